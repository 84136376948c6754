"""Off-policy VariBAD (Zintgraf et al., 2020; Dorfman et al., 2021 "BOReL"): SAC on a VAE belief.

    python varibad.py --memory long --env cheetah

A GRU encoder turns the history (a, r, s') into a belief q(z | tau_:t), carried across the episodes of
a BAMDP rollout; a reward decoder trains it through the ELBO; SAC acts on s + belief. The memory
strategy acts only inside `MultiTaskBuffer` (buffers.py): with `--memory short` the VAE trains on a
task's latest rollouts, with `--memory long` on its whole history; the RL batch holds all of a task's
data in both, and only its latest round in `short-all`.
Read top to bottom like pearl.py: hyperparameters, networks, losses, data collection, evaluation, the
training loop (`main`) and the checks of the settings; the plumbing below them is the same in pearl.py.
"""

import argparse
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

ALGO = "varibad"
# Per-env defaults: a CPU-sized budget (see the README for the paper's budget).
# checkpoint_every: 8-20 CPU-minutes of training between checkpoints.
ENV_DEFAULTS = {
    # point: BOReL's SAC discount 0.9 and entropy weight 0.01 (args_point_robot_sparse.py), chosen on tuning
    # seeds (RESULTS.md, "Tuning runs")
    "point": dict(iterations=200, gamma=0.9, alpha=0.01, autotune=False, rl_updates_per_iter=250,
                  vae_updates_per_iter=25, tasks_per_iter=5, batch_size=128, refresh_every=1,
                  eval_every=10, checkpoint_every=100, sample_test_actions=False),
    "point-dense": dict(iterations=100, gamma=0.99, alpha=0.1, autotune=False, rl_updates_per_iter=250,
                        vae_updates_per_iter=25, tasks_per_iter=5, batch_size=128, refresh_every=1,
                        eval_every=10, checkpoint_every=100, sample_test_actions=False),
    "cheetah": dict(iterations=60, gamma=0.99, alpha=0.2, autotune=False, rl_updates_per_iter=500,
                    vae_updates_per_iter=25, tasks_per_iter=3, batch_size=128, refresh_every=1,
                    eval_every=10, checkpoint_every=40, sample_test_actions=False),
    # ant: PEARL's ant SAC (alpha 0.2, its alpha 1 at reward scale 5; 500 updates of 8 x 128 per 4,000 env
    # steps) for about PEARL's 3.9 CPU-hours (11-12 CPU-s an iteration); beliefs refreshed every 10 iterations,
    # as re-encoding a long memory's history (4.4 M transitions at the end) costs more than an iteration.
    # The tests sample the actions: the policy's mean action stands still (RESULTS.md, "Ant-Semi-Circle")
    "ant": dict(iterations=1100, gamma=0.99, alpha=0.2, autotune=False, rl_updates_per_iter=500,
                vae_updates_per_iter=10, tasks_per_iter=10, batch_size=128, refresh_every=10,
                eval_every=25, checkpoint_every=40, sample_test_actions=True),
}


def parse_args(argv=None):
    # allow_abbrev=False: a flag is spelled out, so analyze.py plan can tell which flags a command sets
    p = argparse.ArgumentParser(prog=f"{ALGO}.py", description=__doc__, formatter_class=HelpFormatter,
                                epilog=defaults_table(), allow_abbrev=False)
    add_run_flags(p, memory="long")
    # Model
    p.add_argument("--latent-dim", type=int_in(1, 256), default=5, help="size of the belief's mean and log variance")
    p.add_argument("--hidden", type=int_in(1, 4096), default=128, help="width of the SAC networks")
    p.add_argument("--hidden-layers", type=int_in(1, 16), default=2, help="hidden layers of the SAC networks")
    p.add_argument("--encoder-hidden", type=int_in(1, 4096), default=128, help="GRU hidden size")
    # SAC and the ELBO
    p.add_argument("--lr", type=positive_float, default=3e-4, help="Adam learning rate of actor and alpha")
    p.add_argument("--critic-lr", type=positive_float, help="Adam learning rate of the critics (default: --lr)")
    p.add_argument("--vae-lr", type=positive_float, default=1e-3, help="Adam learning rate of encoder and decoder")
    p.add_argument("--gamma", type=positive_float, help="discount (per-env default)")
    p.add_argument("--tau", type=positive_float, default=0.005, help="target network smoothing")
    p.add_argument("--alpha", type=positive_float, help="entropy temperature (per-env default)")
    p.add_argument("--autotune", action=argparse.BooleanOptionalAction,
                   help="learn alpha towards entropy -act_dim (per-env default)")
    # The reconstruction term is a mean over decoded steps (as in BOReL). BOReL's point robot uses a KL
    # weight of 0.1; it adapted worse on a tuning seed, hence 0.01 (RESULTS.md, "Tuning runs").
    p.add_argument("--kl-weight", type=float, default=0.01, help="weight of KL(q_t || q_t-1) in the ELBO")
    p.add_argument("--elbo-terms", type=int_in(0, 10**5), default=20,
                   help="belief steps t decoded per rollout (0: all)")
    p.add_argument("--stale-beliefs", action="store_true",
                   help="SAC uses the beliefs computed at collection time (BOReL) instead of refreshed ones")
    p.add_argument("--refresh-every", type=int_in(1, 10**6),
                   help="iterations between belief refreshes: a refresh re-encodes every stored rollout, so its "
                        "cost grows with a long memory's history (per-env default)")
    # Data collection and updates, per iteration
    p.add_argument("--episodes-per-task", type=int_in(1, 100), default=2, help="episodes of one BAMDP rollout")
    p.add_argument("--initial-rollouts", type=int_in(1, 1000), default=1,
                   help="random-action rollouts per train task at iteration 0 (BOReL: 5)")
    p.add_argument("--rollouts-per-task", type=int_in(1, 1000), default=1,
                   help="rollouts per sampled task and iteration (BOReL: 5)")
    p.add_argument("--tasks-per-iter", type=int_in(1, 1000),
                   help="train tasks given new data per iteration (per-env default)")
    p.add_argument("--rl-updates-per-iter", type=int_in(1, 10**6), help="SAC steps per iteration (per-env default)")
    p.add_argument("--vae-updates-per-iter", type=int_in(1, 10**6), help="ELBO steps per iteration (per-env default)")
    p.add_argument("--meta-batch", type=int_in(1, 1000), default=8, help="tasks per SAC step")
    p.add_argument("--batch-size", type=int_in(1, 8192), help="RL transitions per task (per-env default)")
    p.add_argument("--vae-batch", type=int_in(1, 4096), default=16, help="rollouts per VAE step")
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


class BeliefEncoder(nn.Module):
    """q(z | tau_:t): embeddings of (a, r, s') -> GRU -> (mu_t, log var_t). The prior q_0 is the zero hidden state."""

    def __init__(self, obs_dim, act_dim, width, latent_dim):
        super().__init__()
        self.latent_dim, self.hidden_size = latent_dim, width
        self.embed_action, self.embed_reward = nn.Linear(act_dim, 16), nn.Linear(1, 16)
        self.embed_state = nn.Linear(obs_dim, 32)
        self.gru = nn.GRU(16 + 16 + 32, width, batch_first=True)
        self.head = nn.Linear(width, 2 * latent_dim)

    def embed(self, action, reward, next_obs):
        parts = [self.embed_action(action), self.embed_reward(reward[..., None]), self.embed_state(next_obs)]
        return F.relu(torch.cat(parts, -1))

    def belief(self, hidden):
        """(mu, log var) concatenated: the belief that SAC sees."""
        return self.head(hidden)

    def step(self, hidden, action, reward, next_obs):
        """One Bayes-filter step: hidden [n, H] -> new hidden [n, H] after one transition per row."""
        out, _ = self.gru(self.embed(action, reward, next_obs)[:, None], hidden[None])
        return out[:, 0]

    def forward(self, action, reward, next_obs):
        """Beliefs of whole rollouts [B, T, ...] at t = 0..T (t = 0 is the prior): [B, T + 1, 2 * latent]."""
        out, _ = self.gru(self.embed(action, reward, next_obs))
        hidden = torch.cat([torch.zeros_like(out[:, :1]), out], 1)
        return self.belief(hidden)


class RewardDecoder(nn.Module):
    """r_hat(z, s, a, s') (MLP 64-32): what the belief must predict about every step of the rollout."""

    def __init__(self, obs_dim, act_dim, latent_dim):
        super().__init__()
        self.net = mlp(latent_dim + 2 * obs_dim + act_dim, (64, 32), 1)

    def forward(self, z, obs, action, next_obs):
        return self.net(torch.cat([z, obs, action, next_obs], -1)).squeeze(-1)


def gaussian_kl(mu_q, logvar_q, mu_p, logvar_p):
    """KL(N(mu_q, diag e^logvar_q) || N(mu_p, diag e^logvar_p)), summed over the last dim."""
    return 0.5 * torch.sum(logvar_p - logvar_q + (logvar_q.exp() + (mu_q - mu_p) ** 2) / logvar_p.exp() - 1, -1)


class Actor(nn.Module):
    """Tanh-Gaussian policy pi(a | s, belief)."""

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
    """Twin Q(s, belief, a)."""

    def __init__(self, in_dim, widths):
        super().__init__()
        self.q1, self.q2 = mlp(in_dim, widths, 1), mlp(in_dim, widths, 1)

    def forward(self, x):
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


class Agent(nn.Module):
    def __init__(self, obs_dim, act_dim, args):
        super().__init__()
        belief_dim = 2 * args.latent_dim
        self.encoder = BeliefEncoder(obs_dim, act_dim, args.encoder_hidden, args.latent_dim)
        self.decoder = RewardDecoder(obs_dim, act_dim, args.latent_dim)
        widths = (args.hidden,) * args.hidden_layers
        self.actor = Actor(obs_dim + belief_dim, widths, act_dim)
        self.critic = Critic(obs_dim + belief_dim + act_dim, widths)
        self.critic_target = Critic(obs_dim + belief_dim + act_dim, widths)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.log_alpha = nn.Parameter(torch.tensor(math.log(args.alpha)))


def as_tensors(batch, device):
    return {k: torch.as_tensor(v, dtype=torch.float32, device=device) for k, v in batch.items()}


# ----------------------------------------------------------------------------- losses
def elbo_loss(agent, rollouts, elbo_terms, kl_weight, rng):
    """Negative ELBO of whole rollouts [B, T, ...] (VariBAD eq. 10).

    For each belief step t in 0..T (or a random subset of `elbo_terms` of them), z_t ~ q_t decodes all
    T rewards of the rollout, past and future; KL(q_t || q_t-1) keeps consecutive beliefs close, q_-1 = N(0, I)."""
    belief = agent.encoder(rollouts["action"], rollouts["reward"], rollouts["next_obs"])
    mu, logvar = belief.chunk(2, -1)  # [B, T + 1, latent]
    batch, horizon = rollouts["reward"].shape
    terms = np.arange(horizon + 1)
    if 0 < elbo_terms < horizon + 1:
        terms = np.sort(rng.choice(horizon + 1, size=elbo_terms, replace=False))
    z = mu[:, terms] + (0.5 * logvar[:, terms]).exp() * torch.randn_like(mu[:, terms])  # [B, K, latent]
    expand = lambda x: x[:, None].expand(batch, len(terms), *x.shape[1:])  # noqa: E731  [B, K, T, ...]
    z_per_step = z[:, :, None].expand(batch, len(terms), horizon, z.shape[-1])
    predicted = agent.decoder(z_per_step, expand(rollouts["obs"]), expand(rollouts["action"]),
                              expand(rollouts["next_obs"]))
    reconstruction = ((predicted - expand(rollouts["reward"])) ** 2).mean(-1)  # [B, K]
    previous_mu = torch.cat([torch.zeros_like(mu[:, :1]), mu[:, :-1]], 1)
    previous_logvar = torch.cat([torch.zeros_like(logvar[:, :1]), logvar[:, :-1]], 1)
    kl = gaussian_kl(mu, logvar, previous_mu, previous_logvar)[:, terms]  # [B, K]
    return (reconstruction + kl_weight * kl).mean(), reconstruction.mean(), kl.mean()


def make_optimizers(agent, args):
    """Adam for each loss; the VAE (encoder and decoder) has its own, and SAC never trains the encoder."""
    return {
        "critic": torch.optim.Adam(agent.critic.parameters(), lr=args.critic_lr),
        "actor": torch.optim.Adam(agent.actor.parameters(), lr=args.lr),
        "alpha": torch.optim.Adam([agent.log_alpha], lr=args.lr),
        "vae": torch.optim.Adam(list(agent.encoder.parameters()) + list(agent.decoder.parameters()), lr=args.vae_lr),
    }


def sac_update(agent, optimizers, buffer, args, rng, target_entropy):
    """One SAC step on s + stored belief for a meta-batch of train tasks (belief fixed: no RL gradient
    reaches the encoder, as in VariBAD)."""
    tasks = rng.choice(len(buffer.tasks), size=args.meta_batch, replace=False)
    batch = [buffer.sample_transitions(t, args.batch_size, rng) for t in tasks]
    batch = as_tensors({k: np.concatenate([b[k] for b in batch]) for k in batch[0]}, args.device)
    alpha = agent.log_alpha.exp().detach()
    state = torch.cat([batch["obs"], batch["belief"]], -1)
    next_state = torch.cat([batch["next_obs"], batch["next_belief"]], -1)

    # Critic: soft Bellman error; `done` (= terminated) is always 0, so we bootstrap at the time limit
    # and across the episodes of a BAMDP rollout.
    with torch.no_grad():
        next_action, next_log_prob = agent.actor(next_state)
        q1_next, q2_next = agent.critic_target(torch.cat([next_state, next_action], -1))
        soft_q_next = torch.min(q1_next, q2_next) - alpha * next_log_prob
        target = batch["reward"] + args.gamma * (1 - batch["done"]) * soft_q_next
    q1, q2 = agent.critic(torch.cat([state, batch["action"]], -1))
    q_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
    optimizers["critic"].zero_grad()
    q_loss.backward()
    optimizers["critic"].step()

    action, log_prob = agent.actor(state)
    q1_pi, q2_pi = agent.critic(torch.cat([state, action], -1))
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
    return {"q_loss": q_loss.item(), "actor_loss": actor_loss.item(), "alpha": alpha.item()}


def vae_update(agent, optimizer, buffer, args, rng):
    """One ELBO step on whole BAMDP rollouts from the memory window of random train tasks."""
    tasks = rng.integers(0, len(buffer.tasks), size=args.vae_batch)
    rollouts = [buffer.sample_trajectories(t, 1, rng) for t in tasks]
    rollouts = as_tensors({k: np.concatenate([r[k] for r in rollouts]) for k in rollouts[0]}, args.device)
    loss, reconstruction, kl = elbo_loss(agent, rollouts, args.elbo_terms, args.kl_weight, rng)
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    return {"elbo_loss": loss.item(), "reward_mse": reconstruction.item(), "vae_kl": kl.item()}


@torch.no_grad()
def refresh_beliefs(agent, buffer, device):
    """Recompute every stored belief with the current encoder. A belief stored at collection time was
    made by an older encoder, whose latent code means something else by now, so SAC learns to ignore it;
    re-encoding the (short, 2-episode) rollouts every --refresh-every iterations keeps SAC's input consistent
    (--stale-beliefs skips it, as BOReL does)."""
    def encode(rollouts):
        x = as_tensors({k: rollouts[k] for k in ("action", "reward", "next_obs")}, device)
        beliefs = agent.encoder(x["action"], x["reward"], x["next_obs"]).cpu().numpy()  # [n, T + 1, 2L]
        return {"belief": beliefs[:, :-1], "next_belief": beliefs[:, 1:]}
    for task in range(len(buffer.tasks)):
        buffer.relabel(task, encode)


# ----------------------------------------------------------------------------- data collection
@torch.no_grad()
def rollout(agent, envs, num_episodes, device, deterministic=False, random_actions=False, generator=None):
    """A BAMDP rollout of `num_episodes` episodes in every env in lockstep; arrays [n_envs, E * H, ...].
    Sampled actions draw from `generator` (None: the training RNG).

    The belief starts at the prior and is carried across the episodes; it is reset only here, when a
    new rollout begins. Each transition stores the belief before and after it (refresh_beliefs later
    recomputes them with the newer encoder, unless --stale-beliefs)."""
    n = len(envs)
    hidden = torch.zeros(n, agent.encoder.hidden_size, device=device)
    belief = agent.encoder.belief(hidden)
    steps = {}
    for _ in range(num_episodes):
        obs = np.stack([env.reset()[0] for env in envs])
        for _ in range(envs[0].max_episode_steps):
            if random_actions:
                action = torch.rand(n, envs[0].action_space.shape[0]) * 2 - 1
            else:
                actor_in = torch.cat([torch.as_tensor(obs, device=device), belief], -1)
                action = agent.actor(actor_in, deterministic, generator)[0]
            action = action.cpu().numpy()
            results = [env.step(a) for env, a in zip(envs, action)]
            next_obs = np.stack([r[0] for r in results])
            reward = np.array([r[1] for r in results], np.float32)
            hidden = agent.encoder.step(hidden, torch.as_tensor(action, device=device),
                                        torch.as_tensor(reward, device=device), torch.as_tensor(next_obs, device=device))
            next_belief = agent.encoder.belief(hidden)
            infos = [r[4] for r in results]
            record = {"obs": obs, "action": action, "reward": reward, "next_obs": next_obs,
                      "done": [r[2] for r in results],  # terminated: always False in our tasks
                      "belief": belief.cpu().numpy(), "next_belief": next_belief.cpu().numpy(),
                      "position": [i["position"] for i in infos]}
            record.update({key: [i[key] for i in infos] for key in envs[0].step_metric_keys})
            for key, value in record.items():
                steps.setdefault(key, []).append(value)
            obs, belief = next_obs, next_belief
    return {key: np.asarray(value, np.float32).swapaxes(0, 1) for key, value in steps.items()}


def collect(agent, envs, tasks, buffer, num_rollouts, args, random_actions=False):
    """`num_rollouts` BAMDP rollouts per task (one env each), each stored as one trajectory."""
    for env, task in zip(envs, tasks):
        env.set_task(env.train_tasks[task])
        buffer.start_collection(task)  # the memory acts here: short memory forgets the task's older rollouts
    keys = ("obs", "action", "reward", "next_obs", "done", "belief", "next_belief")
    for _ in range(num_rollouts):
        data = rollout(agent, envs[:len(tasks)], args.episodes_per_task, args.device, random_actions=random_actions)
        for i, task in enumerate(tasks):
            buffer.add_trajectory(task, {k: data[k][i] for k in keys})
    return len(tasks) * num_rollouts * args.episodes_per_task * envs[0].max_episode_steps


# ----------------------------------------------------------------------------- evaluation
def test_generator(args, purpose, stream):
    """None (the tests act on the policy's mean), or with --sample-test-actions the tests' own generator."""
    if not args.sample_test_actions:
        return None
    return torch.Generator(args.device).manual_seed(derive_seed(args.seed, purpose, stream=stream))


@torch.no_grad()
def adaptation_test(agent, test_envs, runs, num_episodes, device, generator=None):
    """Meta-test: one rollout of `num_episodes` episodes from the prior belief, updated
    every step and carried across all episodes. `test_envs` holds tasks x runs envs (task-major,
    envs.make_test_envs). Actions are the policy's mean (BOReL's test), or with a `generator`
    (--sample-test-actions) drawn from the policy with it."""
    horizon = test_envs[0].max_episode_steps
    data = rollout(agent, test_envs, num_episodes, device, deterministic=generator is None, generator=generator)
    per_episode = {key: value.reshape(len(test_envs), num_episodes, horizon, *value.shape[2:])
                   for key, value in data.items()}  # [envs, episodes, H, ...]
    result = dict(test_envs[0].episode_metrics(per_episode), returns=per_episode["reward"].sum(2),
                  positions=per_episode["position"])
    shape = (len(test_envs) // runs, runs, num_episodes)  # [tasks, runs, episodes]
    result = {key: value.reshape(shape + value.shape[2:]) for key, value in result.items()}
    mu, logvar = np.split(data["next_belief"][:, -1], 2, axis=-1)  # the final belief
    result["latents"] = mu.reshape(shape[0], runs, -1)
    result["latent_variances"] = np.exp(logvar).reshape(shape[0], runs, -1)
    return result


@torch.no_grad()
def representation_shift(agent, buffer, args, purpose):
    """The paper's proposed mechanism, measured: do the beliefs the VAE was trained on differ from those it
    forms at test time? For each train task in SHIFT_TASKS, the belief after a stored rollout drawn from the
    task's memory window (training-style, as the VAE draws them; a second draw is the noise floor) against
    the belief after as many steps of an adaptation rollout on it (test-time: from the prior belief, actions
    as the test takes them). Own seeds: it never draws from the training RNG."""
    shift_envs = make_shift_envs(args.env, args.seed, purpose)
    beliefs = []
    for stream in ("shift-agent", "shift-floor"):
        rng = np.random.default_rng(derive_seed(args.seed, purpose, stream=stream))
        stored = [buffer.sample_trajectories(task, 1, rng) for task in SHIFT_TASKS]
        stored = as_tensors({k: np.concatenate([r[k] for r in stored]) for k in stored[0]}, args.device)
        beliefs.append(agent.encoder(stored["action"], stored["reward"], stored["next_obs"])[:, -1].cpu().numpy())
    generator = test_generator(args, purpose, "shift-agent")
    test = rollout(agent, shift_envs, args.episodes_per_task, args.device, deterministic=generator is None,
                   generator=generator)["next_belief"][:, -1]
    (train_mu, train_logvar), (floor_mu, floor_logvar), (test_mu, test_logvar) = (np.split(b, 2, axis=-1)
                                                                                  for b in (*beliefs, test))
    return dict(shift_statistics(train_mu, np.exp(train_logvar), test_mu, np.exp(test_logvar)),
                shift_floor_latents=floor_mu, shift_floor_variances=np.exp(floor_logvar))


def evaluate(agent, args, purpose, runs, buffer=None):
    """The adaptation test on fresh test envs with their own seeds (never the training RNG), and with the
    buffer the representation shift."""
    test_envs = make_test_envs(args.env, args.seed, purpose, runs)
    result = adaptation_test(agent, test_envs, runs, args.eval_episodes, args.device,
                             test_generator(args, purpose, "agent"))
    result["tasks"] = test_envs[0].test_tasks
    if buffer is not None:
        result.update(representation_shift(agent, buffer, args, purpose))
    return result


# ----------------------------------------------------------------------------- training loop
def main(argv=None):
    parser, args, checkpoint = read_arguments(argv)  # --resume and --eval-only: the recorded ones
    if args.eval_only:
        return eval_only(parser, args, checkpoint, argv)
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
    trained = (agent, optimizers, buffer, rng, envs)  # what a checkpoint holds, with the counters in `loop`
    loop = dict(iteration=0, checkpoint=0, env_steps=0, updates=0, vae_updates=0, rows=[])
    with one_line_stops(lambda: resume_hint(loop, args), training=lambda: loop["iteration"] < args.iterations) as stop:
        run_dir = start_run(parser, args, argv, checkpoint, loop, trained)
        elapsed = run_clock(loop)
        for iteration in range(loop["iteration"], args.iterations):
            # BOReL: first a random-action rollout of every train task (VAE data), then a few tasks per iteration
            if iteration == 0:
                loop["env_steps"] += sum(collect(agent, envs, tasks, buffer, args.initial_rollouts, args, True)
                                         for tasks in every_task_in_turn(len(train_tasks), len(envs)))
            tasks = rng.choice(len(train_tasks), size=args.tasks_per_iter, replace=False).tolist()
            loop["env_steps"] += collect(agent, envs, tasks, buffer, args.rollouts_per_task, args)

            losses = mean_losses([sac_update(agent, optimizers, buffer, args, rng, target_entropy)
                                  for _ in range(args.rl_updates_per_iter)])
            losses.update(mean_losses([vae_update(agent, optimizers["vae"], buffer, args, rng)
                                       for _ in range(args.vae_updates_per_iter)]))
            if not args.stale_beliefs and (iteration + 1) % args.refresh_every == 0:
                refresh_beliefs(agent, buffer, args.device)
            loop["updates"] += args.rl_updates_per_iter
            loop["vae_updates"] += args.vae_updates_per_iter
            row = dict(iteration=iteration, env_steps=loop["env_steps"], updates=loop["updates"], **elapsed(),
                       vae_updates=loop["vae_updates"], **losses)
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
    if max(args.meta_batch, args.tasks_per_iter) > num_train_tasks:
        p.error(f"--meta-batch {args.meta_batch} and --tasks-per-iter {args.tasks_per_iter} must be <= "
                f"the {num_train_tasks} train tasks of {args.env}")
    one_round = max(args.initial_rollouts, args.rollouts_per_task) * args.episodes_per_task * horizon
    if args.buffer_capacity < one_round:
        p.error(f"--buffer-capacity {args.buffer_capacity} is below one collection round of a task "
                f"({one_round} transitions): the round would evict its own data")
    if not 0 < args.gamma <= 1 or not 0 < args.tau <= 1 or not 0 <= args.kl_weight < math.inf:
        p.error("need 0 < gamma <= 1, 0 < tau <= 1 and kl-weight >= 0")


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
