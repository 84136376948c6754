"""Both algorithm files: evaluation never changes training, and bad input fails early and clearly.

Every bad input must end with exit code 2 and a one-line argparse-style message, without a traceback
and without leaving a run folder behind (the checks run before the run folder is created).
"""

import csv
import inspect
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import pearl  # noqa: E402
import varibad  # noqa: E402

TINY = {
    pearl: ["--rl-updates-per-iter", "3", "--tasks-per-iter", "2", "--meta-batch", "2", "--batch-size", "8",
            "--context-size", "8", "--hidden", "16", "--encoder-hidden", "16", "--initial-episodes", "1"],
    varibad: ["--rl-updates-per-iter", "3", "--vae-updates-per-iter", "2", "--tasks-per-iter", "4", "--meta-batch", "2",
              "--batch-size", "8", "--vae-batch", "2", "--elbo-terms", "4", "--hidden", "16", "--encoder-hidden", "16"],
}
ALGOS = pytest.mark.parametrize("algo", [pearl, varibad], ids=["pearl", "varibad"])


def read_progress(run_dir):
    with open(run_dir / "progress.csv") as f:
        return list(csv.DictReader(f))


def tiny_run(algo, out, *extra):
    return algo.main(TINY[algo] + ["--env", "point", "--iterations", "3", "--final-runs", "1", "--threads", "1",
                                   "--out", str(out), *extra])


def expect_usage_error(algo, argv, capsys, *fragments):
    with pytest.raises(SystemExit) as exit_info:
        algo.main(argv)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2, err
    assert "Traceback" not in err and "usage:" in err
    error_lines = [line for line in err.splitlines() if "error:" in line]
    assert len(error_lines) == 1 and len(error_lines[0]) < 400, err
    for fragment in fragments:
        assert fragment in error_lines[0], error_lines[0]


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    return {algo: tiny_run(algo, out, "--iterations", "1") / "model.pt" for algo in (pearl, varibad)}


@ALGOS
def test_eval_every_does_not_change_training(algo, tmp_path):
    """Evaluation has its own envs and random numbers: the training columns and the final test are
    identical whether the run evaluates every iteration or never before the end."""
    often = tiny_run(algo, tmp_path / "often", "--eval-every", "1")
    rarely = tiny_run(algo, tmp_path / "rarely", "--eval-every", "1000")
    rows_often, rows_rarely = read_progress(often), read_progress(rarely)
    assert len(rows_often) == len(rows_rarely) == 3
    assert all(row["eval_return_ep1"] for row in rows_often) and not rows_rarely[0]["eval_return_ep1"]
    training = [c for c in rows_often[0] if not c.startswith("eval_") and c not in ("wall_time_s", "cpu_time_s")]
    assert {"q_loss", "actor_loss", "inference_window_max", "inference_age", "rl_age"} <= set(training)
    for row_often, row_rarely in zip(rows_often, rows_rarely):
        assert {c: row_often[c] for c in training} == {c: row_rarely[c] for c in training}
    assert rows_often[-1]["eval_return_ep1"] == rows_rarely[-1]["eval_return_ep1"]  # the last row evaluates in both
    a, b = np.load(often / "adaptation.npz"), np.load(rarely / "adaptation.npz")
    for key in a.files:
        np.testing.assert_array_equal(a[key], b[key])


@ALGOS
def test_sampled_test_actions_change_the_test_not_the_training(algo, tmp_path):
    """--sample-test-actions: the tests draw their actions from the policy with their own generator. The
    training is that of a mean-action run, the tests differ from its tests, a rerun repeats them exactly,
    and --eval-only --sample-test-actions on the mean-action run's model.pt gives the same final test."""
    mean = tiny_run(algo, tmp_path / "mean", "--eval-every", "2")  # periodic tests after iterations 2 and 3
    sampled = tiny_run(algo, tmp_path / "sampled", "--eval-every", "2", "--sample-test-actions")
    again = tiny_run(algo, tmp_path / "again", "--eval-every", "2", "--sample-test-actions")
    rows = [read_progress(run) for run in (mean, sampled, again)]
    assert [bool(row["eval_return_ep1"]) for row in rows[1]] == [False, True, True]
    training = [c for c in rows[0][0] if not c.startswith("eval_") and c not in ("wall_time_s", "cpu_time_s")]
    evaluation = [c for c in rows[0][0] if c.startswith("eval_")]
    for row_mean, row_sampled, row_again in zip(*rows):
        assert {c: row_mean[c] for c in training} == {c: row_sampled[c] for c in training}
        assert {c: row_sampled[c] for c in evaluation} == {c: row_again[c] for c in evaluation}
    a, b, c = (np.load(run / "adaptation.npz") for run in (mean, sampled, again))
    assert not np.array_equal(a["positions"], b["positions"])  # other actions, other paths
    for key in b.files:
        np.testing.assert_array_equal(b[key], c[key])
    retest = algo.main(["--eval-only", str(mean / "model.pt"), "--sample-test-actions"])
    for key in ("returns", "success", "positions", "latents"):
        np.testing.assert_array_equal(retest[key], b[key])
    retest = algo.main(["--eval-only", str(sampled / "model.pt"), "--no-sample-test-actions"])
    for key in ("returns", "success", "positions", "latents"):
        np.testing.assert_array_equal(retest[key], a[key])


def test_beliefs_refreshed_less_often_than_the_run_lasts_are_the_stale_ones(tmp_path):
    """--refresh-every 4 in a 3-iteration run never refreshes: the run is the --stale-beliefs run; with
    --refresh-every 2 it refreshes once and is neither."""
    rare, stale, every_2 = (read_progress(tiny_run(varibad, tmp_path / name, *flags)) for name, flags in
                            [("rare", ["--refresh-every", "4"]), ("stale", ["--stale-beliefs"]),
                             ("every_2", ["--refresh-every", "2"])])
    losses = [c for c in rare[0] if c.endswith("_loss")]
    assert [[row[c] for c in losses] for row in rare] == [[row[c] for c in losses] for row in stale]
    assert [[row[c] for c in losses] for row in every_2][:2] == [[row[c] for c in losses] for row in stale][:2]
    assert [row[c] for c in losses for row in every_2[2:]] != [row[c] for c in losses for row in stale[2:]]


@ALGOS
def test_the_ant_tests_sample_actions_and_the_record_spells_out_either_choice(algo):
    """The ant's per-env default is sampled test actions, the point robot's the mean action; the recorded
    command line says which, so that a resume or a retest of either run tests as it ran."""
    _, ant, _ = algo.parse_args(["--env", "ant"])
    _, point, _ = algo.parse_args(["--env", "point"])
    assert ant.sample_test_actions is True and "--sample-test-actions" in ant.command_line
    assert point.sample_test_actions is False and "--no-sample-test-actions" in point.command_line
    assert algo.parse_args(point.command_line + ["--env", "ant"])[1].sample_test_actions is False


@ALGOS
def test_the_course_budget_is_the_point_defaults_but_its_own_and_a_flag_still_wins(algo):
    """--budget course changes exactly COURSE_BUDGET's settings; --budget study is no flag at all; a flag typed
    beside it wins, and the recorded command line gives the same run again."""
    _, study, _ = algo.parse_args(["--env", "point"])
    _, course, _ = algo.parse_args(["--env", "point", "--budget", "course"])
    changed = {key for key in vars(study) if getattr(study, key) != getattr(course, key)} - {"command_line"}
    assert changed == set(algo.COURSE_BUDGET) | {"budget"}
    assert all(getattr(course, key) == value for key, value in algo.COURSE_BUDGET.items())
    assert vars(algo.parse_args(["--env", "point", "--budget", "study"])[1]) == vars(study)
    assert algo.parse_args(["--budget", "course", "--hidden", "32"])[1].hidden == 32
    assert vars(algo.parse_args(course.command_line)[1]) == vars(course)


@ALGOS
def test_bf16_keeps_network_outputs_fp32_and_learns_along_with_fp32(algo, tmp_path):
    """Under autocast the hidden layers are bfloat16, every output layer fp32. A bf16 run's losses stay close to
    its fp32 twin's; with autocast's weight cache (stale after the first optimizer step) they would drift apart."""
    net = algo.mlp(4, (8, 8), 2)
    with torch.autocast("cpu", torch.bfloat16):
        assert net[0](torch.ones(1, 4)).dtype == torch.bfloat16 and net(torch.ones(1, 4)).dtype == torch.float32
    extra = ["--iterations", "4", "--rl-updates-per-iter", "60", "--hidden", "64", "--batch-size", "32"]
    runs = {precision: read_progress(tiny_run(algo, tmp_path / precision, *extra, "--precision", precision))
            for precision in ("fp32", "bf16")}
    for fp32_row, bf16_row in zip(runs["fp32"], runs["bf16"]):
        assert float(bf16_row["q_loss"]) == pytest.approx(float(fp32_row["q_loss"]), rel=0.25), (fp32_row, bf16_row)


@ALGOS
@pytest.mark.parametrize("argv, fragments", [
    (["--seed", "-1"], ["--seed", "must be an integer in [0, 4294967295]"]),
    (["--seed", "18446744073709551616"], ["--seed", "must be an integer in"]),
    (["--threads", "2147483648"], ["--threads", "must be an integer in [1, 256]"]),
    (["--threads", "0"], ["--threads"]),
    (["--batch-size", "10000000000"], ["--batch-size", "[1, 8192]"]),
    (["--batch-size", "1e10"], ["--batch-size", "must be an integer in [1, 8192], got '1e10'"]),
    (["--hidden", "10000000"], ["--hidden", "[1, 4096]"]),
    (["--encoder-hidden", "10000000"], ["--encoder-hidden"]),
    (["--latent-dim", "1000000000"], ["--latent-dim", "[1, 256]"]),
    (["--final-runs", "100000000"], ["--final-runs", "[1, 200]"]),
    (["--eval-episodes", "0"], ["--eval-episodes"]),
    (["--eval-episodes", "1000000000"], ["--eval-episodes", "[1, 100]"]),
    (["--checkpoint-every", "0"], ["--checkpoint-every"]),
    (["--buffer-capacity", "100"], ["--buffer-capacity 100 is below one collection round"]),
    (["--meta-batch", "81"], ["--meta-batch 81", "80 train tasks"]),
    (["--tasks-per-iter", "200"], ["--tasks-per-iter 200", "80 train tasks"]),
    (["--env", "moon"], ["--env"]),
    (["--memory", "no-such-mode"], ["--memory"]),
    (["--gamma", "1.5"], ["gamma"]),
    (["--budget", "course", "--env", "cheetah"], ["--budget course is sized for the point robot"]),
    (["--budget", "week"], ["--budget"]),
    (["--precision", "fp16"], ["--precision"]),
], ids=["seed", "seed-2^64", "threads-2^31", "threads-0", "batch-size", "batch-size-1e10", "hidden", "encoder-hidden",
        "latent-dim", "final-runs", "eval-episodes-0", "eval-episodes-1e9", "checkpoint-every", "capacity",
        "meta-batch", "tasks-per-iter", "env", "memory", "gamma", "course-cheetah", "budget", "precision"])
def test_bad_arguments_fail_before_any_run_folder(algo, argv, fragments, tmp_path, capsys):
    out = tmp_path / "runs"
    expect_usage_error(algo, argv + ["--out", str(out)], capsys, *fragments)
    assert not out.exists()


@pytest.mark.parametrize("algo, flag, limit", [(pearl, "--context-size", 8192), (varibad, "--vae-batch", 4096)],
                         ids=["pearl", "varibad"])
def test_sizes_of_one_file_are_bounded_too(algo, flag, limit, tmp_path, capsys):
    expect_usage_error(algo, [flag, "10000000000", "--out", str(tmp_path / "runs")], capsys, flag, f"[1, {limit}]")
    assert not (tmp_path / "runs").exists()


@ALGOS
def test_networks_and_buffers_larger_than_the_memory_fail_before_any_run_folder(algo, tmp_path, capsys, monkeypatch):
    """The networks estimated on the meta device (nothing allocated), the replay buffers full, against the
    machine's memory: here 1 GiB."""
    monkeypatch.setattr(algo.os, "sysconf", {"SC_PAGE_SIZE": 4096, "SC_PHYS_PAGES": 2**18}.get)
    expect_usage_error(algo, ["--hidden", "4096", "--hidden-layers", "4", "--out", str(tmp_path / "runs")], capsys,
                       "the networks (", "need more than this machine's 1.0 GiB")
    expect_usage_error(algo, ["--buffer-capacity", "1000000", "--out", str(tmp_path / "runs")], capsys,
                       "the networks (0.0 GiB) and full replay buffers (", "GiB, --buffer-capacity) need more than")
    assert not (tmp_path / "runs").exists()
    assert algo.parse_args(["--out", str(tmp_path / "runs")])[1].hidden == 128  # the defaults fit


@ALGOS
def test_bad_out_folders_are_rejected(algo, tmp_path, capsys):
    regular = tmp_path / "a_file"
    regular.write_text("not a folder")
    expect_usage_error(algo, ["--out", str(regular)], capsys, "cannot make a run folder there (File exists)")
    dangling = tmp_path / "dangling"
    dangling.symlink_to(tmp_path / "nowhere")
    expect_usage_error(algo, ["--out", str(dangling)], capsys, "cannot make a run folder there (File exists)")
    expect_usage_error(algo, ["--out", str(regular / "below")], capsys, "(Not a directory)")
    if os.geteuid() == 0:  # root writes through permission bits; /proc refuses new folders even to root
        unwritable = Path("/proc/meta-rl-runs")
    else:
        unwritable = tmp_path / "read_only"
        unwritable.mkdir(mode=0o555)
        unwritable = unwritable / "runs"
    expect_usage_error(algo, ["--out", str(unwritable)], capsys, "cannot make a run folder there")
    expect_usage_error(algo, ["--out", str(tmp_path / ("x" * 256))], capsys, "cannot make a run folder there (File name too long)")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["a_file", "dangling"] + (["read_only"] * (os.geteuid() != 0)))


def test_dangling_out_symlink_exits_from_the_command_line(tmp_path):
    """It used to loop forever; now a subprocess ends at once with exit code 2."""
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    result = subprocess.run([sys.executable, str(ROOT / "pearl.py"), "--out", str(tmp_path / "dangling")],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "cannot make a run folder there" in result.stderr and "Traceback" not in result.stderr


@ALGOS
def test_eval_only_rejects_files_that_are_not_checkpoints(algo, checkpoints, tmp_path, capsys):
    text = tmp_path / "notes.pt"
    text.write_text("hello")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(checkpoints[algo].read_bytes()[:200])
    a_list = tmp_path / "list.pt"
    torch.save([1, 2, 3], a_list)
    code = tmp_path / "code.pt"  # a pickle that would run code if loaded without weights_only
    code.write_bytes(pickle.dumps(print, protocol=2))
    no_record = tmp_path / "no_record.pt"
    torch.save({"algo": algo.__name__, "model": {}}, no_record)
    for path, fragment in [(text, "not a readable checkpoint"), (truncated, "not a readable checkpoint"),
                           (code, "not a readable checkpoint"), (a_list, f"not a {algo.__name__}.py checkpoint"),
                           (no_record, f"not a {algo.__name__}.py checkpoint"), (tmp_path, ": Is a directory"),
                           (tmp_path / ("x" * 256), ": File name too long")]:
        expect_usage_error(algo, ["--eval-only", str(path)], capsys, fragment)
    # The recorded command line is parsed like a typed one: an edited record fails as the typed flag would.
    for flag, value, fragment in [("--hidden", "32", "does not match the network"),
                                  ("--latent-dim", "5.0", "--latent-dim: must be an integer"),
                                  ("--alpha", "0.0", "--alpha: must be a number in (0, 1e6]"), ("--env", "moon", "--env"),
                                  ("--eval-episodes", "0", "--eval-episodes"), ("--seed", "-1", "--seed"),
                                  ("--meta-batch", "81", "80 train tasks")]:
        edited = torch.load(checkpoints[algo], weights_only=True)
        line = edited["command_line"]
        line[line.index(flag) + 1] = value
        torch.save(edited, tmp_path / "edited.pt")
        expect_usage_error(algo, ["--eval-only", str(tmp_path / "edited.pt")], capsys, fragment)


@ALGOS
def test_eval_only_names_the_training_flags_it_would_ignore(algo, checkpoints, capsys):
    expect_usage_error(algo, ["--eval-only", str(checkpoints[algo]), "--env", "cheetah"], capsys, "--env")
    expect_usage_error(algo, ["--eval-only", str(checkpoints[algo]), "--seed", "3", "--autotune"], capsys,
                       "--seed", "--autotune")


@ALGOS
def test_eval_only_prints_the_file_it_wrote(algo, checkpoints, capsys):
    result = algo.main(["--eval-only", str(checkpoints[algo]), "--final-runs", "1", "--threads", "1"])
    written = [line.split(" ", 1)[1] for line in capsys.readouterr().out.splitlines() if line.startswith("wrote ")]
    assert len(written) == 1 and Path(written[0]).parent.parent == checkpoints[algo].parent.parent  # a new run folder
    np.testing.assert_array_equal(np.load(written[0])["returns"], result["returns"])


def test_posterior_episodes_without_prior_episodes_start_from_the_prior(tmp_path):
    """Short memory, no prior episodes: the first posterior episode of a round has no context yet, so it
    uses z ~ prior (oyster starts every collection from the prior) instead of crashing."""
    run_dir = tiny_run(pearl, tmp_path, "--memory", "short", "--prior-episodes", "0", "--posterior-episodes", "2",
                       "--rl-episodes", "0", "--iterations", "2")
    assert len(read_progress(run_dir)) == 2


@ALGOS
def test_help_shows_defaults_and_the_per_env_table(algo, capsys):
    with pytest.raises(SystemExit):
        algo.main(["--help"])
    text = capsys.readouterr().out
    assert "(default: 0.005)" in text and "cheetah" in text and "training iterations (default: " in text
    assert "run seed (tune on >= 100; study seeds 0-9) (default: 0)" in " ".join(text.split())  # 0 is shown too
    assert "torch CPU threads (tests/benchmark.py busy) (default: 1)" in " ".join(text.split())
    assert "short-all" in text
    parser, _, _ = algo.parse_args([])  # every flag has a help string
    assert all(action.help for action in parser._actions), [a.dest for a in parser._actions if not a.help]


@ALGOS
def test_run_prints_its_resolved_config(algo, tmp_path, capsys):
    tiny_run(algo, tmp_path, "--iterations", "1")
    out = capsys.readouterr().out
    assert out.startswith("config: env=point memory=") and " rl_updates_per_iter=3 " in " ".join(out.split())
    config = out[:out.index("\niter 1/1")].splitlines()
    assert 3 <= len(config) <= 12 and max(map(len, config)) <= 120, config  # grouped over a few lines


def test_the_shared_plumbing_is_identical_in_both_files():
    """Everything after the plumbing banner is the same text in pearl.py and varibad.py."""
    banner = "# ============================================================================= plumbing"
    tails = [(ROOT / name).read_text().split(banner) for name in ("pearl.py", "varibad.py")]
    assert all(len(parts) == 2 for parts in tails)
    assert tails[0][1] == tails[1][1]
    for name in ("write_atomically", "Run", "resolve", "eval_only"):
        assert inspect.getsource(getattr(pearl, name)) == inspect.getsource(getattr(varibad, name))
