"""varibad.py: the KL formula, the belief across a BAMDP rollout, the ELBO, and tiny in-process runs."""

import csv
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import varibad  # noqa: E402
from buffers import MultiTaskBuffer  # noqa: E402
from envs import ENV_NAMES, SHIFT_TASKS, make_env  # noqa: E402
from env_metric_checks import EPISODES, FINAL_RUNS, HORIZON, OBS_DIM, check_env_metrics  # noqa: E402

TINY = ["--iterations", "2", "--rl-updates-per-iter", "3", "--vae-updates-per-iter", "2", "--tasks-per-iter", "10",
        "--meta-batch", "2", "--batch-size", "8", "--vae-batch", "2", "--elbo-terms", "4", "--hidden", "16",
        "--encoder-hidden", "16", "--eval-every", "1", "--final-runs", "2", "--threads", "1"]


def read_progress(run_dir):
    with open(run_dir / "progress.csv") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """One tiny run per env (shared by the tests below); the MuJoCo envs' tests have one run per task and
    two episodes per run, their 200-step episodes being most of the suite's time."""
    out = tmp_path_factory.mktemp("runs")
    return {env: varibad.main(TINY + ["--env", env, "--final-runs", str(FINAL_RUNS[env]),
                                  "--eval-episodes", str(EPISODES[env]), "--out", str(out)])
            for env in ENV_NAMES}


def small_agent(obs_dim=2, act_dim=2):
    _, args, _ = varibad.parse_args(["--hidden", "32", "--encoder-hidden", "32"])
    torch.manual_seed(0)
    return varibad.Agent(obs_dim, act_dim, args)


def test_gaussian_kl_matches_closed_form():
    mu_q, var_q, mu_p, var_p = 0.5, 2.0, -1.0, 0.5
    expected = 0.5 * (math.log(var_p / var_q) + (var_q + (mu_q - mu_p) ** 2) / var_p - 1)
    got = varibad.gaussian_kl(torch.tensor([[mu_q]]), torch.tensor([[math.log(var_q)]]),
                              torch.tensor([[mu_p]]), torch.tensor([[math.log(var_p)]]))
    torch.testing.assert_close(got, torch.tensor([expected]))
    same = varibad.gaussian_kl(torch.ones(1, 5), torch.zeros(1, 5), torch.ones(1, 5), torch.zeros(1, 5))
    assert same.item() == 0.0


def test_belief_is_carried_across_episodes_and_reset_between_rollouts(monkeypatch):
    """Record the hidden state the encoder receives at every step of two 2-episode rollouts."""
    agent = small_agent()
    seen, original_step = [], agent.encoder.step

    def recording_step(hidden, action, reward, next_obs):
        new_hidden = original_step(hidden, action, reward, next_obs)
        seen.append((hidden.clone(), new_hidden.clone()))
        return new_hidden

    monkeypatch.setattr(agent.encoder, "step", recording_step)
    envs = [make_env("point", seed=0)]
    first = varibad.rollout(agent, envs, num_episodes=2, device="cpu")
    varibad.rollout(agent, envs, num_episodes=2, device="cpu")
    horizon = envs[0].max_episode_steps
    assert len(seen) == 4 * horizon
    assert torch.all(seen[0][0] == 0)  # a rollout starts at the prior (zero hidden state)
    # Episode 2 starts from the hidden state episode 1 ended with (not reset at the episode boundary).
    assert torch.equal(seen[horizon][0], seen[horizon - 1][1]) and seen[horizon][0].abs().sum() > 0
    assert torch.all(seen[2 * horizon][0] == 0)  # the next rollout is reset to the prior
    # The stored belief at the first step of episode 2 is the belief after the last step of episode 1.
    np.testing.assert_array_equal(first["belief"][0, horizon], first["next_belief"][0, horizon - 1])
    np.testing.assert_allclose(first["belief"][0, 0], agent.encoder.belief(torch.zeros(1, 32))[0].detach())


def test_stepwise_beliefs_match_the_sequence_encoder():
    """The belief stored at collection time (GRU stepped per transition) equals the ELBO's sequence pass."""
    agent = small_agent()
    data = varibad.rollout(agent, [make_env("point", seed=1)], num_episodes=2, device="cpu")
    tensors = varibad.as_tensors(data, "cpu")
    with torch.no_grad():
        beliefs = agent.encoder(tensors["action"], tensors["reward"], tensors["next_obs"])
    np.testing.assert_allclose(beliefs[0, 1:].numpy(), data["next_belief"][0], atol=1e-5)
    np.testing.assert_allclose(beliefs[0, :-1].numpy(), data["belief"][0], atol=1e-5)


def test_refresh_beliefs_recomputes_stored_beliefs_with_the_current_encoder():
    """After the encoder changes, refresh_beliefs makes every stored belief the new encoder's belief."""
    agent = small_agent()
    buffer = MultiTaskBuffer(2, memory="short")
    envs = [make_env("point", seed=0), make_env("point", seed=1)]
    _, args, _ = varibad.parse_args(["--env", "point"])
    for _ in range(2):
        varibad.collect(agent, envs, [0, 1], buffer, 1, args)
    with torch.no_grad():
        for p in agent.encoder.parameters():
            p.add_(0.1 * torch.randn_like(p))
    stale = buffer.sample_transitions(0, 200, np.random.default_rng(0))
    varibad.refresh_beliefs(agent, buffer, "cpu")
    for task in range(2):
        storage = buffer.tasks[task]
        data = varibad.as_tensors({k: v[:storage.size].reshape(2, 120, -1) for k, v in storage.arrays.items()}, "cpu")
        with torch.no_grad():
            beliefs = agent.encoder(data["action"], data["reward"][..., 0], data["next_obs"]).numpy()
        np.testing.assert_allclose(storage.arrays["belief"][:240].reshape(2, 120, -1), beliefs[:, :-1], atol=1e-5)
        np.testing.assert_allclose(storage.arrays["next_belief"][:240].reshape(2, 120, -1), beliefs[:, 1:], atol=1e-5)
    fresh = buffer.sample_transitions(0, 200, np.random.default_rng(0))
    assert np.abs(fresh["belief"] - stale["belief"]).max() > 1e-3  # the stored beliefs did change
    np.testing.assert_array_equal(fresh["reward"], stale["reward"])  # and nothing else did


def test_elbo_is_finite_and_decreases_on_a_fixed_batch():
    """Toy task: random-action rollouts of the dense point robot for 4 goals; 300 ELBO steps."""
    agent = small_agent()
    buffer = MultiTaskBuffer(4, memory="long")
    envs = [make_env("point-dense", seed=i) for i in range(4)]
    _, args, _ = varibad.parse_args(["--episodes-per-task", "1"])
    varibad.collect(agent, envs, [0, 1, 2, 3], buffer, 1, args, random_actions=True)
    rng = np.random.default_rng(0)
    batch = varibad.as_tensors({k: np.concatenate([buffer.sample_trajectories(t, 2, rng)[k] for t in range(4)])
                                for k in ("obs", "action", "reward", "next_obs")}, "cpu")
    optimizer = torch.optim.Adam(list(agent.encoder.parameters()) + list(agent.decoder.parameters()), lr=1e-3)
    losses = []
    for _ in range(300):
        loss, reconstruction, kl = varibad.elbo_loss(agent, batch, elbo_terms=10, kl_weight=0.1, rng=rng)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
        assert math.isfinite(loss.item()) and math.isfinite(kl.item())
    assert np.mean(losses[-20:]) < 0.5 * np.mean(losses[:20])


@pytest.mark.parametrize("env", ENV_NAMES)
def test_tiny_run_writes_complete_run_folder(tiny_runs, env):
    run_dir = tiny_runs[env]
    assert run_dir.name.startswith(f"{env}__varibad__long__s0__")
    config = json.loads((run_dir / "config.json").read_text())
    assert config["env"] == env and config["algo"] == "varibad" and config["alpha"] > 0
    assert {"torch", "numpy", "gymnasium", "mujoco"} <= set(config["versions"])

    rows = read_progress(run_dir)
    assert len(rows) == 2
    assert list(rows[0])[:4] == ["iteration", "env_steps", "updates", "wall_time_s"]  # the format's first columns
    for column in ["iteration", "env_steps", "updates", "wall_time_s", "cpu_time_s", "q_loss", "actor_loss", "elbo_loss"]:
        assert all(math.isfinite(float(row[column])) for row in rows), column
    for e in range(1, EPISODES[env] + 1):
        assert all(math.isfinite(float(row[f"eval_return_ep{e}"])) for row in rows)
        assert all(math.isfinite(float(row[f"eval_success_ep{e}"])) for row in rows)
    assert f"eval_return_ep{EPISODES[env] + 1}" not in rows[0]
    assert [int(r["updates"]) for r in rows] == [3, 6] and [int(r["vae_updates"]) for r in rows] == [2, 4]
    # 80 (100) random rollouts at iteration 0, then 10 per iteration, each of 2 episodes of H steps.
    num_train = 100 if env == "cheetah" else 80
    assert int(rows[-1]["env_steps"]) == (num_train + 2 * 10) * 2 * HORIZON[env]

    result = np.load(run_dir / "adaptation.npz")
    tasks, runs, episodes, latent = 20, FINAL_RUNS[env], EPISODES[env], 5
    assert result["returns"].shape == (tasks, runs, episodes)
    assert result["success"].shape == (tasks, runs, episodes)
    assert result["latents"].shape == result["latent_variances"].shape == (tasks, runs, latent)
    shift_tasks = len(SHIFT_TASKS)  # the representation shift's latents per train task (analyze.py measures it)
    assert result["shift_tasks"].tolist() == list(SHIFT_TASKS)
    for key in ("shift_train_latents", "shift_train_variances", "shift_test_latents", "shift_test_variances",
                "shift_floor_latents", "shift_floor_variances"):
        assert result[key].shape == (shift_tasks, latent), key
    assert result["tasks"].shape == (tasks, 1 if env == "cheetah" else 2)
    assert result["positions"].shape == (tasks, runs, episodes, HORIZON[env], 2)
    assert all(np.isfinite(result[key]).all() for key in result.files)
    assert set(np.unique(result["success"])) <= {0.0, 1.0}
    check_env_metrics(env, result, rows)
    checkpoint = torch.load(run_dir / "model.pt", weights_only=False)
    assert checkpoint["model"]["actor.net.0.weight"].shape[1] == OBS_DIM[env] + 2 * latent


def test_eval_only_reproduces_stored_adaptation(tiny_runs):
    run_dir = tiny_runs["point"]
    stored = np.load(run_dir / "adaptation.npz")
    again = varibad.main(["--eval-only", str(run_dir / "model.pt")])
    np.testing.assert_array_equal(again["returns"], stored["returns"])
    np.testing.assert_array_equal(again["latents"], stored["latents"])


def test_eval_only_rejects_missing_and_mismatched_checkpoints(tiny_runs, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        varibad.main(["--eval-only", str(tmp_path / "nope.pt")])
    assert exit_info.value.code == 2 and "No such file or directory" in capsys.readouterr().err

    checkpoint = torch.load(tiny_runs["point"] / "model.pt", weights_only=False)
    line = checkpoint["command_line"]
    line[line.index("--latent-dim") + 1] = "3"  # the stored weights have latent 5
    torch.save(checkpoint, tmp_path / "bad.pt")
    with pytest.raises(SystemExit) as exit_info:
        varibad.main(["--eval-only", str(tmp_path / "bad.pt")])
    assert exit_info.value.code == 2 and "does not match" in capsys.readouterr().err

    torch.save({"algo": "pearl", "config": {}, "model": {}}, tmp_path / "other.pt")
    with pytest.raises(SystemExit):
        varibad.main(["--eval-only", str(tmp_path / "other.pt")])
    assert "not a varibad.py checkpoint" in capsys.readouterr().err


def test_same_seed_gives_identical_progress(tiny_runs, tmp_path):
    again = varibad.main(TINY + ["--env", "point", "--out", str(tmp_path)])
    first, second = read_progress(tiny_runs["point"]), read_progress(again)
    assert len(first) == len(second) == 2  # zip over no rows would pass vacuously
    for row_a, row_b in zip(first, second):
        for clock in ("wall_time_s", "cpu_time_s"):
            row_a.pop(clock), row_b.pop(clock)
        assert row_a == row_b


def test_bad_arguments_exit_with_usage_error(capsys):
    for argv in (["--env", "moon"], ["--memory", "no-such-mode"], ["--elbo-terms", "-1"], ["--alpha", "0"]):
        with pytest.raises(SystemExit) as exit_info:
            varibad.main(argv)
        assert exit_info.value.code == 2
    assert "usage" in capsys.readouterr().err


def test_per_env_defaults_apply_where_no_flag_is_given():
    """The ant collects 10 tasks an iteration and refreshes its beliefs every 10 iterations; a flag
    overrides any default."""
    resolved = {env: varibad.parse_args(["--env", env])[1] for env in ("point", "cheetah", "ant")}
    assert [resolved[env].tasks_per_iter for env in ("point", "cheetah", "ant")] == [5, 3, 10]
    assert [resolved[env].refresh_every for env in ("point", "cheetah", "ant")] == [1, 1, 10]
    assert (resolved["point"].eval_every, resolved["ant"].iterations) == (10, 1100)
    _, flagged, _ = varibad.parse_args(["--env", "ant", "--autotune", "--batch-size", "64"])
    assert (flagged.autotune, flagged.batch_size) == (True, 64)
    _, flagged, _ = varibad.parse_args(["--env", "point", "--autotune"])
    assert flagged.autotune is True


@pytest.mark.parametrize("memory", ["short", "short-all", "long"])
def test_memory_mode_sets_the_vae_window(tmp_path, memory):
    """Short: the VAE window of a task is its latest rollout (2 episodes x 60 steps); long: all of them."""
    argv = TINY + ["--env", "point", "--memory", memory, "--out", str(tmp_path), "--iterations", "4",
                   "--tasks-per-iter", "40", "--rl-updates-per-iter", "1", "--vae-updates-per-iter", "1",
                   "--eval-every", "100", "--final-runs", "1"]
    window = [int(row["inference_window_max"]) for row in read_progress(varibad.main(argv))]
    one_rollout = 2 * 60
    if memory != "long":
        assert max(window) == one_rollout
    else:
        assert window == sorted(window) and window[-1] > 2 * one_rollout


def test_nan_loss_stops_the_run_and_keeps_the_folder(tmp_path, monkeypatch):
    real_update = varibad.vae_update

    def update_with_nan(*args, **kwargs):
        return dict(real_update(*args, **kwargs), elbo_loss=float("nan"))

    monkeypatch.setattr(varibad, "vae_update", update_with_nan)
    with pytest.raises(SystemExit) as exit_info:
        varibad.main(TINY + ["--env", "point", "--out", str(tmp_path)])
    assert "non-finite elbo_loss at iteration 0" in str(exit_info.value.code)
    run_dir = next(tmp_path.iterdir())
    assert len(read_progress(run_dir)) == 1 and (run_dir / "config.json").is_file()
