"""PEARL (Rakelly et al., 2019): Thompson sampling with a context encoder q(z|c) and SAC on (s, z).

    python pearl.py --memory long --env cheetah

The memory strategy acts only inside `MultiTaskBuffer` (buffers.py): with `--memory short` the encoder's
context comes from a task's latest collection round, with `--memory long` from its whole history; the
RL batch holds all of a task's data in both, and only its latest round in `short-all`.
Read top to bottom: hyperparameters, networks, losses, data collection, evaluation, the training loop
(`main`) and the checks of the settings; the plumbing below them is the same in varibad.py.
"""

import argparse
import collections
import contextlib
import csv
import errno
import importlib.metadata  # the MuJoCo version, without importing MuJoCo here
import io
import json
import math
import os
import shlex
import signal
import sys
import tempfile
import time
from pathlib import Path

import gymnasium
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from buffers import MEMORY_MODES, MultiTaskBuffer, memory_rounds
from envs import ENV_NAMES, SHIFT_TASKS, derive_seed, make_env, make_shift_envs, make_test_envs

ALGO = "pearl"
# Per-env defaults: a CPU-sized budget (see the README for the paper's budget).
# reward_scale multiplies rewards in the Bellman target (oyster): with alpha it sets the entropy weight
# (effective alpha = alpha / reward_scale), and it sets the critic loss against the KL term.
# checkpoint_every: 8-20 CPU-minutes of training between checkpoints.
ENV_DEFAULTS = {
    # point: oyster's sparse-point-robot.json SAC setting (discount 0.9, reward scale 100, kl_lambda 1);
    # RESULTS.md's "Tuning runs" has the runs that chose it.
    "point": dict(iterations=150, gamma=0.9, reward_scale=100.0, alpha=1.0, kl_lambda=1.0,
                  rl_updates_per_iter=300, tasks_per_iter=5,
                  eval_every=10, checkpoint_every=100, sample_test_actions=False),
    "point-dense": dict(iterations=300, gamma=0.99, reward_scale=10.0, alpha=1.0, kl_lambda=0.1,
                        rl_updates_per_iter=300, tasks_per_iter=5,
                        eval_every=10, checkpoint_every=100, sample_test_actions=False),
    "cheetah": dict(iterations=200, gamma=0.99, reward_scale=5.0, alpha=1.0, kl_lambda=0.1,
                    rl_updates_per_iter=500, tasks_per_iter=5,
                    eval_every=10, checkpoint_every=60, sample_test_actions=False),
    # ant: the cheetah's setting, for about 3.9 CPU-hours: twice the time after which a tuning run's episode 2
    # stayed within 0.5 of its goal; the tests sample the actions, as the policy's mean action stands still
    # after ~50 steps (RESULTS.md, "Ant-Semi-Circle")
    "ant": dict(iterations=1300, gamma=0.99, reward_scale=5.0, alpha=1.0, kl_lambda=0.1,
                rl_updates_per_iter=500, tasks_per_iter=5,
                eval_every=25, checkpoint_every=60, sample_test_actions=True),
}


def parse_args(argv=None):
    # allow_abbrev=False: a flag is spelled out, so analyze.py plan can tell which flags a command sets
    p = argparse.ArgumentParser(prog=f"{ALGO}.py", description=__doc__, formatter_class=HelpFormatter,
                                epilog=defaults_table(), allow_abbrev=False)
    add_run_flags(p, memory="short")
    # Model
    p.add_argument("--encoder", choices=("mlp", "gru"), default="mlp",
                   help="mlp: product of per-transition Gaussians; gru: a GRU over the context in order")
    p.add_argument("--latent-dim", type=int_in(1, 256), default=5, help="size of z")
    p.add_argument("--hidden", type=int_in(1, 4096), default=128, help="width of the SAC networks")
    p.add_argument("--hidden-layers", type=int_in(1, 16), default=2, help="hidden layers of the SAC networks")
    p.add_argument("--encoder-hidden", type=int_in(1, 4096), default=128, help="width of the context encoder")
    # SAC and the KL term
    p.add_argument("--lr", type=positive_float, default=3e-4, help="Adam learning rate of actor and alpha")
    p.add_argument("--critic-lr", type=positive_float,
                   help="Adam learning rate of the critics and the encoder they train (default: --lr)")
    p.add_argument("--gamma", type=positive_float, help="discount (per-env default)")
    p.add_argument("--tau", type=positive_float, default=0.005, help="target network smoothing")
    p.add_argument("--reward-scale", type=positive_float, help="reward multiplier in the critic (per-env default)")
    p.add_argument("--alpha", type=positive_float, help="entropy temperature (per-env default)")
    p.add_argument("--autotune", action=argparse.BooleanOptionalAction, default=False,
                   help="learn alpha towards entropy -act_dim")
    p.add_argument("--kl-lambda", type=float, help="weight of KL(q(z|c) || N(0, I)) in the loss (per-env default)")
    p.add_argument("--dense-critic", action="store_true", help="critic learns from the dense reward (oyster)")
    p.add_argument("--oracle", action="store_true", help="the ceiling: policy and critics see the task's true "
                   "parameters (goal xy, target velocity) in place of z; no encoder is trained")
    # Data collection and updates, per iteration
    p.add_argument("--initial-episodes", type=int_in(1, 1000), default=2, help="prior episodes per train task, iter 0")
    p.add_argument("--tasks-per-iter", type=int_in(1, 1000),
                   help="train tasks given new data per iteration (per-env default)")
    # Oyster's split (e.g. 400 prior / 0 posterior / 600 RL-only steps): the context holds z ~ prior
    # episodes, the same kind of data the first posterior at meta-test is inferred from.
    p.add_argument("--prior-episodes", type=int_in(0, 1000), default=2, help="episodes with z ~ prior per task")
    p.add_argument("--posterior-episodes", type=int_in(0, 1000), default=0, help="episodes with z ~ posterior per task")
    p.add_argument("--rl-episodes", type=int_in(0, 1000), default=2, help="posterior episodes kept out of the context")
    p.add_argument("--rl-updates-per-iter", "--updates-per-iter", type=int_in(1, 10**6),
                   help="gradient steps per iteration (per-env default)")
    p.add_argument("--meta-batch", type=int_in(1, 1000), default=8, help="tasks per gradient step")
    p.add_argument("--batch-size", type=int_in(1, 8192), default=128, help="RL transitions per task")
    p.add_argument("--context-size", type=int_in(1, 8192), default=64, help="context transitions per task")
    p.add_argument("--buffer-capacity", type=int_in(1, 10**7), default=100_000, help="transitions per task (FIFO)")
    add_evaluation_flags(p)
    return p, finish_parsing(p, argv)


# ----------------------------------------------------------------------------- networks
def mlp(in_dim, widths, out_dim):
    """Linear-ReLU layers of the given widths, then a linear output layer."""
    dims = [in_dim, *widths]
    modules = []
    for a, b in zip(dims[:-1], dims[1:]):
        modules += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*modules, nn.Linear(dims[-1], out_dim))


def product_of_gaussians(mus, variances):
    """Combine per-transition factors N(mu_i, var_i) over dim -2: PEARL's posterior (its "Probabilistic
    Latent Context" section)."""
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
            self.gru = nn.GRU(ctx_dim, width, batch_first=True)
            self.head = nn.Linear(width, 2 * latent_dim)

    def forward(self, context):
        if self.kind == "mlp":
            mu, pre_var = self.net(context).chunk(2, dim=-1)
            return product_of_gaussians(mu, F.softplus(pre_var))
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
    """Adam for each loss. The encoder learns through the critic's loss (as in PEARL), so one optimizer
    trains both."""
    return {
        "critic_and_encoder": torch.optim.Adam(list(agent.critic.parameters()) + list(agent.encoder.parameters()),
                                               lr=args.critic_lr),
        "actor": torch.optim.Adam(agent.actor.parameters(), lr=args.lr),
        "alpha": torch.optim.Adam([agent.log_alpha], lr=args.lr),
    }


def sac_update(agent, optimizers, buffer, args, rng, target_entropy, train_tasks=None):
    """One gradient step on a meta-batch of train tasks; returns the losses as floats. `train_tasks`, the
    task parameters, is only read with --oracle."""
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
def run_episode(agent, envs, z, deterministic, device, generator=None):
    """One episode in every env in lockstep, z fixed per env; arrays [n_envs, H, ...]. Sampled actions draw
    from `generator` (None: the training RNG)."""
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


def transitions(episode, i):
    """The buffer's trajectory dict for env i of an episode batch."""
    return {k: episode[k][i] for k in ("obs", "action", "reward", "dense_reward", "next_obs", "done")}


def sample_z(mu, var, generator=None):
    """z = mu + sigma * eps; evaluation passes its own generator so it never draws from the training RNG."""
    return mu + var.sqrt() * torch.randn(mu.shape, generator=generator, device=mu.device)


def prior(n, latent_dim, device):
    return torch.zeros(n, latent_dim, device=device), torch.ones(n, latent_dim, device=device)


def oracle_z(task_parameters, args):
    """--oracle: the tasks' true parameters (goal xy, target velocity) in z's place, zero-padded to its size."""
    task_parameters = torch.as_tensor(np.asarray(task_parameters), dtype=torch.float32, device=args.device)
    return F.pad(task_parameters, (0, args.latent_dim - task_parameters.shape[1]))


# A collection episode: where its z comes from, and whether its data joins the context (inference data).
Phase = collections.namedtuple("Phase", "z_from for_inference")
PRIOR_CONTEXT, POSTERIOR_CONTEXT = Phase("prior", True), Phase("posterior", True)
RL_ONLY = Phase("posterior", False)  # oyster's RL-only episodes: the encoder never sees them


def collection_z(agent, envs, tasks, buffer, z_from, args, rng):
    """z for one collection episode per task: from the prior, from the posterior of the task's inference
    window, or (--oracle) the task's true parameters."""
    if args.oracle:
        return oracle_z([env.task for env in envs], args)
    mu, var = prior(len(tasks), args.latent_dim, args.device)
    # Posterior episodes infer z from the task's window. Where the window is still empty (short memory
    # right after start_collection, with no prior episodes) the episode uses z ~ prior instead; oyster
    # starts the first episode of every collection phase from the prior (RESULTS.md, "Where we differ").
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
        episode = run_episode(agent, envs, z, deterministic=False, device=args.device)
        for i, task in enumerate(tasks):
            buffer.add_trajectory(task, transitions(episode, i), for_inference=phase.for_inference)
    return len(tasks) * len(phases) * envs[0].max_episode_steps


# ----------------------------------------------------------------------------- evaluation
@torch.no_grad()
def adaptation_test(agent, test_envs, runs, num_episodes, device, generator, oracle_latents=None,
                    sample_actions=False):
    """Meta-test: episode 1 with z ~ prior, then z ~ posterior of all transitions so far (with --oracle,
    `oracle_latents`: the true task parameters in every episode, stored as the latents). Actions are the
    policy's mean (oyster's test), or with `sample_actions` (--sample-test-actions) drawn from it.

    `test_envs` holds tasks x runs envs (task-major, envs.make_test_envs); all runs are batched."""
    mu, var = prior(len(test_envs), agent.encoder.latent_dim, device)
    context, episodes = [], []
    for _ in range(num_episodes):
        z = sample_z(mu, var, generator) if oracle_latents is None else oracle_latents
        episode = run_episode(agent, test_envs, z, not sample_actions, device, generator)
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
    """The paper's proposed mechanism, measured: do the task latents the encoder was trained on differ from
    those it infers at test time? For each train task in SHIFT_TASKS, q(z | c) from training-style context
    (--context-size transitions drawn from the task's memory window, as the losses draw them) against
    q(z | c) from test-time context: --context-size transitions drawn from the first adaptation episodes
    (as many as one collection round gives the context, at most --eval-episodes), so both posteriors rest
    on as many transitions. A second, independent training-style draw is the shift's noise floor. Own
    seeds: it never draws from the training RNG."""
    shift_envs = make_shift_envs(args.env, args.seed, purpose)
    rng = np.random.default_rng(derive_seed(args.seed, purpose, stream="shift-agent"))
    floor_rng = np.random.default_rng(derive_seed(args.seed, purpose, stream="shift-floor"))
    generator = torch.Generator(args.device).manual_seed(derive_seed(args.seed, purpose, stream="shift-agent"))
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
    return dict(shift_statistics(*(x.cpu().numpy() for x in (train_mu, train_var, test_mu, test_var))),
                shift_floor_latents=floor_mu.cpu().numpy(), shift_floor_variances=floor_var.cpu().numpy())


def evaluate(agent, args, purpose, runs, buffer=None):
    """The adaptation test on fresh test envs with its own seeds and z-noise (never the training RNG), and
    with the buffer (not --oracle, which has no encoder) the representation shift."""
    test_envs = make_test_envs(args.env, args.seed, purpose, runs)
    generator = torch.Generator(args.device).manual_seed(derive_seed(args.seed, purpose, stream="agent"))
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
    parser, args, checkpoint = read_arguments(argv)  # --resume and --eval-only: the recorded ones
    if args.eval_only:
        return eval_only(parser, args, checkpoint, argv)
    torch.manual_seed(args.seed)  # the training RNGs; evaluation has its own (see evaluate)
    rng = np.random.default_rng(args.seed)

    # One training env per task collected in parallel; env slot i gets the "train" seed of run i.
    envs = [make_env(args.env, seed=derive_seed(args.seed, "train", run=i)) for i in range(args.tasks_per_iter)]
    train_tasks = envs[0].train_tasks
    obs_dim, act_dim = envs[0].observation_space.shape[0], envs[0].action_space.shape[0]
    agent = Agent(obs_dim, act_dim, args).to(args.device)
    optimizers = make_optimizers(agent, args)
    buffer = MultiTaskBuffer(len(train_tasks), memory=args.memory, capacity=args.buffer_capacity)
    target_entropy = -float(act_dim)
    initial_phases = [PRIOR_CONTEXT] * args.initial_episodes
    phases = [PRIOR_CONTEXT] * args.prior_episodes + [POSTERIOR_CONTEXT] * args.posterior_episodes
    phases += [RL_ONLY] * args.rl_episodes

    trained = (agent, optimizers, buffer, rng, envs)  # what a checkpoint holds, with the counters in `loop`
    loop = dict(iteration=0, checkpoint=0, env_steps=0, updates=0, rows=[])
    with one_line_stops(lambda: resume_hint(loop, args), training=lambda: loop["iteration"] < args.iterations) as stop:
        run_dir = start_run(parser, args, argv, checkpoint, loop, trained)
        elapsed = run_clock(loop)
        for iteration in range(loop["iteration"], args.iterations):
            # oyster: first prior episodes of every train task (context for all), then a few tasks per iteration
            if iteration == 0:
                loop["env_steps"] += sum(collect(agent, envs, tasks, buffer, initial_phases, args, rng)
                                         for tasks in every_task_in_turn(len(train_tasks), len(envs)))
            tasks = rng.choice(len(train_tasks), size=args.tasks_per_iter, replace=False).tolist()
            loop["env_steps"] += collect(agent, envs, tasks, buffer, phases, args, rng)

            losses = mean_losses([sac_update(agent, optimizers, buffer, args, rng, target_entropy, train_tasks)
                                  for _ in range(args.rl_updates_per_iter)])
            loop["updates"] += args.rl_updates_per_iter
            row = dict(iteration=iteration, env_steps=loop["env_steps"], updates=loop["updates"],
                       **elapsed(), **losses)
            end_iteration(run_dir, loop, row, losses, trained, args, stop)  # evaluation, progress.csv, checkpoint
        return finish_run(run_dir, args, agent, buffer)


# ----------------------------------------------------------------------------- settings checks
def check_args(p, args):
    """Resolve the per-env defaults and reject settings that would fail later, before any run folder exists."""
    if args.final_runs is None:
        args.final_runs = 10
    for key, value in ENV_DEFAULTS[args.env].items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.critic_lr is None:  # recorded as the value used, so runs from before the flag match
        args.critic_lr = args.lr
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
# Everything below is the same in pearl.py and varibad.py (tests/test_checkpoints.py checks it) and is
# not part of the algorithm: argument types, run folders, files written atomically, checkpoints and
# resume, Ctrl-C / SIGTERM, the progress log and --eval-only. A first reading can stop here.
RESUME_FLAGS = ("resume", "threads", "device", "iterations")  # what --resume takes from the command line
EVAL_ONLY_FLAGS = ("eval_only", "final_runs", "device", "threads", "out", "sample_test_actions")  # and --eval-only


def int_in(low, high):
    """An argparse type: an integer in [low, high]. The upper bounds keep a typo (1e10 rollouts, a width of
    10^7) from passing the checks and then failing, after the run folder exists, in an allocation."""
    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"must be an integer in [{low}, {high}], got {text}")
        return value
    return parse


def memory_mode(text):
    """An argparse type: a memory mode of buffers.py."""
    try:
        memory_rounds(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None
    return text


def positive_float(text):
    value = float(text)
    if not value > 0 or not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """--help shows every default (0 too); the per-env ones (default None) are in the table at the end."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False or action.default is argparse.SUPPRESS:
            return action.help
        return f"{action.help} (default: {action.default})"


def defaults_table():
    keys = list(next(iter(ENV_DEFAULTS.values())))
    rows = [["env"] + keys] + [[env] + [values[k] for k in keys] for env, values in ENV_DEFAULTS.items()]
    widths = [max(len(str(row[i])) for row in rows) + 2 for i in range(len(keys) + 1)]
    return "per-env defaults (used where the flag is not given):\n" + "\n".join(
        "  " + "".join(str(cell).ljust(width) for cell, width in zip(row, widths)) for row in rows)


def add_run_flags(p, memory):
    """The flags every run takes: what to train, where it writes, and how it stops and resumes."""
    p.add_argument("--env", choices=ENV_NAMES, default="point", help="task family")
    p.add_argument("--memory", type=memory_mode, default=memory, help=f"memory of the inference data: "
                   f"{', '.join(MEMORY_MODES)} or last-K, the latest K collection rounds of a task (short = last-1)")
    p.add_argument("--seed", type=int_in(0, 2**32 - 1), default=0, help="run seed (tune on >= 100; study seeds 0-4)")
    p.add_argument("--iterations", type=int_in(1, 10**7), help="training iterations (per-env default)")
    p.add_argument("--device", choices=("cpu", "cuda", "auto"), default="cpu", help="torch device")
    p.add_argument("--threads", type=int_in(1, 256), default=1, help="torch CPU threads (two are several times "
                   "slower beside another busy process: tests/benchmark.py busy)")
    p.add_argument("--out", default="runs", help="parent folder of the run folder")
    p.add_argument("--checkpoint-every", type=int_in(1, 10**7),
                   help="iterations between checkpoints, also written at the end (per-env default: 8-20 CPU-minutes)")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue a run from its checkpoint.pt; takes only --threads, "
                   "--device and a larger --iterations (to extend a finished run)")
    p.add_argument("--eval-only", metavar="PATH", help="re-run the final adaptation test of a model.pt or "
                   "checkpoint.pt, next to it or, with --out, as a new run folder")


def add_evaluation_flags(p):
    p.add_argument("--eval-every", type=int_in(1, 10**7),
                   help="iterations between periodic evaluations (per-env default)")
    p.add_argument("--eval-runs", type=int_in(1, 200), default=1, help="runs per test task in a periodic evaluation")
    p.add_argument("--eval-episodes", type=int_in(1, 100), default=5, help="episodes per test run")
    p.add_argument("--final-runs", type=int_in(1, 200), help="runs per test task in the final test (default 10, "
                   "paper 40; with --eval-only the checkpoint's)")
    p.add_argument("--sample-test-actions", action=argparse.BooleanOptionalAction, help="the tests act on actions "
                   "sampled from the policy, not on its mean (oyster's and BOReL's tests: the mean; per-env default); "
                   "with --eval-only, so does the retest")


def finish_parsing(p, argv):
    """A new run resolves and checks its settings (check_args). --resume and --eval-only use the recorded
    settings: they get only the flags they take (RESUME_FLAGS, EVAL_ONLY_FLAGS), None where not given."""
    args = p.parse_args(argv)
    if args.resume and args.eval_only:
        p.error("--resume and --eval-only exclude each other")
    if args.resume or args.eval_only:
        allowed = RESUME_FLAGS if args.resume else EVAL_ONLY_FLAGS
        defaults = {action.dest: action.default for action in p._actions}
        p.set_defaults(**dict.fromkeys(vars(args), None))  # a second parse tells which flags were given
        given = p.parse_args(argv)
        p.set_defaults(**defaults)
        refused = ["--" + key.replace("_", "-") for key, value in vars(given).items()
                   if value is not None and key not in allowed]
        if refused:
            p.error(f"{'--resume' if args.resume else '--eval-only'} uses the recorded settings; {', '.join(refused)} "
                    f"would be ignored (it takes only {', '.join('--' + f.replace('_', '-') for f in allowed[1:])})")
        given.threads, given.device = args.threads, args.device
        args = given
    else:
        check_args(p, args)
    if args.device == "auto":
        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    if args.device == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda requested but CUDA is not available")
    return args


# Flags added after the first checkpointed runs: a config from before lacks them. The value its run had
# (None: the flag's default, resolved by check_args; the ant's test sampled no actions before the flag;
# refresh_every is varibad.py's).
ADDED_LATER = dict(critic_lr=None, hidden_layers=None, sample_test_actions=False, refresh_every=1)


def checked_config(p, config, source):
    """A config read from a file, checked as the command line would be: the parser's own types, bounds and
    choices for every value, then check_args."""
    actions = [action for action in p._actions if action.dest != "help"]
    missing = [action.dest for action in actions if action.dest not in config and action.default is not None
               and action.dest not in ADDED_LATER]
    if missing:
        p.error(f"{source}: the recorded config lacks {', '.join(missing)}")
    values = {action.dest: config.get(action.dest, action.default) for action in actions}
    values.update({key: value for key, value in ADDED_LATER.items()
                   if key in values and key not in config and value is not None})
    for action in actions:
        value = values[action.dest]
        if value is None and action.default is None:
            continue
        try:
            ok = isinstance(value, bool) == (action.nargs == 0)  # flags without a value hold booleans, others never
            ok = ok and (action.type is None or action.type(str(value)) == value)
            ok = ok and (action.type is not None or action.nargs == 0 or isinstance(value, str))
            ok = ok and (action.choices is None or value in action.choices)
        except (argparse.ArgumentTypeError, ValueError):
            ok = False
        if not ok:
            flag = "--" + action.dest.replace("_", "-")
            p.error(f"{source}: the recorded {action.dest} = {value!r} is not a value {flag} takes")
    args = argparse.Namespace(**values)
    check_args(p, args)
    return args


def recorded_run(p, args):
    """--resume RUN_DIR / --eval-only PATH: the run's recorded config (with the flags given now) and its checkpoint."""
    flag = "--resume" if args.resume else "--eval-only"
    path = Path(args.resume) / "checkpoint.pt" if args.resume else Path(args.eval_only)
    try:
        found = path.is_file()
    except OSError as error:  # e.g. a name longer than the OS allows
        p.error(f"{flag}: {path} is not usable ({error.strerror})")
    if not found:
        p.error(f"{flag}: {path} does not exist" + (" (a run stopped before its first checkpoint starts again)"
                                                     if args.resume else ""))
    try:  # weights_only: tensors and plain data only, so opening a file cannot run code
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001  (truncated, not a torch file, pickled objects, ...)
        p.error(f"{flag}: {path} is not a readable checkpoint (torch.load failed: {type(error).__name__})")
    needed = ("config", "model") + (("optimizers", "buffer", "rng", "loop") if args.resume else ())
    if not (isinstance(checkpoint, dict) and checkpoint.get("algo") == ALGO and all(k in checkpoint for k in needed)
            and isinstance(checkpoint["config"], dict)):
        p.error(f"{flag}: {path} is not a {ALGO}.py checkpoint (a dict with algo, {', '.join(needed)})")
    saved = checked_config(p, checkpoint["config"], path)
    saved.threads, saved.device = args.threads, args.device
    if args.eval_only:
        saved.eval_only, saved.out, saved.final_runs = args.eval_only, args.out, args.final_runs or saved.final_runs
        if args.sample_test_actions is not None:
            saved.sample_test_actions = args.sample_test_actions
        return saved, checkpoint
    done = checkpoint["loop"].get("iteration") if isinstance(checkpoint["loop"], dict) else None
    if not isinstance(done, int):
        p.error(f"--resume: {path} holds no iteration count")
    if (args.iterations or saved.iterations) < saved.iterations:
        p.error(f"--resume: --iterations {args.iterations} is below the run's {saved.iterations}; "
                "a run can only be extended")
    saved.iterations, saved.resume = args.iterations or saved.iterations, args.resume
    if (path.parent / "adaptation.npz").exists() and saved.iterations <= done:
        p.error(f"--resume: {path.parent} is finished ({done} iterations and its final test); "
                f"--iterations M > {done} extends it")
    return saved, checkpoint


def make_run_dir(p, args):
    """A new folder <out>/<env>__<algo>__<memory>__s<seed>__<unix time>; never an existing one."""
    out = Path(args.out)
    try:
        if out.is_symlink() and not out.exists():
            p.error(f"--out {out} is a dangling symlink")
        if out.exists() and not out.is_dir():
            p.error(f"--out {out} exists and is not a directory")
        stamp = int(time.time())
        out.mkdir(parents=True, exist_ok=True)
        while True:
            run_dir = out / f"{args.env}__{ALGO}__{args.memory}__s{args.seed}__{stamp}"
            try:
                run_dir.mkdir()  # never reuse a folder: another run's results stay intact
                return run_dir
            except FileExistsError:
                stamp += 1
    except OSError as error:
        p.error(f"--out {out} is not writable ({error.strerror or error})")


def run_config(args, argv):
    """What config.json records: every setting, the library versions and the command line."""
    command_line = sys.argv[1:] if argv is None else list(argv)  # analyze.py plan matches runs by their settings
    versions = {"torch": torch.__version__, "numpy": np.__version__, "gymnasium": gymnasium.__version__,
                "mujoco": importlib.metadata.version("mujoco"), "python": sys.version.split()[0]}
    return json.dumps(dict(vars(args), algo=ALGO, versions=versions, command_line=command_line), indent=2).encode()


class WriteError(Exception):
    """A file could not be written (a full disk, a read-only folder): the run ends with one line."""


class Interrupted(Exception):
    """Raised by the SIGINT / SIGTERM handler, so that the run ends with one line instead of a traceback."""

    def __init__(self, signum):
        super().__init__(f"interrupted by {signal.Signals(signum).name}")
        self.exit_code = 128 + signum  # 130 for Ctrl-C, 143 for SIGTERM (what Slurm sends)


def write_atomically(path, data):
    """Write bytes to a temporary file beside `path`, then rename it over `path`: a kill or a full disk
    leaves the old file or the new one, never a truncated one."""
    temp = path.with_name(f".{path.name}.tmp")
    try:
        with open(temp, "wb") as file:
            file.write(data)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temp, path)
    except BaseException as error:
        with contextlib.suppress(OSError):
            temp.unlink()
        if isinstance(error, OSError):
            reason = "no space left on the device" if error.errno in (errno.ENOSPC, errno.EDQUOT) else error.strerror
            raise WriteError(f"error: {reason} writing {path}") from None
        raise


def torch_bytes(obj):
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return buffer.getbuffer()


@contextlib.contextmanager
def one_line_stops(where, training=None):
    """Ctrl-C, SIGTERM and a failed write end the program with one line, the message and then where(): how
    far it got and how to go on; exit 130 / 143 for the signals, 1 for the write. While training() is true
    the first signal is only noted in the dict this yields: end_iteration then ends the run after the
    iteration, with a checkpoint of it, so that a stop loses no training; a second signal ends it at once."""
    stop = {"signum": None}

    def on_signal(signum, frame):
        if stop["signum"] is None and training is not None and training():
            stop["signum"] = signum
            print(f"{signal.Signals(signum).name}: stopping after this iteration, with a checkpoint "
                  "(a second signal stops at once)", file=sys.stderr, flush=True)
            return
        raise Interrupted(signum)
    previous = {signum: signal.signal(signum, on_signal) for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    except (Interrupted, WriteError) as error:
        print(f"{error}; {where()}", file=sys.stderr, flush=True)
        raise SystemExit(getattr(error, "exit_code", 1)) from None
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def start_run(p, args, argv, checkpoint, loop, trained):
    """The run folder: a new one with its config.json, or for --resume the run's own, with the training state
    and the loop counters restored from checkpoint.pt and progress.csv cut back to the checkpoint's rows
    (the rows after it are redone, not duplicated). A finished run that is extended keeps its final test as
    adaptation_iter<N>.npz (and model_iter<N>.pt)."""
    if checkpoint is None:
        loop["run_dir"] = str(make_run_dir(p, args))
        write_atomically(Path(loop["run_dir"]) / "config.json", run_config(args, argv))
        return Path(loop["run_dir"])
    run_dir, (agent, optimizers, buffer, rng, envs) = Path(args.resume), trained
    try:
        agent.load_state_dict(checkpoint["model"])
        for name, optimizer in optimizers.items():
            optimizer.load_state_dict(checkpoint["optimizers"][name])
        buffer.load_state_dict({key: value.numpy() for key, value in checkpoint["buffer"].items()})
        rng.bit_generator.state = checkpoint["rng"]["numpy"]
        torch.set_rng_state(checkpoint["rng"]["torch"])
        if args.device == "cuda":
            torch.cuda.set_rng_state_all(checkpoint["rng"]["cuda"])
        for env, (env_state, space_state) in zip(envs, checkpoint["rng"]["envs"], strict=True):
            env.np_random.bit_generator.state, env.action_space.np_random.bit_generator.state = env_state, space_state
        loop.update(checkpoint["loop"], run_dir=str(run_dir))
    except (KeyError, TypeError, ValueError, RuntimeError) as error:
        p.error(f"--resume: {run_dir / 'checkpoint.pt'} does not fit the run built from its config "
                f"({type(error).__name__})")
    config = json.loads(run_config(args, argv))
    with contextlib.suppress(OSError, ValueError):  # keep the first command line; record the new settings
        config["command_line"] = json.loads((run_dir / "config.json").read_text())["command_line"]
    write_atomically(run_dir / "config.json", json.dumps(config, indent=2).encode())
    write_atomically(run_dir / "progress.csv", progress_bytes(loop["rows"]))
    if (run_dir / "adaptation.npz").exists():  # extending a finished run: keep its final test and model
        save_checkpoint(run_dir, args, loop, trained)  # first, so that a stop from here on resumes the extension
        os.replace(run_dir / "adaptation.npz", run_dir / f"adaptation_iter{loop['iteration']}.npz")
        with contextlib.suppress(FileNotFoundError):
            os.replace(run_dir / "model.pt", run_dir / f"model_iter{loop['iteration']}.pt")
    print(f"resumed {run_dir} after iteration {loop['iteration']} of {args.iterations}", flush=True)
    return run_dir


def save_checkpoint(run_dir, args, loop, trained):
    """checkpoint.pt: everything the rest of the run depends on (networks, optimizers, alpha, the buffer,
    every random generator, the counters and the progress rows). Evaluation keeps no state between calls
    (each builds its envs and generator from the run seed), so it needs none here."""
    agent, optimizers, buffer, rng, envs = trained
    state = {"algo": ALGO, "config": vars(args), "model": agent.state_dict(),
             "loop": dict(loop, checkpoint=loop["iteration"]),
             "optimizers": {name: optimizer.state_dict() for name, optimizer in optimizers.items()},
             "buffer": {key: torch.from_numpy(value) for key, value in buffer.state_dict().items()},
             "rng": {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state(),
                     "cuda": torch.cuda.get_rng_state_all() if args.device == "cuda" else [],
                     "envs": [[env.np_random.bit_generator.state, env.action_space.np_random.bit_generator.state]
                              for env in envs]}}
    write_atomically(run_dir / "checkpoint.pt", torch_bytes(state))
    loop["checkpoint"] = loop["iteration"]  # only once it is on disk: a signal while writing names the one before


def progress_bytes(rows):
    """progress.csv: one row per iteration; the columns are the rows' keys in order (evaluation columns from
    the first evaluated row), so a new loss is one line in an update function."""
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=list(dict.fromkeys(key for row in rows for key in row)))
    writer.writeheader()
    writer.writerows(rows)
    return text.getvalue().encode()


def log_iteration(run_dir, loop, row, args):
    """Add an iteration's row to progress.csv (rewritten whole, atomically) and print the progress line."""
    loop["rows"].append(row)
    loop["iteration"] = row["iteration"] + 1
    write_atomically(run_dir / "progress.csv", progress_bytes(loop["rows"]))
    evaluated = [r for r in loop["rows"] if "eval_return_ep1" in r]
    last_eval = " ".join(f"{r[f'eval_return_ep{e + 1}']:.1f}" for r in evaluated[-1:]
                         for e in range(args.eval_episodes))
    elapsed = max(row["wall_time_s"], 1e-9)
    eta = elapsed / loop["iteration"] * (args.iterations - loop["iteration"])
    print(f"iter {loop['iteration']}/{args.iterations} | env steps {row['env_steps']} | "
          f"{row['env_steps'] / elapsed:.0f} steps/s | eval return/ep {last_eval or '-'} | ETA {eta / 60:.1f} min",
          flush=True)


def stop_if_diverged(run_dir, loop, row, agent, losses, args):
    """A non-finite loss or weight ends the run before it evaluates (NaN actions would reach the envs)."""
    bad = [key for key, value in losses.items() if not math.isfinite(value)]
    if not bad and not all(torch.isfinite(p).all() for p in agent.parameters()):
        bad = ["network weight"]
    if bad:
        log_iteration(run_dir, loop, row, args)
        sys.exit(f"error: non-finite {bad[0]} at iteration {row['iteration']}; stopping (run folder {run_dir} kept)")


def every_task_in_turn(num_tasks, num_envs):
    """Iteration 0 collects for every train task, num_envs tasks at a time: [0, 1, ..], [num_envs, ..], ..."""
    return [list(range(first, min(first + num_envs, num_tasks))) for first in range(0, num_tasks, num_envs)]


def read_arguments(argv):
    """parse_args, the torch threads, and for --resume / --eval-only the recorded config and checkpoint."""
    parser, args = parse_args(argv)
    torch.set_num_threads(args.threads)
    checkpoint = None
    if args.resume or args.eval_only:  # the recorded config replaces the command line's
        args, checkpoint = recorded_run(parser, args)
    if not args.eval_only:
        print("config:", " ".join(f"{key}={value}" for key, value in vars(args).items()), flush=True)
    return parser, args, checkpoint


def end_iteration(run_dir, loop, row, losses, trained, args, stop):
    """After an iteration's updates: the size of the largest inference window, a stop if a loss or weight
    diverged, the periodic evaluation when due, the progress row, a checkpoint when due, and the end of the
    run if a signal came (stop, from one_line_stops)."""
    agent, _, buffer, _, envs = trained
    row["inference_window_max"] = max(map(buffer.num_inference_transitions, range(len(buffer.tasks))))
    stop_if_diverged(run_dir, loop, row, agent, losses, args)
    last = row["iteration"] == args.iterations - 1
    if (row["iteration"] + 1) % args.eval_every == 0 or last:
        result = evaluate(agent, args, "eval", args.eval_runs, buffer)
        columns = {"return": "returns", **{key: key for key in envs[0].episode_metric_keys}}  # column: result key
        row.update({f"eval_{name}_ep{e + 1}": float(result[key][..., e].mean())
                    for name, key in columns.items() for e in range(args.eval_episodes)})
        if "shift_mmd" in result:
            row.update(eval_shift_distance=float(result["shift_distance"].mean()),
                       eval_shift_mmd=float(result["shift_mmd"]))
    log_iteration(run_dir, loop, row, args)
    if (row["iteration"] + 1) % args.checkpoint_every == 0 or last:
        save_checkpoint(run_dir, args, loop, trained)
    if stop["signum"] is not None:  # a signal came during the iteration: end with the iteration saved
        if loop["checkpoint"] < loop["iteration"]:
            save_checkpoint(run_dir, args, loop, trained)
        raise Interrupted(stop["signum"])


def run_clock(loop):
    """elapsed() -> the wall_time_s and cpu_time_s (this process's CPU seconds, every thread) of a progress
    row; a resumed run's clocks go on from its last row."""
    last = loop["rows"][-1] if loop["rows"] else {}
    wall, cpu = time.time() - last.get("wall_time_s", 0.0), time.process_time() - last.get("cpu_time_s", 0.0)
    return lambda: dict(wall_time_s=round(time.time() - wall, 2), cpu_time_s=round(time.process_time() - cpu, 2))


def resume_hint(loop, args):
    where = f"stopped after {loop['iteration']} of {args.iterations} iterations; "
    if not loop["checkpoint"]:
        return where + f"no checkpoint written (one every {args.checkpoint_every} iterations): start the run again"
    return (where + f"last checkpoint after {loop['checkpoint']}; resume with: "
            f"python {ALGO}.py --resume {shlex.quote(loop['run_dir'])}")


def shift_statistics(train_mu, train_var, test_mu, test_var):
    """The representation shift between training-style and test-time latents [tasks, latent] (means and
    variances of q(z | c)), row i of both from the same task. Per task, ||mu_train - mu_test|| in units of
    the spread between tasks (the root-mean-square distance of the training-style means from their centre:
    0 puts the task where training put it, about 1.4 as far off as another task) and, as
    `shift_distance_sd`, in units of the training-style posterior's spread (root-mean variance over latent
    dims). Over the tasks, MMD^2 between the two sets of means: Gretton et al.'s (2012) unbiased estimate
    for paired samples (no i = j terms, so no shift gives 0), Gaussian kernel whose width is the median
    distance between training-style means; it sees the distribution of latents move, not tasks swapped."""
    gap = np.linalg.norm(train_mu - test_mu, axis=1)
    between_tasks = np.sqrt(((train_mu - train_mu.mean(0)) ** 2).sum(1).mean())
    distance = gap / between_tasks if between_tasks > 0 else np.full_like(gap, np.nan)  # NaN: z ignores the task
    pooled = np.concatenate([train_mu, test_mu]).astype(np.float64)
    squared, n = ((pooled[:, None] - pooled[None]) ** 2).sum(-1), len(train_mu)
    width2 = np.median(squared[:n, :n][np.triu_indices(n, 1)]) or 1.0  # all means equal: any width gives 0
    kernel = np.exp(-squared / (2 * width2))
    off_diagonal = [(block.sum() - np.trace(block)) / (n * (n - 1))
                    for block in (kernel[:n, :n], kernel[n:, n:], kernel[:n, n:])]
    mmd2 = off_diagonal[0] + off_diagonal[1] - 2 * off_diagonal[2]
    return {"shift_tasks": np.array(SHIFT_TASKS), "shift_train_latents": train_mu, "shift_train_variances": train_var,
            "shift_test_latents": test_mu, "shift_test_variances": test_var, "shift_distance": distance,
            "shift_distance_sd": gap / np.sqrt(train_var.mean(1)), "shift_mmd": np.float64(mmd2)}


def mean_losses(losses):
    return {key: float(np.mean([loss[key] for loss in losses])) for key in losses[0]}


def final_test(agent, args, path, buffer=None):
    """The final adaptation test (20 test tasks x --final-runs runs x --eval-episodes; with the buffer also
    the representation shift), saved compressed."""
    result = evaluate(agent, args, "test", args.final_runs, buffer)
    npz = io.BytesIO()
    np.savez_compressed(npz, **result)
    write_atomically(path, npz.getbuffer())
    for key in ("returns", "success", "speed_error", "final_distance"):
        if key in result:
            print(f"final adaptation, {key} per episode:", " ".join(f"{x:.3f}" for x in result[key].mean((0, 1))))
    if "shift_mmd" in result:
        print(f"representation shift: {result['shift_distance'].mean():.3f} between-task spreads, "
              f"MMD^2 {result['shift_mmd']:.4f}")
    print(f"wrote {path}")
    return result


def finish_run(run_dir, args, agent, buffer):
    """The final test, then model.pt (after adaptation.npz: a model.pt means the run is complete)."""
    final_test(agent, args, run_dir / "adaptation.npz", buffer)
    model = {"algo": ALGO, "config": vars(args), "model": agent.state_dict()}  # what --eval-only reads
    write_atomically(run_dir / "model.pt", torch_bytes(model))
    print(f"run folder: {run_dir}")
    return run_dir


def eval_only(p, args, checkpoint, argv):
    """--eval-only PATH: the final test of a saved agent, written next to PATH or, with --out DIR, as a new
    run folder in DIR (the recorded config, a copy of the training's progress.csv) that analyze.py reads."""
    source = Path(args.eval_only)
    env = make_env(args.env)
    agent = Agent(env.observation_space.shape[0], env.action_space.shape[0], args).to(args.device)
    try:
        agent.load_state_dict(checkpoint["model"])
    except (TypeError, ValueError, RuntimeError) as error:  # weights that do not fit the recorded config
        p.error(f"--eval-only: {source} does not match the network built from its config ({type(error).__name__})")
    with one_line_stops(lambda: "the final test was not written"):
        return final_test(agent, args, eval_only_path(p, args, source, argv))


def eval_only_path(p, args, source, argv):
    """Where --eval-only writes, checked before the test (which takes minutes)."""
    if args.out is None:
        try:
            tempfile.TemporaryFile(dir=source.parent).close()
        except OSError as error:
            p.error(f"--eval-only: cannot write beside {source} ({error.strerror}); "
                    "--out DIR writes a run folder there")
        return source.parent / f"adaptation_eval_{time.time_ns()}.npz"
    if not (source.parent / "progress.csv").is_file():
        p.error(f"--eval-only --out: no progress.csv beside {source} "
                "(a run folder for analyze.py needs the training's)")
    run_dir = make_run_dir(p, args)
    write_atomically(run_dir / "config.json", run_config(args, argv))
    write_atomically(run_dir / "progress.csv", (source.parent / "progress.csv").read_bytes())
    return run_dir / "adaptation.npz"


if __name__ == "__main__":
    with one_line_stops(lambda: "stopped before the run began; nothing to resume"):  # main() has its own after that
        main()
