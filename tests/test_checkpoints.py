"""Both algorithm files: checkpoints, --resume, Ctrl-C / SIGTERM and a full disk.

A run killed between two checkpoints and resumed is identical to the same run left alone (every
progress.csv column but the clocks, every adaptation.npz array); a signal ends a run after its iteration,
checkpointed, and signals and failed writes end with one line.
"""

import csv
import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import pearl  # noqa: E402
import varibad  # noqa: E402

# Small enough for seconds, large enough that one iteration outlasts the polling below.
SMALL = {
    pearl: ["--rl-updates-per-iter", "20", "--tasks-per-iter", "2", "--meta-batch", "2", "--batch-size", "16",
            "--context-size", "16", "--hidden", "16", "--encoder-hidden", "16", "--initial-episodes", "1"],
    varibad: ["--rl-updates-per-iter", "20", "--vae-updates-per-iter", "4", "--tasks-per-iter", "4",
              "--meta-batch", "2", "--batch-size", "16", "--vae-batch", "4", "--elbo-terms", "4", "--hidden", "16",
              "--encoder-hidden", "16"],
}
ALGOS = pytest.mark.parametrize("algo", [pearl, varibad], ids=["pearl", "varibad"])
pytestmark = pytest.mark.slow  # subprocesses, signals and resumes: the slow part of the suite


def argv(algo, out, iterations, *extra):
    return SMALL[algo] + ["--env", "point", "--iterations", str(iterations), "--eval-every", "2", "--final-runs", "1",
                          "--checkpoint-every", "3", "--threads", "1", "--out", str(out), *extra]


def read_progress(run_dir):
    with open(run_dir / "progress.csv", newline="") as f:
        return list(csv.DictReader(f))


def assert_same_npz(path_a, path_b):
    with np.load(path_a) as a, np.load(path_b) as b:
        assert sorted(a.files) == sorted(b.files)
        for key in a.files:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def assert_same_run(a, b):
    """Every progress.csv column but the clocks, and every adaptation.npz array, are identical."""
    rows_a, rows_b = read_progress(a), read_progress(b)
    assert [r["iteration"] for r in rows_b] == [str(i) for i in range(len(rows_a))]  # no row twice, none missing
    assert list(rows_a[0]) == list(rows_b[0])
    for row_a, row_b in zip(rows_a, rows_b):
        clocks = {"wall_time_s", "cpu_time_s"}
        assert {k: v for k, v in row_a.items() if k not in clocks} == {k: v for k, v in row_b.items() if k not in clocks}
    assert_same_npz(a / "adaptation.npz", b / "adaptation.npz")


def default_signals():
    """A test's run sees Ctrl-C and hang-ups even where the suite runs in the background or under nohup."""
    for signum in (signal.SIGINT, signal.SIGHUP):
        signal.signal(signum, signal.SIG_DFL)


def start(algo, *args, preexec_fn=default_signals):
    return subprocess.Popen([sys.executable, str(ROOT / f"{algo.__name__}.py"), *args], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, preexec_fn=preexec_fn)


def wait_for_rows(process, out, n, timeout=300):
    """Poll until the run's progress.csv has n rows (it is rewritten atomically, so it always parses)."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        folders = list(out.glob("*/progress.csv"))
        if folders and len(read_progress(folders[0].parent)) >= n:
            return folders[0].parent
        assert process.poll() is None, process.stderr.read()
        time.sleep(0.01)
    raise AssertionError(f"no {n} rows after {timeout} s")


@ALGOS
def test_a_run_killed_between_checkpoints_resumes_to_the_same_numbers(algo, tmp_path):
    straight = algo.main(argv(algo, tmp_path / "straight", 8))
    process = start(algo, *argv(algo, tmp_path / "killed", 8))
    run_dir = wait_for_rows(process, tmp_path / "killed", 5)  # checkpoint after 3 rows, the next after 6
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=60)
    checkpoint = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    rows_at_kill = len(read_progress(run_dir))
    assert checkpoint["loop"]["iteration"] == 3 and rows_at_kill in (5, 6), rows_at_kill
    assert not (run_dir / "adaptation.npz").exists() and not list(run_dir.glob(".*.tmp"))

    resumed = algo.main(["--resume", str(run_dir)])
    assert resumed == run_dir
    assert_same_run(straight, resumed)
    assert (run_dir / "model.pt").is_file()
    for clock in ("wall_time_s", "cpu_time_s"):  # the resumed clocks go on from the checkpoint's last row
        values = [float(row[clock]) for row in read_progress(run_dir)]
        assert values == sorted(values) and values[-1] > 0, (clock, values)


@ALGOS
def test_a_resume_on_other_threads_says_so_and_config_json_records_it(algo, tmp_path, capsys):
    """Another --threads sums in another order: asked for on the resume, it is said and recorded for analyze.py
    (which calls such a run not bit-reproducible). The run's own --threads records nothing, a later plain resume
    keeps the record, and a record that never reached a checkpoint (a crash) is dropped by the next resume."""
    process = start(algo, *argv(algo, tmp_path / "runs", 9))
    run_dir = wait_for_rows(process, tmp_path / "runs", 4)  # checkpoints after 3, 6 and 9 rows
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=60)
    copies = {name: Path(shutil.copytree(run_dir, tmp_path / name / run_dir.name)) for name in ("crash", "stop", "same")}

    def records(folder):
        return json.loads((folder / "config.json").read_text()).get("resumed_on_other_threads")

    capsys.readouterr()
    algo.main(["--resume", str(run_dir), "--threads", "2"])
    out = capsys.readouterr().out
    assert "--threads 2, the run so far 1: after iteration 3 it is not bit-identical" in out, out
    assert records(run_dir) == [{"after": 3, "threads": 2}] and (run_dir / "model.pt").is_file()
    assert json.loads((run_dir / "config.json").read_text())["threads"] == 1  # the first segment's
    assert "--threads 2" in " ".join(torch.load(run_dir / "checkpoint.pt", weights_only=True)["command_line"])

    crashed = start(algo, "--resume", str(copies["crash"]), "--threads", "2")
    while not records(copies["crash"]):
        assert crashed.poll() is None, crashed.stderr.read()
        time.sleep(0.01)
    crashed.send_signal(signal.SIGKILL)  # before its first checkpoint: the checkpoint still holds 1 thread
    crashed.wait(timeout=60)
    assert torch.load(copies["crash"] / "checkpoint.pt", weights_only=True)["loop"]["iteration"] == 3
    algo.main(["--resume", str(copies["crash"])])
    assert "bit-identical" not in capsys.readouterr().out and not records(copies["crash"])

    stopped = start(algo, "--resume", str(copies["stop"]), "--threads", "2")
    wait_for_rows(stopped, tmp_path / "stop", 7)  # past the checkpoint after 6, which holds 2 threads
    stopped.send_signal(signal.SIGTERM)
    assert stopped.wait(timeout=120) == 143
    algo.main(["--resume", str(copies["stop"])])  # goes on at 2 threads: nothing new to record
    assert "bit-identical" not in capsys.readouterr().out and records(copies["stop"]) == [{"after": 3, "threads": 2}]

    algo.main(["--resume", str(copies["same"]), "--threads", "1"])
    assert "bit-identical" not in capsys.readouterr().out and records(copies["same"]) is None
    (copies["same"] / "model.pt").unlink()
    (copies["same"] / "config.json").write_text("[]")  # hand-edited: a record cannot go there, in one line
    with pytest.raises(SystemExit) as stop:
        algo.main(["--resume", str(copies["same"]), "--threads", "2"])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "config.json cannot record --threads (AttributeError)" in err, err


@ALGOS
def test_resume_takes_no_other_flag_but_threads(algo, tmp_path, capsys):
    run_dir = algo.main(argv(algo, tmp_path, 2))
    for extra, fragment in [(["--seed", "3"], "--seed would be ignored (it takes --threads)"),
                            (["--lr", "0.1", "--env", "ant"], "--lr, --env"), (["--threads", "2"], "is finished"),
                            (["--iterations", "4"], "--iterations would be ignored"), ([], "is finished"),
                            (["--eval-only", str(run_dir / "model.pt")], "--eval-only would be ignored")]:
        with pytest.raises(SystemExit) as stop:
            algo.main(["--resume", str(run_dir), *extra])
        err = capsys.readouterr().err
        assert stop.value.code == 2 and fragment in err and "Traceback" not in err, err
    (run_dir / "checkpoint.pt").write_bytes(b"not a checkpoint")
    (run_dir / "model.pt").unlink()
    with pytest.raises(SystemExit) as stop:
        algo.main(["--resume", str(run_dir)])
    assert stop.value.code == 2 and "not a readable checkpoint" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop:
        algo.main(["--resume", str(tmp_path / "nowhere")])
    assert stop.value.code == 2 and "No such file or directory" in capsys.readouterr().err


@pytest.mark.parametrize("algo, signum, code", [(pearl, signal.SIGINT, 130), (varibad, signal.SIGTERM, 143),
                                               (pearl, signal.SIGHUP, 129)],
                         ids=["pearl-ctrl-c", "varibad-sigterm", "pearl-closed-terminal"])
def test_a_signal_ends_the_run_after_its_iteration_and_it_resumes_to_the_same_numbers(algo, signum, code, tmp_path):
    """The signal is noted; the run ends after the iteration it is in, with a checkpoint of that iteration, and
    one line naming the resume command: nothing is redone, and the resumed run equals the run left alone."""
    straight = algo.main(argv(algo, tmp_path / "straight", 8))
    process = start(algo, *argv(algo, tmp_path / "stopped", 8))
    run_dir = wait_for_rows(process, tmp_path / "stopped", 4)  # periodic checkpoints after 3 rows and 6
    process.send_signal(signum)
    err = process.communicate(timeout=120)[1]
    lines = [line for line in err.splitlines() if line.strip()]
    name, rows = signal.Signals(signum).name, len(read_progress(run_dir))
    assert process.returncode == code and "Traceback" not in err, err
    assert len(lines) == 2 and lines[0].startswith(f"{name}: stopping after this iteration, with a checkpoint"), err
    assert lines[1].startswith(f"interrupted by {name}; stopped after {rows} of 8 iterations; "), err
    assert f"last checkpoint after {rows}; resume with: python {algo.__name__}.py --resume {run_dir}" in lines[1]
    assert torch.load(run_dir / "checkpoint.pt", weights_only=True)["loop"]["iteration"] == rows and 4 <= rows < 8
    assert_same_run(straight, algo.main(["--resume", str(run_dir)]))


def test_a_second_signal_stops_at_once(tmp_path):
    """A second signal does not wait for the iteration: the run ends at its last checkpoint, here none yet."""
    slow = ["--checkpoint-every", "100", "--rl-updates-per-iter", "1500"]  # seconds per iteration
    process = start(pearl, *argv(pearl, tmp_path, 40, *slow))
    run_dir = wait_for_rows(process, tmp_path, 1)
    process.send_signal(signal.SIGTERM)
    assert process.stderr.readline().startswith("SIGTERM: stopping after this iteration")
    process.send_signal(signal.SIGINT)
    err = process.communicate(timeout=120)[1]
    assert process.returncode == 130 and "no checkpoint (one every 100 iterations): start it again" in err
    assert len(read_progress(run_dir)) == 1 and not (run_dir / "checkpoint.pt").exists()


@ALGOS
def test_a_ctrl_c_while_torch_imports_ends_quietly(algo, tmp_path):
    """Importing torch takes seconds, before any handler of the run's: a Ctrl-C then ends the process as Ctrl-C
    ends any program (exit 130), with no traceback and nothing written. sitecustomize makes it deterministic:
    the process signals itself when it starts importing torch."""
    (tmp_path / "sitecustomize.py").write_text(
        "import os, signal, sys\n"
        "class CtrlC:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'torch':\n"
        "            os.kill(os.getpid(), signal.SIGINT)\n"
        "sys.meta_path.insert(0, CtrlC())\n")
    env = dict(os.environ, PYTHONPATH=str(tmp_path))
    result = subprocess.run([sys.executable, f"{algo.__name__}.py", "--out", str(tmp_path / "runs")], cwd=ROOT,
                            env=env, capture_output=True, text=True, timeout=120, preexec_fn=default_signals)
    assert result.returncode == -signal.SIGINT and result.stderr == "", result.stderr
    assert not (tmp_path / "runs").exists()


@ALGOS
def test_a_full_disk_leaves_the_last_checkpoint_usable(algo, tmp_path, capsys):
    """/dev/full answers every write with ENOSPC: the final test's temporary file is pointed at it, in a run
    whose final test is still to be written (its last checkpoint is on disk)."""
    run_dir = algo.main(argv(algo, tmp_path / "full", 2))
    (run_dir / "adaptation.npz").unlink()
    (run_dir / "model.pt").unlink()
    (run_dir / f".adaptation.npz.{os.getpid()}.tmp").symlink_to("/dev/full")
    with pytest.raises(SystemExit) as stop:
        algo.main(["--resume", str(run_dir)])
    err_lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert stop.value.code == 1 and len(err_lines) == 1, err_lines
    assert err_lines[0].startswith(f"error: no space left on the device writing {run_dir / 'adaptation.npz'}; ")
    assert "resume with" in err_lines[0]
    assert not (run_dir / "adaptation.npz").exists() and not (run_dir / "model.pt").exists()
    assert not (run_dir / f".adaptation.npz.{os.getpid()}.tmp").exists(), "the temporary file is removed"
    assert algo.main(["--resume", str(run_dir)]) == run_dir  # the final test from the last checkpoint
    assert_same_run(algo.main(argv(algo, tmp_path / "straight", 2)), run_dir)


@ALGOS
def test_a_divergent_run_stops_before_it_evaluates(algo, tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        algo.main(argv(algo, tmp_path, 2, "--lr", "1e6", "--eval-every", "1"))
    message = str(stop.value.code)
    assert message.startswith("error: non-finite ") and "at iteration 0; stopping" in message
    run_dir = next(tmp_path.iterdir())
    rows = read_progress(run_dir)
    assert len(rows) == 1 and "eval_return_ep1" not in rows[0]  # logged, but not evaluated


@ALGOS
def test_eval_only_out_writes_a_run_folder_that_analyze_reads(algo, tmp_path):
    import analyze

    run_dir = algo.main(argv(algo, tmp_path / "train", 2))
    result = algo.main(["--eval-only", str(run_dir / "checkpoint.pt"), "--out", str(tmp_path / "retest"),
                        "--final-runs", "2"])
    (retest,) = (tmp_path / "retest").iterdir()
    assert read_progress(retest) == read_progress(run_dir)
    (loaded,), skipped = analyze.load_runs(tmp_path / "retest")
    assert not skipped and loaded["adaptation"]["returns"].shape == (20, 2, 5)
    np.testing.assert_array_equal(loaded["adaptation"]["returns"], result["returns"])


def test_checkpoint_holds_every_generator_and_loads_safely(tmp_path):
    run_dir = pearl.main(argv(pearl, tmp_path, 2))
    checkpoint = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert set(checkpoint) == {"algo", "command_line", "config", "model", "loop", "optimizers", "buffer", "rng"}
    assert set(checkpoint["rng"]) == {"numpy", "torch", "cuda", "envs"} and len(checkpoint["rng"]["envs"]) == 2
    assert set(checkpoint["optimizers"]) == {"critic_and_encoder", "actor", "alpha"}
    assert checkpoint["loop"]["iteration"] == 2 and len(checkpoint["loop"]["rows"]) == 2
    assert not [p for p in os.listdir(run_dir) if p.endswith(".tmp")]


@ALGOS
def test_how_often_a_run_checkpoints_never_changes_it(algo, tmp_path):
    often = algo.main(argv(algo, tmp_path / "often", 4, "--checkpoint-every", "1"))
    rarely = algo.main(argv(algo, tmp_path / "rarely", 4, "--checkpoint-every", "1000"))
    assert_same_run(often, rarely)


@ALGOS
def test_a_failed_start_restores_the_signal_handlers(algo, tmp_path, capsys):
    """A run that cannot start (here: --out is a file) ends in one line and leaves Ctrl-C as it was."""
    (tmp_path / "a_file").write_text("")
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(SystemExit) as stop:
        algo.main(argv(algo, tmp_path / "a_file", 2))
    assert stop.value.code == 2 and "cannot make a run folder there" in capsys.readouterr().err
    assert signal.getsignal(signal.SIGINT) is before


def stopped_run(out):
    """A pearl run of 8 iterations stopped by SIGTERM after its first rows: a checkpoint, no final test."""
    process = start(pearl, *argv(pearl, out, 8))
    run_dir = wait_for_rows(process, out, 1)
    process.send_signal(signal.SIGTERM)
    process.communicate(timeout=120)
    return run_dir, torch.load(run_dir / "checkpoint.pt", weights_only=True)


def test_a_stopped_run_resumes_in_one_process_at_a_time(tmp_path, capsys):
    run_dir, checkpoint = stopped_run(tmp_path)
    with open(run_dir / ".lock", "a+") as held:  # as a process still training the folder holds it
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        held.truncate(0)
        held.write("12345")
        held.flush()
        with pytest.raises(SystemExit) as stop:
            pearl.main(["--resume", str(run_dir)])
    assert stop.value.code == 2 and "is being trained by process 12345" in capsys.readouterr().err
    assert pearl.main(["--resume", str(run_dir)]) == run_dir  # the lock goes with the process holding it


def test_a_retest_of_a_stopped_run_records_the_iterations_it_trained(tmp_path):
    run_dir, checkpoint = stopped_run(tmp_path / "runs")
    pearl.main(["--eval-only", str(run_dir / "checkpoint.pt"), "--out", str(tmp_path / "retests")])
    (retest,) = (tmp_path / "retests").iterdir()
    config = json.loads((retest / "config.json").read_text())
    assert config["iterations"] == 8 and config["trained_iterations"] == checkpoint["loop"]["iteration"] < 8


def no_room_for(name, monkeypatch):
    """Every write of the file `name` fails as on a full disk."""
    write = pearl.write_atomically

    def full(path, data):
        if path.name == name:
            raise pearl.Stop(f"error: no space left on the device writing {path}", 1)
        write(path, data)
    monkeypatch.setattr(pearl, "write_atomically", full)


def test_a_full_disk_at_the_last_checkpoint_or_at_model_pt_loses_no_run(tmp_path, monkeypatch, capsys):
    no_room_for("checkpoint.pt", monkeypatch)  # the final test needs less room than the last checkpoint
    run_dir = pearl.main(argv(pearl, tmp_path / "a", 2, "--checkpoint-every", "100"))
    assert (run_dir / "adaptation.npz").is_file() and (run_dir / "model.pt").is_file()
    assert "going on to the final test without it" in capsys.readouterr().err
    monkeypatch.undo()
    no_room_for("model.pt", monkeypatch)
    with pytest.raises(SystemExit) as stop:
        pearl.main(argv(pearl, tmp_path / "b", 2))
    assert stop.value.code == 1 and "resume with" in capsys.readouterr().err
    monkeypatch.undo()
    (run_dir,) = (tmp_path / "b").iterdir()
    assert (run_dir / "adaptation.npz").is_file() and pearl.main(["--resume", str(run_dir)]) == run_dir
    assert (run_dir / "model.pt").is_file()


def test_a_closed_stdout_does_not_stop_the_run(tmp_path):
    process = subprocess.Popen([sys.executable, str(ROOT / "pearl.py"), *argv(pearl, tmp_path, 3)], cwd=ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    process.stdout.readline()  # as `| head -1` does
    process.stdout.close()
    err = process.stderr.read()
    assert process.wait(timeout=300) == 0 and "Traceback" not in err, err
    assert (next(tmp_path.iterdir()) / "model.pt").is_file()


def test_a_checkpoint_that_does_not_fit_its_run_is_refused_in_one_line(tmp_path, capsys):
    run_dir = pearl.main(argv(pearl, tmp_path, 2))
    (run_dir / "model.pt").unlink()
    good = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    inf_buffer = dict(good["buffer"])
    key = next(k for k in inf_buffer if k.endswith("data/reward"))
    inf_buffer[key] = torch.full_like(inf_buffer[key], float("inf"))
    for edit, fragment in [({"loop": dict(good["loop"], iteration=999)}, "loop counters"),
                           ({"loop": dict(good["loop"], iteration=-1)}, "loop counters"),
                           ({"loop": {k: v for k, v in good["loop"].items() if k != "rows"}}, "KeyError"),
                           ({"buffer": inf_buffer}, "non-finite")]:
        torch.save(dict(good, **edit), run_dir / "checkpoint.pt")
        with pytest.raises(SystemExit) as stop:
            pearl.main(["--resume", str(run_dir)])
        err_lines = [line for line in capsys.readouterr().err.splitlines() if "error:" in line]
        assert stop.value.code == 2 and len(err_lines) == 1 and "does not fit" in err_lines[0], err_lines
        assert fragment in err_lines[0] and len(read_progress(run_dir)) == 2  # progress.csv untouched
    (run_dir / "config.json").write_text("[]")  # a hand-edited config.json: the checkpoint holds the run
    torch.save(good, run_dir / "checkpoint.pt")
    assert pearl.main(["--resume", str(run_dir)]) == run_dir


def test_under_nohup_a_hang_up_does_not_stop_the_run(tmp_path):
    def nohup():
        default_signals()
        signal.signal(signal.SIGHUP, signal.SIG_IGN)
    process = start(pearl, *argv(pearl, tmp_path, 40), preexec_fn=nohup)
    wait_for_rows(process, tmp_path, 1)
    process.send_signal(signal.SIGHUP)
    run_dir = wait_for_rows(process, tmp_path, 3)  # still training
    process.send_signal(signal.SIGTERM)
    assert process.wait(timeout=120) == 143 and len(read_progress(run_dir)) < 40


def test_a_signal_while_the_last_checkpoint_is_written_stops_with_that_checkpoint(tmp_path, monkeypatch, capsys):
    write = pearl.write_atomically

    def interrupted(path, data):
        if path.name == "checkpoint.pt":
            os.kill(os.getpid(), signal.SIGINT)  # arrives while the checkpoint is written
        write(path, data)
    monkeypatch.setattr(pearl, "write_atomically", interrupted)
    with pytest.raises(SystemExit) as stop:
        pearl.main(argv(pearl, tmp_path, 2, "--checkpoint-every", "100"))
    err = capsys.readouterr().err
    assert stop.value.code == 130 and "last checkpoint after 2; resume with" in err, err
    (run_dir,) = tmp_path.iterdir()
    assert torch.load(run_dir / "checkpoint.pt", weights_only=True)["loop"]["iteration"] == 2
    assert not (run_dir / "adaptation.npz").exists()


def test_a_closed_terminal_ends_the_run_checkpointed(tmp_path):
    """After a hang-up the terminal answers writes with EIO: the run still stops after its iteration."""
    import pty

    master, terminal = pty.openpty()
    process = subprocess.Popen([sys.executable, str(ROOT / "pearl.py"), *argv(pearl, tmp_path, 8)], cwd=ROOT,
                               stdout=terminal, stderr=terminal, preexec_fn=default_signals)
    os.close(terminal)
    run_dir = wait_for_rows(process, tmp_path, 1)
    os.close(master)  # the terminal is gone
    process.send_signal(signal.SIGHUP)
    assert process.wait(timeout=120) == 129
    rows = len(read_progress(run_dir))
    assert torch.load(run_dir / "checkpoint.pt", weights_only=True)["loop"]["iteration"] == rows < 8
