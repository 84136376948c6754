"""pearl.py: the posterior and KL formulas, and tiny in-process runs that write complete run folders."""

import csv
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import pearl  # noqa: E402
from envs import ENV_NAMES, SHIFT_TASKS  # noqa: E402
from env_metric_checks import EPISODES, FINAL_RUNS, HORIZON, OBS_DIM, check_env_metrics  # noqa: E402

TINY = ["--iterations", "2", "--rl-updates-per-iter", "3", "--tasks-per-iter", "2", "--meta-batch", "2",
        "--batch-size", "8", "--context-size", "8", "--hidden", "16", "--encoder-hidden", "16",
        "--eval-every", "1", "--final-runs", "2", "--initial-episodes", "1", "--threads", "1"]


def read_progress(run_dir):
    with open(run_dir / "progress.csv") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """One tiny run per env (shared by the tests below); the MuJoCo envs' tests have one run per task and
    two episodes per run, their 200-step episodes being most of the suite's time."""
    out = tmp_path_factory.mktemp("runs")
    return {env: pearl.main(TINY + ["--env", env, "--final-runs", str(FINAL_RUNS[env]),
                                  "--eval-episodes", str(EPISODES[env]), "--out", str(out)])
            for env in ENV_NAMES}


def test_product_of_gaussians_matches_closed_form():
    mus = torch.tensor([[[1.0, -2.0], [3.0, 0.0]]])
    variances = torch.tensor([[[1.0, 4.0], [3.0, 4.0]]])
    mu, var = pearl.product_of_gaussians(mus, variances)
    # 1/var = 1/1 + 1/3 = 4/3 -> var = 0.75; mu = 0.75 * (1/1 + 3/3) = 1.5. Second dim: var 2, mu -1.
    torch.testing.assert_close(var, torch.tensor([[0.75, 2.0]]))
    torch.testing.assert_close(mu, torch.tensor([[1.5, -1.0]]))


def test_product_of_one_gaussian_is_itself():
    mu, var = pearl.product_of_gaussians(torch.tensor([[[0.3, -0.7]]]), torch.tensor([[[0.5, 2.0]]]))
    torch.testing.assert_close(mu, torch.tensor([[0.3, -0.7]]))
    torch.testing.assert_close(var, torch.tensor([[0.5, 2.0]]))


def test_kl_to_standard_normal_matches_closed_form():
    mu, var = torch.tensor([[1.0, -0.5]]), torch.tensor([[2.0, 0.25]])
    expected = sum(0.5 * (v + m * m - 1 - math.log(v)) for m, v in [(1.0, 2.0), (-0.5, 0.25)])
    torch.testing.assert_close(pearl.kl_to_standard_normal(mu, var), torch.tensor([expected]))
    assert pearl.kl_to_standard_normal(torch.zeros(1, 5), torch.ones(1, 5)).item() == 0.0


@pytest.mark.parametrize("env", ENV_NAMES)
def test_tiny_run_writes_complete_run_folder(tiny_runs, env):
    run_dir = tiny_runs[env]
    assert run_dir.name.startswith(f"{env}__pearl__short__s0__")
    config = json.loads((run_dir / "config.json").read_text())
    assert config["env"] == env and config["algo"] == "pearl" and config["alpha"] > 0
    assert {"torch", "numpy", "gymnasium", "mujoco"} <= set(config["versions"])

    rows = read_progress(run_dir)
    assert len(rows) == 2
    assert list(rows[0])[:4] == ["iteration", "env_steps", "updates", "wall_time_s"]  # the format's first columns
    for column in ["iteration", "env_steps", "updates", "wall_time_s", "cpu_time_s", "q_loss", "actor_loss", "kl"]:
        assert all(math.isfinite(float(row[column])) for row in rows), column
    for e in range(1, EPISODES[env] + 1):
        assert all(math.isfinite(float(row[f"eval_return_ep{e}"])) for row in rows)
        assert all(math.isfinite(float(row[f"eval_success_ep{e}"])) for row in rows)
    assert f"eval_return_ep{EPISODES[env] + 1}" not in rows[0]
    assert [int(r["updates"]) for r in rows] == [3, 6]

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
    assert checkpoint["model"]["actor.net.0.weight"].shape[1] == OBS_DIM[env] + latent


def test_eval_only_reproduces_stored_adaptation(tiny_runs):
    run_dir = tiny_runs["point"]
    stored = np.load(run_dir / "adaptation.npz")
    again = pearl.main(["--eval-only", str(run_dir / "model.pt"), "--final-runs", "2"])
    np.testing.assert_array_equal(again["returns"], stored["returns"])
    np.testing.assert_array_equal(again["latents"], stored["latents"])


def test_eval_only_rejects_missing_and_mismatched_checkpoints(tiny_runs, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        pearl.main(["--eval-only", str(tmp_path / "nope.pt")])
    assert exit_info.value.code == 2 and "No such file or directory" in capsys.readouterr().err

    checkpoint = torch.load(tiny_runs["point"] / "model.pt", weights_only=False)
    line = checkpoint["command_line"]
    line[line.index("--hidden") + 1] = "32"  # the stored weights are 16 wide
    torch.save(checkpoint, tmp_path / "bad.pt")
    with pytest.raises(SystemExit) as exit_info:
        pearl.main(["--eval-only", str(tmp_path / "bad.pt")])
    assert exit_info.value.code == 2 and "does not match" in capsys.readouterr().err

    torch.save({"algo": "varibad", "config": {}, "model": {}}, tmp_path / "other.pt")
    with pytest.raises(SystemExit):
        pearl.main(["--eval-only", str(tmp_path / "other.pt")])
    assert "not a pearl.py checkpoint" in capsys.readouterr().err


def test_same_seed_gives_identical_progress(tiny_runs, tmp_path):
    again = pearl.main(TINY + ["--env", "point", "--out", str(tmp_path)])
    first, second = read_progress(tiny_runs["point"]), read_progress(again)
    assert len(first) == len(second) == 2  # zip over no rows would pass vacuously
    for row_a, row_b in zip(first, second):
        for clock in ("wall_time_s", "cpu_time_s"):
            row_a.pop(clock), row_b.pop(clock)
        assert row_a == row_b


def test_bad_arguments_exit_with_usage_error(capsys):
    for argv in (["--env", "moon"], ["--memory", "no-such-mode"], ["--iterations", "0"], ["--alpha", "-1"]):
        with pytest.raises(SystemExit) as exit_info:
            pearl.main(argv)
        assert exit_info.value.code == 2
    assert "usage" in capsys.readouterr().err


def test_per_env_defaults_apply_where_no_flag_is_given():
    """The ant trains for about 3.9 CPU-hours and evaluates less often; a flag overrides any default."""
    resolved = {env: pearl.parse_args(["--env", env])[1] for env in ("point", "cheetah", "ant")}
    assert [resolved[env].iterations for env in ("point", "cheetah", "ant")] == [150, 200, 1300]
    assert [resolved[env].eval_every for env in ("point", "cheetah", "ant")] == [10, 10, 25]
    assert (resolved["point"].gamma, resolved["point"].reward_scale, resolved["ant"].gamma) == (0.9, 100.0, 0.99)
    _, flagged, _ = pearl.parse_args(["--env", "ant", "--eval-every", "5", "--iterations", "7"])
    assert (flagged.eval_every, flagged.iterations) == (5, 7)


def test_a_run_records_every_flag_and_its_help_shows_the_chosen_envs_defaults(capsys):
    """config.json's command line spells out every resolved flag, so that --resume and --eval-only re-parse
    the run exactly; `--env ant --help` shows the ant's values."""
    _, args, _ = pearl.parse_args(["--env", "ant", "--oracle"])
    again = pearl.parse_args(args.command_line)[1]
    assert vars(again) == vars(args)
    assert "--oracle" in args.command_line and "--no-dense-critic" in args.command_line
    assert args.command_line[args.command_line.index("--iterations") + 1] == "1300"
    with pytest.raises(SystemExit):
        pearl.parse_args(["--env", "ant", "--help"])
    assert "training iterations (default: 1300)" in " ".join(capsys.readouterr().out.split())


@pytest.mark.parametrize("memory", ["short", "short-all", "long"])
def test_memory_mode_sets_the_inference_window(tmp_path, memory):
    """Short: the window never holds more than one collection round of a task (2 episodes x 60 steps).
    Long: it keeps older rounds too, so it grows past that as tasks are revisited."""
    argv = TINY + ["--env", "point", "--memory", memory, "--out", str(tmp_path), "--iterations", "4",
                   "--tasks-per-iter", "40", "--rl-updates-per-iter", "1", "--eval-every", "100", "--final-runs", "1"]
    window = [int(row["inference_window_max"]) for row in read_progress(pearl.main(argv))]
    one_round = 2 * 60  # one prior + one posterior episode are inference data; the RL-only one is not
    if memory != "long":
        assert max(window) <= one_round
    else:
        assert window == sorted(window) and window[-1] > one_round + 60


def test_gru_encoder_is_order_sensitive_and_runs(tmp_path):
    """The GRU encoder reads the context in order; a tiny run with it completes."""
    run_dir = pearl.main(TINY + ["--env", "point", "--encoder", "gru", "--out", str(tmp_path)])
    assert np.isfinite(np.load(run_dir / "adaptation.npz")["latents"]).all()
    encoder = pearl.ContextEncoder(ctx_dim=7, width=8, latent_dim=5, kind="gru")
    context = torch.randn(3, 10, 7)
    mu, var = encoder(context)
    mu_reversed, _ = encoder(context.flip(1))
    assert mu.shape == (3, 5) and (var > 0).all() and not torch.allclose(mu, mu_reversed)


def test_nan_loss_stops_the_run_and_keeps_the_folder(tmp_path, monkeypatch, capsys):
    real_update = pearl.sac_update

    def update_with_nan(*args, **kwargs):
        losses = real_update(*args, **kwargs)
        return dict(losses, q_loss=float("nan"))

    monkeypatch.setattr(pearl, "sac_update", update_with_nan)
    with pytest.raises(SystemExit) as exit_info:
        pearl.main(TINY + ["--env", "point", "--out", str(tmp_path)])
    assert "non-finite q_loss at iteration 0" in str(exit_info.value.code)
    run_dir = next(tmp_path.iterdir())
    assert len(read_progress(run_dir)) == 1 and (run_dir / "config.json").is_file()


def test_oracle_feeds_the_true_task_and_trains_no_encoder(tmp_path):
    """--oracle: z is the task's parameters, zero-padded (the final test stores it as the latents), the KL
    term is 0 and the encoder keeps its initial weights."""
    run_dir = pearl.main(TINY + ["--env", "point", "--oracle", "--out", str(tmp_path)])
    result = np.load(run_dir / "adaptation.npz")
    np.testing.assert_allclose(result["latents"][..., :2], np.repeat(result["tasks"][:, None], 2, axis=1), rtol=1e-6)
    assert np.all(result["latents"][..., 2:] == 0)
    assert all(float(row["kl"]) == 0 for row in read_progress(run_dir))
    assert not any(key.startswith("shift_") for key in result.files)  # no encoder, no representation shift
    assert "eval_shift_mmd" not in read_progress(run_dir)[0]
    model = torch.load(run_dir / "model.pt", weights_only=True)
    torch.manual_seed(0)  # the training run's seed: the same initial encoder
    _, args, _ = pearl.parse_args(TINY + ["--env", "point"])
    initial = pearl.Agent(2, 2, args).encoder.state_dict()
    for key, value in initial.items():
        torch.testing.assert_close(model["model"][f"encoder.{key}"], value)


def test_oracle_needs_room_for_the_task_parameters(capsys):
    with pytest.raises(SystemExit) as exit_info:
        pearl.parse_args(["--env", "point", "--oracle", "--latent-dim", "1"])
    assert exit_info.value.code == 2 and "--latent-dim must be >= 2" in capsys.readouterr().err
