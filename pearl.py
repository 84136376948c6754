"""PEARL (Rakelly et al., 2019): Thompson sampling with a context encoder q(z|c) and SAC on (s, z).

    python pearl.py --memory long --env cheetah

The memory strategy (SPEC section 3) acts only inside `MultiTaskBuffer`: with `--memory short` the
encoder's context comes from a task's latest collection round, with `--memory long` from its whole
history. The RL batch is the same in both modes. Everything below reads top to bottom: arguments,
networks, losses, data collection, evaluation, training loop.
"""

import argparse
import csv
import json
import math
import sys
import time
from pathlib import Path

import gymnasium
import mujoco
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from buffers import MultiTaskBuffer
from envs import ENV_NAMES, make_env

# Per-env defaults: a CPU-sized budget (see the README for the paper's budget).
# reward_scale multiplies rewards in the Bellman target (oyster): with alpha it sets the entropy weight
# (effective alpha = alpha / reward_scale), and it sets the critic loss against the KL term.
ENV_DEFAULTS = {
    "point": dict(iterations=150, reward_scale=10.0, alpha=1.0, updates_per_iter=300, tasks_per_iter=5),
    "point-dense": dict(iterations=300, reward_scale=10.0, alpha=1.0, updates_per_iter=300, tasks_per_iter=5),
    "cheetah": dict(iterations=200, reward_scale=5.0, alpha=1.0, updates_per_iter=500, tasks_per_iter=5),
    "ant": dict(iterations=200, reward_scale=5.0, alpha=1.0, updates_per_iter=500, tasks_per_iter=5),
}


def positive_int(text):
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def positive_float(text):
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", choices=ENV_NAMES, default="point")
    p.add_argument("--memory", choices=("long", "short"), default="short")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--iterations", type=positive_int, help="training iterations (per-env default)")
    p.add_argument("--device", choices=("cpu", "cuda", "auto"), default="cpu")
    p.add_argument("--threads", type=positive_int, default=2, help="torch CPU threads (1 for parallel runs)")
    p.add_argument("--out", default="runs", help="parent folder of the run folder")
    p.add_argument("--eval-only", metavar="PATH", help="re-run the final adaptation test from a model.pt")
    # Model
    p.add_argument("--encoder", choices=("mlp", "gru"), default="mlp")
    p.add_argument("--latent-dim", type=positive_int, default=5)
    p.add_argument("--hidden", type=positive_int, default=128, help="width of the SAC networks")
    p.add_argument("--encoder-hidden", type=positive_int, default=128)
    # SAC and the KL term
    p.add_argument("--lr", type=positive_float, default=3e-4)
    p.add_argument("--gamma", type=positive_float, default=0.99)
    p.add_argument("--tau", type=positive_float, default=0.005, help="target network smoothing")
    p.add_argument("--reward-scale", type=positive_float, help="reward multiplier in the critic (per-env default)")
    p.add_argument("--alpha", type=positive_float, help="entropy temperature (per-env default)")
    p.add_argument("--autotune", action="store_true", help="learn alpha towards entropy -act_dim")
    p.add_argument("--kl-lambda", type=float, default=0.1)
    p.add_argument("--dense-critic", action="store_true", help="critic learns from the dense reward (oyster)")
    # Data collection and updates, per iteration
    p.add_argument("--initial-episodes", type=positive_int, default=2, help="prior episodes per train task, iter 0")
    p.add_argument("--tasks-per-iter", type=positive_int)
    # Oyster's split (e.g. 400 prior / 0 posterior / 600 RL-only steps): the context holds z ~ prior
    # episodes, the same kind of data the first posterior at meta-test is inferred from.
    p.add_argument("--prior-episodes", type=int, default=2, help="episodes with z ~ prior per task")
    p.add_argument("--posterior-episodes", type=int, default=0, help="episodes with z ~ posterior per task")
    p.add_argument("--rl-episodes", type=int, default=2, help="posterior episodes kept out of the context")
    p.add_argument("--updates-per-iter", type=positive_int)
    p.add_argument("--meta-batch", type=positive_int, default=8, help="tasks per gradient step")
    p.add_argument("--batch-size", type=positive_int, default=128, help="RL transitions per task")
    p.add_argument("--context-size", type=positive_int, default=64, help="context transitions per task")
    p.add_argument("--buffer-capacity", type=positive_int, default=100_000, help="transitions per task")
    # Evaluation
    p.add_argument("--eval-every", type=positive_int, default=10)
    p.add_argument("--eval-runs", type=positive_int, default=1)
    p.add_argument("--eval-episodes", type=positive_int, default=5)
    p.add_argument("--final-runs", type=positive_int, help="runs per test task in the final test (default 4, "
                   "paper 40; with --eval-only the checkpoint's)")
    args = p.parse_args(argv)
    if args.final_runs is None and not args.eval_only:
        args.final_runs = 4
    for key, value in ENV_DEFAULTS[args.env].items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if min(args.prior_episodes, args.posterior_episodes, args.rl_episodes) < 0:
        p.error("episode counts must be >= 0")
    if args.prior_episodes + args.posterior_episodes == 0:
        p.error("the context needs data: --prior-episodes + --posterior-episodes must be >= 1")
    if not 0 < args.gamma <= 1 or not 0 < args.tau <= 1 or args.kl_lambda < 0:
        p.error("need 0 < gamma <= 1, 0 < tau <= 1 and kl-lambda >= 0")
    if args.device == "auto":
        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    if args.device == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda requested but CUDA is not available")
    return p, args


# ----------------------------------------------------------------------------- networks
def mlp(in_dim, hidden, out_dim, layers=2):
    dims = [in_dim] + [hidden] * layers
    modules = []
    for a, b in zip(dims[:-1], dims[1:]):
        modules += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*modules, nn.Linear(dims[-1], out_dim))


def product_of_gaussians(mus, variances):
    """Combine per-transition factors N(mu_i, var_i) over dim -2 (PEARL eq. 4's posterior)."""
    variances = variances.clamp(min=1e-7)
    var = 1.0 / torch.sum(1.0 / variances, dim=-2)
    return var * torch.sum(mus / variances, dim=-2), var


class ContextEncoder(nn.Module):
    """q(z|c) from context transitions (s, a, r, s') of shape [tasks, N, ctx_dim] -> (mu, var) [tasks, latent]."""

    def __init__(self, ctx_dim, hidden, latent_dim, kind):
        super().__init__()
        self.kind, self.latent_dim = kind, latent_dim
        if kind == "mlp":  # permutation-invariant: one Gaussian factor per transition
            self.net = mlp(ctx_dim, hidden, 2 * latent_dim, layers=3)
        else:  # the paper's "RNN encoder": a GRU over the context in collection order
            self.gru = nn.GRU(ctx_dim, hidden, batch_first=True)
            self.head = nn.Linear(hidden, 2 * latent_dim)

    def forward(self, context):
        if self.kind == "mlp":
            mu, pre_var = self.net(context).chunk(2, dim=-1)
            return product_of_gaussians(mu, F.softplus(pre_var))
        _, last_hidden = self.gru(context)
        mu, pre_var = self.head(last_hidden[0]).chunk(2, dim=-1)
        return mu, F.softplus(pre_var) + 1e-7


def kl_to_standard_normal(mu, var):
    """KL(N(mu, diag var) || N(0, I)), summed over latent dims (PEARL eq. 3's information bottleneck)."""
    return 0.5 * torch.sum(var + mu**2 - 1.0 - torch.log(var), dim=-1)


class Actor(nn.Module):
    """Tanh-Gaussian policy pi(a | s, z)."""

    def __init__(self, in_dim, hidden, act_dim):
        super().__init__()
        self.net = mlp(in_dim, hidden, 2 * act_dim)

    def forward(self, x, deterministic=False):
        mean, log_std = self.net(x).chunk(2, dim=-1)
        if deterministic:
            return torch.tanh(mean), None
        std = log_std.clamp(-20, 2).exp()
        u = mean + std * torch.randn_like(mean)
        action = torch.tanh(u)
        # log N(u; mean, std) minus the tanh change of variables (SAC appendix C)
        log_prob = (-0.5 * ((u - mean) / std) ** 2 - torch.log(std) - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_prob = log_prob - torch.log(1 - action.pow(2) + 1e-6).sum(-1)
        return action, log_prob


class Critic(nn.Module):
    """Twin Q(s, a, z)."""

    def __init__(self, in_dim, hidden):
        super().__init__()
        self.q1, self.q2 = mlp(in_dim, hidden, 1), mlp(in_dim, hidden, 1)

    def forward(self, x):
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


class Agent(nn.Module):
    def __init__(self, obs_dim, act_dim, args):
        super().__init__()
        ctx_dim = 2 * obs_dim + act_dim + 1
        self.encoder = ContextEncoder(ctx_dim, args.encoder_hidden, args.latent_dim, args.encoder)
        self.actor = Actor(obs_dim + args.latent_dim, args.hidden, act_dim)
        self.critic = Critic(obs_dim + args.latent_dim + act_dim, args.hidden)
        self.critic_target = Critic(obs_dim + args.latent_dim + act_dim, args.hidden)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.log_alpha = nn.Parameter(torch.tensor(math.log(args.alpha)))


def context_tensor(batch, device):
    """Stack (s, a, r, s') into the encoder's input [..., ctx_dim]."""
    parts = [batch["obs"], batch["action"], batch["reward"][..., None], batch["next_obs"]]
    return torch.as_tensor(np.concatenate(parts, axis=-1), dtype=torch.float32, device=device)


# ----------------------------------------------------------------------------- losses
def update(agent, optimizers, buffer, args, rng, target_entropy):
    """One gradient step on a meta-batch of train tasks; returns the losses as floats."""
    device = args.device
    tasks = rng.choice(len(buffer.tasks), size=args.meta_batch, replace=False)
    context = [buffer.sample_context(t, args.context_size, rng) for t in tasks]
    context = context_tensor({k: np.stack([c[k] for c in context]) for k in context[0]}, device)
    rl = [buffer.sample_transitions(t, args.batch_size, rng) for t in tasks]
    rl = {k: torch.as_tensor(np.concatenate([b[k] for b in rl]), device=device) for k in rl[0]}
    reward = args.reward_scale * (rl["dense_reward"] if args.dense_critic else rl["reward"])

    # Posterior over z per task, one sample per task shared by all of that task's RL transitions.
    mu, var = agent.encoder(context)
    z = (mu + var.sqrt() * torch.randn_like(mu)).repeat_interleave(args.batch_size, dim=0)
    kl = kl_to_standard_normal(mu, var).sum()  # summed over the meta-batch's tasks, as in oyster
    alpha = agent.log_alpha.exp().detach()

    # Critic + encoder: soft Bellman error (the encoder learns through Q, PEARL eq. 2) plus the KL.
    # The time limit is not terminal: `done` (= terminated) is always 0, so we bootstrap at H.
    with torch.no_grad():
        next_in = torch.cat([rl["next_obs"], z.detach()], -1)
        next_action, next_log_prob = agent.actor(next_in)
        q1_next, q2_next = agent.critic_target(torch.cat([next_in, next_action], -1))
        target = reward + args.gamma * (1 - rl["done"]) * (torch.min(q1_next, q2_next) - alpha * next_log_prob)
    q1, q2 = agent.critic(torch.cat([rl["obs"], z, rl["action"]], -1))
    q_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
    optimizers["critic"].zero_grad()
    (q_loss + args.kl_lambda * kl).backward()
    optimizers["critic"].step()

    # Actor: maximise min Q - alpha log pi with z detached (the actor does not train the encoder).
    obs_z = torch.cat([rl["obs"], z.detach()], -1)
    action, log_prob = agent.actor(obs_z)
    q1_pi, q2_pi = agent.critic(torch.cat([obs_z, action], -1))
    actor_loss = (alpha * log_prob - torch.min(q1_pi, q2_pi)).mean()
    optimizers["actor"].zero_grad()
    actor_loss.backward()
    optimizers["actor"].step()

    if args.autotune:
        alpha_loss = -(agent.log_alpha * (log_prob.detach() + target_entropy)).mean()
        optimizers["alpha"].zero_grad()
        alpha_loss.backward()
        optimizers["alpha"].step()

    with torch.no_grad():
        for p, p_target in zip(agent.critic.parameters(), agent.critic_target.parameters()):
            p_target.lerp_(p, args.tau)
    return {"q_loss": q_loss.item(), "actor_loss": actor_loss.item(), "kl": kl.item(), "alpha": alpha.item()}


# ----------------------------------------------------------------------------- data collection
@torch.no_grad()
def run_episode(agent, envs, z, deterministic, device):
    """One episode in every env in lockstep, z fixed per env; arrays [n_envs, H, ...]."""
    obs = np.stack([env.reset()[0] for env in envs])
    horizon = envs[0].max_episode_steps
    keys = ("obs", "action", "reward", "dense_reward", "next_obs", "done", "success", "position", "speed_error")
    steps = {key: [] for key in keys}
    for _ in range(horizon):
        actor_in = torch.cat([torch.as_tensor(obs, device=device), z], -1)
        action = agent.actor(actor_in, deterministic)[0].cpu().numpy()
        results = [env.step(a) for env, a in zip(envs, action)]
        next_obs = np.stack([r[0] for r in results])
        infos = [r[4] for r in results]
        steps["obs"].append(obs)
        steps["action"].append(action)
        steps["reward"].append([r[1] for r in results])
        steps["dense_reward"].append([i.get("dense_reward", r[1]) for r, i in zip(results, infos)])
        steps["next_obs"].append(next_obs)
        steps["done"].append([r[2] for r in results])  # terminated: always False in our tasks
        steps["success"].append([i["success"] for i in infos])
        steps["position"].append([i["position"] for i in infos])
        steps["speed_error"].append([abs(i.get("x_velocity", 0.0) - env.task[0]) for i, env in zip(infos, envs)])
        obs = next_obs
    return {key: np.asarray(value, np.float32).swapaxes(0, 1) for key, value in steps.items()}


def transitions(episode, i):
    """The buffer's trajectory dict for env i of an episode batch."""
    return {k: episode[k][i] for k in ("obs", "action", "reward", "dense_reward", "next_obs", "done")}


def sample_z(mu, var):
    return mu + var.sqrt() * torch.randn_like(mu)


def prior(n, latent_dim, device):
    return torch.zeros(n, latent_dim, device=device), torch.ones(n, latent_dim, device=device)


def collect(agent, envs, tasks, buffer, phases, args, rng):
    """Data for `tasks` (one env each), one episode per phase: ("prior" | "posterior", for_inference)."""
    for env, task in zip(envs, tasks):
        env.set_task(env.train_tasks[task])
        buffer.start_collection(task)  # short memory forgets the task's older context here
    for source, for_inference in phases:
        if source == "prior":
            mu, var = prior(len(tasks), args.latent_dim, args.device)
        else:
            context = [buffer.sample_context(t, args.context_size, rng) for t in tasks]
            with torch.no_grad():
                mu, var = agent.encoder(context_tensor({k: np.stack([c[k] for c in context]) for k in context[0]}, args.device))
        episode = run_episode(agent, envs[:len(tasks)], sample_z(mu, var), deterministic=False, device=args.device)
        for i, task in enumerate(tasks):
            buffer.add_trajectory(task, transitions(episode, i), for_inference=for_inference)
    return len(tasks) * len(phases) * envs[0].max_episode_steps


# ----------------------------------------------------------------------------- evaluation
@torch.no_grad()
def adaptation_test(agent, envs, num_tasks, num_episodes, device, env_name):
    """Meta-test (SPEC section 6): episode 1 with z ~ prior, then z ~ posterior of all transitions so far.

    `envs` holds num_tasks x runs envs (task-major); all runs are batched through the networks."""
    runs = len(envs) // num_tasks
    mu, var = prior(len(envs), agent.encoder.latent_dim, device)
    context, returns, success, positions = [], [], [], []
    for _ in range(num_episodes):
        episode = run_episode(agent, envs, sample_z(mu, var), deterministic=True, device=device)
        context.append(context_tensor(episode, device))
        mu, var = agent.encoder(torch.cat(context, dim=1))
        returns.append(episode["reward"].sum(1))
        if env_name == "cheetah":  # the cheetah's metric: mean |v - v*| over the episode's second half
            success.append(episode["speed_error"][:, episode["speed_error"].shape[1] // 2:].mean(1))
        else:
            success.append(episode["success"].max(1))
        positions.append(episode["position"])
    shape = (num_tasks, runs, num_episodes)
    return {
        "returns": np.stack(returns, -1).reshape(shape),
        "success": np.stack(success, -1).reshape(shape),
        "latents": mu.cpu().numpy().reshape(num_tasks, runs, -1),
        "positions": np.stack(positions, 1).reshape(shape + positions[0].shape[1:]),
    }


def make_test_envs(args, runs, seed):
    """One env per (test task, run), each seeded so that an evaluation is reproducible."""
    envs = []
    for task_index in range(20):
        for run in range(runs):
            env = make_env(args.env, seed=seed + 1000 * task_index + run)
            env.set_task(env.test_tasks[task_index])
            envs.append(env)
    return envs


def final_test(agent, args, run_dir, name="adaptation.npz"):
    torch.manual_seed(args.seed + 999)
    envs = make_test_envs(args, args.final_runs, seed=10_000 + args.seed)
    result = adaptation_test(agent, envs, len(envs[0].test_tasks), args.eval_episodes, args.device, args.env)
    result["tasks"] = envs[0].test_tasks
    np.savez(run_dir / name, **result)
    print("final adaptation, return per episode:", " ".join(f"{r:.2f}" for r in result["returns"].mean((0, 1))))
    print("final adaptation, success per episode:", " ".join(f"{s:.3f}" for s in result["success"].mean((0, 1))))
    return result


# ----------------------------------------------------------------------------- run folder
def make_run_dir(args):
    stamp = int(time.time())
    while True:
        run_dir = Path(args.out) / f"{args.env}__pearl__{args.memory}__s{args.seed}__{stamp}"
        try:
            run_dir.mkdir(parents=True)  # never reuse a folder: another run's results stay intact
            return run_dir
        except FileExistsError:
            stamp += 1


def library_versions():
    return {"torch": torch.__version__, "numpy": np.__version__, "gymnasium": gymnasium.__version__,
            "mujoco": mujoco.__version__, "python": sys.version.split()[0]}


def eval_only(parser, args):
    path = Path(args.eval_only)
    if not path.is_file():
        parser.error(f"--eval-only: checkpoint file {path} does not exist")
    checkpoint = torch.load(path, map_location=args.device, weights_only=False)
    if not isinstance(checkpoint, dict) or checkpoint.get("algo") != "pearl":
        parser.error(f"--eval-only: {path} is not a pearl.py checkpoint (algo={checkpoint.get('algo')!r})")
    saved = argparse.Namespace(**checkpoint["config"])
    saved.device, saved.final_runs = args.device, args.final_runs or saved.final_runs
    env = make_env(saved.env)
    agent = Agent(env.observation_space.shape[0], env.action_space.shape[0], saved).to(args.device)
    try:
        agent.load_state_dict(checkpoint["model"])
    except RuntimeError as error:
        parser.error(f"--eval-only: {path} does not match the network built from its config: {error}")
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return final_test(agent, saved, path.parent, name=f"adaptation_eval_{stamp}_{time.time_ns()}.npz")


# ----------------------------------------------------------------------------- training loop
def main(argv=None):
    parser, args = parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.eval_only:
        return eval_only(parser, args)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    run_dir = make_run_dir(args)
    config = dict(vars(args), algo="pearl", versions=library_versions())
    (run_dir / "config.json").write_text(json.dumps(config, indent=2))

    envs = [make_env(args.env, seed=args.seed + i) for i in range(args.tasks_per_iter)]
    train_tasks = envs[0].train_tasks
    obs_dim, act_dim = envs[0].observation_space.shape[0], envs[0].action_space.shape[0]
    agent = Agent(obs_dim, act_dim, args).to(args.device)
    optimizers = {
        "critic": torch.optim.Adam(list(agent.critic.parameters()) + list(agent.encoder.parameters()), lr=args.lr),
        "actor": torch.optim.Adam(agent.actor.parameters(), lr=args.lr),
        "alpha": torch.optim.Adam([agent.log_alpha], lr=args.lr),
    }
    buffer = MultiTaskBuffer(len(train_tasks), memory=args.memory, capacity=args.buffer_capacity)
    eval_envs = make_test_envs(args, args.eval_runs, seed=20_000 + args.seed)
    target_entropy = -float(act_dim)
    initial_phases = [("prior", True)] * args.initial_episodes
    phases = [("prior", True)] * args.prior_episodes + [("posterior", True)] * args.posterior_episodes
    phases += [("posterior", False)] * args.rl_episodes  # RL-only: kept out of the context (oyster)

    columns = ["iteration", "env_steps", "updates", "wall_time_s", "q_loss", "actor_loss", "kl", "alpha",
               "context_window_max"]
    columns += [f"eval_return_ep{e + 1}" for e in range(args.eval_episodes)]
    columns += [f"eval_success_ep{e + 1}" for e in range(args.eval_episodes)]
    progress_file = open(run_dir / "progress.csv", "w", newline="")
    progress = csv.DictWriter(progress_file, fieldnames=columns)
    progress.writeheader()

    start, env_steps, updates, last_eval = time.time(), 0, 0, "-"
    for iteration in range(args.iterations):
        # Data collection (oyster): at iteration 0 every train task gets prior episodes, so that every
        # task has context; then each iteration a few tasks get prior, posterior and RL-only episodes.
        if iteration == 0:
            for first in range(0, len(train_tasks), len(envs)):
                tasks = list(range(first, min(first + len(envs), len(train_tasks))))
                env_steps += collect(agent, envs, tasks, buffer, initial_phases, args, rng)
        tasks = rng.choice(len(train_tasks), size=args.tasks_per_iter, replace=False).tolist()
        env_steps += collect(agent, envs, tasks, buffer, phases, args, rng)

        losses = [update(agent, optimizers, buffer, args, rng, target_entropy) for _ in range(args.updates_per_iter)]
        updates += len(losses)
        row = {key: float(np.mean([loss[key] for loss in losses])) for key in losses[0]}
        row.update(iteration=iteration, env_steps=env_steps, updates=updates, wall_time_s=round(time.time() - start, 2),
                   context_window_max=max(buffer.num_inference_transitions(t) for t in range(len(train_tasks))))
        if (iteration + 1) % args.eval_every == 0 or iteration == args.iterations - 1:
            result = adaptation_test(agent, eval_envs, 20, args.eval_episodes, args.device, args.env)
            for e in range(args.eval_episodes):
                row[f"eval_return_ep{e + 1}"] = float(result["returns"][..., e].mean())
                row[f"eval_success_ep{e + 1}"] = float(result["success"][..., e].mean())
            last_eval = " ".join(f"{r:.1f}" for r in result["returns"].mean((0, 1)))
        progress.writerow(row)
        progress_file.flush()
        bad = [key for key in ("q_loss", "actor_loss", "kl") if not math.isfinite(row[key])]
        if bad:
            progress_file.close()
            sys.exit(f"error: non-finite {bad[0]} at iteration {iteration}; stopping (run folder {run_dir} kept)")
        elapsed = time.time() - start
        eta = elapsed / (iteration + 1) * (args.iterations - iteration - 1)
        print(f"iter {iteration + 1}/{args.iterations} | env steps {env_steps} | {env_steps / elapsed:.0f} steps/s | "
              f"eval return/ep {last_eval} | ETA {eta / 60:.1f} min", flush=True)
    progress_file.close()

    torch.save({"algo": "pearl", "config": vars(args), "model": agent.state_dict()}, run_dir / "model.pt")
    final_test(agent, args, run_dir)
    print(f"run folder: {run_dir}")
    return run_dir


if __name__ == "__main__":
    main()
