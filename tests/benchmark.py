"""Speed benchmarks for the project (not collected by pytest): prints tables, asserts nothing.

    python tests/benchmark.py                 # every section
    python tests/benchmark.py envs buffer     # chosen sections
    python tests/benchmark.py --seconds 0.5   # shorter measurements

Each section is one function `bench_<name>(args)` that measures, prints its table with `print_table`
and returns its rows; register it in SECTIONS (PEARL / VariBAD sections go there too).
"""

import argparse
import os
import platform
import sys
import time

import numpy as np

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO_ROOT)

import gymnasium as gym  # noqa: E402

import envs  # noqa: E402
from buffers import MultiTaskBuffer  # noqa: E402

REPEATS = 3  # best of 3, measurements of the compared variants interleaved


# ---------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------


def print_table(title, header, rows):
    """Print rows (lists of already formatted strings) under a header, columns aligned."""
    widths = [max(len(str(cell)) for cell in column) for column in zip(header, *rows)]
    line = "  ".join("-" * w for w in widths)
    print(f"\n{title}\n{line}")
    print("  ".join(str(h).ljust(w) for h, w in zip(header, widths)))
    print(line)
    for row in rows:
        print("  ".join(str(c).ljust(w) for c, w in zip(row, widths)))
    print(line, flush=True)


def best_of(measures, repeats=REPEATS):
    """Run each zero-argument measure `repeats` times, interleaved; return the best (largest) result of each."""
    results = [[] for _ in measures]
    for _ in range(repeats):
        for i, measure in enumerate(measures):
            results[i].append(measure())
    return [max(r) for r in results]


def fmt_rate(x):
    return f"{x:,.0f}"


# ---------------------------------------------------------------------------------------------
# Section: environments
# ---------------------------------------------------------------------------------------------

# Raw gymnasium v5 equivalents with the same observation settings as our envs (None: no equivalent).
RAW_ENVS = {
    "point": None,
    "point-dense": None,
    "cheetah": ("HalfCheetah-v5", {}),
    "ant": ("Ant-v5", dict(exclude_current_positions_from_observation=False,
                           include_cfrc_ext_in_observation=False, terminate_when_unhealthy=False,
                           healthy_reward=0.0, contact_cost_weight=0.0)),
}
POINT_TARGET = 100_000  # steps/s
RATIO_TARGET = 0.9  # our env vs gymnasium.make of the raw env


def env_steps_per_second(env, actions, horizon, seconds):
    """Steps/s of `env` over about `seconds`, with pre-generated actions and a reset every `horizon` steps."""
    env.reset(seed=0)
    steps, t, n = 0, 0, len(actions)
    start = time.perf_counter()
    deadline = start + seconds
    while True:
        for _ in range(1000):
            _, _, terminated, truncated, _ = env.step(actions[steps % n])
            steps += 1
            t += 1
            if terminated or truncated or t == horizon:
                env.reset()
                t = 0
        now = time.perf_counter()
        if now >= deadline:
            return steps / (now - start)


def bench_envs(args):
    """Env steps/s: our env next to gymnasium.make(raw v5 env) and its bare class, measured in the same run."""
    header = ["env", "ours steps/s", "gym.make steps/s", "ratio", "bare raw steps/s", "ratio", "target"]
    rows = []
    for name in envs.ENV_NAMES:
        ours = envs.make_env(name, seed=0)
        H = ours.max_episode_steps
        actions = np.random.default_rng(0).uniform(-1, 1, (10_000,) + ours.action_space.shape).astype(np.float32)
        if RAW_ENVS[name] is None:
            (rate,) = best_of([lambda: env_steps_per_second(ours, actions, H, args.seconds)])
            verdict = "ok" if rate >= POINT_TARGET else "MISSED"
            rows.append([name, fmt_rate(rate), "-", "-", "-", "-", f">= {POINT_TARGET:,} ({verdict})"])
            continue
        raw_id, kwargs = RAW_ENVS[name]
        made = gym.make(raw_id, **kwargs)  # TimeLimit/OrderEnforcing/PassiveEnvChecker wrappers included
        bare = gym.make(raw_id, **kwargs).unwrapped  # the raw MuJoCo env class, no wrappers (like ours)
        rate, rate_made, rate_bare = best_of([
            lambda: env_steps_per_second(ours, actions, H, args.seconds),
            lambda: env_steps_per_second(made, actions, H, args.seconds),
            lambda: env_steps_per_second(bare, actions, H, args.seconds),
        ])
        ratio = rate / rate_made
        verdict = "ok" if ratio >= RATIO_TARGET else "MISSED"
        rows.append([name, fmt_rate(rate), fmt_rate(rate_made), f"{ratio:.2f}x", fmt_rate(rate_bare),
                     f"{rate / rate_bare:.2f}x", f">= {RATIO_TARGET}x vs gym.make ({verdict})"])
        made.close()
        bare.close()
        ours.close()
    print_table(f"Environments (best of {REPEATS} x {args.seconds:g} s, interleaved; reset every H steps)",
                header, rows)
    return rows


# ---------------------------------------------------------------------------------------------
# Section: the multi-task buffer
# ---------------------------------------------------------------------------------------------

NUM_TASKS, T = 16, 200  # cheetah-sized trajectories: obs 17, action 6
SAMPLE_TARGET_MS = 1.0  # for the 16 x 256 transition batches


def cheetah_trajectory(rng):
    return {
        "obs": rng.standard_normal((T, 17), dtype=np.float32),
        "action": rng.uniform(-1, 1, (T, 6)).astype(np.float32),
        "reward": rng.standard_normal((T, 1), dtype=np.float32),
        "next_obs": rng.standard_normal((T, 17), dtype=np.float32),
        "done": np.zeros((T, 1), np.float32),
    }


def time_batches(call, repeats):
    """Median and best wall time (ms) of `call()` over `repeats` calls."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times)), 1e3 * min(times)


def fill_buffer(pool, rounds=120, per_round=5):
    """A fresh long-memory buffer filled by `rounds` x (start_collection, `per_round` trajectories) per task.

    120 rounds x 5 = 600 trajectories = 120,000 transitions per task > capacity 100,000, so array growth
    and the ring wrap are both inside the timing. Returns (buffer, number of adds, seconds).
    """
    buf = MultiTaskBuffer(NUM_TASKS, memory="long", capacity=100_000)
    adds = 0
    start = time.perf_counter()
    for _ in range(rounds):
        for task in range(NUM_TASKS):
            buf.start_collection(task)
            for _ in range(per_round):
                buf.add_trajectory(task, pool[adds % len(pool)])
                adds += 1
    return buf, adds, time.perf_counter() - start


def bench_buffer(args):
    """add_trajectory throughput, then sampling time for 16-task meta-batches from a full buffer."""
    rng = np.random.default_rng(0)
    pool = [cheetah_trajectory(rng) for _ in range(32)]  # pre-generated, reused round robin
    best = None
    for _ in range(REPEATS):  # fresh buffer each time (first-touch page faults included), keep the best
        buf = None  # free the previous buffer first
        buf, adds, elapsed = fill_buffer(pool)
        best = elapsed if best is None else min(best, elapsed)
    rows = [["add_trajectory (T=200, obs 17, act 6)", f"{adds / best:,.0f} traj/s",
             f"{adds * T / best:,.0f} transitions/s",
             f"best of {REPEATS} fills: {adds:,} adds into {NUM_TASKS} tasks, growth + wrap at capacity", ""]]

    sample_rng = np.random.default_rng(1)
    repeats = max(20, int(200 * args.seconds))
    samplers = [
        ("sample_transitions", "16 tasks x 256", lambda t: buf.sample_transitions(t, 256, sample_rng), True),
        ("sample_context", "16 tasks x 256", lambda t: buf.sample_context(t, 256, sample_rng), True),
        ("sample_trajectories", "16 tasks x 4 traj (T=200)", lambda t: buf.sample_trajectories(t, 4, sample_rng), False),
    ]
    for memory in ("long", "short"):
        buf.memory = memory  # benchmark only: the same stored data seen through the other window
        window = buf.num_inference_transitions(0)
        for name, batch, sample, has_target in samplers:
            if memory == "short" and name == "sample_transitions":
                continue  # identical code path in both modes
            median, best = time_batches(lambda: [sample(t) for t in range(NUM_TASKS)], repeats)
            label = "both" if name == "sample_transitions" else memory
            target = (f"< {SAMPLE_TARGET_MS:g} ms ({'ok' if median < SAMPLE_TARGET_MS else 'MISSED'})"
                      if has_target else "")
            rows.append([f"{name} [{label}]", f"{median:.3f} ms median", f"{best:.3f} ms best",
                         f"{batch}; window {window:,} / stored {buf.num_transitions(0):,} per task", target])
    print_table("MultiTaskBuffer (cheetah-sized data, capacity 100,000 per task)",
                ["operation", "rate / time", "", "setting", "target"], rows)
    return rows


# ---------------------------------------------------------------------------------------------
# Driver
# ---------------------------------------------------------------------------------------------

SECTIONS = {
    "envs": bench_envs,
    "buffer": bench_buffer,
    # "pearl": bench_pearl, "varibad": bench_varibad  <- added by their authors
}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sections", nargs="*", help=f"sections to run (default: all of {', '.join(SECTIONS)})")
    parser.add_argument("--seconds", type=float, default=1.0, help="length of one measurement (default 1.0)")
    args = parser.parse_args(argv)
    unknown = [name for name in args.sections if name not in SECTIONS]
    if unknown:
        parser.error(f"unknown section(s) {unknown}; choose from {list(SECTIONS)}")
    print(f"python {platform.python_version()}, numpy {np.__version__}, gymnasium {gym.__version__}, "
          f"{os.cpu_count()} CPUs, {platform.processor() or platform.machine()}")
    for name in args.sections or SECTIONS:
        SECTIONS[name](args)


if __name__ == "__main__":
    main()
