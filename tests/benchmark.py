"""Speed benchmarks for the project (not collected by pytest): prints tables, asserts nothing.

    python tests/benchmark.py                 # every section
    python tests/benchmark.py envs buffer     # chosen sections
    python tests/benchmark.py --seconds 0.5   # shorter measurements
    python tests/benchmark.py precision --checkpoint RUN/checkpoint.pt   # bf16's gradient error on a trained run

Each section is one function `bench_<name>(args)` that measures, prints its table with `print_table`
and returns its rows; register it in SECTIONS (PEARL / VariBAD sections go there too).
"""

import argparse
import math
import os
import platform
import sys
import time
from pathlib import Path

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
# Algorithms: gradient updates/s at the default settings against a bare SAC update
# ---------------------------------------------------------------------------------------------


def bare_sac_step(in_dim, act_dim, hidden, batch, threads):
    """A plain SAC update (twin Q, tanh-Gaussian actor) of the given widths and batch, on random data."""
    import torch
    import torch.nn as nn

    torch.set_num_threads(threads)

    def net(out):
        return nn.Sequential(nn.Linear(in_dim + (act_dim if out == 1 else 0), hidden), nn.ReLU(),
                             nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, out))

    q1, q2, q1_target, q2_target, actor = net(1), net(1), net(1), net(1), net(2 * act_dim)
    critic_opt = torch.optim.Adam(list(q1.parameters()) + list(q2.parameters()), lr=3e-4)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=3e-4)
    s, a, r, s2 = torch.randn(batch, in_dim), torch.rand(batch, act_dim) * 2 - 1, torch.randn(batch), torch.randn(batch, in_dim)

    def policy(x):
        mean, log_std = actor(x).chunk(2, -1)
        std = log_std.clamp(-20, 2).exp()
        u = mean + std * torch.randn_like(mean)
        action = torch.tanh(u)
        log_prob = (-0.5 * ((u - mean) / std) ** 2 - std.log()).sum(-1) - torch.log(1 - action**2 + 1e-6).sum(-1)
        return action, log_prob

    def step():
        with torch.no_grad():
            a2, logp2 = policy(s2)
            x2 = torch.cat([s2, a2], -1)
            target = r + 0.99 * (torch.min(q1_target(x2), q2_target(x2)).squeeze(-1) - 0.1 * logp2)
        x = torch.cat([s, a], -1)
        q_loss = ((q1(x).squeeze(-1) - target) ** 2).mean() + ((q2(x).squeeze(-1) - target) ** 2).mean()
        critic_opt.zero_grad(), q_loss.backward(), critic_opt.step()
        a_pi, logp = policy(s)
        x_pi = torch.cat([s, a_pi], -1)
        actor_loss = (0.1 * logp - torch.min(q1(x_pi), q2(x_pi)).squeeze(-1)).mean()
        actor_opt.zero_grad(), actor_loss.backward(), actor_opt.step()
        with torch.no_grad():
            for net_, target_net in ((q1, q1_target), (q2, q2_target)):
                for p, p_target in zip(net_.parameters(), target_net.parameters()):
                    p_target.lerp_(p, 0.005)

    return step


def rate(step, seconds):
    """Calls per second of `step`, after two warm-up calls."""
    step(), step()
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        step()
        count += 1
    return count / (time.perf_counter() - start)


def algorithm_setup(module, env_name, threads):
    """An agent, its optimizers and a buffer filled by one initial collection, at the file's defaults."""
    import torch

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    _, args, _ = module.parse_args(["--env", env_name, "--threads", str(threads)])
    env_pool = [envs.make_env(env_name, seed=i) for i in range(args.tasks_per_iter)]
    obs_dim, act_dim = env_pool[0].observation_space.shape[0], env_pool[0].action_space.shape[0]
    agent = module.Agent(obs_dim, act_dim, args)
    buffer = MultiTaskBuffer(len(env_pool[0].train_tasks), memory="long")
    return args, agent, env_pool, buffer, obs_dim, act_dim


def bench_pearl(args):
    """PEARL's update (encoder + SAC on a meta-batch) against a bare SAC update of the same widths and total batch."""
    import torch

    import pearl

    rows = []
    for env_name in ("point", "cheetah"):
        for threads in (1, 2):
            cfg, agent, env_pool, buffer, obs_dim, act_dim = algorithm_setup(pearl, env_name, threads)
            rng = np.random.default_rng(0)
            tasks = list(range(len(env_pool[0].train_tasks)))
            for first in range(0, len(tasks), len(env_pool)):
                pearl.collect(agent, env_pool, tasks[first:first + len(env_pool)], buffer, [pearl.PRIOR_CONTEXT], cfg, rng)
            optimizers = {
                "critic_and_encoder": torch.optim.Adam(list(agent.critic.parameters()) + list(agent.encoder.parameters())),
                "actor": torch.optim.Adam(agent.actor.parameters()), "alpha": torch.optim.Adam([agent.log_alpha])}
            pearl_rate = rate(lambda: pearl.sac_update(agent, optimizers, buffer, cfg, rng, -float(act_dim)), args.seconds)
            batch = cfg.meta_batch * cfg.batch_size
            sac_rate = rate(bare_sac_step(obs_dim + cfg.latent_dim, act_dim, cfg.hidden, batch, threads), args.seconds)
            ratio = pearl_rate / sac_rate
            rows.append([env_name, str(threads), f"{cfg.meta_batch} x {cfg.batch_size} = {batch}", str(cfg.hidden),
                         f"{pearl_rate:.1f}", f"{sac_rate:.1f}", f"{ratio:.2f}x",
                         f">= 0.7x ({'ok' if ratio >= 0.7 else 'MISSED'})"])
    print_table("PEARL gradient updates/s (defaults) vs a bare SAC update of the same widths and total batch",
                ["env", "threads", "batch", "width", "PEARL upd/s", "bare SAC upd/s", "ratio", "target"], rows)
    return rows


def bench_varibad(args):
    """VariBAD's SAC update (on s + stored belief) and VAE update against the same bare SAC update."""
    import torch

    import varibad

    rows = []
    for env_name in ("point", "cheetah"):
        for threads in (1, 2):
            cfg, agent, env_pool, buffer, obs_dim, act_dim = algorithm_setup(varibad, env_name, threads)
            rng = np.random.default_rng(0)
            tasks = list(range(len(env_pool[0].train_tasks)))
            for first in range(0, len(tasks), len(env_pool)):
                varibad.collect(agent, env_pool, tasks[first:first + len(env_pool)], buffer, 1, cfg, random_actions=True)
            optimizers = {"critic": torch.optim.Adam(agent.critic.parameters()),
                          "actor": torch.optim.Adam(agent.actor.parameters()),
                          "alpha": torch.optim.Adam([agent.log_alpha]),
                          "vae": torch.optim.Adam(list(agent.encoder.parameters()) + list(agent.decoder.parameters()))}
            rl_rate = rate(lambda: varibad.sac_update(agent, optimizers, buffer, cfg, rng, -float(act_dim)), args.seconds)
            vae_rate = rate(lambda: varibad.vae_update(agent, optimizers["vae"], buffer, cfg, rng), args.seconds)
            batch = cfg.meta_batch * cfg.batch_size
            sac_rate = rate(bare_sac_step(obs_dim + 2 * cfg.latent_dim, act_dim, cfg.hidden, batch, threads),
                            args.seconds)
            ratio = rl_rate / sac_rate
            rows.append([env_name, str(threads), str(batch), f"{rl_rate:.1f}", f"{sac_rate:.1f}", f"{ratio:.2f}x",
                         f">= 0.8x ({'ok' if ratio >= 0.8 else 'MISSED'})",
                         f"{vae_rate:.1f} ({cfg.vae_batch} rollouts x {cfg.episodes_per_task * env_pool[0].max_episode_steps}"
                         f" steps, {cfg.elbo_terms} ELBO terms)"])
    print_table("VariBAD updates/s (defaults) vs a bare SAC update of the same widths and total batch",
                ["env", "threads", "RL batch", "RL upd/s", "bare SAC upd/s", "ratio", "target", "VAE upd/s"], rows)
    return rows


def native_bf16():
    """Whether this CPU multiplies bfloat16 natively: its flags (Linux: avx512_bf16, amx_bf16; Arm: bf16)."""
    try:
        flags = set(Path("/proc/cpuinfo").read_text().split())
    except OSError:  # not Linux: torch's capability alone
        flags = set()
    return sorted(flags & {"avx512_bf16", "amx_bf16", "bf16"})


def bench_precision(args):
    """SAC updates per CPU-second in fp32 and under --precision bf16, side by side (interleaved), at the cheetah
    and ant defaults, one thread. VariBAD's VAE stays fp32, so only its SAC update is timed."""
    import torch

    import pearl
    import varibad

    def cpu_rate(step):  # calls per CPU-second, after two warm-up calls
        step(), step()
        count, start = 0, time.process_time()
        while time.process_time() - start < args.seconds:
            step()
            count += 1
        return count / (time.process_time() - start)

    rows, native = [], native_bf16()
    for module in (pearl, varibad):
        for env_name in ("cheetah", "ant"):
            cfg, agent, env_pool, buffer, obs_dim, act_dim = algorithm_setup(module, env_name, 1)
            rng, tasks = np.random.default_rng(0), list(range(len(env_pool[0].train_tasks)))
            for first in range(0, len(tasks), len(env_pool)):
                some = tasks[first:first + len(env_pool)]
                if module is pearl:
                    pearl.collect(agent, env_pool, some, buffer, [pearl.PRIOR_CONTEXT], cfg, rng)
                else:
                    varibad.collect(agent, env_pool, some, buffer, 1, cfg, random_actions=True)
            optimizers = module.make_optimizers(agent, cfg)

            def update(bf16):
                with torch.autocast("cpu", torch.bfloat16, enabled=bf16, cache_enabled=False):  # as in main
                    module.sac_update(agent, optimizers, buffer, cfg, rng, -float(act_dim))

            fp32_rate, bf16_rate = best_of([lambda: cpu_rate(lambda: update(False)),
                                            lambda: cpu_rate(lambda: update(True))])
            rows.append([module.ALGO, env_name, f"{cfg.meta_batch} x {cfg.batch_size}", str(cfg.hidden),
                         f"{fp32_rate:.1f}", f"{bf16_rate:.1f}", f"{bf16_rate / fp32_rate:.2f}x"])
    print_table(f"SAC updates per CPU-second, fp32 vs --precision bf16 (1 thread; torch CPU capability "
                f"{torch.backends.cpu.get_cpu_capability()}, native bf16: {', '.join(native) or 'no'})",
                ["algo", "env", "batch", "width", "fp32 upd/s", "bf16 upd/s", "bf16 / fp32"], rows)
    if not native:
        print("This CPU has no native bfloat16: autocast emulates it, and bf16 is expected to be slower here.")
    for path in args.checkpoint:
        rows += bf16_gradient_error(Path(path))
    return rows


def bf16_gradient_error(path, batches=16):
    """Why the output layers stay fp32: one SAC step's gradients on a trained run's checkpoint.pt, under bf16 with
    fp32 output layers (as the scripts run) and with bf16 output layers, against fp32 on the same batch. The error is
    |g - g_fp32| / |g_fp32|, the median over `batches` batches; the yardstick is the same between two fp32 batches."""
    import copy

    import torch

    import pearl
    import varibad

    checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    module = {"pearl": pearl, "varibad": varibad}[checkpoint["algo"]]
    _, cfg, _ = module.parse_args([str(arg) for arg in checkpoint["command_line"]])
    torch.set_num_threads(1)
    env = envs.make_env(cfg.env)
    act_dim = env.action_space.shape[0]
    agent = module.Agent(env.observation_space.shape[0], act_dim, cfg)
    agent.load_state_dict(checkpoint["model"])
    optimizers = module.make_optimizers(agent, cfg)
    for name, optimizer in optimizers.items():
        optimizer.load_state_dict(checkpoint["optimizers"][name])
    buffer = MultiTaskBuffer(len(env.train_tasks), memory=cfg.memory, capacity=cfg.buffer_capacity)
    buffer.load_state_dict({key: value.numpy() for key, value in checkpoint["buffer"].items()})
    buffer.set_clock(checkpoint["loop"]["iteration"], cfg.iterations)

    def gradients(seed, bf16=False, bf16_outputs=False):
        """Each optimizer's gradient where sac_update steps it; no step is taken, so every gradient (the actor's,
        through the critic, too) is at the checkpoint's weights."""
        step_agent, step_optimizers = copy.deepcopy((agent, optimizers))
        grads = {}
        for name, optimizer in step_optimizers.items():
            def record(name=name, optimizer=optimizer):
                grads[name] = torch.cat([w.grad.flatten() for group in optimizer.param_groups
                                         for w in group["params"] if w.grad is not None])
            optimizer.step = record
        torch.manual_seed(seed)
        full_precision_forward = module.FullPrecisionLinear.forward
        if bf16_outputs:
            module.FullPrecisionLinear.forward = torch.nn.Linear.forward
        try:
            with torch.autocast("cpu", torch.bfloat16, enabled=bf16, cache_enabled=False):
                rng, oracle_tasks = np.random.default_rng(seed), [env.train_tasks] if module is pearl else []
                module.sac_update(step_agent, step_optimizers, buffer, cfg, rng, -float(act_dim), *oracle_tasks)
        finally:
            module.FullPrecisionLinear.forward = full_precision_forward
        return grads

    errors = {}  # (optimizer, variant) -> relative errors over the batches
    for seed in range(batches):
        fp32 = gradients(seed)
        variants = {"bf16, fp32 outputs": gradients(seed, bf16=True),
                    "bf16 outputs too": gradients(seed, bf16=True, bf16_outputs=True),
                    "fp32, another batch": gradients(seed + batches)}
        for variant, grads in variants.items():
            for name in ("critic_and_encoder", "critic", "actor"):
                if name in fp32:
                    errors.setdefault((name, variant), []).append(float((grads[name] - fp32[name]).norm()
                                                                         / fp32[name].norm()))
    names = sorted({name for name, _ in errors}, reverse=True)
    variants = list(dict.fromkeys(variant for _, variant in errors))
    rows = [[module.ALGO, cfg.env, name, *(f"{np.median(errors[name, variant]):.4f}" for variant in variants)]
            for name in names]
    print_table(f"gradient error against fp32 on the same batch, median of {batches} (trained: {path})",
                ["algo", "env", "gradient", *variants], rows)
    return rows


def filled_run(module, env_name):
    """A Run at the end of a default-budget run of `module` on `env_name`: networks, optimizers and a buffer
    holding as many transitions per task as the default iterations collect (random numbers,
    which torch.save stores as they are, so the size is the real one)."""
    import torch

    _, args, _ = module.parse_args(["--env", env_name])
    env_pool = [envs.make_env(env_name, seed=i) for i in range(args.tasks_per_iter)]
    obs_dim, act_dim, horizon = (env_pool[0].observation_space.shape[0], env_pool[0].action_space.shape[0],
                                 env_pool[0].max_episode_steps)
    agent = module.Agent(obs_dim, act_dim, args)
    optimizers = {name: torch.optim.Adam(agent.parameters()) for name in ("critic", "actor")}
    num_tasks = len(env_pool[0].train_tasks)
    if module.__name__ == "pearl":  # one trajectory per episode
        length, initial = horizon, args.initial_episodes
        per_round = args.prior_episodes + args.posterior_episodes + args.rl_episodes
        keys = {"obs": obs_dim, "action": act_dim, "reward": None, "dense_reward": None, "next_obs": obs_dim, "done": None}
    else:  # one trajectory per BAMDP rollout
        length, initial, per_round = args.episodes_per_task * horizon, args.initial_rollouts, args.rollouts_per_task
        keys = {"obs": obs_dim, "action": act_dim, "reward": None, "next_obs": obs_dim, "done": None,
                "belief": 2 * args.latent_dim, "next_belief": 2 * args.latent_dim}
    rng = np.random.default_rng(0)
    buffer = MultiTaskBuffer(num_tasks, memory=args.memory, capacity=args.buffer_capacity)
    rounds = [list(range(num_tasks))] * initial + [rng.choice(num_tasks, args.tasks_per_iter, replace=False)
                                                   for _ in range(args.iterations) for _ in range(per_round)]
    for tasks in rounds:
        for task in tasks:
            buffer.add_trajectory(int(task), {key: rng.standard_normal((length,) if dim is None else (length, dim))
                                              .astype(np.float32) for key, dim in keys.items()})
    run = module.Run(None, args, None, dict(agent=agent, optimizers=optimizers, buffer=buffer, rng=rng, envs=env_pool),
                     env_steps=0, updates=0)
    row = {"iteration": 0, "env_steps": 0, "wall_time_s": 0.0, **{f"column_{i}": 0.5 for i in range(30)}}
    run.rows, run.done = [dict(row)] * args.iterations, args.iterations
    return args, run


def bench_checkpoint(args):
    """Size and write time of checkpoint.pt at the end of each env's default budget, and its load time."""
    import tempfile

    import torch

    import pearl
    import varibad

    torch.set_num_threads(1)
    rows = []
    for module in (pearl, varibad):
        for env_name in ("point", "cheetah", "ant"):
            run_args, run = filled_run(module, env_name)
            buffer = run.state["buffer"]
            transitions = sum(buffer.num_transitions(t) for t in range(len(buffer.tasks)))
            with tempfile.TemporaryDirectory() as folder:
                run.dir = Path(folder)
                start = time.perf_counter()
                run.save()
                write_s = time.perf_counter() - start
                size = (Path(folder) / "checkpoint.pt").stat().st_size
                start = time.perf_counter()
                torch.load(Path(folder) / "checkpoint.pt", weights_only=True)
                load_s = time.perf_counter() - start
            rows.append([module.__name__, env_name, str(run_args.iterations), f"{transitions:,}",
                         f"{size / 2**20:,.1f}", f"{write_s:.2f}", f"{load_s:.2f}", str(run_args.checkpoint_every)])
    print_table("checkpoint.pt at the end of the default budget (written atomically: temp file, fsync, rename)",
                ["algo", "env", "iterations", "transitions", "MiB", "write s", "load s", "checkpoint every"], rows)
    return rows


def bench_shift(args):
    """What the representation-shift measurement adds to a periodic evaluation (1 run per test task), per env
    and algorithm at the defaults, on the buffer of a default-budget run (filled_run)."""
    import torch

    import pearl
    import varibad

    torch.set_num_threads(1)
    rows = []
    for module in (pearl, varibad):
        for env_name in ("point", "cheetah", "ant"):
            run_args, run = filled_run(module, env_name)
            agent, buffer = run.state["agent"], run.state["buffer"]
            seconds = {}
            for label, measure in (("evaluation", lambda: module.evaluate(agent, run_args, "eval", run_args.eval_runs)),
                                   ("shift", lambda: module.representation_shift(agent, buffer, run_args, "eval"))):
                measure()  # a warm-up call first: the first one pays for imports and allocations
                start = time.perf_counter()
                measure()
                seconds[label] = time.perf_counter() - start
            extra = seconds["shift"]
            rows.append([module.__name__, env_name, f"{seconds['evaluation']:.1f}", f"{extra:.1f}",
                         f"{extra / seconds['evaluation']:.0%}", str(run_args.eval_every)])
    print_table("periodic evaluation without and with the representation shift (s, --threads 1)",
                ["algo", "env", "evaluation s", "shift adds s", "shift / evaluation", "eval every"], rows)
    return rows


def bench_busy(args):
    """A short run's wall time beside one busy process (a Python loop on one core), with the default
    --threads and with 1 and 2 threads. Two threads wait on each other when the other core is taken."""
    import subprocess
    import tempfile

    command = [sys.executable, os.path.join(REPO_ROOT, "varibad.py"), "--env", "point", "--iterations", "2",
               "--rl-updates-per-iter", "50", "--vae-updates-per-iter", "5", "--final-runs", "2"]
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    times = {}
    try:
        with tempfile.TemporaryDirectory() as out:
            variants = [("default", []), ("--threads 1", ["--threads", "1"])] * 2 + [("--threads 2", ["--threads", "2"])]
            for label, extra in variants:  # the fastest of two interleaved tries (one of the slow variant)
                start = time.perf_counter()
                subprocess.run(command + extra + ["--out", out], check=True, capture_output=True)
                times[label] = min(times.get(label, math.inf), time.perf_counter() - start)
    finally:
        busy.kill()
        busy.wait()
    rows = [[label, f"{seconds:.1f}", f"{seconds / times['--threads 1']:.2f}x"] for label, seconds in times.items()]
    print_table(f"beside one busy process: {' '.join(command[1:])} (wall s; ratio to --threads 1)",
                ["threads", "wall s", "ratio"], rows)
    return rows


# ---------------------------------------------------------------------------------------------
# Driver
# ---------------------------------------------------------------------------------------------

SECTIONS = {
    "envs": bench_envs,
    "buffer": bench_buffer,
    "pearl": bench_pearl,
    "varibad": bench_varibad,
    "precision": bench_precision,
    "checkpoint": bench_checkpoint,
    "shift": bench_shift,
    "busy": bench_busy,
}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sections", nargs="*", help=f"sections to run (default: all of {', '.join(SECTIONS)})")
    parser.add_argument("--seconds", type=float, default=1.0, help="length of one measurement (default 1.0)")
    parser.add_argument("--checkpoint", action="append", default=[], help="precision: a trained run's checkpoint.pt "
                        "on which to compare one step's gradients in bf16 and fp32 (repeat for more)")
    args = parser.parse_args(argv)
    unknown = [name for name in args.sections if name not in SECTIONS]
    if unknown:
        parser.error(f"unknown section(s) {unknown}; choose from {list(SECTIONS)}")
    if args.checkpoint and args.sections and "precision" not in args.sections:
        parser.error("--checkpoint is read by the precision section only")
    print(f"python {platform.python_version()}, numpy {np.__version__}, gymnasium {gym.__version__}, "
          f"{os.cpu_count()} CPUs, {platform.processor() or platform.machine()}")
    for name in args.sections or SECTIONS:
        SECTIONS[name](args)


if __name__ == "__main__":
    main()
