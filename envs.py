"""The four meta-RL task families of the study, on gymnasium 1.x and MuJoCo.

    env = make_env("point", seed=0)
    env.set_task(env.train_tasks[3])        # one row of the fixed task set
    obs, info = env.reset()
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Every env carries the same task set in every process (drawn from TASK_SEED), ends episodes by
`truncated=True` after `max_episode_steps` steps, never sets `terminated`, and reports
`info["success"]`, `info["position"]` (agent xy) and, for the sparse tasks, `info["dense_reward"]`
(the ant: `info["distance"]` to the goal).
The envs are returned bare (no gymnasium wrappers), so these attributes are reachable directly.
The envs also own the evaluation protocol's env side: `derive_seed` gives every env
its own random stream, `make_test_envs` builds the test-env set (`make_shift_envs` the train-task
envs of the representation-shift measurement), and `env.episode_metrics` turns the
per-step info of an episode into its metrics, so the algorithm files never branch on the env name.
"""

import math
import re

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.envs.mujoco.ant_v5 import AntEnv
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv

ENV_NAMES = ("point", "point-dense", "cheetah", "ant")
TASK_SEED = 1337  # one fixed draw of the task sets, shared by every run, algorithm and seed
GOAL_RADIUS = 0.2  # success disc around the goal (point robot and ant)
VELOCITY_BAND = 0.5  # cheetah's sparse bonus: |v - v*| <= 0.5
SEED_PURPOSES = ("train", "eval", "test")  # training envs, periodic evaluation, final adaptation test
SEED_STREAMS = ("env", "agent", "shift-env", "shift-agent", "shift-floor")  # an env's resets, the agent's own
# noise (PEARL's z at evaluation), the same two for the representation-shift measurement on train tasks, and
# the shift's second training-style draw (its noise floor)
SHIFT_TASKS = tuple(range(0, 80, 4))  # the 20 train tasks whose representation shift is measured: 0, 4, .., 76


def derive_seed(run_seed, purpose, task=0, run=0, stream="env"):
    """A seed of its own for every (run seed, purpose, task, run, stream): SeedSequence mixes them all, so
    no two runs, purposes, tasks, test runs or streams share a random stream (seed + offset schemes overlap)."""
    if any(isinstance(x, bool) or not isinstance(x, (int, np.integer)) for x in (run_seed, task, run)):
        raise TypeError(f"run_seed, task and run must be integers, got {run_seed!r}, {task!r}, {run!r}")
    if purpose not in SEED_PURPOSES or stream not in SEED_STREAMS:
        raise ValueError(f"unknown seed purpose {purpose!r} or stream {stream!r}; expected one of "
                         f"{SEED_PURPOSES} and of {SEED_STREAMS}")
    entropy = [int(run_seed), SEED_PURPOSES.index(purpose), int(task), int(run)]
    entropy += [SEED_STREAMS.index(stream)] if stream != "env" else []  # env seeds: the four numbers alone
    return int(np.random.SeedSequence(entropy).generate_state(1, np.uint64)[0])


def semicircle_goals(num_tasks, rng):
    """Goals on the upper unit semicircle, angle ~ U(0, pi); rows are (x, y)."""
    angles = rng.uniform(0.0, math.pi, size=num_tasks)
    return np.stack([np.cos(angles), np.sin(angles)], axis=1)


def make_task_sets(name):
    """The fixed (train_tasks, test_tasks) of an env family, identical in every process."""
    rng = np.random.default_rng(TASK_SEED)
    if name in ("point", "point-dense", "ant"):
        tasks = semicircle_goals(80 + 20, rng)
        return tasks[:80], tasks[80:]
    if name == "cheetah":
        tasks = rng.uniform(0.0, 3.0, size=(100 + 20, 1))  # target velocities v*
        return tasks[:100], tasks[100:]
    raise ValueError(f"unknown env {name!r}; expected one of {ENV_NAMES}")


class TaskMixin:
    """Task set, `set_task`/`task`, the horizon and input checks shared by all four envs."""

    step_metric_keys = ("success",)  # the per-step info that episode_metrics needs
    episode_metric_keys = ("success",)  # what it returns

    def init_tasks(self, name, horizon):
        self.train_tasks, self.test_tasks = make_task_sets(name)
        self.max_episode_steps = horizon
        self.elapsed_steps = None  # None until the first reset
        self._task = self.train_tasks[0].copy()

    @property
    def task(self):
        return self._task.copy()

    def set_task(self, task):
        task = np.asarray(task, dtype=np.float64)
        if task.shape != self._task.shape:
            raise ValueError(f"task must have shape {self._task.shape}, got {task.shape}")
        if not np.isfinite(task).all():
            raise ValueError(f"task must be finite, got {task}")
        self._task = task.copy()

    def checked_action(self, action):
        if self.elapsed_steps is None:
            raise ValueError("step() called before reset(): reset the env first")
        action = np.asarray(action, dtype=np.float64)
        if action.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {action.shape}")
        if not all(map(math.isfinite, action.tolist())):  # (a plain loop: np.isfinite costs 3x on 2 numbers)
            raise ValueError(f"action must be finite, got {action}")
        return np.minimum(np.maximum(action, -1.0), 1.0)  # = np.clip for finite actions, at half its cost

    def episode_metrics(self, steps):
        """Episode metrics from per-step info arrays [..., H] (keys: step_metric_keys): success = the goal
        region was reached at least once."""
        return {"success": np.asarray(steps["success"], np.float32).max(-1)}

    def rng_state(self):
        """The env's random state (reset noise and action-space draws), as a checkpoint stores it."""
        return [self.np_random.bit_generator.state, self.action_space.np_random.bit_generator.state]

    def set_rng_state(self, state):
        self.np_random.bit_generator.state, self.action_space.np_random.bit_generator.state = state

    def tick(self):
        """Count a step; True when the horizon H is reached (a time limit, never a terminal state)."""
        self.elapsed_steps += 1
        return self.elapsed_steps >= self.max_episode_steps


class PointRobotEnv(TaskMixin, gym.Env):
    """2-D point robot, p' = p + 0.1 a. Sparse: r = 1 inside the goal disc; dense: r = -||p' - g||."""

    metadata = {"render_modes": []}

    def __init__(self, dense=False):
        self.dense = dense
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.init_tasks("point", horizon=60)
        self._position = np.zeros(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.elapsed_steps = 0
        # Start outside the ring of possible goals (BOReL): redraw while 0.8 <= ||p|| <= 1.2.
        while True:
            self._position = self.np_random.uniform((-1.5, -0.5), (1.5, 1.5))
            if not 0.8 <= math.hypot(*self._position) <= 1.2:
                break
        return self._position.astype(np.float32), {"position": self._position.copy()}

    def step(self, action):
        self._position = self._position + 0.1 * self.checked_action(action)
        distance = math.hypot(self._position[0] - self._task[0], self._position[1] - self._task[1])
        success = distance <= GOAL_RADIUS
        reward = -distance if self.dense else float(success)
        info = {"success": success, "position": self._position.copy(), "dense_reward": -distance}
        return self._position.astype(np.float32), reward, False, self.tick(), info


class SparseHalfCheetahVelEnv(TaskMixin, HalfCheetahEnv):
    """HalfCheetah-v5 running at a target velocity v*: r = -|v - v*| - 0.05||a||^2 + 1[|v - v*| <= 0.5]."""

    step_metric_keys = episode_metric_keys = ("success", "speed_error")

    def __init__(self):
        HalfCheetahEnv.__init__(self)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (17,), np.float32)
        self.init_tasks("cheetah", horizon=200)

    def _initialize_simulation(self):
        """gymnasium's half_cheetah.xml sets the total mass with the compiler attribute `settotalmass`,
        which MuJoCo 4 deprecates (a warning per model); compile without it and set the same total mass
        the way MuJoCo's message advises (identical masses, inertias and derived constants)."""
        with open(self.fullpath) as file:
            xml = file.read()
        total_mass = float(re.search(r'settotalmass="([^"]+)"', xml).group(1))  # 14 in gymnasium's file
        model = mujoco.MjModel.from_xml_string(re.sub(r'\s+settotalmass="[^"]+"', "", xml))
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)  # as gymnasium does
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        data = mujoco.MjData(model)
        mujoco.mj_setTotalmass(model, total_mass)
        mujoco.mj_setConst(model, data)
        return model, data

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed)
        self.elapsed_steps = 0
        return obs.astype(np.float32), info

    def episode_metrics(self, steps):
        """success = the velocity band held: the mean |v - v*| over the episode's second half is <= 0.5;
        that mean is also returned as `speed_error` (lower is better)."""
        errors = np.asarray(steps["speed_error"])
        speed_error = errors[..., errors.shape[-1] // 2:].mean(-1)
        return {"success": (speed_error <= VELOCITY_BAND).astype(np.float32), "speed_error": speed_error}

    def step(self, action):
        action = self.checked_action(action)
        x_before = self.data.qpos[0]
        self.do_simulation(action, self.frame_skip)
        x_velocity = (self.data.qpos[0] - x_before) / self.dt
        speed_error = abs(x_velocity - self._task[0])
        dense_reward = -speed_error - 0.05 * float(action @ action)
        success = bool(speed_error <= VELOCITY_BAND)
        info = {
            "success": success,
            "position": np.array([self.data.qpos[0], 0.0]),
            "dense_reward": dense_reward,
            "x_velocity": float(x_velocity),
            "speed_error": float(speed_error),
        }
        obs = self._get_obs().astype(np.float32)
        return obs, dense_reward + float(success), False, self.tick(), info


class AntSemiCircleEnv(TaskMixin, AntEnv):
    """Ant-v5 walking to a goal on the semicircle: r = -||xy - g||_1 - 0.1||a||^2 (BOReL's ant-semicircle)."""

    step_metric_keys = ("success", "distance")
    episode_metric_keys = ("success", "final_distance")  # how close the walk ends (standing still: 1)

    def __init__(self):
        AntEnv.__init__(
            self,
            exclude_current_positions_from_observation=False,  # the torso xy is part of the state
            include_cfrc_ext_in_observation=False,
            terminate_when_unhealthy=False,
            healthy_reward=0.0,
            contact_cost_weight=0.0,
        )
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (29,), np.float32)
        self.init_tasks("ant", horizon=200)

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed)  # keeps gymnasium's small reset noise
        self.elapsed_steps = 0
        return obs.astype(np.float32), info

    def step(self, action):
        action = self.checked_action(action)
        self.do_simulation(action, self.frame_skip)
        xy = self.data.qpos[:2].copy()  # free-joint position of the torso
        offset = xy - self._task
        reward = -float(np.abs(offset).sum()) - 0.1 * float(action @ action)
        distance = math.hypot(*offset)
        info = {"success": distance <= GOAL_RADIUS, "distance": distance, "position": xy}
        obs = self._get_obs().astype(np.float32)
        return obs, reward, False, self.tick(), info

    def episode_metrics(self, steps):
        """success as for the point robot, and `final_distance`: the distance to the goal at the last step."""
        return {**super().episode_metrics(steps), "final_distance": np.asarray(steps["distance"])[..., -1]}


def make_test_envs(name, seed, purpose, runs):
    """The test-env set: one env per (test task, run), task-major (env i is task i // runs), each seeded
    by derive_seed(seed, purpose, task, run); purpose "eval" (periodic) or "test" (final test). Built
    anew for every evaluation, so every periodic evaluation of a run sees the same start states."""
    if isinstance(runs, bool) or not isinstance(runs, (int, np.integer)) or runs < 1:
        raise ValueError(f"runs must be a positive integer, got {runs!r}")
    test_envs = []
    for task in range(len(make_task_sets(name)[1])):
        for run in range(runs):
            env = make_env(name, seed=derive_seed(seed, purpose, task, run))
            env.set_task(env.test_tasks[task])
            test_envs.append(env)
    return test_envs


def make_shift_envs(name, seed, purpose):
    """One env per train task in SHIFT_TASKS (in that order), seeded by derive_seed(seed, purpose, task,
    stream="shift-env"): the representation-shift measurement runs adaptation episodes on train tasks,
    the only tasks with data in the buffer."""
    shift_envs = []
    for task in SHIFT_TASKS:
        env = make_env(name, seed=derive_seed(seed, purpose, task, stream="shift-env"))
        env.set_task(env.train_tasks[task])
        shift_envs.append(env)
    return shift_envs


def make_env(name, seed=None):
    """A bare task env by name (one of ENV_NAMES); `seed` seeds its reset noise / start positions."""
    if name == "point":
        env = PointRobotEnv(dense=False)
    elif name == "point-dense":
        env = PointRobotEnv(dense=True)
    elif name == "cheetah":
        env = SparseHalfCheetahVelEnv()
    elif name == "ant":
        env = AntSemiCircleEnv()
    else:
        raise ValueError(f"unknown env {name!r}; expected one of {ENV_NAMES}")
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env
