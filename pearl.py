"""PEARL (Rakelly et al., 2019): Thompson sampling with a context encoder q(z|c) and SAC on (s, z).

    python pearl.py --memory long --env cheetah

The memory strategy (SPEC section 3) acts only inside `MultiTaskBuffer`: with `--memory short` the
encoder's context comes from a task's latest collection round, with `--memory long` from its whole
history; the RL batch holds all of a task's data in both, and only its latest round in `short-all`.
Everything below reads top to bottom: arguments, networks, losses, data collection, evaluation,
training loop.
"""

import argparse
import csv
import importlib.metadata  # the MuJoCo version, without importing it here (SPEC section 1)
import json
import math
import sys
import time
from pathlib import Path

import gymnasium
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from buffers import MEMORY_MODES, MultiTaskBuffer
from envs import ENV_NAMES, derive_seed, make_env, make_test_envs

# Per-env defaults: a CPU-sized budget (see the README for the paper's budget).
# reward_scale multiplies rewards in the Bellman target (oyster): with alpha it sets the entropy weight
# (effective alpha = alpha / reward_scale), and it sets the critic loss against the KL term.
ENV_DEFAULTS = {
    # point: oyster's sparse-point-robot.json SAC setting (discount 0.9, reward scale 100, kl_lambda 1);
    # the README's tuning section has the runs that chose it.
    "point": dict(iterations=150, gamma=0.9, reward_scale=100.0, alpha=1.0, kl_lambda=1.0,
                  rl_updates_per_iter=300, tasks_per_iter=5, eval_every=10),
    "point-dense": dict(iterations=300, gamma=0.99, reward_scale=10.0, alpha=1.0, kl_lambda=0.1,
                        rl_updates_per_iter=300, tasks_per_iter=5, eval_every=10),
    "cheetah": dict(iterations=200, gamma=0.99, reward_scale=5.0, alpha=1.0, kl_lambda=0.1,
                    rl_updates_per_iter=500, tasks_per_iter=5, eval_every=10),
    # ant: the cheetah's setting for about 60 CPU-minutes (README, "The ant")
    "ant": dict(iterations=300, gamma=0.99, reward_scale=5.0, alpha=1.0, kl_lambda=0.1,
                rl_updates_per_iter=500, tasks_per_iter=5, eval_every=25),
}
EVAL_ONLY_FLAGS = ("eval_only", "final_runs", "device", "threads")  # what --eval-only takes from the command line


def positive_int(text):
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def non_negative_int(text):
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text}")
    return value


def positive_float(text):
    value = float(text)
    if not value > 0 or not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """--help shows every default; the per-env ones (default None) are in the table at the end."""

    def _get_help_string(self, action):
        if action.default in (None, False, argparse.SUPPRESS):
            return action.help
        return f"{action.help} (default: {action.default})"


def defaults_table():
    keys = list(next(iter(ENV_DEFAULTS.values())))
    rows = [["env"] + keys] + [[env] + [values[k] for k in keys] for env, values in ENV_DEFAULTS.items()]
    widths = [max(len(str(row[i])) for row in rows) + 2 for i in range(len(keys) + 1)]
    return "per-env defaults (used where the flag is not given):\n" + "\n".join(
        "  " + "".join(str(cell).ljust(width) for cell, width in zip(row, widths)) for row in rows)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter, epilog=defaults_table())
    p.add_argument("--env", choices=ENV_NAMES, default="point", help="task family")
    p.add_argument("--memory", choices=MEMORY_MODES, default="short", help="memory of the inference data")
    p.add_argument("--seed", type=non_negative_int, default=0, help="run seed (tune on >= 100; study seeds 0-4)")
    p.add_argument("--iterations", type=positive_int, help="training iterations (per-env default)")
    p.add_argument("--device", choices=("cpu", "cuda", "auto"), default="cpu", help="torch device")
    p.add_argument("--threads", type=positive_int, default=2, help="torch CPU threads (1 for parallel runs)")
    p.add_argument("--out", default="runs", help="parent folder of the run folder")
    p.add_argument("--eval-only", metavar="PATH", help="re-run the final adaptation test from a model.pt")
    # Model
    p.add_argument("--encoder", choices=("mlp", "gru"), default="mlp",
                   help="mlp: product of per-transition Gaussians; gru: a GRU over the context in order")
    p.add_argument("--latent-dim", type=positive_int, default=5, help="size of z")
    p.add_argument("--hidden", type=positive_int, default=128, help="width of the SAC networks")
    p.add_argument("--encoder-hidden", type=positive_int, default=128, help="width of the context encoder")
    # SAC and the KL term
    p.add_argument("--lr", type=positive_float, default=3e-4, help="Adam learning rate of every network")
    p.add_argument("--gamma", type=positive_float, help="discount (per-env default)")
    p.add_argument("--tau", type=positive_float, default=0.005, help="target network smoothing")
    p.add_argument("--reward-scale", type=positive_float, help="reward multiplier in the critic (per-env default)")
    p.add_argument("--alpha", type=positive_float, help="entropy temperature (per-env default)")
    p.add_argument("--autotune", action="store_true", help="learn alpha towards entropy -act_dim")
    p.add_argument("--kl-lambda", type=float, help="weight of KL(q(z|c) || N(0, I)) in the loss (per-env default)")
    p.add_argument("--dense-critic", action="store_true", help="critic learns from the dense reward (oyster)")
    # Data collection and updates, per iteration
    p.add_argument("--initial-episodes", type=positive_int, default=2, help="prior episodes per train task, iter 0")
    p.add_argument("--tasks-per-iter", type=positive_int, help="train tasks given new data per iteration (per-env default)")
    # Oyster's split (e.g. 400 prior / 0 posterior / 600 RL-only steps): the context holds z ~ prior
    # episodes, the same kind of data the first posterior at meta-test is inferred from.
    p.add_argument("--prior-episodes", type=non_negative_int, default=2, help="episodes with z ~ prior per task")
    p.add_argument("--posterior-episodes", type=non_negative_int, default=0, help="episodes with z ~ posterior per task")
    p.add_argument("--rl-episodes", type=non_negative_int, default=2, help="posterior episodes kept out of the context")
    p.add_argument("--rl-updates-per-iter", "--updates-per-iter", type=positive_int,  # the second: SPEC section 4
                   help="gradient steps per iteration (per-env default)")
    p.add_argument("--meta-batch", type=positive_int, default=8, help="tasks per gradient step")
    p.add_argument("--batch-size", type=positive_int, default=128, help="RL transitions per task")
    p.add_argument("--context-size", type=positive_int, default=64, help="context transitions per task")
    p.add_argument("--buffer-capacity", type=positive_int, default=100_000, help="transitions per task (FIFO)")
    # Evaluation
    p.add_argument("--eval-every", type=positive_int, help="iterations between periodic evaluations (per-env default)")
    p.add_argument("--eval-runs", type=positive_int, default=1, help="runs per test task in a periodic evaluation")
    p.add_argument("--eval-episodes", type=positive_int, default=5, help="episodes per test run")
    p.add_argument("--final-runs", type=positive_int, help="runs per test task in the final test (default 10, "
                   "paper 40; with --eval-only the checkpoint's)")
    args = p.parse_args(argv)
    if args.eval_only:
        p.set_defaults(**dict.fromkeys(vars(args), None))  # a second parse tells which flags were given
        given = [key for key, value in vars(p.parse_args(argv)).items() if value is not None]
        ignored = ["--" + key.replace("_", "-") for key in given if key not in EVAL_ONLY_FLAGS]
        if ignored:
            p.error(f"--eval-only uses the checkpoint's settings; {', '.join(ignored)} would be ignored "
                    "(it takes only --final-runs, --device and --threads)")
    else:
        check_args(p, args)
    if args.device == "auto":
        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    if args.device == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda requested but CUDA is not available")
    return p, args


def check_args(p, args):
    """Resolve the per-env defaults and reject settings that would fail later, before any run folder exists."""
    if args.final_runs is None:
        args.final_runs = 10
    for key, value in ENV_DEFAULTS[args.env].items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    env = make_env(args.env)
    num_train_tasks, horizon = len(env.train_tasks), env.max_episode_steps
    if args.prior_episodes + args.posterior_episodes == 0:
        p.error("the context needs data: --prior-episodes + --posterior-episodes must be >= 1")
    if max(args.meta_batch, args.tasks_per_iter) > num_train_tasks:
        p.error(f"--meta-batch {args.meta_batch} and --tasks-per-iter {args.tasks_per_iter} must be <= "
                f"the {num_train_tasks} train tasks of {args.env}")
    one_round = max(args.initial_episodes, args.prior_episodes + args.posterior_episodes + args.rl_episodes) * horizon
    if args.buffer_capacity < one_round:
        p.error(f"--buffer-capacity {args.buffer_capacity} is below one collection round of a task "
                f"({one_round} transitions): the round would evict its own data")
    if not 0 < args.gamma <= 1 or not 0 < args.tau <= 1 or not 0 <= args.kl_lambda < math.inf:
        p.error("need 0 < gamma <= 1, 0 < tau <= 1 and kl-lambda >= 0")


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


def as_tensors(batch, device):
    return {k: torch.as_tensor(v, dtype=torch.float32, device=device) for k, v in batch.items()}


def context_tensor(batch, device):
    """Stack (s, a, r, s') into the encoder's input [..., ctx_dim]."""
    parts = [batch["obs"], batch["action"], batch["reward"][..., None], batch["next_obs"]]
    return torch.as_tensor(np.concatenate(parts, axis=-1), dtype=torch.float32, device=device)


def stack_contexts(contexts, device):
    """Per-task context batches (dicts of [N, ...]) -> the encoder's input [tasks, N, ctx_dim]."""
    return context_tensor({k: np.stack([c[k] for c in contexts]) for k in contexts[0]}, device)


# ----------------------------------------------------------------------------- losses
def sac_update(agent, optimizers, buffer, args, rng, target_entropy):
    """One gradient step on a meta-batch of train tasks; returns the losses as floats."""
    tasks = rng.choice(len(buffer.tasks), size=args.meta_batch, replace=False)
    context = stack_contexts([buffer.sample_context(t, args.context_size, rng) for t in tasks], args.device)
    rl = [buffer.sample_transitions(t, args.batch_size, rng) for t in tasks]
    rl = as_tensors({k: np.concatenate([b[k] for b in rl]) for k in rl[0]}, args.device)
    reward = args.reward_scale * (rl["dense_reward"] if args.dense_critic else rl["reward"])

    # Posterior over z per task, one sample per task shared by all of that task's RL transitions.
    mu, var = agent.encoder(context)
    z = sample_z(mu, var).repeat_interleave(args.batch_size, dim=0)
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
    steps = {}
    for _ in range(envs[0].max_episode_steps):
        actor_in = torch.cat([torch.as_tensor(obs, device=device), z], -1)
        action = agent.actor(actor_in, deterministic)[0].cpu().numpy()
        results = [env.step(a) for env, a in zip(envs, action)]
        next_obs = np.stack([r[0] for r in results])
        infos = [r[4] for r in results]
        record = {"obs": obs, "action": action, "reward": [r[1] for r in results],
                  "dense_reward": [i.get("dense_reward", r[1]) for r, i in zip(results, infos)],
                  "next_obs": next_obs, "done": [r[2] for r in results],  # terminated: always False here
                  "position": [i["position"] for i in infos]}
        record.update({key: [i[key] for i in infos] for key in envs[0].step_metric_keys})
        for key, value in record.items():
            steps.setdefault(key, []).append(value)
        obs = next_obs
    return {key: np.asarray(value, np.float32).swapaxes(0, 1) for key, value in steps.items()}


def transitions(episode, i):
    """The buffer's trajectory dict for env i of an episode batch."""
    return {k: episode[k][i] for k in ("obs", "action", "reward", "dense_reward", "next_obs", "done")}


def sample_z(mu, var, generator=None):
    """z = mu + sigma * eps; evaluation passes its own generator so it never draws from the training RNG."""
    return mu + var.sqrt() * torch.randn(mu.shape, generator=generator, device=mu.device)


def prior(n, latent_dim, device):
    return torch.zeros(n, latent_dim, device=device), torch.ones(n, latent_dim, device=device)


def collect(agent, envs, tasks, buffer, phases, args, rng):
    """Data for `tasks` (one env each), one episode per phase: ("prior" | "posterior", for_inference)."""
    for env, task in zip(envs, tasks):
        env.set_task(env.train_tasks[task])
        buffer.start_collection(task)  # the memory acts here: short memory forgets the task's older context
    for source, for_inference in phases:
        mu, var = prior(len(tasks), args.latent_dim, args.device)
        # Posterior episodes infer z from the task's window. Where the window is still empty (short memory
        # right after start_collection, with no prior episodes) the episode uses z ~ prior instead; oyster
        # starts the first episode of every collection phase from the prior (README, "Where we differ").
        if source == "posterior":
            ready = [i for i, task in enumerate(tasks) if buffer.num_inference_transitions(task) > 0]
            if ready:
                contexts = [buffer.sample_context(tasks[i], args.context_size, rng) for i in ready]
                with torch.no_grad():
                    mu[ready], var[ready] = agent.encoder(stack_contexts(contexts, args.device))
        episode = run_episode(agent, envs[:len(tasks)], sample_z(mu, var), deterministic=False, device=args.device)
        for i, task in enumerate(tasks):
            buffer.add_trajectory(task, transitions(episode, i), for_inference=for_inference)
    return len(tasks) * len(phases) * envs[0].max_episode_steps


# ----------------------------------------------------------------------------- evaluation
@torch.no_grad()
def adaptation_test(agent, test_envs, runs, num_episodes, device, generator):
    """Meta-test (SPEC section 6): episode 1 with z ~ prior, then z ~ posterior of all transitions so far.

    `test_envs` holds tasks x runs envs (task-major, envs.make_test_envs); all runs are batched."""
    mu, var = prior(len(test_envs), agent.encoder.latent_dim, device)
    context, episodes = [], []
    for _ in range(num_episodes):
        episode = run_episode(agent, test_envs, sample_z(mu, var, generator), deterministic=True, device=device)
        context.append(context_tensor(episode, device))
        mu, var = agent.encoder(torch.cat(context, dim=1))
        episodes.append(dict(test_envs[0].episode_metrics(episode), returns=episode["reward"].sum(1),
                             positions=episode["position"]))
    shape = (len(test_envs) // runs, runs, num_episodes)  # [tasks, runs, episodes]
    result = {key: np.stack([e[key] for e in episodes], 1).reshape(shape + episodes[0][key].shape[1:])
              for key in episodes[0]}
    result["latents"] = mu.cpu().numpy().reshape(shape[0], runs, -1)
    return result


def evaluate(agent, args, purpose, runs):
    """The adaptation test on fresh test envs with its own seeds and z-noise (never the training RNG)."""
    test_envs = make_test_envs(args.env, args.seed, purpose, runs)
    generator = torch.Generator(args.device).manual_seed(derive_seed(args.seed, purpose, stream="agent"))
    result = adaptation_test(agent, test_envs, runs, args.eval_episodes, args.device, generator)
    result["tasks"] = test_envs[0].test_tasks
    return result


def final_test(agent, args, path):
    """The final adaptation test (SPEC section 6), saved compressed to `path`."""
    result = evaluate(agent, args, "test", args.final_runs)
    np.savez_compressed(path, **result)
    for key in ("returns", "success", "speed_error", "final_distance"):
        if key in result:
            print(f"final adaptation, {key} per episode:", " ".join(f"{x:.3f}" for x in result[key].mean((0, 1))))
    print(f"wrote {path}")
    return result


# ----------------------------------------------------------------------------- run folder
def make_run_dir(parser, args, algo):
    """A new folder <out>/<env>__<algo>__<memory>__s<seed>__<unix time>; never an existing one."""
    out = Path(args.out)
    if out.is_symlink() and not out.exists():
        parser.error(f"--out {out} is a dangling symlink")
    if out.exists() and not out.is_dir():
        parser.error(f"--out {out} exists and is not a directory")
    stamp = int(time.time())
    try:
        out.mkdir(parents=True, exist_ok=True)
        while True:
            run_dir = out / f"{args.env}__{algo}__{args.memory}__s{args.seed}__{stamp}"
            try:
                run_dir.mkdir()  # never reuse a folder: another run's results stay intact
                return run_dir
            except FileExistsError:
                stamp += 1
    except OSError as error:
        parser.error(f"--out {out} is not writable ({error.strerror or error})")


def library_versions():
    return {"torch": torch.__version__, "numpy": np.__version__, "gymnasium": gymnasium.__version__,
            "mujoco": importlib.metadata.version("mujoco"), "python": sys.version.split()[0]}


def eval_only(parser, args, algo):
    """--eval-only PATH: rebuild the agent from a checkpoint and re-run the final test next to it."""
    path = Path(args.eval_only)
    if not path.is_file():
        parser.error(f"--eval-only: checkpoint file {path} does not exist")
    try:  # weights_only: tensors and plain data only, so opening a file cannot run code
        checkpoint = torch.load(path, map_location=args.device, weights_only=True)
    except Exception as error:  # noqa: BLE001  (truncated, not a torch file, pickled objects, ...)
        parser.error(f"--eval-only: {path} is not a readable checkpoint (torch.load failed: {type(error).__name__})")
    if not (isinstance(checkpoint, dict) and checkpoint.get("algo") == algo
            and isinstance(checkpoint.get("config"), dict) and isinstance(checkpoint.get("model"), dict)):
        parser.error(f"--eval-only: {path} is not a {algo}.py checkpoint (a dict with algo, config and model)")
    missing = sorted(set(vars(args)) - set(checkpoint["config"]))
    if missing:
        parser.error(f"--eval-only: the config in {path} lacks {', '.join(missing)}")
    saved = argparse.Namespace(**checkpoint["config"])
    saved.device, saved.final_runs = args.device, args.final_runs or saved.final_runs
    if saved.env not in ENV_NAMES or not isinstance(saved.final_runs, int) or saved.final_runs < 1:
        parser.error(f"--eval-only: the config in {path} has env {saved.env!r} and final_runs {saved.final_runs!r}")
    try:
        env = make_env(saved.env)
        agent = Agent(env.observation_space.shape[0], env.action_space.shape[0], saved).to(args.device)
        agent.load_state_dict(checkpoint["model"])
    except (TypeError, ValueError, RuntimeError) as error:  # config values or weights that do not fit
        reason = str(error).strip().splitlines()[0][:120] if str(error).strip() else ""
        parser.error(f"--eval-only: {path} does not match the network built from its config "
                     f"({type(error).__name__}: {reason})")
    return final_test(agent, saved, path.parent / f"adaptation_eval_{time.time_ns()}.npz")


def mean_losses(losses):
    return {key: float(np.mean([loss[key] for loss in losses])) for key in losses[0]}


# ----------------------------------------------------------------------------- training loop
def main(argv=None):
    parser, args = parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.eval_only:
        return eval_only(parser, args, "pearl")
    run_dir = make_run_dir(parser, args, "pearl")
    command_line = sys.argv[1:] if argv is None else list(argv)  # analyze.py plan matches runs by their flags
    config = dict(vars(args), algo="pearl", versions=library_versions(), command_line=command_line)
    (run_dir / "config.json").write_text(json.dumps(config, indent=2))
    print("config:", " ".join(f"{key}={value}" for key, value in vars(args).items()), flush=True)
    torch.manual_seed(args.seed)  # the training RNGs; evaluation has its own (see evaluate)
    rng = np.random.default_rng(args.seed)

    # One training env per task collected in parallel; env slot i gets the "train" seed of run i.
    envs = [make_env(args.env, seed=derive_seed(args.seed, "train", run=i)) for i in range(args.tasks_per_iter)]
    train_tasks = envs[0].train_tasks
    obs_dim, act_dim = envs[0].observation_space.shape[0], envs[0].action_space.shape[0]
    agent = Agent(obs_dim, act_dim, args).to(args.device)
    optimizers = {
        "critic": torch.optim.Adam(list(agent.critic.parameters()) + list(agent.encoder.parameters()), lr=args.lr),
        "actor": torch.optim.Adam(agent.actor.parameters(), lr=args.lr),
        "alpha": torch.optim.Adam([agent.log_alpha], lr=args.lr),
    }
    buffer = MultiTaskBuffer(len(train_tasks), memory=args.memory, capacity=args.buffer_capacity)
    target_entropy = -float(act_dim)
    initial_phases = [("prior", True)] * args.initial_episodes
    phases = [("prior", True)] * args.prior_episodes + [("posterior", True)] * args.posterior_episodes
    phases += [("posterior", False)] * args.rl_episodes  # RL-only: kept out of the context (oyster)
    eval_metrics = {"return": "returns", **{key: key for key in envs[0].episode_metric_keys}}  # column: result key
    eval_columns = [f"eval_{name}_ep{e + 1}" for name in eval_metrics for e in range(args.eval_episodes)]

    progress_file, progress = open(run_dir / "progress.csv", "w", newline=""), None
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

        losses = mean_losses([sac_update(agent, optimizers, buffer, args, rng, target_entropy)
                              for _ in range(args.rl_updates_per_iter)])
        updates += args.rl_updates_per_iter
        row = dict(iteration=iteration, env_steps=env_steps, updates=updates, wall_time_s=round(time.time() - start, 2),
                   **losses, inference_window_max=max(map(buffer.num_inference_transitions, range(len(train_tasks)))))
        if (iteration + 1) % args.eval_every == 0 or iteration == args.iterations - 1:
            result = evaluate(agent, args, "eval", args.eval_runs)
            row.update({f"eval_{name}_ep{e + 1}": float(result[key][..., e].mean())
                        for name, key in eval_metrics.items() for e in range(args.eval_episodes)})
            last_eval = " ".join(f"{r:.1f}" for r in result["returns"].mean((0, 1)))
        if progress is None:  # the columns are the first row's keys, so a new loss is one line in sac_update
            progress = csv.DictWriter(progress_file, fieldnames=list(row) + [c for c in eval_columns if c not in row])
            progress.writeheader()
        progress.writerow(row)
        progress_file.flush()
        bad = [key for key, value in losses.items() if not math.isfinite(value)]
        if bad:
            progress_file.close()
            sys.exit(f"error: non-finite {bad[0]} at iteration {iteration}; stopping (run folder {run_dir} kept)")
        elapsed = time.time() - start
        eta = elapsed / (iteration + 1) * (args.iterations - iteration - 1)
        print(f"iter {iteration + 1}/{args.iterations} | env steps {env_steps} | {env_steps / elapsed:.0f} steps/s | "
              f"eval return/ep {last_eval} | ETA {eta / 60:.1f} min", flush=True)
    progress_file.close()

    torch.save({"algo": "pearl", "config": vars(args), "model": agent.state_dict()}, run_dir / "model.pt")
    final_test(agent, args, run_dir / "adaptation.npz")
    print(f"run folder: {run_dir}")
    return run_dir


if __name__ == "__main__":
    main()
