"""Tests for buffers.py: the long/short inference window, the RL sampler, FIFO, errors.

Every test trajectory carries its own provenance inside its arrays: `round` (collection round id),
`task` (task index), `kind` (1 = inference data, 0 = RL-only) and `serial` (a per-task running index of
the transition), so a sampled batch tells exactly where each of its rows came from.
"""

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from buffers import MEMORY_MODES, MultiTaskBuffer  # noqa: E402


class Feeder:
    """Adds tagged trajectories to a buffer and keeps the per-task serial counter."""

    def __init__(self, buf):
        self.buf = buf
        self.serial = {}

    def add(self, task, T=10, round_id=0, for_inference=True):
        start = self.serial.get(task, 0)
        self.serial[task] = start + T
        self.buf.add_trajectory(task, make_traj(T, round_id, task, start, for_inference), for_inference=for_inference)
        return start


def make_traj(T, round_id=0, task=0, start=0, for_inference=True):
    serial = np.arange(start, start + T)
    return {
        "obs": np.stack([serial, serial + 0.5, serial + 0.25], axis=1).astype(np.float32),
        "action": np.full((T, 2), round_id, np.float32),
        "reward": serial.astype(np.float32) * -1.0,
        "next_obs": np.stack([serial + 1, serial + 1.5, serial + 1.25], axis=1).astype(np.float32),
        "done": serial % 2 == 0,
        "round": np.full(T, round_id, np.int64),
        "task": np.full(T, task, np.int64),
        "kind": np.full(T, int(for_inference), np.int64),
        "serial": serial,
    }


def assert_rows_consistent(batch):
    """Each sampled row is one transition: all keys of the row agree with its serial number."""
    serial = batch["serial"]
    np.testing.assert_array_equal(batch["obs"][..., 0], serial.astype(np.float32))
    np.testing.assert_array_equal(batch["next_obs"][..., 0], (serial + 1).astype(np.float32))
    np.testing.assert_array_equal(batch["reward"], -serial.astype(np.float32))
    np.testing.assert_array_equal(batch["done"], serial % 2 == 0)
    np.testing.assert_array_equal(batch["action"][..., 0], batch["round"].astype(np.float32))
    assert batch["done"].dtype == bool and batch["obs"].dtype == np.float32


def rng(seed=0):
    return np.random.default_rng(seed)


def fill_rounds(buf, rounds=4, trajs_per_round=3, T=10, task=0, feeder=None):
    """start_collection + `trajs_per_round` inference trajectories per round; round ids 1..rounds."""
    feeder = feeder or Feeder(buf)
    for r in range(1, rounds + 1):
        buf.start_collection(task)
        for _ in range(trajs_per_round):
            feeder.add(task, T, round_id=r)
    return feeder


# ---------------------------------------------------------------------------------------------
# The memory window
# ---------------------------------------------------------------------------------------------


def test_short_memory_only_samples_current_round():
    """short: after each start_collection, sample_context/sample_trajectories see only that round's data."""
    buf = MultiTaskBuffer(1, memory="short")
    feeder = Feeder(buf)
    for r in range(1, 6):
        buf.start_collection(0)
        for _ in range(3):
            feeder.add(0, T=10, round_id=r)
        context = buf.sample_context(0, 500, rng(r))
        trajs = buf.sample_trajectories(0, 30, rng(r))
        assert set(context["round"].tolist()) == {r}
        assert set(trajs["round"].ravel().tolist()) == {r}
        assert trajs["obs"].shape == (30, 10, 3) and trajs["reward"].shape == (30, 10)
        assert_rows_consistent(context)
        assert_rows_consistent(trajs)
        assert buf.num_inference_transitions(0) == 3 * 10  # the last round's size
        assert buf.num_transitions(0) == r * 3 * 10  # the RL buffer keeps everything


def test_long_memory_samples_old_rounds():
    """long: the window holds every inference trajectory ever stored, so old rounds appear in samples."""
    buf = MultiTaskBuffer(1, memory="long")
    feeder = Feeder(buf)
    for r in range(1, 6):
        buf.start_collection(0)
        for _ in range(3):
            feeder.add(0, T=10, round_id=r)
        assert buf.num_inference_transitions(0) == r * 3 * 10  # grows with every round
        assert set(buf.sample_context(0, 2000, rng(r))["round"].tolist()) == set(range(1, r + 1))
        assert set(buf.sample_trajectories(0, 300, rng(r))["round"].ravel().tolist()) == set(range(1, r + 1))


def test_short_memory_window_empty_right_after_start_collection():
    """short: start_collection empties the window until new inference data arrives; RL data stays."""
    buf = MultiTaskBuffer(1, memory="short")
    fill_rounds(buf, rounds=2)
    buf.start_collection(0)
    assert buf.num_inference_transitions(0) == 0
    assert buf.num_transitions(0) == 60
    with pytest.raises(ValueError, match="inference window is empty"):
        buf.sample_context(0, 8, rng())
    with pytest.raises(ValueError, match="inference window is empty"):
        buf.sample_trajectories(0, 2, rng())
    assert len(buf.sample_transitions(0, 8, rng())["serial"]) == 8


def test_sample_transitions_identical_in_both_modes():
    """RL sampler: same data and the same rng seed give identical arrays in long and short mode."""
    buffers = {mode: MultiTaskBuffer(2, memory=mode) for mode in ("long", "short")}
    for buf in buffers.values():
        feeder = Feeder(buf)
        for task in (0, 1):
            fill_rounds(buf, rounds=3, task=task, feeder=feeder)
            feeder.add(task, T=10, round_id=9, for_inference=False)
    for task in (0, 1):
        long_batch = buffers["long"].sample_transitions(task, 1000, rng(42))
        short_batch = buffers["short"].sample_transitions(task, 1000, rng(42))
        assert long_batch.keys() == short_batch.keys()
        for key in long_batch:
            np.testing.assert_array_equal(long_batch[key], short_batch[key])
        # it covers all rounds and RL-only data in the short mode too
        assert set(short_batch["round"].tolist()) == {1, 2, 3, 9}
        assert buffers["long"].num_transitions(task) == buffers["short"].num_transitions(task) == 100


@pytest.mark.parametrize("memory", ["long", "short"])
def test_rl_only_data_never_reaches_inference(memory):
    """for_inference=False: never in sample_context/sample_trajectories (either mode), but in sample_transitions."""
    buf = MultiTaskBuffer(1, memory=memory)
    feeder = Feeder(buf)
    for r in range(1, 4):
        buf.start_collection(0)
        feeder.add(0, T=10, round_id=r, for_inference=True)
        feeder.add(0, T=10, round_id=r, for_inference=False)
        feeder.add(0, T=10, round_id=r, for_inference=False)
        assert set(buf.sample_context(0, 1000, rng(r))["kind"].tolist()) == {1}
        assert set(buf.sample_trajectories(0, 100, rng(r))["kind"].ravel().tolist()) == {1}
        assert set(buf.sample_transitions(0, 1000, rng(r))["kind"].tolist()) == {0, 1}
        assert buf.num_inference_transitions(0) == (10 if memory == "short" else 10 * r)


@pytest.mark.parametrize("memory", ["long", "short"])
def test_window_of_only_rl_data_is_empty(memory):
    """for_inference=False only: the inference window is empty (clear error), the RL sampler works."""
    buf = MultiTaskBuffer(1, memory=memory)
    buf.start_collection(0)
    Feeder(buf).add(0, T=10, for_inference=False)
    assert buf.num_inference_transitions(0) == 0
    with pytest.raises(ValueError, match="window is empty"):
        buf.sample_context(0, 4, rng())
    assert buf.sample_transitions(0, 4, rng())["kind"].tolist() == [0, 0, 0, 0]


@pytest.mark.parametrize("memory", ["long", "short"])
def test_per_task_isolation(memory):
    """Tasks are independent: samples of task k only hold task k; start_collection of one task leaves the others alone."""
    buf = MultiTaskBuffer(3, memory=memory)
    feeder = Feeder(buf)
    for task in range(3):
        buf.start_collection(task)
        for _ in range(task + 1):
            feeder.add(task, T=10, round_id=task + 1)
    buf.start_collection(0)  # task 0 starts a new round; tasks 1 and 2 must be unaffected
    for task in (1, 2):
        assert buf.num_transitions(task) == buf.num_inference_transitions(task) == 10 * (task + 1)
        for batch in (buf.sample_context(task, 200, rng()), buf.sample_transitions(task, 200, rng()),
                      buf.sample_trajectories(task, 20, rng())):
            assert set(batch["task"].ravel().tolist()) == {task}
    assert buf.num_inference_transitions(0) == (0 if memory == "short" else 10)
    assert set(buf.sample_transitions(0, 100, rng())["task"].tolist()) == {0}


def test_sample_context_in_collection_order():
    """sample_context returns its transitions in collection order (non-decreasing serial), across rounds."""
    buf = MultiTaskBuffer(1, memory="long")
    fill_rounds(buf, rounds=5, trajs_per_round=4, T=25)
    for seed in range(5):
        serial = buf.sample_context(0, 256, rng(seed))["serial"]
        assert np.all(np.diff(serial) >= 0)
        assert len(np.unique(serial)) > 100  # a real sample, not one repeated transition


def test_same_seeded_generator_same_batch():
    """The same seeded numpy Generator gives the same batch from every sampler; another seed differs."""
    buf = MultiTaskBuffer(1, memory="long")
    fill_rounds(buf, rounds=3, trajs_per_round=4, T=10)
    for sample, n in ((buf.sample_transitions, 64), (buf.sample_context, 64), (buf.sample_trajectories, 8)):
        a, b, c = sample(0, n, rng(5)), sample(0, n, rng(5)), sample(0, n, rng(6))
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
        assert not np.array_equal(a["serial"], c["serial"])


def test_sample_trajectories_are_whole_and_contiguous():
    """sample_trajectories returns whole stored trajectories: [n, T, ...], consecutive serials from a trajectory start."""
    buf = MultiTaskBuffer(1, memory="long")
    fill_rounds(buf, rounds=2, trajs_per_round=3, T=7)
    batch = buf.sample_trajectories(0, 50, rng())
    assert batch["obs"].shape == (50, 7, 3) and batch["done"].shape == (50, 7)
    np.testing.assert_array_equal(batch["serial"], batch["serial"][:, :1] + np.arange(7))
    assert np.all(batch["serial"][:, 0] % 7 == 0)
    assert_rows_consistent(batch)


# ---------------------------------------------------------------------------------------------
# Capacity, FIFO eviction and growth
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("memory", ["long", "short"])
def test_fifo_eviction_at_capacity(memory):
    """FIFO: at capacity the oldest transitions leave the RL sampler; a partly evicted trajectory leaves the window."""
    buf = MultiTaskBuffer(1, memory=memory, capacity=100)
    feeder = Feeder(buf)
    buf.start_collection(0)
    for _ in range(5):  # trajectories with serials [0,30) [30,60) [60,90) [90,120) [120,150)
        feeder.add(0, T=30)
    assert buf.num_transitions(0) == 100
    rl = buf.sample_transitions(0, 60_000, rng())
    assert set(rl["serial"].tolist()) == set(range(50, 150))  # exactly the newest 100, nothing older
    counts = np.bincount(rl["serial"] - 50)  # uniform: ~600 each (sd ~24)
    assert counts.min() > 450 and counts.max() < 750
    assert_rows_consistent(rl)
    # trajectory [30, 60) is only partly stored (50..59): not in the inference window any more
    assert buf.num_inference_transitions(0) == 90
    context = buf.sample_context(0, 60_000, rng())
    assert set(context["serial"].tolist()) == set(range(60, 150))
    counts = np.bincount(context["serial"] - 60)  # uniform over the window: ~667 each (sd ~26)
    assert counts.min() > 500 and counts.max() < 830
    assert np.all(np.diff(context["serial"]) >= 0)  # collection order survives the ring wrap
    trajs = buf.sample_trajectories(0, 300, rng())
    assert set(trajs["serial"][:, 0].tolist()) == {60, 90, 120}
    assert_rows_consistent(context)
    assert_rows_consistent(trajs)


def test_fifo_eviction_after_growth():
    """Growth then wrap: with capacity 3000 (arrays start at 1024 and double), 20 x 200 transitions keep the newest 3000."""
    buf = MultiTaskBuffer(1, memory="long", capacity=3000)
    feeder = Feeder(buf)
    for _ in range(20):
        feeder.add(0, T=200)
        assert buf.num_transitions(0) == min(feeder.serial[0], 3000)
    rl = buf.sample_transitions(0, 200_000, rng())
    assert set(rl["serial"].tolist()) == set(range(1000, 4000))
    assert_rows_consistent(rl)
    assert buf.num_inference_transitions(0) == 3000  # trajectory boundaries coincide with the FIFO edge
    trajs = buf.sample_trajectories(0, 500, rng())
    assert set(trajs["serial"][:, 0].tolist()) == set(range(1000, 4000, 200))
    assert_rows_consistent(trajs)


def test_geometric_growth_keeps_data():
    """Geometric growth: every transition survives many adds (4 x 256 fill the first 1024 slots exactly,
    then 300 x 37: 12,124 transitions, several array doublings)."""
    buf = MultiTaskBuffer(1, memory="long", capacity=100_000)
    feeder = Feeder(buf)
    lengths = [256] * 4 + [37] * 300
    for i, T in enumerate(lengths):
        feeder.add(0, T=T, round_id=i % 4)
        if i % 50 == 0:
            allocated = len(buf.tasks[0].arrays["obs"])  # light look inside: preallocated, grown by doubling
            assert feeder.serial[0] <= allocated <= max(1024, 2 * feeder.serial[0])
    total = sum(lengths)
    assert buf.num_transitions(0) == buf.num_inference_transitions(0) == total
    rl = buf.sample_transitions(0, 400_000, rng())
    assert set(rl["serial"].tolist()) == set(range(total))
    assert_rows_consistent(rl)
    context = buf.sample_context(0, 400_000, rng(1))
    assert len(np.unique(context["serial"])) == total
    assert_rows_consistent(context)


# ---------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------


def test_bad_memory_mode_and_sizes():
    """Constructor: unknown memory mode or non-positive sizes raise ValueError saying so."""
    with pytest.raises(ValueError, match="unknown memory mode 'no-such-mode'"):
        MultiTaskBuffer(2, memory="no-such-mode")
    with pytest.raises(ValueError, match="must be a positive integer"):
        MultiTaskBuffer(0)
    with pytest.raises(ValueError, match="must be a positive integer"):
        MultiTaskBuffer(2, capacity=0)


def test_mismatched_keys_and_shapes():
    """add_trajectory: keys or per-step shapes differing from the task's first trajectory raise ValueError."""
    buf = MultiTaskBuffer(2)
    buf.add_trajectory(0, make_traj(5))
    missing = make_traj(5)
    del missing["done"]
    with pytest.raises(ValueError, match="do not match"):
        buf.add_trajectory(0, missing)
    extra = dict(make_traj(5), belief=np.zeros((5, 10)))
    with pytest.raises(ValueError, match="do not match"):
        buf.add_trajectory(0, extra)
    wrong_shape = dict(make_traj(5), obs=np.zeros((5, 4), np.float32))
    with pytest.raises(ValueError, match=r"keys/shapes .*\(4,\).*do not match"):
        buf.add_trajectory(0, wrong_shape)
    # another task has its own (still unset) layout
    buf.add_trajectory(1, wrong_shape)
    assert buf.num_transitions(1) == 5 and buf.num_transitions(0) == 5


def test_unequal_or_empty_first_dims():
    """add_trajectory: arrays with unequal or zero first dims, scalars, non-dicts, over-capacity raise ValueError."""
    buf = MultiTaskBuffer(1, capacity=50)
    with pytest.raises(ValueError, match="same non-zero first dim"):
        buf.add_trajectory(0, dict(make_traj(5), reward=np.zeros(4)))
    with pytest.raises(ValueError, match="same non-zero first dim"):
        buf.add_trajectory(0, make_traj(0))
    with pytest.raises(ValueError, match="same non-zero first dim"):
        buf.add_trajectory(0, {"obs": np.float32(1.0)})
    with pytest.raises(ValueError, match="non-empty dict"):
        buf.add_trajectory(0, {})
    with pytest.raises(ValueError, match="non-empty dict"):
        buf.add_trajectory(0, [np.zeros(3)])
    with pytest.raises(ValueError, match="exceeds the capacity 50"):
        buf.add_trajectory(0, make_traj(51))
    assert buf.num_transitions(0) == 0  # nothing half-added


def test_empty_buffer_sampling():
    """Sampling a task with no data raises ValueError saying what is empty."""
    buf = MultiTaskBuffer(2, memory="long")
    with pytest.raises(ValueError, match="no stored transitions"):
        buf.sample_transitions(0, 4, rng())
    with pytest.raises(ValueError, match="long-memory inference window is empty"):
        buf.sample_context(0, 4, rng())
    with pytest.raises(ValueError, match="long-memory inference window is empty"):
        buf.sample_trajectories(1, 4, rng())


@pytest.mark.parametrize("task", [-1, 3, 100])
def test_bad_task_index(task):
    """Every method rejects a task index outside [0, num_tasks) with ValueError."""
    buf = MultiTaskBuffer(3)
    buf.add_trajectory(0, make_traj(5))
    calls = [
        lambda: buf.start_collection(task),
        lambda: buf.add_trajectory(task, make_traj(5)),
        lambda: buf.sample_transitions(task, 4, rng()),
        lambda: buf.sample_context(task, 4, rng()),
        lambda: buf.sample_trajectories(task, 4, rng()),
        lambda: buf.num_transitions(task),
        lambda: buf.num_inference_transitions(task),
    ]
    for call in calls:
        with pytest.raises(ValueError, match=rf"task index {task} out of range \[0, 3\)"):
            call()


@pytest.mark.parametrize("n", [0, -5, 2.5, None, "8"])
def test_bad_batch_size(n):
    """Samplers reject a batch size that is not a positive integer with ValueError."""
    buf = MultiTaskBuffer(1)
    buf.add_trajectory(0, make_traj(5))
    for sample in (buf.sample_transitions, buf.sample_context, buf.sample_trajectories):
        with pytest.raises(ValueError, match="batch size must be a positive integer"):
            sample(0, n, rng())


def test_numpy_integer_batch_size_and_task():
    """numpy integers are accepted as batch size and task index (e.g. from rng.integers)."""
    buf = MultiTaskBuffer(2)
    buf.add_trajectory(1, make_traj(5))
    task, n = np.int64(1), np.int64(3)
    assert buf.sample_transitions(task, n, rng())["obs"].shape == (3, 3)
    assert buf.sample_context(task, n, rng())["obs"].shape == (3, 3)
    assert buf.sample_trajectories(task, n, rng())["obs"].shape == (3, 5, 3)


def test_unequal_trajectory_lengths_in_window():
    """sample_trajectories needs equal-length trajectories in the window; otherwise a clear ValueError."""
    buf = MultiTaskBuffer(1, memory="long")
    buf.add_trajectory(0, make_traj(5))
    buf.add_trajectory(0, make_traj(6))
    with pytest.raises(ValueError, match="different lengths"):
        buf.sample_trajectories(0, 2, rng())
    assert buf.sample_context(0, 10, rng())["obs"].shape == (10, 3)  # transitions are fine


def test_relabel_rewrites_every_fully_stored_trajectory():
    """relabel sees all fully stored trajectories (both windows), in order, and writes the new values back."""
    buf = MultiTaskBuffer(2, memory="short", capacity=100)
    feeder = Feeder(buf)
    for round_id in range(5):  # serials [0,30) .. [120,150); [30,60) is partly evicted at capacity 100
        buf.start_collection(0)
        feeder.add(0, T=30, round_id=round_id)
    feeder.add(1, T=30)
    seen = []

    def negate_reward(trajs):
        seen.append(trajs["serial"][:, 0].tolist())
        return {"reward": -trajs["reward"]}

    buf.relabel(0, negate_reward)
    assert seen == [[60, 90, 120]]  # the short window holds only [120,150): relabel ignores windows
    rl = buf.sample_transitions(0, 5000, rng())
    whole = rl["serial"] >= 60
    np.testing.assert_array_equal(rl["reward"][whole], rl["serial"][whole])  # rewritten: -(-serial)
    np.testing.assert_array_equal(rl["reward"][~whole], -rl["serial"][~whole])  # partly evicted: untouched
    assert np.all(buf.sample_transitions(1, 100, rng())["reward"] <= 0)  # other tasks untouched
    buf.relabel(0, lambda trajs: {})  # no-op function is fine; an empty task is skipped
    MultiTaskBuffer(1).relabel(0, negate_reward)
    assert len(seen) == 1


# ---------------------------------------------------------------------------------------------
# short-all: the paper's literal wording (the RL batch forgets too), and input checks
# ---------------------------------------------------------------------------------------------


def test_the_study_memory_modes_are_listed():
    """The study's modes are there (an assignment may add more)."""
    assert {"long", "short", "short-all"} <= set(MEMORY_MODES)


def test_a_01_window_draws_exactly_the_uniform_sample():
    """The memory modes keep their random draws: with a 0/1 window, sample_context draws one integer per
    transition, uniformly over the window's transitions (the rule written out here)."""
    buf = MultiTaskBuffer(1, memory="long")
    feed = Feeder(buf)
    for round_id, T in enumerate([10, 7, 12]):
        buf.start_collection(0)
        feed.add(0, T=T, round_id=round_id)
    draws = np.sort(rng(3).integers(0, 29, size=50))  # 29 transitions in the window, in collection order
    np.testing.assert_array_equal(buf.sample_context(0, 50, rng(3))["serial"], draws)


def filled(memory, rounds=5, T=10):
    """A one-task buffer of `memory` holding `rounds` collection rounds of one inference trajectory each."""
    buf = MultiTaskBuffer(1, memory=memory)
    feed = Feeder(buf)
    for round_id in range(rounds):
        buf.start_collection(0)
        feed.add(0, T=T, round_id=round_id)
    return buf


@pytest.mark.parametrize("k, kept", [(1, {4}), (2, {3, 4}), (4, {1, 2, 3, 4}), (9, {0, 1, 2, 3, 4})])
def test_last_k_samples_the_latest_k_rounds(k, kept):
    buf = filled(f"last-{k}")
    assert set(buf.sample_context(0, 2000, rng())["round"]) == kept
    assert buf.num_inference_transitions(0) == 10 * len(kept)
    assert set(buf.sample_transitions(0, 2000, rng())["round"]) == set(range(5))  # the RL batch: everything


def test_the_dial_ends_are_short_and_long():
    """last-1 draws exactly what short draws; last-K with K at least the rounds so far draws what long does."""
    same = [("short", "last-1"), ("long", "last-5"), ("long", "last-1000")]
    for a, b in same:
        np.testing.assert_array_equal(filled(a).sample_context(0, 300, rng(7))["serial"],
                                      filled(b).sample_context(0, 300, rng(7))["serial"])
        np.testing.assert_array_equal(filled(a).sample_trajectories(0, 30, rng(7))["serial"],
                                      filled(b).sample_trajectories(0, 30, rng(7))["serial"])


@pytest.mark.parametrize("name", ["last-0", "last-03", "last-x", "last-", "last--2", "last3", "Long"])
def test_a_name_that_is_no_memory_mode_is_refused(name):
    with pytest.raises(ValueError, match="expected one of long, short, short-all or last-K"):
        MultiTaskBuffer(1, memory=name)


def test_a_last_k_buffer_restores_from_its_state_and_refuses_another_k():
    buf = filled("last-3")
    restored = MultiTaskBuffer(1, memory="last-3")
    restored.load_state_dict(buf.state_dict())
    np.testing.assert_array_equal(restored.sample_context(0, 50, rng(1))["serial"],
                                  buf.sample_context(0, 50, rng(1))["serial"])
    with pytest.raises(ValueError, match="does not fit"):
        MultiTaskBuffer(1, memory="last-2").load_state_dict(buf.state_dict())


def newer_rounds_more_likely(memory, history):
    """An assignment's window: every round of inference data, a round k rounds old weighted 0.5**k."""
    return history.for_inference * 0.5 ** (history.current_round - history.round)


def test_a_weighted_window_samples_newer_rounds_more_often(monkeypatch):
    """Weights instead of a mask: the latest round is drawn about twice as often per transition as the one
    before it and four times as often as the one before that; RL-only data is never drawn."""
    import buffers
    monkeypatch.setattr(buffers, "inference_window", newer_rounds_more_likely)
    buf = MultiTaskBuffer(1, memory="long")
    feed = Feeder(buf)
    for round_id in range(3):
        buf.start_collection(0)
        feed.add(0, T=20, round_id=round_id)
        feed.add(0, T=20, round_id=round_id, for_inference=False)
    batch = buf.sample_context(0, 70_000, rng())
    assert_rows_consistent(batch)
    assert set(batch["kind"]) == {1}
    counts = np.bincount(batch["round"], minlength=3)
    np.testing.assert_allclose(counts / counts.sum(), [1 / 7, 2 / 7, 4 / 7], atol=0.01)
    assert buf.num_inference_transitions(0) == 60  # weight > 0: in the window
    trajectories = buf.sample_trajectories(0, 7_000, rng())["round"][:, 0]
    np.testing.assert_allclose(np.bincount(trajectories, minlength=3) / 7_000, [1 / 7, 2 / 7, 4 / 7], atol=0.02)


def newest_trajectories(memory, history, budget=4):
    """The README's budget assignment: the task's `budget` newest inference trajectories, whatever their rounds."""
    age = np.cumsum(history.for_inference[::-1])[::-1]
    return history.for_inference & (age <= budget)


def test_a_budget_window_keeps_the_newest_trajectories_across_rounds(monkeypatch):
    """The budget assignment: with 3 inference trajectories per round, a budget of 4 holds the latest round
    and the newest trajectory of the round before; RL-only data never counts against it."""
    import buffers
    monkeypatch.setattr(buffers, "inference_window", newest_trajectories)
    buf = MultiTaskBuffer(1, memory="long")
    feed = Feeder(buf)
    starts = []
    for round_id in range(3):
        buf.start_collection(0)
        starts += [feed.add(0, T=10, round_id=round_id) for _ in range(3)]
        feed.add(0, T=10, round_id=round_id, for_inference=False)
    batch = buf.sample_context(0, 4000, rng())
    assert_rows_consistent(batch)
    assert set(batch["kind"]) == {1} and buf.num_inference_transitions(0) == 40
    assert set(batch["serial"] // 10 * 10) == set(starts[-4:])  # the four newest inference trajectories


def test_an_added_mode_runs_and_checkpoints(monkeypatch):
    """The README's recency assignment, applied as it says (under a name no student's mode takes): a branch of
    inference_window returns its weights, so the name is a memory mode; the buffer samples, and its state (a
    checkpoint's) restores under the same name."""
    import buffers
    with pytest.raises(ValueError, match="unknown memory mode 'test-recency'"):
        buffers.check_memory("test-recency")
    window = buffers.inference_window
    monkeypatch.setattr(buffers, "inference_window", lambda memory, history: (
        newer_rounds_more_likely(memory, history) if memory == "test-recency" else window(memory, history)))
    assert buffers.check_memory("test-recency") == "test-recency"
    buf = filled("test-recency")
    restored = MultiTaskBuffer(1, memory="test-recency")
    restored.load_state_dict(buf.state_dict())
    np.testing.assert_array_equal(restored.sample_context(0, 40, rng(2))["serial"],
                                  buf.sample_context(0, 40, rng(2))["serial"])
    with pytest.raises(ValueError, match="does not fit"):
        MultiTaskBuffer(1, memory="long").load_state_dict(buf.state_dict())


def test_a_window_with_a_negative_weight_is_refused(monkeypatch):
    """Also when it gets past check_memory's small history: the buffer checks every window it draws from."""
    import buffers
    buf = MultiTaskBuffer(1)
    monkeypatch.setattr(buffers, "inference_window", lambda memory, history: history.round - 5.0)
    buf.start_collection(0)
    Feeder(buf).add(0)
    with pytest.raises(ValueError, match="one finite weight >= 0 per trajectory"):
        buf.sample_context(0, 4, rng())


def test_short_all_rl_batch_and_window_see_only_the_latest_round():
    """short-all: after start_collection, both the RL batch (including RL-only data) and the inference
    window hold only the new round; short keeps every round in the RL batch."""
    buffers = {mode: MultiTaskBuffer(1, memory=mode) for mode in ("short", "short-all")}
    for buf in buffers.values():
        feeder = fill_rounds(buf, rounds=3)
        feeder.add(0, T=10, round_id=3, for_inference=False)  # RL-only data of the latest round
    short_all, short = buffers["short-all"], buffers["short"]
    rl = short_all.sample_transitions(0, 2000, rng())
    assert set(rl["round"]) == {3} and set(rl["kind"]) == {0, 1}
    assert_rows_consistent(rl)
    assert set(short.sample_transitions(0, 2000, rng())["round"]) == {1, 2, 3}
    assert set(short_all.sample_context(0, 500, rng())["round"]) == {3}
    assert set(short_all.sample_context(0, 500, rng())["kind"]) == {1}
    assert short_all.num_inference_transitions(0) == 30 and short_all.num_transitions(0) == 100

    short_all.start_collection(0)  # a new round: nothing to sample until its data arrives
    with pytest.raises(ValueError, match="short-all-memory RL window"):
        short_all.sample_transitions(0, 4, rng())
    with pytest.raises(ValueError, match="short-all-memory inference window is empty"):
        short_all.sample_context(0, 4, rng())
    Feeder(short_all).add(0, T=10, round_id=4)
    assert set(short_all.sample_transitions(0, 200, rng())["round"]) == {4}


def test_short_all_rl_batch_is_uniform_over_the_round():
    buf = MultiTaskBuffer(1, memory="short-all")
    buf.start_collection(0)
    feeder = Feeder(buf)
    feeder.add(0, T=10)
    feeder.add(0, T=30)
    counts = np.bincount(buf.sample_transitions(0, 40_000, rng())["serial"], minlength=40)
    assert counts.min() > 800 and counts.max() < 1200  # 1000 expected for each of the 40 transitions


@pytest.mark.parametrize("key, bad", [("reward", np.nan), ("obs", np.inf), ("next_obs", -np.inf)])
def test_non_finite_trajectory_is_rejected(key, bad):
    buf = MultiTaskBuffer(1)
    traj = make_traj(5)
    traj[key] = traj[key].astype(np.float32)
    traj[key][2] = bad
    with pytest.raises(ValueError, match=f"trajectory array '{key}' holds NaN or infinite values"):
        buf.add_trajectory(0, traj)
    assert buf.num_transitions(0) == 0


@pytest.mark.parametrize("task", [1.0, 0.5, "0", None, True])
def test_non_integer_task_index_is_rejected(task):
    buf = MultiTaskBuffer(2)
    with pytest.raises(ValueError, match="task index must be an integer"):
        buf.add_trajectory(task, make_traj(5))
    with pytest.raises(ValueError, match="task index must be an integer"):
        buf.start_collection(task)


def test_a_later_trajectory_may_not_lose_precision_to_the_first_ones_dtype():
    """The first trajectory fixes each array's dtype: a float reward after an int one is refused (it would
    be truncated); ints into a float array and float64 into float32 are the same kind and allowed."""
    buf = MultiTaskBuffer(1)
    buf.add_trajectory(0, dict(make_traj(5), reward=np.arange(5)))  # int rewards
    with pytest.raises(ValueError, match="'reward' has dtype float64, but this task stores int64"):
        buf.add_trajectory(0, dict(make_traj(5), reward=np.full(5, 0.5)))
    buf.add_trajectory(0, dict(make_traj(5), reward=np.arange(5), obs=np.zeros((5, 3))))  # float64 obs into float32
    assert buf.num_transitions(0) == 10


@pytest.mark.parametrize("memory", MEMORY_MODES)
def test_state_dict_restores_the_buffer_exactly(memory):
    """A buffer restored from state_dict() holds the same data in the same ring slots: the same generator
    draws the same batches from both, also after both grow, wrap around (FIFO) and are relabelled."""
    a, b = MultiTaskBuffer(3, memory=memory, capacity=2500), MultiTaskBuffer(3, memory=memory, capacity=2500)
    feeder = Feeder(a)
    for task in range(2):  # task 2 stays empty
        fill_rounds(a, rounds=5, trajs_per_round=3, T=100, task=task, feeder=feeder)
    b.load_state_dict(a.state_dict())
    for buf in (a, b):
        for task in range(2):
            buf.start_collection(task)
            for _ in range(15):  # grows past 2500 transitions: the ring wraps
                buf.add_trajectory(task, make_traj(100, round_id=9, task=task, start=10_000))
        buf.relabel(0, lambda trajs: {"reward": trajs["reward"] * 2})
    for task in range(2):
        for draw in ("sample_transitions", "sample_context", "sample_trajectories"):
            batch_a, batch_b = getattr(a, draw)(task, 7, rng(1)), getattr(b, draw)(task, 7, rng(1))
            for key in batch_a:
                np.testing.assert_array_equal(batch_a[key], batch_b[key])
        assert a.num_inference_transitions(task) == b.num_inference_transitions(task)
    with pytest.raises(ValueError, match="does not fit this buffer"):
        MultiTaskBuffer(4, memory=memory, capacity=2500).load_state_dict(a.state_dict())


@pytest.mark.parametrize("make, error, fragment", [
    (lambda: MultiTaskBuffer(2, capacity=float("inf")), TypeError, "capacity must be a positive integer"),
    (lambda: MultiTaskBuffer(2.5), TypeError, "num_tasks must be a positive integer"),
    (lambda: MultiTaskBuffer(True), TypeError, "num_tasks must be a positive integer"),
])
def test_sizes_that_are_not_integers_are_refused(make, error, fragment):
    with pytest.raises(error, match=fragment):
        make()


def test_for_inference_and_rng_must_be_what_they_say():
    """A string "False" would count as True, and a wrong rng fails deep inside numpy: both are refused."""
    buf = MultiTaskBuffer(1)
    traj = {"obs": np.zeros((4, 2), np.float32)}
    with pytest.raises(TypeError, match="for_inference must be a bool"):
        buf.add_trajectory(0, traj, for_inference="False")
    buf.add_trajectory(0, traj, for_inference=np.bool_(True))  # numpy's bool is a bool
    for sample in (buf.sample_transitions, buf.sample_context, buf.sample_trajectories):
        with pytest.raises(TypeError, match="rng must be a numpy.random.Generator"):
            sample(0, 2, np.random.RandomState(0))


def test_a_window_sees_each_trajectory_s_round_iteration_length_return_and_the_clock(monkeypatch):
    """The History a window gets: one entry per stored trajectory (its round, the iteration set_clock stamped it
    with, its length, the sum of its rewards, whether it is inference data), the task's round and the clock; a
    checkpoint's state keeps all of it."""
    import buffers
    seen = []
    window = buffers.inference_window
    monkeypatch.setattr(buffers, "inference_window", lambda memory, history: seen.append(history) or
                        window(memory, history))
    buf = MultiTaskBuffer(2, memory="long")
    for iteration, T in ((0, 10), (3, 20)):
        buf.set_clock(iteration, 8)
        buf.start_collection(1)
        buf.add_trajectory(1, dict(make_traj(T), reward=np.full(T, 0.5)))
        buf.add_trajectory(1, dict(make_traj(T), reward=np.ones(T)), for_inference=False)
    buf.set_clock(5, 8)
    buf.sample_context(1, 4, rng())
    history = seen[-1]
    np.testing.assert_array_equal(history.round, [1, 1, 2, 2])
    np.testing.assert_array_equal(history.collected_at, [0, 0, 3, 3])
    np.testing.assert_array_equal(history.length, [10, 10, 20, 20])
    np.testing.assert_array_equal(history.episode_return, [5, 10, 10, 20])
    np.testing.assert_array_equal(history.for_inference, [True, False, True, False])
    assert (history.current_round, history.now, history.total_iterations) == (2, 5, 8)
    restored = MultiTaskBuffer(2, memory="long")
    restored.load_state_dict(buf.state_dict())
    restored.set_clock(5, 8)
    restored.sample_context(1, 4, rng())
    for field in ("round", "collected_at", "length", "episode_return", "for_inference"):
        np.testing.assert_array_equal(getattr(seen[-1], field), getattr(history, field))


def test_the_mean_ages_show_what_each_memory_draws():
    """Ages in iterations since collection, as the windows weight the data: one round at iteration 0 and one at 6
    of 10 transitions each; at iteration 10 long draws both (age 7), short and short-all the latest (4), and the
    RL batch of long and short all of it (7)."""
    ages = {}
    for memory in ("long", "short", "short-all"):
        buf = MultiTaskBuffer(3, memory=memory)
        for iteration in (0, 6):
            buf.set_clock(iteration, 20)
            buf.start_collection(0)
            buf.add_trajectory(0, make_traj(10))
        buf.set_clock(10, 20)
        ages[memory] = buf.mean_ages()
    assert ages["long"] == {"inference_age": 7.0, "rl_age": 7.0}
    assert ages["short"] == {"inference_age": 4.0, "rl_age": 7.0}
    assert ages["short-all"] == {"inference_age": 4.0, "rl_age": 4.0}


def test_the_rl_age_counts_a_partly_evicted_trajectory_by_what_is_left_of_it():
    buf = MultiTaskBuffer(1, memory="long", capacity=25)
    for iteration in (0, 1, 2):
        buf.set_clock(iteration, 5)
        buf.add_trajectory(0, make_traj(10))
    buf.set_clock(4, 5)  # 5 transitions of iteration 0 are left, 10 of iteration 1, 10 of iteration 2
    assert buf.mean_ages()["rl_age"] == (5 * 4 + 10 * 3 + 10 * 2) / 25


def test_the_window_report_shows_each_round_s_share_and_the_ages():
    """`python buffers.py --report MODE`: one row per round; short draws its context from the last round only, long
    from all 8 alike; the ages, 15 and 71 iterations, sit beside long's and short's. A bad mode: one line, exit 2."""
    import subprocess
    buffers_py = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "buffers.py")
    out = subprocess.run([sys.executable, buffers_py, "--report", "short"], capture_output=True, text=True, check=True)
    lines = out.stdout.splitlines()
    rows = [line.split() for line in lines if line.split()[0].isdigit()]
    assert [row[-2:] for row in rows] == [["0.0%", "12.5%"]] * 7 + [["100.0%", "12.5%"]]
    assert lines[-2:] == ["mean age,     short: inference  15.0, RL  71.0 iterations",
                          "mean age,      long: inference  71.0, RL  71.0 iterations"]
    bad = subprocess.run([sys.executable, buffers_py, "--report", "no-such-mode"], capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.splitlines()[-1].endswith("unknown memory mode 'no-such-mode'; "
                                                                         "expected one of long, short, short-all or last-K (K >= 1), or a mode of your own "
                                                                         "in inference_window")


def test_a_window_cannot_rewrite_the_buffer_through_its_history(monkeypatch):
    import buffers

    def in_place(memory, history):
        weights = history.for_inference
        weights &= history.round > 1  # the trap: this would clear the stored flags
        return weights
    monkeypatch.setattr(buffers, "inference_window", in_place)
    buf = filled("long")
    with pytest.raises(ValueError, match="read-only"):
        buf.sample_context(0, 4, rng())


@pytest.mark.parametrize("edit, message", [
    (lambda state: state.__setitem__("task0/data/obs", np.zeros((len(state["task0/data/obs"]), 4), np.float32)),
     "differ in their keys, shapes or dtypes"),
    (lambda state: state.__setitem__("task0/data/reward", state["task0/data/reward"][:-1]), "do not agree"),
    (lambda state: state.__setitem__("task1/traj_round", state["task1/traj_round"][:-1]), "do not agree"),
    (lambda state: state.__setitem__("task0/counters", np.array([-5, 1, 1, 1024])), "do not agree"),
])
def test_a_state_whose_arrays_do_not_agree_is_refused(edit, message):
    """A hand-edited or corrupted checkpoint: a task storing other shapes than the rest, an array shorter than its
    counters say, records that miss a trajectory, a negative counter; each a ValueError, no later traceback."""
    buf = MultiTaskBuffer(2)
    feeder = Feeder(buf)
    for task in range(2):
        buf.start_collection(task)
        feeder.add(task, T=10)
        feeder.add(task, T=10)
    state = buf.state_dict()
    edit(state)
    with pytest.raises(ValueError, match=message):
        MultiTaskBuffer(2).load_state_dict(state)


@pytest.mark.filterwarnings("ignore:divide by zero:RuntimeWarning", "ignore:invalid value:RuntimeWarning")
@pytest.mark.parametrize("window, message", [
    (lambda memory, history: history.for_inference * (history.now / (history.total_iterations - 100)),
     "ZeroDivisionError"),
    (lambda memory, history: np.ones(len(history.round)), "0 to RL-only ones"),
    (lambda memory, history: history.for_inference & (history.round > 5), "some to inference data"),
    (lambda memory, history: history.for_inference * np.exp(history.episode_return) / np.ptp(history.episode_return[:2]),
     "a finite weight >= 0"),
])
def test_a_mode_whose_window_misbehaves_is_refused_in_one_line(monkeypatch, window, message):
    """check_memory tries a new mode on a small history, at the first iteration and the last: a window that fails,
    weights RL-only data, keeps nothing, or divides by a spread of 0 (equal returns) is a ValueError up front."""
    import buffers
    monkeypatch.setattr(buffers, "inference_window", window)
    with pytest.raises(ValueError, match=message):
        buffers.check_memory("mine")


def test_an_older_buffer_state_is_refused_in_one_line():
    state = filled("long").state_dict()
    del state["task0/traj_iteration"], state["task0/traj_return"]
    with pytest.raises(ValueError, match="resume the run with the code that wrote it"):
        MultiTaskBuffer(1, memory="long").load_state_dict(state)
