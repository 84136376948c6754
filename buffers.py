"""MultiTaskBuffer: one replay buffer per task, with a long or a short memory.

    buf = MultiTaskBuffer(num_tasks=80, memory="short")
    buf.start_collection(task)                    # right before new data for `task` is collected
    buf.add_trajectory(task, {"obs": ..., "action": ..., "reward": ..., "next_obs": ..., "done": ...})
    rl_batch = buf.sample_transitions(task, 256, rng)   # SAC: every stored transition of the task
    context = buf.sample_context(task, 100, rng)        # task inference: the memory window only

The memory strategy acts only through the two window functions below: `inference_window` (what the
inference network samples) and `rl_window` (what the RL batch samples; everything except in short-all).
Each sees a task's `History` (per stored trajectory: its round, iteration, length, return; the clocks) and
returns a sampling weight per trajectory: a 0/1 mask (every mode here) draws uniformly over the transitions
inside the window; other weights make a transition of trajectory i w_i / w_j times as likely as one of
trajectory j (e.g. newer rounds more likely). `python buffers.py --report MODE` shows what a mode draws.
"""

from typing import NamedTuple

import numpy as np

MEMORY_MODES = ("long", "short", "short-all")  # the study's modes; also "last-K" for any K >= 1 (memory_rounds)


def memory_rounds(memory):
    """How many of a task's latest collection rounds the inference network samples: every round (None) for
    long, 1 for short and short-all, K for last-K (the dial between them: short is last-1). Anything else
    is not a memory mode: ValueError."""
    if memory == "long":
        return None
    if memory in ("short", "short-all"):
        return 1
    k = memory[len("last-"):] if isinstance(memory, str) and memory.startswith("last-") else ""
    if not (k.isdecimal() and k == str(int(k)) and int(k) >= 1):  # last-3, not last-0, last-03 or last-x
        raise ValueError(f"unknown memory mode {memory!r}; expected one of {', '.join(MEMORY_MODES)} "
                         "or last-K (K >= 1), or a mode of your own in inference_window")
    return int(k)


class History(NamedTuple):
    """What a window function sees of one task: an entry per stored trajectory (read-only), then the clocks."""
    round: np.ndarray  # the task's collection round it came from (1, 2, ...: its start_collection calls)
    collected_at: np.ndarray  # the training iteration it was collected at (set_clock)
    length: np.ndarray  # its number of transitions
    episode_return: np.ndarray  # the sum of its rewards
    for_inference: np.ndarray  # bool: the inference network may sample it (PEARL's RL-only episodes: False)
    current_round: int  # the task's latest round
    now: int  # the training iteration, 0 to total_iterations - 1
    total_iterations: int  # the run's


def check_memory(memory):
    """What --memory and MultiTaskBuffer accept: a mode whose windows give usable weights on a small history, at
    the first iteration and the last (a ValueError otherwise, in one line, before any run folder exists)."""
    for now in (0, 99):  # two rounds, each an inference and an RL-only trajectory; returns equal, then not
        history = History(np.array([1, 1, 2, 2]), np.array([0, 0, now, now]), np.full(4, 10), np.array([0, 0, 0, 2.0]),
                          np.array([True, False, True, False]), current_round=2, now=now, total_iterations=100)
        try:
            inference, rl = inference_window(memory, history), rl_window(memory, history)
        except ValueError:
            raise
        except Exception as error:  # noqa: BLE001  (a student's window: a ZeroDivisionError, a TypeError, ...)
            raise ValueError(f"memory mode {memory!r}: its window fails on a test history ({type(error).__name__}: "
                             f"{error})") from None
        inference, rl = np.asarray(inference, float), None if rl is None else np.asarray(rl, float)
        usable = [w.shape == (4,) and np.isfinite(w).all() and (w >= 0).all() for w in (inference, rl) if w is not None]
        if not all(usable) or inference[[1, 3]].any() or not inference.any() or (rl is not None and not rl[2:].any()):
            raise ValueError(f"memory mode {memory!r}: its windows must give a finite weight >= 0 per trajectory, 0 "
                             "to RL-only ones and some to inference data (the RL window: to the latest round)")
    return memory


def inference_window(memory, history):
    """The weight with which the inference network samples each stored trajectory of a task (here a 0/1
    mask: which trajectories it may sample).

    Long memory: every trajectory ever stored for inference, so the encoder sees the task's whole
    history, collected by many past policies. Short memory (and short-all): only trajectories from the
    latest collection round (PEARL clears a task's context buffer right before collecting for it), so
    the encoder sees only the task's most recent data, made by the policy of that round (a task is
    collected every few iterations, so that policy is a recent one, not always the current one);
    last-K: the latest K rounds.
    """
    # A mode of your own: an `if memory == "name": return weights` here (README, "Modify the sampler").
    kept = memory_rounds(memory)  # long: None (all), short and short-all: 1, last-K: K; any other: ValueError
    if kept is None:
        return history.for_inference
    return history.for_inference & (history.round > history.current_round - kept)


def rl_window(memory, history):
    """The weight with which the RL batch samples each stored trajectory of a task (here a 0/1 mask), or
    None for every stored transition alike. Long and short: None (PEARL's code never clears the RL buffer).
    Short-all, the paper's wording (section 3.3, "clearing the replay buffer at the start of each training
    iteration") read per task: only the task's latest collection round (clearing every task's data each
    iteration would leave the tasks not collected in it with nothing to sample)."""
    if memory == "short-all":
        return history.round == history.current_round
    return None


class TaskStorage:
    """The transitions of one task in preallocated ring arrays, plus one row of metadata per trajectory."""

    def __init__(self, capacity):
        self.capacity = capacity
        self.arrays = None  # key -> array [allocated, ...], created by the first trajectory
        self.num_added = 0  # transitions ever added; transition i lives in slot i % capacity
        self.round = 0  # current collection round, advanced by start_collection
        # Trajectory metadata: start (absolute index), length, round, iteration, return, for_inference.
        self.traj_start = np.zeros(16, np.int64)
        self.traj_length = np.zeros(16, np.int64)
        self.traj_round = np.zeros(16, np.int64)
        self.traj_iteration = np.zeros(16, np.int64)
        self.traj_return = np.zeros(16)
        self.traj_for_inference = np.zeros(16, bool)
        self.num_traj = 0

    @property
    def size(self):
        return min(self.num_added, self.capacity)

    def check_keys(self, traj):
        if not isinstance(traj, dict) or not traj:
            raise ValueError("a trajectory must be a non-empty dict of arrays")
        traj = {key: np.asarray(value) for key, value in traj.items()}
        for key, value in traj.items():
            if value.dtype.kind == "f" and not np.isfinite(value).all():
                raise ValueError(f"trajectory array {key!r} holds NaN or infinite values; expected finite numbers")
        lengths = {key: (value.shape[0] if value.ndim else 0) for key, value in traj.items()}
        length = lengths[next(iter(traj))]
        if length == 0 or any(n != length for n in lengths.values()):
            raise ValueError(f"all arrays of a trajectory need the same non-zero first dim, got {lengths}")
        if length > self.capacity:
            raise ValueError(f"trajectory of length {length} exceeds the capacity {self.capacity}")
        if self.arrays is not None:
            expected = {key: array.shape[1:] for key, array in self.arrays.items()}
            got = {key: value.shape[1:] for key, value in traj.items()}
            if expected != got:
                raise ValueError(f"trajectory keys/shapes {got} do not match this task's {expected}")
            for key, value in traj.items():  # e.g. float rewards into an int array would be truncated
                if not np.can_cast(value.dtype, self.arrays[key].dtype, casting="same_kind"):
                    raise ValueError(f"trajectory array {key!r} has dtype {value.dtype}, but this task stores "
                                     f"{self.arrays[key].dtype} (fixed by its first trajectory)")
        return traj, length

    def grow(self, needed):
        """Double the arrays (up to capacity) until `needed` transitions fit; only before the ring wraps."""
        allocated = self.allocated
        if needed <= allocated or allocated == self.capacity:
            return
        new_size = allocated
        while new_size < min(needed, self.capacity):
            new_size = min(2 * new_size, self.capacity)
        for key, array in self.arrays.items():
            bigger = np.zeros((new_size,) + array.shape[1:], array.dtype)
            bigger[:allocated] = array
            self.arrays[key] = bigger

    def add(self, traj, for_inference, iteration):
        traj, length = self.check_keys(traj)
        if self.arrays is None:
            first_size = min(self.capacity, max(1024, length))
            self.arrays = {k: np.zeros((first_size,) + v.shape[1:], v.dtype) for k, v in traj.items()}
        self.grow(self.num_added + length)
        allocated = self.allocated
        start = self.num_added % allocated
        for key, value in traj.items():
            if start + length <= allocated:  # the usual case: one contiguous slice of the ring
                self.arrays[key][start:start + length] = value
            else:  # the trajectory wraps around the end of the ring
                self.arrays[key][(start + np.arange(length)) % allocated] = value
        if self.num_traj == len(self.traj_start):
            for name in self.METADATA:
                setattr(self, name, np.resize(getattr(self, name), 2 * self.num_traj))
        i = self.num_traj
        self.traj_start[i], self.traj_length[i] = self.num_added, length
        self.traj_round[i], self.traj_iteration[i], self.traj_for_inference[i] = self.round, iteration, for_inference
        self.traj_return[i] = np.sum(traj.get("reward", 0.0))
        self.num_traj += 1
        self.num_added += length

    def fully_stored(self):
        """Mask over trajectories: True where FIFO eviction has not touched any of its transitions."""
        return self.traj_start[:self.num_traj] >= self.num_added - self.capacity

    def weighted(self, weights):
        """(indices, weights) of the fully stored trajectories (FIFO) with a positive window weight."""
        weights = np.asarray(weights, dtype=float)
        if weights.shape != (self.num_traj,) or not np.all(np.isfinite(weights) & (weights >= 0)):
            raise ValueError(f"a window needs one finite weight >= 0 per trajectory ({self.num_traj}), got "
                             f"{weights.shape} {weights[:5]}")
        trajs = np.flatnonzero(self.fully_stored() & (weights > 0))
        return trajs, weights[trajs]

    def history(self, clock):
        """The window functions' view of this task (clock: the training iteration and the run's iterations)."""
        n = self.num_traj
        views = [getattr(self, name)[:n] for name in ("traj_round", "traj_iteration", "traj_length", "traj_return",
                                                      "traj_for_inference")]
        for view in views:  # read-only: a window's `w &= ...` on them would rewrite the buffer
            view.flags.writeable = False
        return History(*views, self.round, *clock)

    def window(self, memory, clock):
        """(indices, weights) of the trajectories in the inference window that are still fully stored."""
        return self.weighted(inference_window(memory, self.history(clock)))

    def rl_trajectories(self, memory, clock):
        """(indices, weights) of the fully stored trajectories in the RL window, or None when it is all
        stored data alike."""
        weights = rl_window(memory, self.history(clock))
        return None if weights is None else self.weighted(weights)

    def mean_age(self, window, now):
        """The mean age (iterations since collection) of the transitions a window draws, as it weights them;
        window None: every stored transition alike, partly evicted trajectories by the part still stored."""
        if window is None:
            start, length = self.traj_start[:self.num_traj], self.traj_length[:self.num_traj]
            trajs = np.arange(self.num_traj)
            mass = np.clip(start + length - (self.num_added - self.capacity), 0, length)
        else:
            trajs, weights = window
            mass = weights * self.traj_length[trajs]
        return np.sum(mass * (now - self.traj_iteration[trajs])) / np.sum(mass)

    def sample_from(self, trajs, weights, n, rng):
        """Absolute indices of n transitions of trajectories `trajs`, in collection order: uniform over their
        transitions when the weights are equal (one integer draw each), else a transition of trajectory i
        with probability proportional to weights[i] (one uniform draw each: which trajectory and where)."""
        lengths = self.traj_length[trajs]
        if np.all(weights == weights[0]):
            offsets = np.concatenate(([0], np.cumsum(lengths)))
            picks = np.sort(rng.integers(0, offsets[-1], size=n))
            which = np.searchsorted(offsets, picks, side="right") - 1
            return self.traj_start[trajs][which] + picks - offsets[which]
        mass = np.concatenate(([0.0], np.cumsum(weights * lengths)))
        u = np.sort(rng.random(n)) * mass[-1]
        which = np.minimum(np.searchsorted(mass, u, side="right") - 1, len(trajs) - 1)
        step = np.minimum(((u - mass[which]) / weights[which]).astype(np.int64), lengths[which] - 1)
        return self.traj_start[trajs][which] + step

    def common_length(self, trajs, task):
        """The length T shared by the trajectories `trajs` (whole-trajectory batches need one T)."""
        lengths = self.traj_length[trajs]
        if np.any(lengths != lengths[0]):
            raise ValueError(f"task {task}: trajectories have different lengths {np.unique(lengths)}")
        return lengths[0]

    def gather(self, absolute_indices):
        slots = absolute_indices % self.allocated
        return {key: array.take(slots, axis=0) for key, array in self.arrays.items()}

    METADATA = ("traj_start", "traj_length", "traj_round", "traj_iteration", "traj_return", "traj_for_inference")

    def state_dict(self, prefix):
        """Everything this task holds as flat numpy arrays (for a checkpoint): the counters, the trajectory
        metadata and the used part of the ring arrays with their allocated length."""
        state = {prefix + "counters": np.array([self.num_added, self.round, self.num_traj, self.allocated])}
        state.update({prefix + name: getattr(self, name)[:self.num_traj] for name in self.METADATA})
        for key, array in (self.arrays or {}).items():
            state[prefix + "data/" + key] = array[:min(self.num_added, self.allocated)]
        return state

    def load_state_dict(self, state, prefix):
        self.num_added, self.round, self.num_traj, allocated = (int(x) for x in state[prefix + "counters"])
        data = {key[len(prefix + "data/"):]: value for key, value in state.items() if key.startswith(prefix + "data/")}
        if any(prefix + name not in state for name in self.METADATA):
            raise ValueError("the buffer state predates the trajectories' iterations and returns: resume the run with "
                             "the code that wrote it")
        start, length = state[prefix + "traj_start"], state[prefix + "traj_length"]
        if (min(self.num_added, self.round, self.num_traj, allocated) < 0 or allocated > self.capacity
                or allocated < min(self.num_added, self.capacity) or bool(data) != (self.num_added > 0)
                or any(len(state[prefix + name]) != self.num_traj for name in self.METADATA)
                or (self.num_traj and start[-1] + length[-1] != self.num_added)
                or any(len(value) != min(self.num_added, allocated) for value in data.values())):
            raise ValueError(f"{prefix[:-1]}: its counters, trajectory records and stored arrays do not agree")
        for name in self.METADATA:
            setattr(self, name, np.resize(state[prefix + name], max(16, self.num_traj)))
        if not all(np.isfinite(value).all() for value in data.values()):
            raise ValueError("the stored transitions hold a non-finite number")
        self.arrays = None
        if data:  # the same allocated length as before, so every transition keeps its ring slot
            self.arrays = {key: np.zeros((allocated,) + value.shape[1:], value.dtype) for key, value in data.items()}
            for key, value in data.items():
                self.arrays[key][:len(value)] = value

    @property
    def allocated(self):
        return 0 if self.arrays is None else len(next(iter(self.arrays.values())))


class MultiTaskBuffer:
    """Per-task replay storage; `capacity` is in transitions per task, FIFO."""

    def __init__(self, num_tasks, memory="long", capacity=100_000):
        check_memory(memory)  # a ValueError for anything but a usable memory mode
        for name, value in (("num_tasks", num_tasks), ("capacity", capacity)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise TypeError(f"{name} must be a positive integer, got {value!r}")
            if value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        self.memory = memory
        self.tasks = [TaskStorage(int(capacity)) for _ in range(int(num_tasks))]
        self.clock = (0, 1)  # the training iteration and the run's total, for the windows

    def set_clock(self, iteration, iterations):
        """The training clock: new trajectories are stamped with `iteration`; the windows see both."""
        self.clock = (int(iteration), int(iterations))

    def storage(self, task, n=1, rng=None):
        if rng is not None and not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        if not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"batch size must be a positive integer, got {n!r}")
        if isinstance(task, bool) or not isinstance(task, (int, np.integer)):
            raise ValueError(f"task index must be an integer, got {task!r}")
        if not 0 <= task < len(self.tasks):
            raise ValueError(f"task index {task} out of range [0, {len(self.tasks)})")
        return self.tasks[task]

    def start_collection(self, task):
        """A new collection round begins for `task`: in short memory its older inference data leaves the window."""
        self.storage(task).round += 1

    def add_trajectory(self, task, traj, for_inference=True):
        if not isinstance(for_inference, (bool, np.bool_)):  # "False" would count as True
            raise TypeError(f"for_inference must be a bool, got {for_inference!r}")
        self.storage(task).add(traj, bool(for_inference), self.clock[0])

    def sample_transitions(self, task, n, rng):
        """RL batch: n transitions uniformly over the RL window (long, short: ALL stored transitions)."""
        storage = self.storage(task, n, rng)
        window = storage.rl_trajectories(self.memory, self.clock)
        if storage.size == 0 or (window is not None and len(window[0]) == 0):
            raise ValueError(f"task {task}: no stored transitions in the {self.memory}-memory RL window")
        if window is None:  # every stored transition, including those of partly evicted trajectories
            newest = storage.num_added
            return storage.gather(rng.integers(newest - storage.size, newest, size=n))
        return storage.gather(storage.sample_from(*window, n, rng))

    def sample_context(self, task, n, rng):
        """Inference batch: n transitions from the window (uniformly for a 0/1 window), in collection order."""
        storage = self.storage(task, n, rng)
        return storage.gather(storage.sample_from(*self.nonempty_window(task), n, rng))

    def sample_trajectories(self, task, n, rng):
        """Inference batch: n whole trajectories from the window (equal lengths; drawn with probability
        proportional to their weights, uniformly for a 0/1 window), arrays [n, T, ...]."""
        storage = self.storage(task, n, rng)
        trajs, weights = self.nonempty_window(task)
        length = storage.common_length(trajs, task)
        if np.all(weights == weights[0]):
            chosen = trajs[rng.integers(0, len(trajs), size=n)]
        else:
            chosen = trajs[rng.choice(len(trajs), size=n, p=weights / weights.sum())]
        return storage.gather(storage.traj_start[chosen][:, None] + np.arange(length))

    def nonempty_window(self, task):
        trajs, weights = self.storage(task).window(self.memory, self.clock)
        if len(trajs) == 0:
            raise ValueError(f"task {task}: the {self.memory}-memory inference window is empty "
                             "(no for_inference data since the last start_collection?)")
        return trajs, weights

    def relabel(self, task, function):
        """Rewrite stored data in place: `function` gets every fully stored trajectory of the task (any
        window, equal lengths) as arrays [n, T, ...] and returns a dict of new arrays for some keys.
        VariBAD uses it to recompute its stored beliefs with the current encoder."""
        storage = self.storage(task)
        trajs = np.flatnonzero(storage.fully_stored())
        if len(trajs) == 0:
            return
        index = storage.traj_start[trajs][:, None] + np.arange(storage.common_length(trajs, task))
        slots = index % storage.allocated
        for key, value in function(storage.gather(index)).items():
            storage.arrays[key][slots] = value

    def state_dict(self):
        """The whole buffer as a flat dict of numpy arrays; load_state_dict(state_dict()) restores it exactly,
        so a resumed run draws the same batches as one left alone."""
        state = {"layout": np.array([len(self.tasks), self.tasks[0].capacity, self.memory_index()]),
                 "memory": np.frombuffer(self.memory.encode(), np.uint8).copy()}
        for task, storage in enumerate(self.tasks):
            state.update(storage.state_dict(f"task{task}/"))
        return state

    def memory_index(self):
        """The memory's index in MEMORY_MODES (-1 for last-K and any added mode: the "memory" entry names it)."""
        return MEMORY_MODES.index(self.memory) if self.memory in MEMORY_MODES else -1

    def load_state_dict(self, state):
        layout = [len(self.tasks), self.tasks[0].capacity, self.memory_index()]
        saved = bytes(state["memory"]).decode() if "memory" in state else None  # older checkpoints: the index only
        if [int(x) for x in state["layout"]] != layout or saved not in (None, self.memory):
            raise ValueError(f"buffer state of (tasks, capacity, memory index) {state['layout'].tolist()} and memory "
                             f"{saved!r} does not fit this buffer's {layout} and {self.memory!r}")
        for task, storage in enumerate(self.tasks):
            storage.load_state_dict(state, f"task{task}/")
        stored = [storage.arrays for storage in self.tasks if storage.arrays]
        kinds = {(key, array.shape[1:], array.dtype) for arrays in stored for key, array in arrays.items()}
        if len(kinds) != len({key for key, _, _ in kinds}) or len({frozenset(arrays) for arrays in stored}) > 1:
            raise ValueError("the tasks' stored arrays differ in their keys, shapes or dtypes")

    def num_transitions(self, task):
        return self.storage(task).size

    def num_inference_transitions(self, task):
        storage = self.storage(task)
        return int(storage.traj_length[storage.window(self.memory, self.clock)[0]].sum())

    def mean_ages(self):
        """The mean age, in iterations since collection, of the data each window draws, over the tasks holding
        any (a meta-batch draws its tasks alike): what a memory mode does, visible in any run."""
        ages, now = {"inference_age": [], "rl_age": []}, self.clock[0]
        for storage in self.tasks:
            if storage.num_traj:
                window = storage.window(self.memory, self.clock)
                if len(window[0]):
                    ages["inference_age"].append(storage.mean_age(window, now))
                ages["rl_age"].append(storage.mean_age(storage.rl_trajectories(self.memory, self.clock), now))
        return {key: float(np.mean(values)) if values else float("nan") for key, values in ages.items()}


def window_report(memory, now=127, iterations=128, every=16, horizon=60):
    """What `memory` draws from one synthetic task at iteration `now`: a round every `every` iterations (80 train
    tasks, 5 collected per iteration), each of two inference episodes and two RL-only ones, their returns best in
    rounds 4 and 7 (not rising with training: a return-weighted mode reads apart from a recent one). Per
    round, the share of the draws of each window; then the mean ages next to long's and short's."""
    modes, rounds = list(dict.fromkeys((memory, "long", "short"))), now // every + 1
    buffers = {mode: MultiTaskBuffer(1, memory=mode) for mode in modes}
    for k in range(rounds):
        for buffer in buffers.values():
            buffer.set_clock(k * every, iterations)
            buffer.start_collection(0)
            for offset, for_inference in ((0.0, True), (0.5, True), (-1.0, False), (-0.5, False)):
                reward = np.full(horizon, (5 * k % 8 + 1 + offset) / horizon)  # returns 0-8.5, by round
                buffer.add_trajectory(0, {"reward": reward, "obs": np.zeros((horizon, 1))}, for_inference)
    for buffer in buffers.values():
        buffer.set_clock(now, iterations)
    storage, clock = buffers[memory].tasks[0], buffers[memory].clock
    history = storage.history(clock)

    def shares(window):  # of the draws, per round
        trajs, weights = (np.arange(storage.num_traj), np.ones(storage.num_traj)) if window is None else window
        mass = np.bincount(history.round[trajs], weights * history.length[trajs], minlength=rounds + 1)[1:]
        return mass / mass.sum()

    print(f"memory {memory}: one task, a round every {every} iterations, now iteration {clock[0]} of {clock[1]}")
    print("round  collected at  age  returns (inference | RL-only)  inference draws  RL draws")
    inference, rl = shares(storage.window(memory, clock)), shares(storage.rl_trajectories(memory, clock))
    for k in range(rounds):
        returns = history.episode_return[history.round == k + 1]
        print(f"{k + 1:5d}  {k * every:12d}  {clock[0] - k * every:3d}  {returns[0]:7.1f} {returns[1]:4.1f} | "
              f"{returns[2]:4.1f} {returns[3]:4.1f}  {inference[k]:15.1%}  {rl[k]:8.1%}")
    for mode, buffer in buffers.items():
        ages = buffer.mean_ages()
        print(f"mean age, {mode:>9}: inference {ages['inference_age']:5.1f}, RL {ages['rl_age']:5.1f} iterations")


if __name__ == "__main__":
    import argparse
    parser = argparse.ArgumentParser(description="What a memory mode's windows draw from a synthetic task.")
    parser.add_argument("--report", metavar="MODE", required=True, help="a memory mode, e.g. short, long, last-3")
    parser.add_argument("--now", type=int, default=127, help="the training iteration (of 128) at which the windows "
                        "are read (default: 127, the last)")
    args = parser.parse_args()
    if not 0 <= args.now < 128:
        parser.error(f"--now must be an iteration in 0-127, got {args.now}")
    try:
        window_report(check_memory(args.report), args.now)
    except ValueError as error:
        parser.error(str(error))
