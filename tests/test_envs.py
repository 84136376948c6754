"""Tests for envs.py: reward formulas at hand-placed states, horizons, spaces, task sets."""

import hashlib
import json
import os
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO_ROOT)

import envs  # noqa: E402

OBS_DIM = {"point": 2, "point-dense": 2, "cheetah": 17, "ant": 29}
ACT_DIM = {"point": 2, "point-dense": 2, "cheetah": 6, "ant": 8}
HORIZON = {"point": 60, "point-dense": 60, "cheetah": 200, "ant": 200}
TASK_SHAPES = {"point": (80, 20, 2), "point-dense": (80, 20, 2), "cheetah": (100, 20, 1), "ant": (80, 20, 2)}
ANT_KWARGS = dict(
    exclude_current_positions_from_observation=False,
    include_cfrc_ext_in_observation=False,
    terminate_when_unhealthy=False,
    healthy_reward=0.0,
    contact_cost_weight=0.0,
)


@pytest.fixture(scope="module")
def env_cache():
    """One env per name for the whole module (MuJoCo model compilation is the slow part)."""
    return {name: envs.make_env(name, seed=0) for name in envs.ENV_NAMES}


@pytest.fixture(params=envs.ENV_NAMES)
def any_env(request, env_cache):
    env = env_cache[request.param]
    env.set_task(env.train_tasks[0])
    return request.param, env


def rng_actions(act_dim, n, seed=0):
    return np.random.default_rng(seed).uniform(-1.0, 1.0, size=(n, act_dim)).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Point robot
# ---------------------------------------------------------------------------------------------


def point_step(env, position, goal, action):
    """Place the point robot at `position` with goal `goal`, take one step."""
    env.reset(seed=0)
    env.set_task(np.asarray(goal, dtype=np.float64))
    env._position = np.asarray(position, dtype=np.float64)
    return env.step(np.asarray(action, dtype=np.float64))


GOAL = (0.0, 1.0)
# (start p, action, expected sparse reward): distances are to GOAL after the step (p' = p + 0.1 a).
POINT_CASES = [
    pytest.param((0.05, 1.0), (0.0, 0.0), 1.0, id="inside"),
    pytest.param((0.2, 1.0), (0.0, 0.0), 1.0, id="exactly-on-edge"),  # hypot(0.2, 0) == 0.2 exactly
    pytest.param((0.1, 1.0), (1.0, 0.0), 1.0, id="step-onto-edge"),  # 0.1 + 0.1 == 0.2 exactly
    pytest.param((0.2 + 1e-9, 1.0), (0.0, 0.0), 0.0, id="just-outside"),
    pytest.param((0.0, 0.0), (0.0, 0.0), 0.0, id="far-outside"),
    pytest.param((0.15, 1.0), (1.0, 0.0), 0.0, id="p-inside-but-p'-outside"),
    pytest.param((0.25, 1.0), (-1.0, 0.0), 1.0, id="p-outside-but-p'-inside"),
]


@pytest.mark.parametrize("position, action, expected", POINT_CASES)
def test_point_sparse_reward_disc(env_cache, position, action, expected):
    """point: reward 1 iff ||p' - g|| <= 0.2 (p' after the step), success agrees, dense_reward = -||p' - g||."""
    env = env_cache["point"]
    _, reward, _, _, info = point_step(env, position, GOAL, action)
    p_next = np.asarray(position) + 0.1 * np.asarray(action)
    distance = float(np.linalg.norm(p_next - np.asarray(GOAL)))
    assert reward == expected
    assert info["success"] == (expected == 1.0)
    assert isinstance(info["success"], (bool, np.bool_))
    assert info["dense_reward"] == pytest.approx(-distance, abs=1e-12)


@pytest.mark.parametrize("position, action, _expected", POINT_CASES)
def test_point_dense_reward(env_cache, position, action, _expected):
    """point-dense: reward = -||p' - g|| at the same states; success still marks the goal disc."""
    env = env_cache["point-dense"]
    _, reward, _, _, info = point_step(env, position, GOAL, action)
    p_next = np.asarray(position) + 0.1 * np.asarray(action)
    distance = float(np.linalg.norm(p_next - np.asarray(GOAL)))
    assert reward == pytest.approx(-distance, abs=1e-12)
    assert info["dense_reward"] == reward
    assert info["success"] == (distance <= envs.GOAL_RADIUS + 1e-12)


def test_point_dense_reward_random_states(env_cache):
    """point-dense: reward = -||p' - g|| on random starts, goals and actions."""
    env = env_cache["point-dense"]
    rng = np.random.default_rng(1)
    for _ in range(50):
        goal = env.train_tasks[rng.integers(len(env.train_tasks))]
        position, action = rng.uniform(-1.5, 1.5, 2), rng.uniform(-1, 1, 2)
        _, reward, _, _, info = point_step(env, position, goal, action)
        assert reward == pytest.approx(-np.linalg.norm(position + 0.1 * action - goal), abs=1e-9)
        np.testing.assert_allclose(info["position"], position + 0.1 * action, atol=1e-12)


@pytest.mark.parametrize(
    "action, delta",
    [
        ((1.0, -1.0), (0.1, -0.1)),
        ((0.3, -0.2), (0.03, -0.02)),
        ((5.0, -7.0), (0.1, -0.1)),  # clipped to [-1, 1]
        ((-3.0, 0.5), (-0.1, 0.05)),  # clipped per axis
    ],
)
def test_point_action_scale_and_clip(env_cache, action, delta):
    """point: p' = p + 0.1 * clip(a, -1, 1); obs and info["position"] both report p'."""
    env = env_cache["point"]
    obs, _, _, _, info = point_step(env, (0.5, 0.5), GOAL, action)
    expected = np.array([0.5, 0.5]) + np.array(delta)
    np.testing.assert_allclose(info["position"], expected, atol=1e-6)
    np.testing.assert_allclose(obs, expected.astype(np.float32), atol=1e-6)
    assert obs.dtype == np.float32


def test_point_start_positions(env_cache):
    """point: reset starts lie in [-1.5, 1.5] x [-0.5, 1.5] and never on the goal ring 0.8 <= ||p|| <= 1.2."""
    env = env_cache["point"]
    env.reset(seed=123)
    starts = np.array([env.reset()[1]["position"] for _ in range(3000)])
    norms = np.linalg.norm(starts, axis=1)
    assert not np.any((norms >= 0.8) & (norms <= 1.2))
    assert starts[:, 0].min() >= -1.5 and starts[:, 0].max() <= 1.5
    assert starts[:, 1].min() >= -0.5 and starts[:, 1].max() <= 1.5
    # the draw really covers the box: both inside and outside the ring, both x signs
    assert (norms < 0.8).any() and (norms > 1.2).any() and (starts[:, 0] < 0).any() and (starts[:, 0] > 0).any()


def test_point_reset_seed_reproducible(env_cache):
    """point: reset(seed=s) gives the same start (and the same following starts); other seeds differ."""
    env = env_cache["point"]
    first = [env.reset(seed=7)[0]] + [env.reset()[0] for _ in range(5)]
    again = [env.reset(seed=7)[0]] + [env.reset()[0] for _ in range(5)]
    np.testing.assert_array_equal(np.array(first), np.array(again))
    assert not np.array_equal(env.reset(seed=8)[0], first[0])
    # two fresh envs made with the same seed start at the same place
    a, b = envs.make_env("point", seed=3), envs.make_env("point", seed=3)
    np.testing.assert_array_equal(a._position, b._position)


# ---------------------------------------------------------------------------------------------
# Cheetah
# ---------------------------------------------------------------------------------------------


def cheetah_reward(info, action, target):
    error = abs(info["x_velocity"] - target)
    dense = -error - 0.05 * float(np.dot(action, action))
    return dense, dense + float(error <= envs.VELOCITY_BAND)


def test_cheetah_reward_random_actions(env_cache):
    """cheetah: r = -|v - v*| - 0.05||a||^2 + 1[|v - v*| <= 0.5] from the reported x_velocity; dense = same without bonus."""
    env = env_cache["cheetah"]
    env.set_task(np.array([1.5]))
    env.reset(seed=1)
    for action in rng_actions(6, 40, seed=2):
        x_before = env.data.qpos[0]
        _, reward, _, _, info = env.step(action)
        dense, expected = cheetah_reward(info, action.astype(np.float64), 1.5)
        assert reward == pytest.approx(expected, abs=1e-9)
        assert info["dense_reward"] == pytest.approx(dense, abs=1e-9)
        assert info["success"] == (abs(info["x_velocity"] - 1.5) <= 0.5)
        # v is the forward velocity of the torso over the step, x is the torso position
        assert info["x_velocity"] == pytest.approx((env.data.qpos[0] - x_before) / env.dt, abs=1e-9)
        np.testing.assert_array_equal(info["position"], [env.data.qpos[0], 0.0])
        assert info["position"].shape == (2,)


@pytest.mark.parametrize("offset, bonus", [(0.0, True), (0.4, True), (-0.4, True), (0.6, False), (-0.6, False), (2.0, False)])
def test_cheetah_bonus_on_and_off(env_cache, offset, bonus):
    """cheetah: with v* = v + offset (v measured from the same seeded state and action) the bonus is on iff |offset| <= 0.5."""
    env = env_cache["cheetah"]
    action = rng_actions(6, 1, seed=5)[0]
    env.reset(seed=11)
    velocity = env.step(action)[4]["x_velocity"]  # the velocity this state + action produces
    env.set_task(np.array([velocity + offset]))
    env.reset(seed=11)  # MuJoCo reset + the same seed -> the same state, bit for bit
    _, reward, _, _, info = env.step(action)
    assert info["x_velocity"] == velocity
    assert info["success"] is bonus
    control = 0.05 * float(np.dot(action.astype(np.float64), action.astype(np.float64)))
    assert info["dense_reward"] == pytest.approx(-abs(offset) - control, abs=1e-9)
    assert reward == pytest.approx(-abs(offset) - control + float(bonus), abs=1e-9)


def test_cheetah_bonus_band_edge_inclusive(env_cache):
    """cheetah: |v - v*| == 0.5 exactly still earns the bonus; the next float beyond does not."""
    env = env_cache["cheetah"]
    action = rng_actions(6, 1, seed=5)[0]
    env.reset(seed=11)
    velocity = env.step(action)[4]["x_velocity"]
    target = velocity + 0.5
    for _ in range(20):  # find a float v* with |v - v*| == 0.5 exactly
        if abs(velocity - target) == 0.5:
            break
        target = np.nextafter(target, np.inf if abs(velocity - target) < 0.5 else -np.inf)
    assert abs(velocity - target) == 0.5
    for v_star, bonus in ((target, True), (np.nextafter(target, np.inf), False)):
        env.set_task(np.array([v_star]))
        env.reset(seed=11)
        _, reward, _, _, info = env.step(action)
        assert info["success"] is bonus
        assert reward == info["dense_reward"] + float(bonus)


@pytest.mark.parametrize("name", ["cheetah", "ant"])
def test_mujoco_actions_clipped(env_cache, name):
    """cheetah/ant: actions beyond +-1 are clipped before simulation and before the control cost."""
    env = env_cache[name]
    action = 3.0 * rng_actions(ACT_DIM[name], 1, seed=8)[0]
    results = []
    for a in (action, np.clip(action, -1.0, 1.0)):
        env.reset(seed=2)
        results.append(env.step(a))
    np.testing.assert_array_equal(results[0][0], results[1][0])
    assert results[0][1] == results[1][1]


def test_cheetah_matches_gymnasium_half_cheetah(env_cache):
    """cheetah: same observation and x_velocity as gymnasium's HalfCheetah-v5 from the same seed and actions."""
    env = env_cache["cheetah"]
    raw = gym.make("HalfCheetah-v5").unwrapped
    obs, _ = env.reset(seed=4)
    raw_obs, _ = raw.reset(seed=4)
    np.testing.assert_array_equal(obs, raw_obs.astype(np.float32))
    for action in rng_actions(6, 10, seed=4):
        obs, _, _, _, info = env.step(action)
        raw_obs, _, _, _, raw_info = raw.step(action)
        np.testing.assert_array_equal(obs, raw_obs.astype(np.float32))
        assert info["x_velocity"] == pytest.approx(raw_info["x_velocity"], abs=1e-12)
    raw.close()


# ---------------------------------------------------------------------------------------------
# Ant
# ---------------------------------------------------------------------------------------------


def test_ant_reward_random_actions(env_cache):
    """ant: r = -||xy - g||_1 - 0.1||a||^2 with xy = qpos[:2] after the step == info["position"]; success iff L2 <= 0.2."""
    env = env_cache["ant"]
    goal = env.train_tasks[5]
    env.set_task(goal)
    env.reset(seed=1)
    for action in rng_actions(8, 40, seed=3):
        _, reward, _, _, info = env.step(action)
        xy = env.data.qpos[:2]
        np.testing.assert_array_equal(info["position"], xy)
        a = action.astype(np.float64)
        assert reward == pytest.approx(-np.abs(xy - goal).sum() - 0.1 * float(a @ a), abs=1e-9)
        assert info["success"] == (np.linalg.norm(xy - goal) <= 0.2)


@pytest.mark.parametrize(
    "offset, success",
    [
        ((0.0, 0.0), True),  # goal at the torso
        ((0.14, 0.14), True),  # L2 0.198 <= 0.2 although L1 0.28 > 0.2: success uses L2
        ((0.15, 0.15), False),  # L2 0.212
        ((0.0, 0.19), True),
        ((-0.21, 0.0), False),
        ((1.0, 1.0), False),
    ],
)
def test_ant_success_disc(env_cache, offset, success):
    """ant: success iff ||xy - g||_2 <= 0.2, with g placed relative to where the torso will be after the step."""
    env = env_cache["ant"]
    action = rng_actions(8, 1, seed=9)[0]
    env.reset(seed=21)
    xy = env.step(action)[4]["position"]
    env.set_task(xy - np.asarray(offset))
    env.reset(seed=21)  # the same seeded state -> the same step, bit for bit
    _, reward, _, _, info = env.step(action)
    np.testing.assert_array_equal(info["position"], xy)
    assert info["success"] is success
    a = action.astype(np.float64)
    assert reward == pytest.approx(-np.abs(offset).sum() - 0.1 * float(a @ a), abs=1e-9)


def test_ant_matches_gymnasium_ant(env_cache):
    """ant: same observation (qpos incl. torso xy + qvel) and torso xy as gymnasium's Ant-v5 with our settings."""
    env = env_cache["ant"]
    raw = gym.make("Ant-v5", **ANT_KWARGS).unwrapped
    obs, _ = env.reset(seed=4)
    raw_obs, _ = raw.reset(seed=4)
    np.testing.assert_array_equal(obs, raw_obs.astype(np.float32))
    for action in rng_actions(8, 10, seed=4):
        obs, _, _, _, info = env.step(action)
        raw_obs, _, _, _, raw_info = raw.step(action)
        np.testing.assert_array_equal(obs, raw_obs.astype(np.float32))
        np.testing.assert_allclose(info["position"], [raw_info["x_position"], raw_info["y_position"]], atol=1e-12)
    raw.close()


# ---------------------------------------------------------------------------------------------
# All four envs
# ---------------------------------------------------------------------------------------------


def test_horizon_truncation(any_env):
    """all: truncated False before step H, True at step H; terminated never True; reset restarts the count."""
    name, env = any_env
    assert env.max_episode_steps == HORIZON[name]
    for episode in range(2):
        env.reset(seed=episode)
        for t, action in enumerate(rng_actions(ACT_DIM[name], HORIZON[name], seed=episode), start=1):
            _, _, terminated, truncated, info = env.step(action)
            assert terminated is False
            assert truncated is (t == HORIZON[name]), f"step {t}"
            assert {"success", "position"} <= set(info) and info["position"].shape == (2,)
            if name != "ant":
                assert "dense_reward" in info
    env.reset()
    assert env.step(np.zeros(ACT_DIM[name], np.float32))[3] is False


def test_spaces_and_observations(any_env):
    """all: action Box(-1, 1, (act_dim,), float32); float32 obs of shape (2, 2, 17, 29) inside observation_space."""
    name, env = any_env
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (ACT_DIM[name],), np.float32)
    assert isinstance(env.observation_space, gym.spaces.Box)
    assert env.observation_space.shape == (OBS_DIM[name],) and env.observation_space.dtype == np.float32
    obs, _ = env.reset(seed=0)
    observations = [obs] + [env.step(a)[0] for a in rng_actions(ACT_DIM[name], 5)]
    for obs in observations:
        assert obs.shape == (OBS_DIM[name],) and obs.dtype == np.float32
        assert obs in env.observation_space


def test_reset_seed_reproducible_all(any_env):
    """all: reset(seed=s) then the same actions give the same observations and rewards."""
    name, env = any_env
    actions = rng_actions(ACT_DIM[name], 5, seed=1)
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=5)
        steps = [env.step(a)[:2] for a in actions]
        runs.append((obs, [s[0] for s in steps], [s[1] for s in steps]))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(np.array(runs[0][1]), np.array(runs[1][1]))
    assert runs[0][2] == runs[1][2]


def test_task_set_sizes_and_geometry(any_env):
    """all: 80/20, 80/20, 100/20, 80/20 tasks; point/ant goals on the upper unit semicircle; cheetah v* in [0, 3]."""
    name, env = any_env
    n_train, n_test, task_dim = TASK_SHAPES[name]
    assert env.train_tasks.shape == (n_train, task_dim) and env.test_tasks.shape == (n_test, task_dim)
    tasks = np.concatenate([env.train_tasks, env.test_tasks])
    assert np.issubdtype(tasks.dtype, np.floating)
    if name == "cheetah":
        assert tasks.min() >= 0.0 and tasks.max() <= 3.0
    else:
        np.testing.assert_allclose(np.linalg.norm(tasks, axis=1), 1.0, atol=1e-12)
        assert np.all(tasks[:, 1] >= 0.0)
    assert len(np.unique(tasks, axis=0)) == len(tasks)  # no repeated task, train and test disjoint


def test_set_task_and_task_property(any_env):
    """all: set_task takes one row of the task arrays; env.task returns it (a copy)."""
    _, env = any_env
    env.set_task(env.test_tasks[3])
    np.testing.assert_array_equal(env.task, env.test_tasks[3])
    env.task[0] = 123.0  # mutating the returned array must not change the env
    np.testing.assert_array_equal(env.task, env.test_tasks[3])


@pytest.mark.parametrize("name", envs.ENV_NAMES)
def test_task_sets_identical_across_seeds(name, env_cache):
    """all: make_env seeds do not change the task set (it comes from TASK_SEED only)."""
    reference = env_cache[name]
    for seed in (None, 1, 99):
        other = envs.make_env(name, seed=seed)
        np.testing.assert_array_equal(other.train_tasks, reference.train_tasks)
        np.testing.assert_array_equal(other.test_tasks, reference.test_tasks)
        other.close()


CHILD_SCRIPT = """
import hashlib, json, sys
sys.path.insert(0, {root!r})
import envs
out = {{}}
for name in envs.ENV_NAMES:
    env = envs.make_env(name, seed={seed})
    out[name] = [hashlib.sha256(env.train_tasks.tobytes() + env.test_tasks.tobytes()).hexdigest(),
                 env.train_tasks.tolist(), env.test_tasks.tolist()]
print(json.dumps(out))
"""


def test_task_sets_identical_across_processes(env_cache):
    """all: two separate Python processes (different hash seeds, make_env seeds) produce the same task sets as this one."""
    children = []
    for seed in (0, 1):
        environ = dict(os.environ, PYTHONHASHSEED=str(seed))
        code = CHILD_SCRIPT.format(root=REPO_ROOT, seed=seed)
        children.append(subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                                         stderr=subprocess.PIPE, text=True, env=environ, cwd=REPO_ROOT))
    results = []
    for child in children:
        stdout, stderr = child.communicate(timeout=60)
        assert child.returncode == 0, stderr
        results.append(json.loads(stdout.strip().splitlines()[-1]))
    assert results[0] == results[1]
    for name, env in env_cache.items():
        digest = hashlib.sha256(env.train_tasks.tobytes() + env.test_tasks.tobytes()).hexdigest()
        assert results[0][name][0] == digest
        assert results[0][name][1] == env.train_tasks.tolist() and results[0][name][2] == env.test_tasks.tolist()


def test_check_env_passes(any_env):
    """all: gymnasium's check_env passes on the env (only its warnings about infinite obs bounds are allowed)."""
    _, env = any_env
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=True)
    other = [str(w.message) for w in caught if "infinity" not in str(w.message)]
    assert other == []


# ---------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------


def test_make_env_unknown_name():
    """make_env: an unknown name raises ValueError listing the valid names."""
    with pytest.raises(ValueError, match="nope") as error:
        envs.make_env("nope")
    for name in envs.ENV_NAMES:
        assert repr(name) in str(error.value)


@pytest.mark.parametrize("bad_task", [np.zeros(3), np.zeros((1, 2)), np.zeros(()), np.zeros(1)])
def test_set_task_wrong_shape(env_cache, bad_task):
    """set_task: a wrong shape raises ValueError naming the expected shape (point: (2,), cheetah: (1,))."""
    with pytest.raises(ValueError, match=r"task must have shape \(2,\)"):
        env_cache["point"].set_task(bad_task)
    if bad_task.shape != (1,):
        with pytest.raises(ValueError, match=r"task must have shape \(1,\)"):
            env_cache["cheetah"].set_task(bad_task)


def test_step_wrong_action_shape(any_env):
    """step: an action of the wrong shape raises ValueError naming the expected shape."""
    name, env = any_env
    env.reset(seed=0)
    for bad in (np.zeros(ACT_DIM[name] + 1), np.zeros((1, ACT_DIM[name])), np.zeros(())):
        with pytest.raises(ValueError, match=rf"action must have shape \({ACT_DIM[name]},\)"):
            env.step(bad)


# ---------------------------------------------------------------------------------------------
# Input checks, seeds, the test-env set and the episode metrics
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_action_is_rejected(any_env, bad):
    name, env = any_env
    env.reset(seed=0)
    action = np.zeros(ACT_DIM[name], np.float32)
    action[-1] = bad
    with pytest.raises(ValueError, match="action must be finite"):
        env.step(action)


def test_nan_task_is_rejected(any_env):
    _, env = any_env
    task = env.train_tasks[0].copy()
    task[0] = np.nan
    with pytest.raises(ValueError, match="task must be finite"):
        env.set_task(task)


@pytest.mark.parametrize("name", envs.ENV_NAMES)
def test_step_before_reset_is_rejected(name):
    env = envs.make_env(name)  # no seed: make_env does not reset it
    with pytest.raises(ValueError, match=r"step\(\) called before reset\(\)"):
        env.step(np.zeros(ACT_DIM[name], np.float32))
    env.reset(seed=0)
    env.step(np.zeros(ACT_DIM[name], np.float32))


def test_derive_seed_gives_every_purpose_task_and_run_its_own_stream():
    seeds = {(s, p, t, r): envs.derive_seed(s, p, t, r)
             for s in range(4) for p in envs.SEED_PURPOSES for t in range(20) for r in range(4)}
    assert len(set(seeds.values())) == len(seeds)  # no collisions, e.g. (s, run r + 1) vs (s + 1, run r)
    assert envs.derive_seed(3, "test", 5, 2) == seeds[(3, "test", 5, 2)]  # a pure function
    agent = {envs.derive_seed(s, p, stream="agent") for s in range(4) for p in envs.SEED_PURPOSES}
    assert len(agent) == 12 and not agent & set(seeds.values())  # PEARL's z-noise shares no env's seed
    with pytest.raises(ValueError, match="unknown seed purpose"):
        envs.derive_seed(0, "final")


def test_neighbouring_run_seeds_get_different_test_starts():
    """The old scheme seed + 1000 task + run gave seed s, run r+1 the same env as seed s+1, run r."""
    a = envs.make_test_envs("point", 0, "test", runs=4)
    b = envs.make_test_envs("point", 1, "test", runs=4)
    starts_a = [env.reset()[0] for env in a[:4]]
    starts_b = [env.reset()[0] for env in b[:4]]
    assert not any(np.array_equal(x, y) for x in starts_a for y in starts_b)


def test_make_test_envs_is_task_major_and_reproducible():
    test_envs = envs.make_test_envs("point", 7, "eval", runs=3)
    assert len(test_envs) == 20 * 3
    for i, env in enumerate(test_envs):
        np.testing.assert_array_equal(env.task, env.test_tasks[i // 3])
    again = envs.make_test_envs("point", 7, "eval", runs=3)
    for env, twin in zip(test_envs, again):
        np.testing.assert_array_equal(env.reset()[0], twin.reset()[0])
    other = envs.make_test_envs("point", 7, "test", runs=3)  # another purpose: other start states
    assert not np.array_equal(test_envs[0].reset()[0], other[0].reset()[0])


def test_episode_metrics_point_success_is_reaching_the_goal():
    env = envs.make_env("point")
    steps = {"success": np.array([[0, 0, 1, 0], [0, 0, 0, 0]], bool)}
    np.testing.assert_array_equal(env.episode_metrics(steps)["success"], [1.0, 0.0])
    assert env.episode_metric_keys == ("success",)


def test_episode_metrics_ant_final_distance_is_the_last_steps(env_cache):
    env = env_cache["ant"]
    steps = {"success": np.array([[0, 1, 0], [0, 0, 0]], bool), "distance": np.array([[0.9, 0.1, 0.3], [1.0, 0.8, 0.6]])}
    metrics = env.episode_metrics(steps)
    np.testing.assert_array_equal(metrics["success"], [1.0, 0.0])
    np.testing.assert_allclose(metrics["final_distance"], [0.3, 0.6])
    assert env.episode_metric_keys == ("success", "final_distance")
    env.set_task(np.array([0.0, 1.0]))
    env.reset(seed=0)
    info = env.step(np.zeros(8, np.float32))[4]
    assert info["distance"] == pytest.approx(np.linalg.norm(info["position"] - [0.0, 1.0]))


def test_episode_metrics_cheetah_band_held_over_the_second_half():
    env = envs.make_env("cheetah")
    errors = np.array([[5.0, 5.0, 0.4, 0.6],     # second half mean 0.5: band held (edge inclusive)
                       [0.0, 0.0, 0.5, 0.7],     # 0.6: not held, though it starts inside
                       [9.0, 9.0, 0.1, 0.1]])
    metrics = env.episode_metrics({"speed_error": errors, "success": errors <= 0.5})
    np.testing.assert_allclose(metrics["speed_error"], [0.5, 0.6, 0.1])
    np.testing.assert_array_equal(metrics["success"], [1.0, 0.0, 1.0])
    assert env.episode_metric_keys == ("success", "speed_error")


def test_cheetah_step_reports_its_speed_error(env_cache):
    env = env_cache["cheetah"]
    env.set_task(np.array([1.5]))
    env.reset(seed=0)
    info = env.step(np.zeros(6, np.float32))[4]
    assert info["speed_error"] == pytest.approx(abs(info["x_velocity"] - 1.5))


def test_cheetah_builds_without_the_deprecated_settotalmass_and_keeps_its_masses():
    """MuJoCo 4 warns about gymnasium's settotalmass; our cheetah compiles without it, same total mass 14."""
    code = ("import envs; env = envs.make_env('cheetah', seed=0); "
            "print(round(float(env.model.body_mass.sum()), 9))")
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "settotalmass" not in result.stderr + result.stdout
    assert result.stdout.strip() == "14.0"
    raw = gym.make("HalfCheetah-v5").unwrapped
    ours = envs.make_env("cheetah")
    for field in ("body_mass", "body_inertia", "dof_invweight0", "body_invweight0"):
        np.testing.assert_allclose(getattr(ours.model, field), getattr(raw.model, field), rtol=1e-12, atol=1e-12)
    raw.close()


def test_seeds_and_run_counts_that_are_not_integers_are_refused():
    """derive_seed(1.9) would silently be derive_seed(1); make_test_envs(runs=-1) an empty test set."""
    for bad in (1.9, "1", True):
        with pytest.raises(TypeError, match="must be integers"):
            envs.derive_seed(bad, "train")
    with pytest.raises(TypeError, match="must be integers"):
        envs.derive_seed(1, "train", task=0.5)
    for runs in (0, -1, 1.5):
        with pytest.raises(ValueError, match="runs must be a positive integer"):
            envs.make_test_envs("point", 0, "test", runs)
