"""PEARL (Rakelly et al., 2019): Thompson sampling with a context encoder q(z|c) and SAC on (s, z).

    python pearl.py --memory long --env cheetah

The memory strategy acts only inside `MultiTaskBuffer` (buffers.py): with `--memory short` the encoder's
context comes from a task's latest collection round, with `--memory long` from its whole history; the
RL batch holds all of a task's data in both, and only its latest round in `short-all`.
Read top to bottom: settings, networks, losses, collection, evaluation, `main`; the plumbing below is varibad.py's.
"""

import argparse
import collections
import math
import contextlib, errno, fcntl, importlib.metadata, io, json, os, shlex, signal, sys, textwrap, time  # noqa: E401
from pathlib import Path  # (these two lines: the plumbing's)
if __name__ == "__main__" and signal.getsignal(signal.SIGINT) is signal.default_int_handler:  # not if ignored
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # a Ctrl-C while torch loads ends quietly, not in a traceback

import gymnasium
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from buffers import MEMORY_MODES, MultiTaskBuffer, check_memory
from envs import ENV_NAMES, SHIFT_TASKS, derive_seed, make_env, make_shift_envs, make_test_envs

ALGO = "pearl"
# Per-env defaults, a CPU-sized budget (RESULTS.md: how each was chosen). reward_scale multiplies rewards in
# the Bellman target (oyster): it sets the entropy weight (alpha / reward_scale) and the critic loss against KL.
ENV_DEFAULTS = {  # over the flags' own defaults
    "point": dict(iterations=150, gamma=0.9, reward_scale=100.0, kl_lambda=1.0, rl_updates_per_iter=300,
                  checkpoint_every=100),
    "point-dense": dict(iterations=300, reward_scale=10.0, rl_updates_per_iter=300, checkpoint_every=100),
    "cheetah": dict(iterations=200),
    "ant": dict(iterations=1300, eval_every=25, sample_test_actions=True),  # the mean action stands still
}
# --budget course: a point-robot run of 4-7 CPU-minutes, at which the study's two largest effects still
# show (RESULTS.md, "The course budget"). The same in both files.
COURSE_BUDGET = dict(iterations=100, rl_updates_per_iter=100)


def parse_args(argv=None):
    """The parser and the run's settings (--env X --help shows X's); for --resume and --eval-only, the checkpoint."""
    p = argparse.ArgumentParser(prog=f"{ALGO}.py", description=__doc__, formatter_class=HelpFormatter,
                                allow_abbrev=False)  # flags spelled out, so that analyze.py plan can match them
    p.add_argument("--env", choices=ENV_NAMES, default="point", help="task family")
    p.add_argument("--memory", type=memory_mode, default="short", help=f"memory of the inference data: "
                   f"{', '.join(MEMORY_MODES)} or last-K, the latest K collection rounds of a task (short = last-1); "
                   "or a mode of your own (buffers.py)")
    p.add_argument("--seed", type=int_in(0, 2**32 - 1), default=0, help="run seed (tune on >= 100; study seeds 0-9)")
    p.add_argument("--iterations", type=int_in(1, 10**7), help="training iterations")
    p.add_argument("--budget", choices=("study", "course"), default="study",
                   help="study: the defaults below; course: a point run of 4-7 CPU-minutes (COURSE_BUDGET)")
    p.add_argument("--out", default="runs", help="parent folder of the run folder")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue a stopped run from its checkpoint.pt")
    p.add_argument("--eval-only", metavar="PATH", help="the final test of a model.pt or checkpoint.pt, as a new run")
    p.add_argument("--eval-every", type=int_in(1, 10**7), default=10, help="iterations between periodic evaluations")
    p.add_argument("--eval-runs", type=int_in(1, 200), default=1, help="runs per test task in a periodic evaluation")
    p.add_argument("--eval-episodes", type=int_in(1, 100), default=5, help="episodes per test run")
    p.add_argument("--final-runs", type=int_in(1, 200), default=10, help="runs per test task, final test (paper: 40)")
    p.add_argument("--sample-test-actions", action=argparse.BooleanOptionalAction, default=False,
                   help="the tests act on actions sampled from the policy, not on its mean (oyster's test)")
    # Model
    p.add_argument("--encoder", choices=("mlp", "gru"), default="mlp",
                   help="mlp: product of per-transition Gaussians; gru: a GRU over the context in order")
    p.add_argument("--latent-dim", type=int_in(1, 256), default=5, help="size of z")
    p.add_argument("--hidden", type=int_in(1, 4096), default=128, help="width of the SAC networks")
    p.add_argument("--hidden-layers", type=int_in(1, 16), default=2, help="hidden layers of the SAC networks")
    p.add_argument("--encoder-hidden", type=int_in(1, 4096), default=128, help="width of the context encoder")
    # SAC and the KL term
    p.add_argument("--lr", type=positive_float, default=3e-4, help="Adam learning rate of actor and alpha")
    p.add_argument("--critic-lr", type=positive_float, help="Adam rate of the critics and encoder (default: --lr)")
    p.add_argument("--gamma", type=positive_float, default=0.99, help="discount")
    p.add_argument("--tau", type=positive_float, default=0.005, help="target network smoothing")
    p.add_argument("--reward-scale", type=positive_float, default=5.0, help="reward multiplier in the critic")
    p.add_argument("--alpha", type=positive_float, default=1.0, help="entropy temperature")
    p.add_argument("--autotune", action=argparse.BooleanOptionalAction, default=False,
                   help="learn alpha towards entropy -act_dim")
    p.add_argument("--kl-lambda", type=float, default=0.1, help="weight of KL(q(z|c) || N(0, I)) in the loss")
    p.add_argument("--dense-critic", action=argparse.BooleanOptionalAction, default=False,
                   help="critic learns from the dense reward (oyster)")
    p.add_argument("--oracle", action=argparse.BooleanOptionalAction, default=False, help="the ceiling: policy and "
                   "critics see the task's true parameters (goal xy, target velocity) in place of z; no encoder")
    # Data collection and updates, per iteration
    p.add_argument("--initial-episodes", type=int_in(1, 1000), default=2, help="prior episodes per train task, iter 0")
    p.add_argument("--tasks-per-iter", type=int_in(1, 1000), default=5, help="train tasks given new data per iteration")
    # oyster's split (400 prior / 600 RL-only steps): the context holds the kind of data meta-test starts from
    p.add_argument("--prior-episodes", type=int_in(0, 1000), default=2, help="episodes with z ~ prior per task")
    p.add_argument("--posterior-episodes", type=int_in(0, 1000), default=0, help="episodes with z ~ posterior per task")
    p.add_argument("--rl-episodes", type=int_in(0, 1000), default=2, help="posterior episodes kept out of the context")
    p.add_argument("--rl-updates-per-iter", type=int_in(1, 10**6), default=500, help="gradient steps per iteration")
    p.add_argument("--meta-batch", type=int_in(1, 1000), default=8, help="tasks per gradient step")
    p.add_argument("--batch-size", type=int_in(1, 8192), default=128, help="RL transitions per task")
    p.add_argument("--context-size", type=int_in(1, 8192), default=64, help="context transitions per task")
    p.add_argument("--buffer-capacity", type=int_in(1, 10**7), default=100_000, help="transitions per task (FIFO)")
    # The machine
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="torch device")
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32",
                   help="bf16: SAC's hidden layers multiply in bfloat16 (autocast; tests/benchmark.py precision)")
    p.add_argument("--threads", type=int_in(1, 256), default=1, help="torch CPU threads (tests/benchmark.py busy)")
    p.add_argument("--checkpoint-every", type=int_in(1, 10**7), default=60, help="iterations between checkpoints")
    return resolve(p, argv)


# ----------------------------------------------------------------------------- networks
class FullPrecisionLinear(nn.Linear):
    """A network's output layer, fp32 under --precision bf16 too: what leaves a network (Q values, means, log stds,
    variances) keeps fp32's 24-bit mantissa (bf16's 8 bits round a Q value of 500 to a multiple of 2), and every
    loss, target and KL computed from it is fp32. A bf16 one moved the critic's gradient further from fp32's on all
    four trained runs measured (tests/benchmark.py precision)."""

    def forward(self, x):
        with torch.autocast(x.device.type, enabled=False):
            return super().forward(x.float())


def mlp(in_dim, widths, out_dim):
    """Linear-ReLU layers of the given widths, then a linear output layer."""
    dims = [in_dim, *widths]
    modules = []
    for a, b in zip(dims[:-1], dims[1:]):
        modules += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*modules, FullPrecisionLinear(dims[-1], out_dim))


def product_of_gaussians(mus, variances):
    """PEARL's posterior (its "Probabilistic Latent Context"): the product of the factors N(mu_i, var_i), dim -2."""
    variances = variances.clamp(min=1e-7)
    var = 1.0 / torch.sum(1.0 / variances, dim=-2)
    return var * torch.sum(mus / variances, dim=-2), var


class ContextEncoder(nn.Module):
    """q(z|c) from context transitions (s, a, r, s') of shape [tasks, N, ctx_dim] -> (mu, var) [tasks, latent]."""

    def __init__(self, ctx_dim, width, latent_dim, kind):
        super().__init__()
        self.kind, self.latent_dim = kind, latent_dim
        if kind == "mlp":  # permutation-invariant: one Gaussian factor per transition
            self.net = mlp(ctx_dim, (width,) * 3, 2 * latent_dim)
        else:  # the paper's "RNN encoder": a GRU over the context in collection order
            self.gru, self.head = nn.GRU(ctx_dim, width, batch_first=True), FullPrecisionLinear(width, 2 * latent_dim)

    def forward(self, context):
        if self.kind == "mlp":
            mu, pre_var = self.net(context).chunk(2, dim=-1)
            return product_of_gaussians(mu, F.softplus(pre_var))
        with torch.autocast(context.device.type, enabled=False):  # the recurrence in fp32, as VariBAD's encoder
            _, last_hidden = self.gru(context)
        mu, pre_var = self.head(last_hidden[0]).chunk(2, dim=-1)
        return mu, F.softplus(pre_var) + 1e-7


def kl_to_standard_normal(mu, var):
    """KL(N(mu, diag var) || N(0, I)), summed over latent dims (PEARL's information bottleneck, same section)."""
    return 0.5 * torch.sum(var + mu**2 - 1.0 - torch.log(var), dim=-1)


class Actor(nn.Module):
    """Tanh-Gaussian policy pi(a | s, z)."""

    def __init__(self, in_dim, widths, act_dim):
        super().__init__()
        self.net = mlp(in_dim, widths, 2 * act_dim)

    def forward(self, x, deterministic=False, generator=None):
        mean, log_std = self.net(x).chunk(2, dim=-1)
        if deterministic:
            return torch.tanh(mean), None
        std = log_std.clamp(-20, 2).exp()
        u = mean + std * torch.randn(mean.shape, generator=generator, device=mean.device)  # tests: their own generator
        action = torch.tanh(u)
        # log N(u; mean, std) minus the tanh change of variables (SAC appendix C)
        log_prob = (-0.5 * ((u - mean) / std) ** 2 - torch.log(std) - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_prob = log_prob - torch.log(1 - action.pow(2) + 1e-6).sum(-1)
        return action, log_prob


class Critic(nn.Module):
    """Twin Q(s, a, z)."""

    def __init__(self, in_dim, widths):
        super().__init__()
        self.q1, self.q2 = mlp(in_dim, widths, 1), mlp(in_dim, widths, 1)

    def forward(self, x):
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


class Agent(nn.Module):
    def __init__(self, obs_dim, act_dim, args):
        super().__init__()
        ctx_dim = 2 * obs_dim + act_dim + 1
        self.encoder = ContextEncoder(ctx_dim, args.encoder_hidden, args.latent_dim, args.encoder)
        widths = (args.hidden,) * args.hidden_layers
        self.actor = Actor(obs_dim + args.latent_dim, widths, act_dim)
        self.critic = Critic(obs_dim + args.latent_dim + act_dim, widths)
        self.critic_target = Critic(obs_dim + args.latent_dim + act_dim, widths)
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
def make_optimizers(agent, args):
    """Adam for each loss; the encoder learns through the critic's loss (as in PEARL), so one optimizer trains both."""
    critic_and_encoder = list(agent.critic.parameters()) + list(agent.encoder.parameters())
    return {"critic_and_encoder": torch.optim.Adam(critic_and_encoder, lr=args.critic_lr),
            "actor": torch.optim.Adam(agent.actor.parameters(), lr=args.lr),
            "alpha": torch.optim.Adam([agent.log_alpha], lr=args.lr)}


def sac_update(agent, optimizers, buffer, args, rng, target_entropy, train_tasks=None):
    """One gradient step on a meta-batch of train tasks (`train_tasks`: read only by --oracle); the losses."""
    tasks = rng.choice(len(buffer.tasks), size=args.meta_batch, replace=False)
    if not args.oracle:
        context = stack_contexts([buffer.sample_context(t, args.context_size, rng) for t in tasks], args.device)
    batch = [buffer.sample_transitions(t, args.batch_size, rng) for t in tasks]
    batch = as_tensors({k: np.concatenate([b[k] for b in batch]) for k in batch[0]}, args.device)
    reward = args.reward_scale * (batch["dense_reward"] if args.dense_critic else batch["reward"])

    if args.oracle:  # the ceiling: the true task parameters stand in for z, and nothing trains the encoder
        z, kl = oracle_z(train_tasks[tasks], args).repeat_interleave(args.batch_size, dim=0), torch.zeros(())
    else:  # posterior over z per task, one sample per task shared by all of that task's RL transitions
        mu, var = agent.encoder(context)
        z = sample_z(mu, var).repeat_interleave(args.batch_size, dim=0)
        kl = kl_to_standard_normal(mu, var).sum()  # summed over the meta-batch's tasks, as in oyster
    alpha = agent.log_alpha.exp().detach()

    # Critic + encoder: soft Bellman error (the encoder learns through Q, as in PEARL) plus the KL.
    # The time limit is not terminal: `done` (= terminated) is always 0, so we bootstrap at H.
    with torch.no_grad():
        next_in = torch.cat([batch["next_obs"], z.detach()], -1)
        next_action, next_log_prob = agent.actor(next_in)
        q1_next, q2_next = agent.critic_target(torch.cat([next_in, next_action], -1))
        target = reward + args.gamma * (1 - batch["done"]) * (torch.min(q1_next, q2_next) - alpha * next_log_prob)
    q1, q2 = agent.critic(torch.cat([batch["obs"], z, batch["action"]], -1))
    q_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
    optimizers["critic_and_encoder"].zero_grad()
    (q_loss + args.kl_lambda * kl).backward()
    optimizers["critic_and_encoder"].step()

    # Actor: maximise min Q - alpha log pi with z detached (the actor does not train the encoder).
    obs_z = torch.cat([batch["obs"], z.detach()], -1)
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
def rollout(agent, envs, z, deterministic, device, generator=None):
    """One episode in every env in lockstep, z fixed per env; arrays [n_envs, H, ...]. generator None: training's."""
    obs = np.stack([env.reset()[0] for env in envs])
    steps = {}
    for _ in range(envs[0].max_episode_steps):
        actor_in = torch.cat([torch.as_tensor(obs, device=device), z], -1)
        action = agent.actor(actor_in, deterministic, generator)[0].cpu().numpy()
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


def sample_z(mu, var, generator=None):
    """z = mu + sigma * eps; evaluation passes its own generator so it never draws from the training RNG."""
    return mu + var.sqrt() * torch.randn(mu.shape, generator=generator, device=mu.device)


def oracle_z(task_parameters, args):
    """--oracle: the tasks' true parameters (goal xy, target velocity) in z's place, zero-padded to its size."""
    task_parameters = torch.as_tensor(np.asarray(task_parameters), dtype=torch.float32, device=args.device)
    return F.pad(task_parameters, (0, args.latent_dim - task_parameters.shape[1]))


# A collection episode: where its z comes from, and whether its data joins the context (inference data).
Phase = collections.namedtuple("Phase", "z_from for_inference")
PRIOR_CONTEXT, POSTERIOR_CONTEXT = Phase("prior", True), Phase("posterior", True)
RL_ONLY = Phase("posterior", False)  # oyster's RL-only episodes: the encoder never sees them


def collection_z(agent, envs, tasks, buffer, z_from, args, rng):
    """z for one collection episode per task: prior, posterior of the task's window, or (--oracle) the task."""
    if args.oracle:
        return oracle_z([env.task for env in envs], args)
    mu = torch.zeros(len(tasks), args.latent_dim, device=args.device)  # the prior N(0, I)
    var = torch.ones_like(mu)
    # Where the window is still empty (short memory, no prior episodes) the episode uses z ~ prior, as
    # oyster's first episode of every collection phase does (RESULTS.md, "Where we differ").
    if z_from == "posterior":
        ready = [i for i, task in enumerate(tasks) if buffer.num_inference_transitions(task) > 0]
        if ready:
            contexts = [buffer.sample_context(tasks[i], args.context_size, rng) for i in ready]
            with torch.no_grad():
                mu[ready], var[ready] = agent.encoder(stack_contexts(contexts, args.device))
    return sample_z(mu, var)


def collect(agent, envs, tasks, buffer, phases, args, rng):
    """Data for `tasks` (one env each), one episode per Phase in `phases`."""
    envs = envs[:len(tasks)]
    for env, task in zip(envs, tasks):
        env.set_task(env.train_tasks[task])
        buffer.start_collection(task)  # the memory acts here: short memory forgets the task's older context
    for phase in phases:
        z = collection_z(agent, envs, tasks, buffer, phase.z_from, args, rng)
        episode = rollout(agent, envs, z, deterministic=False, device=args.device)
        for i, task in enumerate(tasks):
            trajectory = {k: episode[k][i] for k in ("obs", "action", "reward", "dense_reward", "next_obs", "done")}
            buffer.add_trajectory(task, trajectory, for_inference=phase.for_inference)
    return len(tasks) * len(phases) * envs[0].max_episode_steps


# ----------------------------------------------------------------------------- evaluation
@torch.no_grad()
def adaptation_test(agent, test_envs, runs, num_episodes, device, generator, oracle_latents=None,
                    sample_actions=False):
    """Meta-test on tasks x runs envs (task-major, envs.make_test_envs): episode 1 with z ~ prior, then z ~ the
    posterior of all transitions so far (--oracle: the true task parameters). Actions: the policy's mean
    (oyster's test) or, with `sample_actions`, drawn from it."""
    mu = torch.zeros(len(test_envs), agent.encoder.latent_dim, device=device)  # the prior N(0, I)
    var = torch.ones_like(mu)
    context, episodes = [], []
    for _ in range(num_episodes):
        z = sample_z(mu, var, generator) if oracle_latents is None else oracle_latents
        episode = rollout(agent, test_envs, z, not sample_actions, device, generator)
        if oracle_latents is None:  # the oracle is told the task: nothing to infer
            context.append(context_tensor(episode, device))
            mu, var = agent.encoder(torch.cat(context, dim=1))
        episodes.append(dict(test_envs[0].episode_metrics(episode), returns=episode["reward"].sum(1),
                             positions=episode["position"]))
    shape = (len(test_envs) // runs, runs, num_episodes)  # [tasks, runs, episodes]
    result = {key: np.stack([e[key] for e in episodes], 1).reshape(shape + episodes[0][key].shape[1:])
              for key in episodes[0]}
    if oracle_latents is not None:
        mu, var = oracle_latents, torch.zeros_like(oracle_latents)
    else:
        result["context"] = torch.cat(context, dim=1)  # [envs, transitions, ctx_dim], for the shift
    result["latents"] = mu.cpu().numpy().reshape(shape[0], runs, -1)  # the final posterior's mean and variance
    result["latent_variances"] = var.cpu().numpy().reshape(shape[0], runs, -1)
    return result


@torch.no_grad()
def representation_shift(agent, buffer, args, purpose):
    """The paper's proposed mechanism: for each train task in SHIFT_TASKS, q(z | c) from training-style context
    (drawn from the memory window, as the losses draw it; a second draw is the noise floor) against q(z | c)
    from as many transitions of the task's first adaptation episodes. Own seeds, never the training RNG."""
    shift_envs = make_shift_envs(args.env, args.seed, purpose)
    rng = np.random.default_rng(derive_seed(args.seed, purpose, stream="shift-agent"))
    floor_rng = np.random.default_rng(derive_seed(args.seed, purpose, stream="shift-floor"))
    generator = test_generator(args, purpose, "shift-agent")
    train_mu, train_var = agent.encoder(stack_contexts(
        [buffer.sample_context(task, args.context_size, rng) for task in SHIFT_TASKS], args.device))
    floor_mu, floor_var = agent.encoder(stack_contexts(
        [buffer.sample_context(task, args.context_size, floor_rng) for task in SHIFT_TASKS], args.device))
    episodes = min(args.prior_episodes + args.posterior_episodes, args.eval_episodes)  # no more than a test has
    context = adaptation_test(agent, shift_envs, 1, episodes, args.device, generator,
                              sample_actions=args.sample_test_actions)["context"]
    picks = np.sort(floor_rng.integers(0, context.shape[1], size=(len(SHIFT_TASKS), args.context_size)), axis=1)
    rows = torch.arange(len(SHIFT_TASKS), device=context.device)[:, None]
    test_mu, test_var = agent.encoder(context[rows, torch.as_tensor(picks, device=context.device)])
    return {"shift_tasks": np.array(SHIFT_TASKS), "shift_train_latents": train_mu.cpu().numpy(),
            "shift_train_variances": train_var.cpu().numpy(), "shift_test_latents": test_mu.cpu().numpy(),
            "shift_test_variances": test_var.cpu().numpy(), "shift_floor_latents": floor_mu.cpu().numpy(),
            "shift_floor_variances": floor_var.cpu().numpy()}  # analyze.py measures the shift from them


def evaluate(agent, args, purpose, runs, buffer=None):
    """The adaptation test on fresh test envs, own seeds (never the training RNG); with the buffer, the shift."""
    test_envs = make_test_envs(args.env, args.seed, purpose, runs)
    generator = test_generator(args, purpose, "agent")
    oracle_latents = oracle_z([env.task for env in test_envs], args) if args.oracle else None
    result = adaptation_test(agent, test_envs, runs, args.eval_episodes, args.device, generator, oracle_latents,
                             args.sample_test_actions)
    result.pop("context", None)
    result["tasks"] = test_envs[0].test_tasks
    if buffer is not None and not args.oracle:
        result.update(representation_shift(agent, buffer, args, purpose))
    return result


# ----------------------------------------------------------------------------- training loop
def main(argv=None):
    parser, args, checkpoint = parse_args(argv)  # --resume and --eval-only: the recorded settings
    torch.set_num_threads(args.threads)
    if args.eval_only:
        return eval_only(parser, args, checkpoint)
    torch.manual_seed(args.seed)  # the training RNGs; evaluation draws none (see adaptation_test)
    rng = np.random.default_rng(args.seed)

    # One training env per task collected in parallel; env slot i gets the "train" seed of run i.
    envs = [make_env(args.env, seed=derive_seed(args.seed, "train", run=i)) for i in range(args.tasks_per_iter)]
    train_tasks = envs[0].train_tasks
    obs_dim, act_dim = envs[0].observation_space.shape[0], envs[0].action_space.shape[0]
    agent = Agent(obs_dim, act_dim, args).to(args.device)
    optimizers = make_optimizers(agent, args)
    buffer = MultiTaskBuffer(len(train_tasks), memory=args.memory, capacity=args.buffer_capacity)
    target_entropy = -float(act_dim)
    # --precision bf16: the updates' hidden layers multiply in bfloat16 (FullPrecisionLinear keeps the rest fp32).
    # No weight cache: a cached bf16 copy would go stale at the first optimizer step, and training diverges.
    bf16_updates = torch.autocast(args.device, torch.bfloat16, enabled=args.precision == "bf16",
                                  cache_enabled=False)
    initial_phases = [PRIOR_CONTEXT] * args.initial_episodes
    phases = [PRIOR_CONTEXT] * args.prior_episodes + [POSTERIOR_CONTEXT] * args.posterior_episodes
    phases += [RL_ONLY] * args.rl_episodes

    state = dict(agent=agent, optimizers=optimizers, buffer=buffer, rng=rng, envs=envs)  # what a checkpoint holds
    with Run(parser, args, checkpoint, state, env_steps=0, updates=0) as run:
        for iteration in range(run.done, args.iterations):
            buffer.set_clock(iteration, args.iterations)  # the memory windows' clock (buffers.History)
            # 1. Collect (oyster): at first prior episodes of every train task, then new data for a few tasks
            if iteration == 0:
                for first in range(0, len(train_tasks), len(envs)):
                    tasks = list(range(first, min(first + len(envs), len(train_tasks))))
                    run.counts["env_steps"] += collect(agent, envs, tasks, buffer, initial_phases, args, rng)
            tasks = rng.choice(len(train_tasks), size=args.tasks_per_iter, replace=False).tolist()
            run.counts["env_steps"] += collect(agent, envs, tasks, buffer, phases, args, rng)

            # 2. Update: SAC and the encoder, on meta-batches of train tasks
            with bf16_updates:
                losses = [sac_update(agent, optimizers, buffer, args, rng, target_entropy, train_tasks)
                          for _ in range(args.rl_updates_per_iter)]
            run.counts["updates"] += args.rl_updates_per_iter
            row = run.new_row(iteration, losses)  # mean losses; stops the run on a non-finite one

            # 3. Evaluate on the test tasks every --eval-every iterations and after the last
            if (iteration + 1) % args.eval_every == 0 or iteration == args.iterations - 1:
                row.update(evaluation_columns(evaluate(agent, args, "eval", args.eval_runs, buffer), envs[0],
                                              args.eval_episodes))

            # 4. Log progress.csv and checkpoint when due
            run.log(row)
        return run.finish()


# ----------------------------------------------------------------------------- settings checks
def check_args(p, args):
    """Reject settings that would fail later, before any run folder exists."""
    args.critic_lr = args.critic_lr or args.lr  # recorded as the value used, so runs from before the flag match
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
    if args.oracle and args.latent_dim < env.train_tasks.shape[1]:
        p.error(f"--oracle puts the {env.train_tasks.shape[1]} task parameters of {args.env} in z: "
                f"--latent-dim must be >= {env.train_tasks.shape[1]}")


# ============================================================================= plumbing
# Everything below is the same in pearl.py and varibad.py (tests/test_checkpoints.py checks it) and is not
# part of the algorithm: argument types, the recorded command line, run folders, files written whole,
# checkpoints and resume, signals, the progress log, the final test and --eval-only.
EVAL_ONLY_FLAGS = ("--final-runs", "--threads", "--device", "--out", "--sample-test-actions",
                   "--no-sample-test-actions")  # --resume takes only --threads: the run goes on as recorded
SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)  # Ctrl-C; kill or a job's time limit; a closed terminal


def int_in(low, high):
    """An argparse type: an integer in [low, high]; the bounds stop a typo before it fails in an allocation."""
    def parse(text):
        if not text.lstrip("-").isdigit() or not low <= int(text) <= high:
            raise argparse.ArgumentTypeError(f"must be an integer in [{low}, {high}], got {text!r}")
        return int(text)
    return parse


def positive_float(text):
    """An argparse type: a number in (0, 1e6]; a larger one overflows float32 in Adam's first step."""
    if not 0 < float(text) <= 1e6:
        raise argparse.ArgumentTypeError(f"must be a number in (0, 1e6], got {text}")
    return float(text)


def memory_mode(text):
    try:
        return check_memory(text)  # a mode buffers.py's window functions answer for
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    def _get_help_string(self, action):  # every default, the chosen --env's included
        shown = action.default not in (None, argparse.SUPPRESS)
        return f"{action.help} (default: {action.default})" if shown else action.help


def resolve(p, argv):
    """argv over the --env's defaults; --resume re-parses the recorded command line, --eval-only that plus its own
    few flags (argparse keeps the last). The run's command line: every flag with its resolved value."""
    argv = sys.argv[1:] if argv is None else list(argv)
    early = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    for flag in ("--env", "--budget", "--resume", "--eval-only", "--out"):
        early.add_argument(flag)
    typed, checkpoint = early.parse_known_args(argv)[0], None
    if mode := "--resume" if typed.resume else "--eval-only" if typed.eval_only else None:
        own = (mode, *EVAL_ONLY_FLAGS) if typed.eval_only else (mode, "--threads")
        if refused := [arg.split("=")[0] for arg in argv if arg.startswith("--") and arg.split("=")[0] not in own]:
            p.error(f"{mode} uses the recorded settings; {', '.join(refused)} would be ignored (it takes "
                    f"{', '.join(own[1:])})")
        path = Path(typed.resume) / "checkpoint.pt" if typed.resume else Path(typed.eval_only)
        try:  # weights_only: tensors and plain data only, so opening a file cannot run code
            checkpoint = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as error:  # noqa: BLE001  (missing, a folder, truncated, not a torch file, ...)
            reason = error.strerror if isinstance(error, OSError) else \
                f"not a readable checkpoint (torch.load failed: {type(error).__name__})"
            p.error(f"{mode}: {path}: {reason}"
                    + (" (a run stopped before its first checkpoint starts again)" if typed.resume else ""))
        if not (isinstance(checkpoint, dict) and checkpoint.get("algo") == ALGO and "model" in checkpoint
                and isinstance(checkpoint.get("command_line"), list)):
            p.error(f"{mode}: {path} is not a {ALGO}.py checkpoint of this version (older ones: use their code)")
        if typed.resume and (path.parent / "model.pt").exists():
            p.error(f"--resume: {path.parent} is finished (its final test and model.pt are written)")
        argv = [str(arg) for arg in checkpoint["command_line"]] + argv
    recorded = early.parse_known_args(argv)[0]
    env = recorded.env or p.get_default("env")
    p.set_defaults(**ENV_DEFAULTS.get(env, {}))
    if recorded.budget == "course":
        if env != "point":
            p.error(f"--budget course is sized for the point robot, not --env {env}")
        p.set_defaults(**COURSE_BUDGET)
    args = p.parse_args(argv)
    check_args(p, args)
    if args.device == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda requested but CUDA is not available")
    env = make_env(args.env)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    with torch.device("meta"):  # the networks' size, allocating nothing
        agent = Agent(obs_dim, act_dim, args)
    # At an update's peak 6 float32 a parameter (weights, gradients, Adam's moments, temporaries); full replay
    # buffers: every train task's --buffer-capacity transitions of float32 s, a, s', done and PEARL's two rewards
    # or VariBAD's reward and two beliefs (mean and log variance each).
    networks = 24 * sum(weight.numel() for weight in agent.parameters())
    floats = 2 * obs_dim + act_dim + (2 + 4 * args.latent_dim if ALGO == "varibad" else 3)
    buffers = 0 if typed.eval_only else 4 * len(env.train_tasks) * args.buffer_capacity * floats
    have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if networks + buffers > have:
        p.error(f"the networks ({networks / 2**30:.1f} GiB) and full replay buffers ({buffers / 2**30:.1f} GiB, "
                f"--buffer-capacity) need more than this machine's {have / 2**30:.1f} GiB")
    if typed.eval_only and typed.out is None:
        args.out = str(path.resolve().parent.parent)  # beside the tested run's folder
    args.command_line = []  # a run is its command line
    for action in p._actions[1:]:  # after --help
        value = getattr(args, action.dest)
        if value is not None and action.dest not in ("resume", "eval_only"):
            on_off = isinstance(action, argparse.BooleanOptionalAction)
            args.command_line += [action.option_strings[0 if value else 1]] if on_off else \
                [action.option_strings[0], str(value)]
    return p, args, checkpoint


def make_run_dir(p, args):
    """<out>/<env>__<algo>__<memory>__s<seed>__<unix time>, new, with config.json: the settings and versions."""
    out, stamp = Path(args.out), int(time.time())
    try:
        out.mkdir(parents=True, exist_ok=True)
        while (run_dir := out / f"{args.env}__{ALGO}__{args.memory}__s{args.seed}__{stamp}").exists():
            stamp += 1
        run_dir.mkdir()
    except OSError as error:
        p.error(f"--out {out}: cannot make a run folder there ({error.strerror or error})")
    versions = {"torch": torch.__version__, "numpy": np.__version__, "gymnasium": gymnasium.__version__,
                "mujoco": importlib.metadata.version("mujoco"), "python": sys.version.split()[0]}
    write_atomically(run_dir / "config.json", json.dumps(dict(vars(args), algo=ALGO, versions=versions),
                                                         indent=2).encode())
    return run_dir


class Stop(Exception):
    """Stop(message, exit code): a signal (128 + its number) or a failed write (1) ends the run in one line."""


def say(text, stream=None):
    """print, flushed. A closed pipe (`| head`) or terminal must not stop a run: its lines go to /dev/null then."""
    stream = stream or sys.stdout
    try:
        print(text, file=stream, flush=True)
    except OSError:  # EPIPE, or EIO after a hang-up
        os.dup2(os.open(os.devnull, os.O_WRONLY), stream.fileno())


def write_atomically(path, data):
    """A temporary file beside `path`, renamed over it: a kill or a full disk leaves the old file or the new."""
    temp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(temp, "wb") as file:
            if isinstance(data, bytes):
                file.write(data)
            else:  # a torch object: a checkpoint or model.pt
                torch.save(data, file)
            file.flush()
            os.fsync(file.fileno())  # on disk before the rename, so a power loss leaves the old file or the new
        os.replace(temp, path)
    except OSError as error:
        reason = "no space left on the device" if error.errno in (errno.ENOSPC, errno.EDQUOT) else error.strerror
        raise Stop(f"error: {reason} writing {path}", 1) from None
    finally:  # after a signal or a failed write no half-written file stays
        with contextlib.suppress(OSError):
            temp.unlink()


class Run:
    """A run's folder, counters, rows, clocks and the stop a signal asks for; `state`: the rest a checkpoint holds."""

    def __init__(self, p, args, checkpoint, state, **counts):
        self.p, self.args, self.checkpoint, self.state, self.counts = p, args, checkpoint, state, counts
        self.rows, self.done, self.saved, self.signum, self.testing, self.lock = [], 0, 0, None, False, None
        self.loss_keys = []  # the progress line's, named by new_row

    def __enter__(self):
        config = " ".join(f"{key}={value}" for key, value in vars(self.args).items() if key != "command_line")
        say(textwrap.fill(config, 116, initial_indent="config: ", subsequent_indent="  ", break_long_words=False,
                          break_on_hyphens=False))
        kept = {signal.SIGHUP} if signal.getsignal(signal.SIGHUP) is signal.SIG_IGN else set()  # nohup's stays off
        self.handlers = {signum: signal.signal(signum, self.on_signal) for signum in set(SIGNALS) - kept}
        try:
            self.dir = make_run_dir(self.p, self.args) if self.checkpoint is None else Path(self.args.resume)
            try:  # held while this process trains the folder; the OS lets go when the process dies
                self.lock = open(self.dir / ".lock", "a+")
                fcntl.flock(self.lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                self.lock.truncate(0)
                print(os.getpid(), file=self.lock, end="", flush=True)
            except BlockingIOError:
                self.p.error(f"{self.dir} is being trained by process {(self.dir / '.lock').read_text()}")
            except OSError as error:  # a filesystem without locks (NFS nolock, Lustre without flock)
                say(f"warning: {self.dir} is not locked ({error.strerror})", sys.stderr)
            if self.checkpoint is not None:
                self.restore(self.checkpoint)
        except BaseException as error:  # __exit__ is not called for __enter__: its one line, its handlers
            self.__exit__(type(error), error, None)
            raise
        last = self.rows[-1] if self.rows else {}  # a resumed run's clocks go on from its last row
        self.clocks = time.time() - last.get("wall_time_s", 0.0), time.process_time() - last.get("cpu_time_s", 0.0)
        return self

    def __exit__(self, kind, error, traceback):
        for signum, handler in self.handlers.items():
            signal.signal(signum, handler)
        if self.lock:  # lets go of the folder
            self.lock.close()
        if isinstance(error, Stop):  # one line: the reason, how far the run got and how to go on
            where = f"stopped after {self.done} of {self.args.iterations} iterations"
            if self.saved and (self.dir / "checkpoint.pt").is_file():
                where += (f"; last checkpoint after {self.saved}; resume with: python "
                          f"{shlex.quote(os.path.relpath(__file__))} --resume {shlex.quote(str(self.dir))}")
            else:
                where += f"; no checkpoint (one every {self.args.checkpoint_every} iterations): start it again"
            say(f"{error.args[0]}; {where}", sys.stderr)
            raise SystemExit(error.args[1]) from None

    def on_signal(self, signum, frame):
        """While training, the first signal asks for a stop after the iteration, with a checkpoint of it."""
        if self.signum is not None or self.testing:
            raise Stop(f"interrupted by {signal.Signals(signum).name}", 128 + signum)
        self.signum = signum
        say(f"{signal.Signals(signum).name}: stopping after this iteration, with a checkpoint "
            "(a second signal stops at once)", sys.stderr)

    def new_row(self, iteration, *step_losses):
        """The iteration's progress row: each loss's mean over its steps. A non-finite loss or weight ends the run
        here, before it evaluates."""
        losses = {key: float(np.mean([step[key] for step in steps])) for steps in step_losses for key in steps[0]}
        self.loss_keys = list(losses)
        buffer = self.state["buffer"]
        row = dict(iteration=iteration, env_steps=self.counts["env_steps"], updates=self.counts["updates"],
                   wall_time_s=round(time.time() - self.clocks[0], 2),
                   cpu_time_s=round(time.process_time() - self.clocks[1], 2))
        row.update(self.counts, **losses)
        row["inference_window_max"] = max(map(buffer.num_inference_transitions, range(len(buffer.tasks))))
        row.update(buffer.mean_ages())  # iterations since collection of the data each window draws
        bad = [key for key, value in losses.items() if not math.isfinite(value)]
        if bad or not all(torch.isfinite(p).all() for p in self.state["agent"].parameters()):
            write_atomically(self.dir / "progress.csv", progress_bytes(self.rows + [row]))  # no checkpoint of it
            sys.exit(f"error: non-finite {(bad or ['network weight'])[0]} at iteration {iteration}; stopping "
                     f"(run folder {self.dir} kept)")
        return row

    def log(self, row):
        """progress.csv (rewritten whole), the progress line, a checkpoint when due, the stop a signal asked for."""
        self.rows.append(row)
        self.done = row["iteration"] + 1
        write_atomically(self.dir / "progress.csv", progress_bytes(self.rows))
        say(self.progress_line(row))
        if self.done % self.args.checkpoint_every == 0 or self.done == self.args.iterations or self.signum:
            self.save()
        if self.signum:  # also a signal that came while the checkpoint was written: the run stops with it
            if self.saved < self.done:
                self.save()
            raise Stop(f"interrupted by {signal.Signals(self.signum).name}", 128 + self.signum)

    def progress_line(self, row):
        """The iteration, its speed and losses, the data's age, the latest evaluation's success, the ETA; the rates
        over about the last 10 iterations, whole evaluation periods (a running average would drift)."""
        span = self.args.eval_every * -(-10 // self.args.eval_every)
        before = self.rows[-span - 1] if len(self.rows) > span else dict(iteration=-1, updates=0, wall_time_s=0.0)
        seconds = max(row["wall_time_s"] - before["wall_time_s"], 1e-9)
        eta = seconds / (row["iteration"] - before["iteration"]) * (self.args.iterations - self.done) / 60
        evals = [r for r in self.rows if "eval_success_ep1" in r]
        success = " ".join(f"{evals[-1][f'eval_success_ep{e + 1}']:.2f}" for e in range(self.args.eval_episodes)) \
            if evals else ""
        return (f"iter {self.done}/{self.args.iterations} | env steps {row['env_steps']} | "
                f"{(row['updates'] - before['updates']) / seconds:.0f} updates/s | "
                + " ".join(f"{key} {row[key]:.3g}" for key in self.loss_keys)
                + f" | data age {row['inference_age']:.1f} inference, {row['rl_age']:.1f} RL | "
                + (f"success/episode {success} (eval of iter {evals[-1]['iteration'] + 1})" if evals else "no eval yet")
                + f" | ETA {eta:.1f} min")

    def save(self):
        """checkpoint.pt: all the rest of the run depends on (evaluation keeps no state: each builds its own)."""
        agent, optimizers, buffer, rng, envs = map(self.state.get, ("agent", "optimizers", "buffer", "rng", "envs"))
        state = {"algo": ALGO, "command_line": self.args.command_line, "config": vars(self.args),
                 "model": agent.state_dict(), "loop": dict(self.counts, iteration=self.done, rows=self.rows),
                 "optimizers": {name: optimizer.state_dict() for name, optimizer in optimizers.items()},
                 "buffer": {key: torch.from_numpy(value) for key, value in buffer.state_dict().items()},
                 "rng": {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state(),
                         "cuda": torch.cuda.get_rng_state_all() if self.args.device == "cuda" else [],
                         "envs": [env.rng_state() for env in envs]}}
        try:
            write_atomically(self.dir / "checkpoint.pt", state)
        except Stop as error:  # the last checkpoint is only a safety net for the final test, which needs less room
            if self.done < self.args.iterations or self.signum:
                raise
            say(f"{error.args[0]}; going on to the final test without it", sys.stderr)
            return
        self.saved = self.done  # only once it is on disk: a signal while writing names the one before

    def restore(self, checkpoint):
        """--resume: the training state and counters of checkpoint.pt, progress.csv cut back to its rows."""
        agent, optimizers, buffer, rng, envs = map(self.state.get, ("agent", "optimizers", "buffer", "rng", "envs"))
        try:
            loop = checkpoint["loop"]
            iteration, line = loop["iteration"], checkpoint["command_line"]
            threads = int(line[line.index("--threads") + 1]) if "--threads" in line else self.p.get_default("threads")
            if not (isinstance(iteration, int) and len(loop["rows"]) == iteration <= self.args.iterations):
                raise ValueError(f"its loop counters do not fit {self.args.iterations} iterations")
            agent.load_state_dict(checkpoint["model"])
            for name, optimizer in optimizers.items():
                optimizer.load_state_dict(checkpoint["optimizers"][name])
            buffer.load_state_dict({key: value.numpy() for key, value in checkpoint["buffer"].items()})
            rng.bit_generator.state = checkpoint["rng"]["numpy"]
            torch.set_rng_state(checkpoint["rng"]["torch"])
            if self.args.device == "cuda":
                torch.cuda.set_rng_state_all(checkpoint["rng"]["cuda"])
            for env, env_state in zip(envs, checkpoint["rng"]["envs"], strict=True):
                env.set_rng_state(env_state)
            self.rows, self.done = loop["rows"], loop["iteration"]
            self.counts.update({key: loop[key] for key in self.counts})
        except (KeyError, TypeError, ValueError, RuntimeError) as error:  # hand-edited or from other code
            reason = str(error).partition("\n")[0]
            self.p.error(f"--resume: {self.dir / 'checkpoint.pt'} does not fit the run built from its config "
                         f"({type(error).__name__}: {reason})")
        self.saved = self.done
        self.record_threads(threads)
        (self.dir / "adaptation.npz").unlink(missing_ok=True)  # a final test without model.pt is redone
        write_atomically(self.dir / "progress.csv", progress_bytes(self.rows))
        say(f"resumed {self.dir} after iteration {self.done} of {self.args.iterations}")

    def record_threads(self, threads):
        """config.json's resumed_on_other_threads: each resume on other --threads (from there on the sums run in
        another order), after which iteration and on how many. A record past the checkpoint died in a crash. A
        config.json that cannot hold a record fails only the resume that needs one: the checkpoint holds the run."""
        new = [{"after": self.done, "threads": self.args.threads}] if self.args.threads != threads else []
        try:
            config = json.loads((self.dir / "config.json").read_text())
            recorded = config.get("resumed_on_other_threads", [])
            kept = [segment for segment in recorded if segment["after"] < self.done] + new
        except (OSError, ValueError, AttributeError, KeyError, TypeError) as error:
            if new:
                self.p.error(f"--resume: {self.dir / 'config.json'} cannot record --threads ({type(error).__name__})")
            return
        if new:
            say(f"--threads {self.args.threads}, the run so far {threads}: after iteration {self.done} it is not "
                "bit-identical to the run left alone (config.json records it)")
        if kept != recorded:
            config["resumed_on_other_threads"] = kept
            write_atomically(self.dir / "config.json", json.dumps(config, indent=2).encode())

    def finish(self):
        """The final test, then model.pt (after adaptation.npz: a model.pt means the run is complete)."""
        self.testing = True  # a signal now stops the run at once; the last checkpoint holds its trained agent
        if self.signum:
            raise Stop(f"interrupted by {signal.Signals(self.signum).name}", 128 + self.signum)
        final_test(self.state["agent"], self.args, self.dir / "adaptation.npz", self.state["buffer"])
        model = {"algo": ALGO, "command_line": self.args.command_line, "model": self.state["agent"].state_dict()}
        write_atomically(self.dir / "model.pt", model)  # what --eval-only reads
        say(f"run folder: {self.dir}")
        return self.dir


def progress_bytes(rows):
    """progress.csv: a row per iteration; its columns, the rows' keys in order (eval columns from the first)."""
    columns = list(dict.fromkeys(key for row in rows for key in row))
    lines = [columns] + [[str(row.get(column, "")) for column in columns] for row in rows]
    return "".join(",".join(line) + "\r\n" for line in lines).encode()


def test_generator(args, purpose, stream):
    """The tests' own torch generator (z noise, sampled test actions): they never draw from the training RNG."""
    return torch.Generator(args.device).manual_seed(derive_seed(args.seed, purpose, stream=stream))


def evaluation_columns(result, env, episodes):
    """A periodic evaluation's progress.csv columns: per test episode the mean return and episode metrics."""
    names = {"return": "returns", **{key: key for key in env.episode_metric_keys}}  # column: result key
    return {f"eval_{name}_ep{e + 1}": float(result[key][..., e].mean()) for name, key in names.items()
            for e in range(episodes)}


def final_test(agent, args, path, buffer=None):
    """The final adaptation test (20 test tasks x --final-runs x --eval-episodes; the shift's latents), compressed."""
    result = evaluate(agent, args, "test", args.final_runs, buffer)
    np.savez_compressed(npz := io.BytesIO(), **result)
    write_atomically(path, npz.getvalue())
    for key in [key for key in ("returns", "success", "speed_error", "final_distance") if key in result]:
        say(f"final adaptation, {key} per episode: " + " ".join(f"{x:.3f}" for x in result[key].mean((0, 1))))
    say(f"wrote {path}")
    return result


def eval_only(p, args, checkpoint):
    """--eval-only PATH: a saved agent's final test as a new run folder in --out (by default the run's)."""
    source, env = Path(args.eval_only), make_env(args.env)
    agent = Agent(env.observation_space.shape[0], env.action_space.shape[0], args).to(args.device)
    try:
        agent.load_state_dict(checkpoint["model"])
    except (TypeError, ValueError, RuntimeError) as error:  # weights that do not fit the recorded config
        p.error(f"--eval-only: {source} does not match the network built from its config ({type(error).__name__})")
    if not (source.parent / "progress.csv").is_file():
        p.error(f"--eval-only: no progress.csv beside {source} (a run folder for analyze.py needs it)")
    # A checkpoint of a stopped run trained fewer iterations than its config says (model.pt: all of them).
    args.trained_iterations = checkpoint["loop"]["iteration"] if "loop" in checkpoint else args.iterations
    run_dir = make_run_dir(p, args)
    signal.signal(signal.SIGINT, signal.default_int_handler)  # a Ctrl-C: the one line below
    try:
        write_atomically(run_dir / "progress.csv", (source.parent / "progress.csv").read_bytes())
        return final_test(agent, args, run_dir / "adaptation.npz")
    except (Stop, KeyboardInterrupt) as error:
        sys.exit(f"{error.args[0] if error.args else 'interrupted by SIGINT'}; no final test in {run_dir}")


if __name__ == "__main__":
    main()
