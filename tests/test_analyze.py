"""analyze.py on small synthetic run folders with planted numbers."""
import csv
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import analyze  # noqa: E402

TASKS, RUNS, EPISODES = 8, 5, 5  # 40 latents per run for the t-SNE


def make_run(root, env, algo, memory, seed, success, returns, eval_rows=3, progress=True, adaptation=True,
             eval_distance=True, **config):
    """A run folder whose final test has success[..., k] == success and returns[..., k] == returns[k]
    (the cheetah's speed_error == 1 - success); an ant's progress.csv also logs its eval final distance
    (1 - the eval success) unless eval_distance=False (runs from before it was logged); `config` adds
    config.json fields."""
    stamp = 1700000000 + seed
    while (root / f"{env}__{algo}__{memory}__s{seed}__{stamp}").exists():
        stamp += 1000
    folder = root / f"{env}__{algo}__{memory}__s{seed}__{stamp}"
    folder.mkdir(parents=True)
    config = dict(env=env, algo=algo, memory=memory, seed=seed, threads=1 + seed % 2, out=str(root), **config)
    (folder / "config.json").write_text(json.dumps(config))
    rng = np.random.default_rng(seed)
    horizon = 200 if env == "cheetah" else 60
    if env == "cheetah":
        tasks = np.linspace(0.2, 2.8, TASKS)[:, None]
        param = tasks[:, 0] / 3
    else:
        angles = np.linspace(0.1, np.pi - 0.1, TASKS)
        tasks = np.stack([np.cos(angles), np.sin(angles)], 1)
        param = angles / np.pi
    # Latents that encode the task, so the t-SNE shows a colour gradient.
    latents = np.stack([np.cos(3 * param), np.sin(3 * param), param, 0 * param, 0 * param], 1)[:, None]
    latents = latents + 0.05 * rng.standard_normal((TASKS, RUNS, 5))
    # Behaviour: each episode gets closer to the task (point: the goal; cheetah: the target velocity).
    t = np.linspace(0, 1, horizon)[:, None]
    positions = np.zeros((TASKS, RUNS, EPISODES, horizon, 2))
    for i in range(TASKS):
        for e in range(EPISODES):
            if env == "cheetah":
                velocity = tasks[i, 0] * (1 - np.exp(-5 * t[:, 0])) * (0.6 + 0.1 * e)
                positions[i, :, e, :, 0] = np.cumsum(velocity) * analyze.CHEETAH_DT
            else:
                start = np.array([1.3 - 0.3 * e, -0.4])
                end = tasks[i] + (4 - e) * 0.15 * np.array([np.cos(e), np.sin(e)])
                positions[i, :, e] = start + t * (end - start)
    if adaptation:
        planted = np.broadcast_to(np.asarray(returns, float), (TASKS, RUNS, EPISODES))
        extra = {"speed_error": np.full((TASKS, RUNS, EPISODES), 1 - success)} if env == "cheetah" else {}
        np.savez_compressed(folder / "adaptation.npz", returns=planted, success=np.full((TASKS, RUNS, EPISODES), success),
                            latents=latents, tasks=tasks, positions=positions, **extra)
    lines = []
    if progress:
        columns = ["iteration", "env_steps", "updates", "wall_time_s", "q_loss"]
        columns += [f"eval_return_ep{k}" for k in range(1, 6)] + [f"eval_success_ep{k}" for k in range(1, 6)]
        distance = env == "ant" and eval_distance
        columns += [f"eval_final_distance_ep{k}" for k in range(1, 6)] if distance else []
        lines.append(",".join(columns))
        for it in range(2 * eval_rows):
            cells = [it, 1000 * (it + 1), 50 * (it + 1), 1.5 * it, 0.1]
            if it % 2 == 1:  # every second row is an evaluation row
                level = min(1.0, (it + 1) / (2 * eval_rows)) * (success if env != "cheetah" else 1.0)
                cells += [10 * level + k for k in range(5)] + [level] * 5 + [1 - level] * 5 * distance
            else:
                cells += [""] * (10 + 5 * distance)
            lines.append(",".join(str(c) for c in cells))
    (folder / "progress.csv").write_text("\n".join(lines) + ("\n" if lines else ""))
    return folder



def plant_shift(folder, shift, floor=None):
    """Add the representation shift's stored latents to a run's adaptation.npz: training-style latents on a
    unit circle (a spread between tasks of 1), test-time latents `shift` away from each in a dimension of
    their own, and the second training-style draw `floor` away (None: a run from before that draw)."""
    angles = np.linspace(0, 2 * np.pi, 20, endpoint=False)
    train = np.stack([np.cos(angles), np.sin(angles), 0 * angles, 0 * angles, 0 * angles], 1)
    extra = dict(shift_train_latents=train, shift_test_latents=train + shift * np.eye(5)[2])
    if floor is not None:
        extra["shift_floor_latents"] = train + floor * np.eye(5)[3]
    with np.load(folder / "adaptation.npz") as data:
        arrays = dict(data)
    np.savez(folder / "adaptation.npz", **arrays, **extra)


def build_runs(root):
    """2 seeds of point/pearl/long (success 0.2 and 0.4), point/varibad/short, one cheetah and one ant run."""
    make_run(root, "point", "pearl", "long", 0, success=0.2, returns=[1, 2, 3, 4, 5])
    make_run(root, "point", "pearl", "long", 1, success=0.4, returns=[3, 4, 5, 6, 7], eval_rows=2)  # fewer eval rows
    make_run(root / "nested", "point", "varibad", "short", 0, success=0.5, returns=[10, 20, 30, 40, 50])
    make_run(root, "cheetah", "pearl", "long", 0, success=0.75, returns=[-100, -90, -80, -70, -60])
    make_run(root, "ant", "varibad", "long", 0, success=0.25, returns=[-200, -150, -100, -50, -25])
    return root


FIGURES = ["training_curves.png", "adaptation.png", "tsne_point.png", "tsne_cheetah.png", "tsne_ant.png",
           "behaviour_point_pearl_long.png", "behaviour_point_varibad_short.png", "behaviour_cheetah_pearl_long.png",
           "behaviour_ant_varibad_long.png",
           "paths_point.png", "paths_ant.png"]


@pytest.fixture(scope="module")
def output(tmp_path_factory):
    runs = build_runs(tmp_path_factory.mktemp("runs"))
    out = tmp_path_factory.mktemp("figures")
    assert analyze.main([str(runs), "--out", str(out), "--all-figures"]) == 0
    return out


@pytest.mark.parametrize("name", FIGURES + ["summary.md", "verdicts.md", "tables.md"])
def test_every_output_is_written(output, name):
    size = (output / name).stat().st_size
    assert 0 < size < 300_000


def summary_rows(text):
    """The rows of the mean ± std tables (not the per-run tables), keyed by env, algo, memory, setting."""
    tables = [block for block in text.split("\n\n") if block.startswith("| env |")]
    return {tuple(cell.strip() for cell in line.strip("|").split("|")[:4]): line
            for table in tables for line in table.splitlines() if "---" not in line}


def test_summary_holds_the_planted_numbers(output):
    text = (output / "summary.md").read_text(encoding="utf-8")
    rows = summary_rows(text)
    pearl = rows[("point", "pearl", "long", "default")]
    assert "| 0, 1 |" in pearl  # two seeds (their threads and out differ: bookkeeping, not a setting)
    assert pearl.count("0.30 ± 0.14") == 5  # success 0.2 and 0.4 in every episode: sample std 0.1 * sqrt(2)
    for k in range(5):  # returns k+1 and k+3: mean k+2, sample std sqrt(2)
        assert f"{k + 2:.2f} ± 1.41" in pearl
    varibad = rows[("point", "varibad", "short", "default")]
    # one seed: the mean alone, no spread
    assert "| 0 | 0.50 | 0.50 | 0.50 | 0.50 | 0.50 | 10.00 | 20.00 | 30.00 | 40.00 | 50.00 |" in varibad
    assert "±" not in varibad
    cheetah = rows[("cheetah", "pearl", "long", "default")]
    assert cheetah.count("| 0.75 ") == 5 and cheetah.count("| 0.25 ") == 5 and "| -100.00 " in cheetah
    assert "speed error ep 1" in text and "success ep 5" in text and "return ep 5" in text
    assert text.index("| ant |") < text.index("| cheetah |") < text.index("| point | pearl") < text.index("| point | varibad")
    # The ant's distance to the goal at the end of each episode, from the planted paths: 0.6 - 0.15 (k - 1).
    ant = rows[("ant", "varibad", "long", "default")]
    assert "final distance ep 1" in text and "| 0.60 | 0.45 | 0.30 | 0.15 | 0.00 |" in ant
    # Valid markdown tables: every row of a table has as many cells as its header.
    tables = [block for block in text.split("\n\n") if block.startswith("|")]
    assert len(tables) == 6  # per env: mean ± std over seeds, then every run
    for table in tables:
        assert len({len(line.strip("|").split("|")) for line in table.splitlines()}) == 1, table


def test_eval_curves_carry_the_ants_final_distance_where_it_was_logged(tmp_path):
    logged = analyze.load_run(make_run(tmp_path, "ant", "pearl", "short", 0, success=0.5, returns=[0] * 5))
    np.testing.assert_allclose(logged["curve"]["final_distance"], 1 - logged["curve"]["success"])
    np.testing.assert_allclose(logged["curve"]["success"][:, 0], [0.5 / 3, 0.5 * 2 / 3, 0.5])
    older = analyze.load_run(make_run(tmp_path, "ant", "pearl", "short", 1, success=0.5, returns=[0] * 5,
                                      eval_distance=False))
    assert "final_distance" not in older["curve"] and older["curve"]["returns"].shape == (3, 5)
    out = tmp_path / "figures"
    out.mkdir()
    analyze.plot_by_env(analyze.group_runs([logged, older]), out / "curves.png", training=True)  # one run lacks the row
    assert (out / "curves.png").stat().st_size > 0


def test_the_ants_stored_final_distance_is_used_and_older_runs_get_it_from_the_paths(tmp_path):
    folder = make_run(tmp_path, "ant", "varibad", "long", 0, success=0.5, returns=[0] * 5)
    from_paths = analyze.load_run(folder)["adaptation"]["final_distance"]
    with np.load(folder / "adaptation.npz") as data:
        arrays = dict(data)
    np.savez_compressed(folder / "adaptation.npz", **arrays, final_distance=np.full_like(from_paths, 0.42))
    np.testing.assert_array_equal(analyze.load_run(folder)["adaptation"]["final_distance"], 0.42)
    np.savez_compressed(folder / "adaptation.npz", **arrays, final_distance=np.zeros(3))
    assert "inconsistent shapes" in analyze.load_run(folder)


def test_summary_lists_every_run_with_its_cost(output):
    """The per-run table: each run's success per episode, test runs, env steps and wall time, and the total."""
    text = (output / "summary.md").read_text(encoding="utf-8")
    point = text[text.index("### point: every run"):]
    rows = [line for line in point.splitlines() if line.startswith("| pearl") or line.startswith("| varibad")]
    # pearl long seed 1: 2 eval rows -> 4 progress rows, last row env_steps 4000 and wall_time_s 4.5
    assert rows[1].startswith("| pearl | long | default | 1 | 5 | 0.400 | 0.400 | 0.400 | 0.400 | 0.400 | ")
    assert rows[1].endswith(" | 4,000 | 4 | – |")  # the planted progress.csv logs no cpu_time_s
    assert rows[2].startswith("| varibad | short | default | 0 | 5 | 0.500 |") and rows[2].endswith("| 6,000 | 8 | – |")
    # the planted latents encode the task: each run's latent order (the column before the cost) is high
    assert all(float(row.strip("|").split("|")[-4]) > 0.6 for row in rows), rows
    assert "3 runs, 20 s of training wall time in all" in point  # 7.5 + 4.5 + 7.5 = 19.5
    ant = text[text.index("### ant: every run"):]
    assert "| final distance ep 1 |" in ant
    assert "| varibad | long | default | 0 | 5 | 0.250 | 0.250 | 0.250 | 0.250 | 0.250 | 0.600 | 0.450 | 0.300 | 0.150 | 0.000 |" in ant


def test_a_retests_copied_training_is_counted_and_drawn_once(tmp_path, monkeypatch):
    """A retest of a saved model (--eval-only) carries its training run's progress.csv: the total counts it
    once and its arm figure draws the final test of both but the training curves of the base only."""
    runs = tmp_path / "runs"
    make_run(runs, "point", "pearl", "long", 0, 0.5, [1] * 5)  # wall time 7.5 s (3 eval rows)
    make_run(runs, "point", "pearl", "long", 0, 0.3, [1] * 5, eval_only="runs/model.pt", sample_test_actions=True)
    out = tmp_path / "figures"
    drawn = {"curves": set(), "adaptation": set()}
    for name, kind in (("draw_curves", "curves"), ("draw_adaptation", "adaptation")):
        original = getattr(analyze, name)
        def record(ax, members, *rest, original=original, kind=kind, **options):
            drawn[kind].update(key[3] for key, _ in members)
            return original(ax, members, *rest, **options)
        monkeypatch.setattr(analyze, name, record)
    assert analyze.main([str(runs), "--out", str(out)]) == 0
    assert drawn["adaptation"] == {"", "sample_test_actions=True"} and drawn["curves"] == {""}, drawn
    assert "2 runs (1 of them retests of a saved model), 8 s of training wall time in all" in (
        out / "summary.md").read_text(encoding="utf-8")


def test_a_run_resumed_on_other_threads_pools_with_its_cell_and_is_named_not_bit_reproducible(tmp_path):
    runs = tmp_path / "runs"
    make_run(runs, "point", "pearl", "long", 0, 0.5, [1] * 5)
    make_run(runs, "point", "pearl", "long", 1, 0.5, [1] * 5, resumed_on_other_threads=[{"after": 3, "threads": 2}])
    groups = analyze.group_runs(analyze.load_runs(runs)[0])
    assert [(key, [run["seed"] for run in members]) for key, members in groups.items()] == [
        (("point", "pearl", "long", ""), [0, 1])]
    analyze.write_summary(groups, tmp_path / "summary.md")
    assert "about the CPU time). Resumed on other --threads, not bit-reproducible: pearl long default seed 1.\n" in (
        tmp_path / "summary.md").read_text(encoding="utf-8")


def test_ablations_are_grouped_apart_and_named(tmp_path):
    """Runs that differ in a config value (not the seed, not bookkeeping) are separate groups, named by it;
    on a tie between values the flag's default is the common one, so its group is "default"."""
    runs = tmp_path / "runs"
    for seed in (0, 1):
        make_run(runs, "point", "varibad", "long", seed, 0.8, [1] * 5, stale_beliefs=False, kl_weight=0.01)
        make_run(runs, "point", "varibad", "long", seed, 0.2, [1] * 5, stale_beliefs=True, kl_weight=0.01)
    make_run(runs, "point", "pearl", "long", 0, 0.5, [1] * 5, kl_lambda=0.1)  # pearl's own family: no setting
    out = tmp_path / "figures"
    assert analyze.main([str(runs), "--out", str(out), "--all-figures"]) == 0
    rows = summary_rows((out / "summary.md").read_text(encoding="utf-8"))
    assert rows[("point", "varibad", "long", "default")].count("0.80 ± 0.00") == 5
    assert rows[("point", "varibad", "long", "stale_beliefs=True")].count("0.20 ± 0.00") == 5
    assert ("point", "pearl", "long", "default") in rows
    assert (out / "behaviour_point_varibad_long_stale_beliefs=True.png").stat().st_size > 0


@pytest.mark.slow
def test_regeneration_is_byte_for_byte(tmp_path):
    """The committed figures/ are reproducible from results/: two processes (with different hash seeds)
    write identical files, and stale outputs of an earlier grouping are removed."""
    runs = build_runs(tmp_path / "runs")
    first, second = tmp_path / "first", tmp_path / "second"
    second.mkdir()
    (second / "behaviour_point_pearl_long_old-setting.png").write_bytes(b"stale")
    for out, hash_seed in ((first, "1"), (second, "123")):
        result = subprocess.run([sys.executable, str(ROOT / "analyze.py"), str(runs), "--out", str(out)],
                                capture_output=True, text=True, timeout=300, env=dict(os.environ, PYTHONHASHSEED=hash_seed))
        assert result.returncode == 0, result.stderr
    names = sorted(path.name for path in first.iterdir())
    assert names == sorted(path.name for path in second.iterdir()) and "summary.md" in names
    assert not any(name.startswith("behaviour_") for name in names)  # drawn with --all-figures only
    for name in names:
        assert (first / name).read_bytes() == (second / name).read_bytes(), name


@pytest.mark.slow
def test_analyze_never_imports_an_algorithm_file(tmp_path):
    """It reads run folders: the scripts' defaults (for naming groups and for plan) come from a child process,
    so neither pearl.py, varibad.py nor torch enters analyze.py's own process."""
    runs = build_runs(tmp_path / "runs")
    probe = ("import sys, analyze\n"
             f"assert analyze.main([{str(runs)!r}, '--out', {str(tmp_path / 'figures')!r}]) == 0\n"
             "assert analyze.main(['plan', '--env', 'point', '--algo', 'pearl', 'varibad', '--memory', 'long',\n"
             f"                    '--seeds', '0-1', '--results', {str(runs)!r}]) == 0\n"
             "print('loaded:', sorted({'pearl', 'varibad', 'torch'} & set(sys.modules)))")
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert "python varibad.py --env point --memory long --seed 0" in result.stdout  # plan asked the scripts
    assert result.stdout.strip().splitlines()[-1] == "loaded: []"


def test_a_script_that_cannot_answer_is_one_clear_error(tmp_path, monkeypatch, capsys):
    """Where the scripts cannot run (here: as if torch were missing), analyze.py says so in one line."""
    runs = build_runs(tmp_path / "runs")
    monkeypatch.setattr(analyze, "ASK_SCRIPT", "raise ModuleNotFoundError(\"No module named 'torch'\")")
    analyze.script_defaults.cache_clear()
    with pytest.raises(SystemExit) as stop:
        analyze.main([str(runs), "--out", str(tmp_path / "figures")])
    assert stop.value.code == 2
    assert "asking the algorithm scripts for their defaults failed: ModuleNotFoundError: No module named 'torch'" in (
        capsys.readouterr().err)


def test_a_students_runs_get_their_own_figures_folder(tmp_path, monkeypatch):
    """analyze.py RUNS writes into RUNS/figures, never into the repository's figures/ (the study's own are
    regenerated with an explicit --out figures)."""
    make_run(tmp_path / "runs", "point", "pearl", "short", 0, 0.5, [1] * 5)
    monkeypatch.chdir(tmp_path)
    assert analyze.main(["runs"]) == 0
    assert (tmp_path / "runs" / "figures" / "verdicts.md").is_file() and not (tmp_path / "figures").exists()


def test_seeds_option_selects_runs(tmp_path):
    runs = build_runs(tmp_path / "runs")
    out = tmp_path / "figures"
    assert analyze.main([str(runs), "--out", str(out), "--seeds", "1"]) == 0
    rows = summary_rows((out / "summary.md").read_text(encoding="utf-8"))
    assert list(rows) == [("env", "algo", "memory", "setting"), ("point", "pearl", "long", "default")]


def test_half_written_runs_are_skipped_with_a_message(tmp_path, capsys):
    runs = tmp_path / "runs"
    make_run(runs, "point", "pearl", "short", 0, success=1.0, returns=[5] * 5)  # a single valid run
    no_npz = make_run(runs, "point", "pearl", "short", 1, 1.0, [5] * 5, adaptation=False)
    empty = make_run(runs, "point", "pearl", "short", 2, 1.0, [5] * 5, progress=False)
    bad_config = make_run(runs, "point", "pearl", "short", 3, 1.0, [5] * 5)
    (bad_config / "config.json").write_text('{"env": "point", "alg')
    bad_npz = make_run(runs, "point", "pearl", "short", 4, 1.0, [5] * 5)
    (bad_npz / "adaptation.npz").write_bytes(b"PK\x03\x04 truncated")
    strings = make_run(runs, "point", "pearl", "short", 8, 1.0, [5] * 5)
    with np.load(strings / "adaptation.npz") as data:
        arrays = dict({key: data[key] for key in data.files}, returns=np.full((TASKS, RUNS, EPISODES), "x"))
    np.savez(strings / "adaptation.npz", **arrays)
    garbage = make_run(runs, "point", "pearl", "short", 6, 1.0, [5] * 5)
    (garbage / "adaptation.npz").write_bytes(b"SECRET-BYTES " * 500)
    corrupt_member = make_run(runs, "point", "pearl", "short", 7, 1.0, [5] * 5)
    data = bytearray((corrupt_member / "adaptation.npz").read_bytes())
    data[200:400] = bytes(200)  # inside the compressed arrays
    (corrupt_member / "adaptation.npz").write_bytes(bytes(data))
    no_latents = make_run(runs, "point", "pearl", "short", 5, 1.0, [5] * 5)
    with np.load(no_latents / "adaptation.npz") as data:
        arrays = {key: data[key] for key in data.files if key != "latents"}
    np.savez(no_latents / "adaptation.npz", **arrays)

    out = tmp_path / "figures"
    assert analyze.main([str(runs), "--out", str(out), "--all-figures"]) == 0
    captured = capsys.readouterr()  # analyze.py reports on stdout
    err = captured.out
    assert "Traceback" not in captured.err
    assert f"skipping {no_npz}: no adaptation.npz" in err
    assert f"skipping {empty}: progress.csv is empty" in err
    assert f"skipping {bad_config}: config.json unreadable" in err
    assert f"skipping {bad_npz}: adaptation.npz unreadable" in err
    for folder in (bad_npz, garbage, corrupt_member):
        (line,) = [line for line in err.splitlines() if line.startswith(f"skipping {folder}:")]
        assert "adaptation.npz unreadable" in line and len(line) - len(str(folder)) <= 200, line
    assert "SECRET" not in err
    assert f"skipping {strings}: adaptation.npz array returns is not numeric" in err
    assert f"skipping {no_latents}: adaptation.npz lacks the array(s) latents" in err
    assert "found 1 runs in 1 groups" in err
    for name in ["training_curves.png", "adaptation.png", "tsne_point.png", "behaviour_point_pearl_short.png"]:
        assert (out / name).stat().st_size > 0
        assert f"wrote {out / name}" in err
    assert "| point | pearl | short | default | 0 | 1.00 |" in (out / "summary.md").read_text(encoding="utf-8")


def test_missing_runs_dir_exits_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        analyze.main([str(tmp_path / "nowhere"), "--out", str(tmp_path / "figures")])
    assert exit_info.value.code == 2
    assert "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "figures").exists()


def test_runs_dir_without_valid_runs_exits_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        analyze.main([str(tmp_path)])
    assert exit_info.value.code == 2
    assert "no run folders" in capsys.readouterr().err
    make_run(tmp_path, "point", "pearl", "long", 0, 0.5, [1] * 5, adaptation=False)
    with pytest.raises(SystemExit) as exit_info:
        analyze.main([str(tmp_path)])
    assert exit_info.value.code == 2
    captured = capsys.readouterr()
    assert "no adaptation.npz" in captured.out and "none of the 1 run folder(s)" in captured.err


def test_command_line_exit_code(tmp_path):
    result = subprocess.run([sys.executable, str(ROOT / "analyze.py"), str(tmp_path)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert "error: no run folders" in result.stderr and "usage:" in result.stderr


@pytest.mark.parametrize("kind", ["file", "dangling", "below_a_file"])
def test_bad_out_is_rejected_before_any_run_is_loaded(tmp_path, capsys, monkeypatch, kind):
    runs = build_runs(tmp_path / "runs")
    (tmp_path / "a_file").write_text("x")
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    out = {"file": tmp_path / "a_file", "dangling": tmp_path / "dangling", "below_a_file": tmp_path / "a_file" / "f"}[kind]
    monkeypatch.setattr(analyze, "load_run", lambda folder: pytest.fail("a run was loaded"))
    with pytest.raises(SystemExit) as exit_info:
        analyze.main([str(runs), "--out", str(out)])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "--out" in err and "Traceback" not in err


def test_plan_prints_the_missing_cells_and_nothing_once_they_are_done(tmp_path, capsys):
    """A finished run counts for a cell when its settings equal what the cell's command resolves to today."""
    results = tmp_path / "results"
    make_run(results, "point", "pearl", "long", 0, 0.5, [1] * 5, kl_lambda=1.0)  # today's point default: done
    make_run(results, "point", "pearl", "short", 0, 0.5, [1] * 5, kl_lambda=0.5)  # another arm
    make_run(results, "point", "varibad", "long", 1, 0.5, [1] * 5, kl_weight=0.1)  # another arm
    make_run(results, "point", "varibad", "short", 0, 0.5, [1] * 5, gamma=0.99)  # from before the default changed
    argv = ["plan", "--env", "point", "--algo", "pearl", "varibad", "--memory", "long", "short", "--seeds", "0-1",
            "--results", str(results)]
    assert analyze.main(argv) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 7 and lines[0] == f"python pearl.py --env point --memory short --seed 0 --threads 1 --out {results}"
    assert not any("pearl.py --env point --memory long --seed 0 " in line for line in lines)  # that cell is done
    assert any("varibad.py --env point --memory short --seed 0 " in line for line in lines)
    pearl_argv = argv[:5] + argv[6:]
    assert analyze.main(pearl_argv + ["--", "--kl-lambda", "0.5"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 3 and all(line.endswith(" --kl-lambda 0.5") for line in lines)
    assert "pearl.py --env point --memory long --seed 0" in lines[0]


def test_plan_rejects_flags_the_script_rejects(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        analyze.main(["plan", "--env", "point", "--algo", "pearl", "--memory", "long", "--seeds", "0",
                      "--results", str(tmp_path), "--", "--stale-beliefs"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.strip().splitlines()[-1] == (
        "analyze.py plan: error: pearl.py --env point --memory long --stale-beliefs: "
        "unrecognized arguments: --stale-beliefs")


def test_plan_rejects_bad_seeds(capsys):
    with pytest.raises(SystemExit) as exit_info:
        analyze.main(["plan", "--env", "point", "--algo", "pearl", "--memory", "long", "--seeds", "4-1"])
    assert exit_info.value.code == 2 and "seeds must look like" in capsys.readouterr().err


def test_figure_file_names_name_an_arm_or_its_setting():
    """A setting becomes part of a figure's file name: a named arm by its name, a short setting as itself, a
    long one by a stable hash (the same name in every process)."""
    assert analyze.setting_slug("") == ""
    assert analyze.setting_slug(analyze.arm_setting("varibad", "CPU-hour study")) == "_CPU-hour_study"
    assert analyze.setting_slug("stale_beliefs=True") == "_stale_beliefs=True"
    long_setting = " ".join(f"flag_{i}={i}" for i in range(12))
    assert analyze.setting_slug(long_setting) == "_" + hashlib.sha1(long_setting.encode()).hexdigest()[:10]


def test_groups_are_named_by_their_departure_from_the_most_common_setting(tmp_path, capsys):
    """Three default seeds and one ablation: the default group is "default", the ablation names its value;
    a key that an older run's config lacks is not a difference (that run pools with the default)."""
    runs = tmp_path / "runs"
    for seed in (0, 1):
        make_run(runs, "point", "varibad", "long", seed, 0.8, [1] * 5, kl_weight=0.01, rollouts_per_task=1)
    # older: no rollouts_per_task; a larger final test and rarer evaluation are not a setting either
    make_run(runs, "point", "varibad", "long", 2, 0.6, [1] * 5, kl_weight=0.01, final_runs=10, eval_every=50)
    make_run(runs, "point", "varibad", "long", 3, 0.2, [1] * 5, kl_weight=0.1, rollouts_per_task=1)
    out = tmp_path / "figures"
    assert analyze.main([str(runs), "--out", str(out)]) == 0
    rows = summary_rows((out / "summary.md").read_text(encoding="utf-8"))
    assert "| 0, 1, 2 |" in rows[("point", "varibad", "long", "default")]
    assert "| 3 |" in rows[("point", "varibad", "long", "kl_weight=0.1")]
    assert len(rows) == 3  # the header and the two groups


def test_a_flag_only_newer_runs_record_is_a_setting_when_they_depart_from_its_default(tmp_path):
    """Runs from before --oracle existed lack the key: they ran without it, so the oracle runs that record
    oracle=True form their own group however many there are, and runs recording the default pool with them."""
    for seed in (0, 1, 2):
        make_run(tmp_path, "point", "pearl", "short", seed, 0.4, [1] * 5)  # older: no "oracle" key
        make_run(tmp_path, "point", "pearl", "short", seed, 1.0, [1] * 5, oracle=True)
    make_run(tmp_path, "point", "pearl", "short", 3, 0.4, [1] * 5, oracle=False)
    groups = analyze.group_runs(analyze.load_runs(tmp_path)[0])
    assert {key: [run["seed"] for run in runs] for key, runs in groups.items()} == {
        ("point", "pearl", "short", ""): [0, 1, 2, 3], ("point", "pearl", "short", "oracle=True"): [0, 1, 2]}


@pytest.mark.parametrize("trained_episodes, shaded", [(2, True), (5, False)])
def test_adaptation_shades_varibads_trained_horizon(tmp_path, monkeypatch, trained_episodes, shaded):
    """Test episodes past VariBAD's training rollouts are shaded apart; none when it trained on all 5."""
    make_run(tmp_path, "cheetah", "varibad", "long", 0, success=0.5, returns=[1] * 5, episodes_per_task=trained_episodes)
    make_run(tmp_path, "cheetah", "pearl", "long", 0, success=0.5, returns=[1] * 5)
    figures = []
    monkeypatch.setattr(analyze, "save", lambda fig, path: figures.append(fig))
    analyze.plot_by_env(analyze.group_runs(analyze.load_runs(tmp_path)[0]), tmp_path / "adaptation.png", training=False)
    labels = {patch.get_label() for ax in figures[0].axes for patch in ax.patches}
    assert ("VariBAD's trained horizon (2 episodes)" in labels) == shaded


def test_latent_order_is_one_for_latents_that_sort_the_tasks_and_zero_for_noise():
    """latent_order: near 1 when each latent's nearest latents share its task, near 0 when latents ignore
    the task, unchanged by scaling all latents, NaN latents left out."""
    rng = np.random.default_rng(0)
    angles = np.linspace(0.1, np.pi - 0.1, 20)
    tasks = np.stack([np.cos(angles), np.sin(angles)], 1)
    sorted_latents = np.stack([angles, 0 * angles], 1)[:, None] + 0.01 * rng.standard_normal((20, 10, 2))
    noise = rng.standard_normal((20, 10, 2))
    order = analyze.latent_order(sorted_latents, tasks, "ant")
    assert order > 0.9
    assert abs(analyze.latent_order(noise, tasks, "ant")) < 0.1
    assert analyze.latent_order(1000 * sorted_latents, tasks, "ant") == pytest.approx(order)
    with_gaps = sorted_latents.copy()
    with_gaps[:, 0] = np.nan  # a run whose latents were not stored
    assert analyze.latent_order(with_gaps, tasks, "ant") > 0.9
    assert np.isnan(analyze.latent_order(sorted_latents[:1, :5], tasks[:1], "ant"))  # too few latents
    cheetah = analyze.latent_order(np.linspace(0, 3, 20)[:, None, None] + 0 * noise[..., :1],
                                   np.linspace(0, 3, 20)[:, None], "cheetah")
    assert cheetah > 0.9  # a 1-d task parameter (target velocity) works the same way


def test_runs_with_wrong_types_or_shapes_are_skipped_with_a_reason(tmp_path, capsys):
    runs = tmp_path / "runs"
    make_run(runs, "point", "pearl", "short", 0, success=1.0, returns=[5] * 5)  # the one valid run
    nan_time = make_run(runs, "point", "pearl", "short", 1, 1.0, [5] * 5)
    lines = (nan_time / "progress.csv").read_text().splitlines()
    cells = lines[-1].split(",")
    cells[3] = "nan"  # wall_time_s
    (nan_time / "progress.csv").write_text("\n".join(lines[:-1] + [",".join(cells)]) + "\n")
    string_field = make_run(runs, "point", "varibad", "short", 2, 1.0, [5] * 5, episodes_per_task="2")
    string_seed = make_run(runs, "point", "pearl", "short", 3, 1.0, [5] * 5)
    config = json.loads((string_seed / "config.json").read_text())
    (string_seed / "config.json").write_text(json.dumps(dict(config, seed="3")))
    odd = {}
    for key, seed in (("positions", 4), ("tasks", 5)):
        odd[key] = make_run(runs, "point", "pearl", "short", seed, 1.0, [5] * 5)
        with np.load(odd[key] / "adaptation.npz") as data:
            arrays = {k: data[k] for k in data.files}
        arrays[key] = np.concatenate([arrays[key], arrays[key][..., :1]], axis=-1)  # a third coordinate
        np.savez(odd[key] / "adaptation.npz", **arrays)
    assert analyze.main([str(runs), "--out", str(tmp_path / "figures")]) == 0
    captured = capsys.readouterr()
    err = captured.out
    assert "Traceback" not in captured.err and "found 1 runs in 1 groups" in err
    assert f"skipping {nan_time}: progress.csv's last row has env_steps 6000.0 and wall_time_s nan" in err
    assert f'skipping {string_field}: config.json has episodes_per_task = "2", expected an integer >= 0' in err
    assert f'skipping {string_seed}: config.json has seed = "3"' in err
    for key, folder in odd.items():
        assert f"skipping {folder}: adaptation.npz array {key} has shape" in err
    assert "nan" not in (tmp_path / "figures" / "summary.md").read_text(encoding="utf-8")


def test_seeds_that_match_no_run_say_so_and_write_nothing(tmp_path, capsys):
    runs = tmp_path / "runs"
    for seed in (0, 1):
        make_run(runs, "point", "pearl", "short", seed, 1.0, [5] * 5)
    with pytest.raises(SystemExit) as exit_info:
        analyze.main([str(runs), "--out", str(tmp_path / "figures"), "--seeds", "50-60"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "none of the 2 run folder(s)" in err and "a seed in 50-60 (2 complete)" in err
    assert not (tmp_path / "figures").exists()
    with pytest.raises(SystemExit) as exit_info:
        analyze.main([str(runs), "--out", str(tmp_path / ("x" * 256))])
    assert exit_info.value.code == 2 and "is not writable (File name too long)" in capsys.readouterr().err


@pytest.mark.parametrize("extra, fragment", [
    (["--", "--seed", "5"], "--seed after --"), (["--", "--env=cheetah"], "--env=cheetah after --"),
    (["--", "--out", "elsewhere"], "--out after --"), (["--", "--threads", "2"], "--threads after --"),
    (["--", "--resume", "x"], "--resume after --"), (["--threads", "0"], "must be an integer in [1, 256]"),
    (["--seeds", "0-1000000000"], "at most 10000 seeds")], ids=["seed", "env", "out", "threads", "resume",
                                                                "threads-0", "seeds"])
def test_plan_refuses_flags_it_sets_itself_and_sizes_it_cannot_hold(tmp_path, capsys, extra, fragment):
    argv = ["plan", "--env", "point", "--algo", "pearl", "--memory", "long", "--seeds", "0", "--results", str(tmp_path)]
    if extra[0] == "--seeds":
        argv = argv[:argv.index("--seeds")] + argv[argv.index("--seeds") + 2:]
    with pytest.raises(SystemExit) as exit_info:
        analyze.main(argv + extra)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and fragment in err and "Traceback" not in err, err


def test_plan_resumes_a_cell_whose_run_has_a_checkpoint(tmp_path, capsys):
    results, runs = tmp_path / "results", tmp_path / "runs"
    make_run(results, "point", "pearl", "long", 0, 0.5, [1] * 5)  # finished in the store
    unfinished = make_run(runs, "point", "pearl", "short", 0, 0.5, [1] * 5, adaptation=False)
    (unfinished / "checkpoint.pt").write_bytes(b"a checkpoint")
    make_run(runs, "point", "pearl", "long", 1, 0.5, [1] * 5, adaptation=False)  # killed before its first checkpoint
    assert analyze.main(["plan", "--env", "point", "--algo", "pearl", "--memory", "long", "short", "--seeds", "0-1",
                         "--results", str(results), "--out", str(runs)]) == 0
    assert capsys.readouterr().out.splitlines() == [
        f"python pearl.py --resume {unfinished}",
        f"python pearl.py --env point --memory long --seed 1 --threads 1 --out {runs}",
        f"python pearl.py --env point --memory short --seed 1 --threads 1 --out {runs}"]


def test_oracle_runs_are_the_ceiling_and_stay_out_of_the_tsne(tmp_path, capsys, monkeypatch):
    runs = tmp_path / "runs"
    for seed in (0, 1):
        make_run(runs, "point", "pearl", "short", seed, 0.4, [1] * 5, oracle=False)
        make_run(runs, "point", "pearl", "short", seed, 1.0, [9] * 5, oracle=True)
    embedded = []
    monkeypatch.setattr(analyze, "latent_order", lambda latents, tasks, env: embedded.append(latents.shape) or 0.5)
    assert analyze.main([str(runs), "--out", str(tmp_path / "figures")]) == 0
    summary = (tmp_path / "figures" / "summary.md").read_text(encoding="utf-8")
    assert "oracle=True" in summary  # its own group, with its own rows
    key = ("point", "pearl", "short", "oracle=True")
    assert analyze.is_oracle(key) and analyze.group_label(key) == "oracle ceiling (pearl / short)"
    assert analyze.style(key, ["short"])["color"] == "black"
    tsne_panels = len(embedded) - 4  # latent_order also fills the per-run table: 4 runs
    assert tsne_panels == 1, embedded  # the t-SNE shows the inferring group only


@pytest.mark.parametrize("low, high, claim, sign, expected", [
    (0.1, 0.3, ">", 1, "supported"), (-0.3, -0.1, ">", 1, "contradicted"), (-0.1, 0.3, ">", 1, "inconclusive"),
    (-0.3, -0.1, ">", -1, "supported"), (0.1, 0.3, ">", -1, "contradicted"),  # lower is better
    (-0.05, 0.08, "=", 1, "supported"), (0.02, 0.09, "=", 1, "supported"),  # inside the margin wins
    (0.05, 0.3, "=", 1, "contradicted"), (-0.3, 0.05, "=", 1, "inconclusive"),
    (0.02, 0.09, ">", 1, "not reproduced (below the margin)"),  # an effect too small to matter, though it excludes 0
    (-0.05, 0.08, ">", 1, "not reproduced (below the margin)"), (-0.09, -0.02, ">", -1, "not reproduced (below the margin)")])
def test_one_labelling_rule(low, high, claim, sign, expected):
    assert analyze.label(low, high, claim, sign, margin=0.1) == expected


def test_without_a_margin_an_effect_claim_is_never_below_it():
    assert analyze.label(0.01, 0.02, ">", 1, margin=0.0) == "supported"


@pytest.mark.filterwarnings("ignore:Precision loss")  # planted runs: equal values within a cell
def test_an_effect_inside_the_margin_is_not_reproduced_and_two_failing_cells_are_not_applicable(tmp_path):
    """Point PEARL short beats long by 0.01 on every seed: the interval lies inside +-0.1, so the paper's
    effect is not there at the margin. VariBAD and PEARL both below SOLVED: their rows compare failures."""
    for seed in range(4):
        make_run(tmp_path / "failing", "point", "pearl", "long", seed, 0.04 + 0.01 * seed, [1] * 5)
        make_run(tmp_path / "failing", "point", "pearl", "short", seed, 0.05 + 0.01 * seed + 0.001 * seed ** 2, [1] * 5)
        make_run(tmp_path / "failing", "point", "varibad", "long", seed, 0.09 - 0.01 * seed, [1] * 5)
    groups = analyze.group_runs(analyze.load_runs(tmp_path / "failing")[0])
    rows = {(row["finding"][0], row["env"]): row for row in analyze.verdict_rows(groups)}
    assert rows[("2", "point")]["label"] == "not applicable (neither solves the task)"  # success 0.04-0.09
    assert rows[("2", "point")]["low"] is not None and rows[("2", "point")]["decide"] is None
    for row in rows.values():
        assert row["holm"] is None  # a not-applicable row is outside the family
    for seed in range(4):
        make_run(tmp_path / "solving", "point", "pearl", "long", seed, 0.44 + 0.01 * seed, [1] * 5)
        make_run(tmp_path / "solving", "point", "pearl", "short", seed, 0.45 + 0.01 * seed + 0.001 * seed ** 2, [1] * 5)
    groups = analyze.group_runs(analyze.load_runs(tmp_path / "solving")[0])
    solving = next(row for row in analyze.verdict_rows(groups) if row["finding"][0] == "2")
    assert solving["low"] > 0 and solving["high"] < 0.1  # the difference is real, and small
    assert solving["label"] == "not reproduced (below the margin)"


def test_the_shift_is_measured_against_its_noise_floor_and_its_tasks(tmp_path):
    """From the stored latents: the shift in between-task spreads, the floor between two training-style
    draws, and the share of tasks whose test-time latent lies nearest their own; a run from before the
    second draw has no floor, and the dial then reads its raw shift."""
    folder = make_run(tmp_path, "point", "pearl", "long", 0, 0.5, [1] * 5)
    plant_shift(folder, 0.3, floor=0.1)
    measured = analyze.shift_measures(analyze.load_run(folder)["adaptation"])
    assert measured["shift"] == pytest.approx(0.3) and measured["floor"] == pytest.approx(0.1)
    assert measured["own"] == 1.0
    assert analyze.shift_values([analyze.load_run(folder)]) == {0: pytest.approx(0.2)}  # the shift less its floor
    with np.load(folder / "adaptation.npz") as data:
        arrays = dict(data)
    arrays["shift_test_latents"] = np.roll(arrays["shift_train_latents"], 1, axis=0)  # each test latent on a neighbour
    del arrays["shift_floor_latents"]
    np.savez(folder / "adaptation.npz", **arrays)
    measured = analyze.shift_measures(analyze.load_run(folder)["adaptation"])
    assert measured["own"] == 0.0 and np.isnan(measured["floor"])
    assert analyze.shift_values([analyze.load_run(folder)])[0] == pytest.approx(measured["shift"])


@pytest.mark.filterwarnings("ignore:Precision loss")  # planted runs: equal values within a cell
def test_each_row_names_its_label_on_the_other_episode_windows(tmp_path):
    """Planted: PEARL short ahead of long in episode 2 only. Finding 2 (episodes 1-5) names the labels on
    episodes 1, 2 and 2-5; finding 5 (episodes 2-5) on 1, 2 and 1-5."""
    for seed in range(4):
        make_run(tmp_path, "point", "pearl", "long", seed, 0.5, [1] * 5)
        folder = make_run(tmp_path, "point", "pearl", "short", seed, 0.5, [1] * 5)
        with np.load(folder / "adaptation.npz") as data:
            arrays = dict(data)
        arrays["success"] = arrays["success"].copy()
        arrays["success"][..., 1] = 0.8 + 0.01 * seed  # episode 2
        np.savez(folder / "adaptation.npz", **arrays)
    rows = {row["finding"][0]: row for row in analyze.verdict_rows(analyze.group_runs(analyze.load_runs(tmp_path)[0]))}
    assert list(rows["2"]["windows"]) == [(1,), (2,), (2, 3, 4, 5)]
    assert rows["2"]["windows"][(2,)] == "supported"
    assert rows["2"]["windows"][(1,)] == "not reproduced (below the margin)"  # equal in episode 1
    assert list(rows["5"]["windows"]) == [(1,), (2,), (1, 2, 3, 4, 5)]


def test_holm_keeps_a_decision_only_while_the_step_down_holds():
    rows = [dict(p=0.001, label="supported"), dict(p=0.02, label="contradicted"), dict(p=0.04, label="supported"),
            dict(p=0.3, label="inconclusive"), dict(p=None, label="too few seeds"),
            dict(p=0.0001, label="not applicable (neither solves the task)")]
    survives, family = analyze.holm(rows)
    assert family == 4  # rows with an interval that apply
    assert survives == [True, False, False, None, None, None]  # 0.02 > 0.05 / 3 stops the step-down


def test_exact_p_over_sign_flips_and_splits():
    assert analyze.exact_p([1, 2, 3, 4, 5], [0, 1, 2, 3, 4], paired=True) == pytest.approx(2 / 32)  # its floor
    assert analyze.exact_p([1.0, 2.0, 3.0], [1.5, 1.0, 3.5], paired=True) == pytest.approx(1.0)  # mean 0
    assert analyze.exact_p([4, 5, 6], [1, 2, 3], paired=False) == pytest.approx(2 / 20)  # C(6, 3) splits


def test_t_tests_p_is_below_five_percent_exactly_when_the_interval_decides():
    a, b = [0.50, 0.52, 0.55, 0.49], [0.40, 0.45, 0.41, 0.44]
    for paired in (True, False):
        difference, low, high, zero, equivalence = analyze.t_test(a, b, paired, margin=0.1)
        assert (zero < 0.05) == (low > 0 or high < 0)
        for margin in (0.1, 0.2, 0.3):
            *_, equivalence = analyze.t_test(a, b, paired, margin=margin)
            assert (equivalence < 0.05) == (-margin <= low and high <= margin), (paired, margin)


@pytest.mark.filterwarnings("ignore:Precision loss")  # the planted latents order the tasks identically in every run
def test_verdicts_pair_memories_of_one_algorithm_and_use_scipys_intervals(tmp_path):
    """Planted success per seed: PEARL short beats long on every seed by 0.1 (paired), VariBAD long is far
    above PEARL long (Welch); the intervals are scipy's, the labels follow the rule."""
    from scipy import stats

    runs = tmp_path / "runs"
    for seed, long_ in enumerate([0.2, 0.4, 0.3]):
        make_run(runs, "point", "pearl", "long", seed, long_, [1] * 5)
        make_run(runs, "point", "pearl", "short", seed, long_ + 0.08 + 0.02 * seed, [1] * 5)  # +0.08, +0.10, +0.12
        make_run(runs, "point", "varibad", "long", seed, 0.9 - 0.02 * seed, [1] * 5)
    groups = analyze.group_runs(analyze.load_runs(runs)[0])
    rows = {(row["finding"][0], row["env"]): row for row in analyze.verdict_rows(groups)}
    memory = rows[("2", "point")]
    assert memory["paired"] and memory["seeds"][0] == [0, 1, 2]
    expected = stats.ttest_rel(memory["a"], memory["b"]).confidence_interval(0.95)
    assert (memory["low"], memory["high"]) == pytest.approx((expected.low, expected.high))
    assert memory["difference"] == pytest.approx(0.1) and memory["label"] == "supported"
    algorithms = rows[("1", "point")]
    expected = stats.ttest_ind(algorithms["a"], algorithms["b"], equal_var=False).confidence_interval(0.95)
    assert algorithms["a"] == pytest.approx([0.9, 0.88, 0.86]) and algorithms["b"] == pytest.approx([0.2, 0.4, 0.3])
    assert not algorithms["paired"] and (algorithms["low"], algorithms["high"]) == pytest.approx((expected.low, expected.high))
    assert algorithms["label"] == "supported"
    analyze.write_verdicts(groups, tmp_path / "verdicts.md")
    text = (tmp_path / "verdicts.md").read_text(encoding="utf-8")
    assert "| 2 | point | success (ep 1-5) | pearl short − long | a better (higher) |" in text
    assert ("2", "cheetah") not in rows  # no runs, no row



def test_the_checks_label_the_course_budget_and_bf16_by_the_findings_rule(tmp_path):
    """Planted: at --budget course VariBAD long is 0.3 above short and 0.6 above PEARL long on 3 seeds, and bf16
    PEARL short is fp32's within 0.005 per seed: course.md reads supported twice (no study runs: no study rows),
    precision.md supported, with a row per pair of runs. An older fp32 run of seed 0 (longer, far off) is left out
    of the comparison and of its cost, as a seed's later run stands for it."""
    runs = tmp_path / "runs"
    course = dict(budget="course", iterations=100, rl_updates_per_iter=100)
    make_run(runs, "point", "pearl", "short", 0, 0.9, [1] * 5, eval_rows=10)
    for seed in range(3):
        make_run(runs, "point", "varibad", "long", seed, 0.8 - 0.02 * seed, [1] * 5, **course)
        make_run(runs, "point", "varibad", "short", seed, 0.5 - 0.03 * seed, [1] * 5, **course)
        make_run(runs, "point", "pearl", "long", seed, 0.2 + 0.02 * seed, [1] * 5, **course)
        make_run(runs, "point", "pearl", "short", seed, 0.4 + 0.05 * seed, [1] * 5)
        make_run(runs, "point", "pearl", "short", seed, 0.4 + 0.05 * seed + 0.005 * (seed - 1), [1] * 5,
                 precision="bf16")
    groups = analyze.group_runs(analyze.load_runs(runs)[0])
    for name, checks in analyze.CHECKS.items():
        analyze.write_checks(groups, tmp_path / name, checks)
    course_rows = [line for line in (tmp_path / "course.md").read_text().splitlines() if line.startswith("| point")]
    assert len(course_rows) == 2 and all("**supported**" in line for line in course_rows), course_rows
    assert "| varibad long − pearl long (budget=course) | a better | 0.800 0.780 0.760 | 0.200 0.220 0.240 | " \
           "+0.560 [" in course_rows[0]
    precision = (tmp_path / "precision.md").read_text()
    assert "| point | success (ep 1-5) | pearl short: precision=bf16 − precision=fp32 | no effect (±0.1) |" in precision
    assert "**supported**" in precision and precision.count("| point | pearl short: precision=bf16 − precision=fp32 |") == 3
    assert "| 0.400 0.450 0.500 | +0.000 [" in precision and "| **supported** | 0.1 wall / 0.1 wall |" in precision


def test_the_course_arm_is_what_budget_course_changes():
    """analyze.py's course arm is the scripts' COURSE_BUDGET: the settings in which `--budget course` departs."""
    for algo in ("pearl", "varibad"):
        course, = analyze.ask_script(algo, [["--env", "point", "--budget", "course"]])
        defaults = analyze.script_defaults(algo)["point"]
        changed = {key: value for key, value in course.items()
                   if key not in analyze.BOOKKEEPING and value != defaults.get(key)}
        assert changed == analyze.COURSE == analyze.ARMS["course budget"][algo]


def test_a_comparison_with_one_seed_says_too_few_seeds_instead_of_vanishing(tmp_path):
    """VariBAD on seed 0 only, PEARL on seeds 0-2: its rows are in the table, without an interval, labelled
    too few seeds; a comparison without runs in one of its cells still has no row."""
    runs = tmp_path / "runs"
    for seed in range(3):
        make_run(runs, "point", "pearl", "long", seed, 0.2 + 0.1 * seed, [1] * 5)
    make_run(runs, "point", "varibad", "long", 0, 0.9, [1] * 5)
    make_run(runs, "point", "varibad", "short", 0, 0.8, [1] * 5)
    groups = analyze.group_runs(analyze.load_runs(runs)[0])
    rows = {(row["finding"][0], row["env"]): row for row in analyze.verdict_rows(groups)}
    for finding, a, b in (("1", [0.9], [0.2, 0.3, 0.4]), ("3", [0.8], [0.9])):
        row = rows[(finding, "point")]
        assert row["label"] == "too few seeds" and row["difference"] is None
        assert row["a"] == pytest.approx(a) and row["b"] == pytest.approx(b)
    assert ("2", "point") not in rows  # no PEARL short runs: nothing to compare
    analyze.write_verdicts(groups, tmp_path / "verdicts.md")
    text = (tmp_path / "verdicts.md").read_text(encoding="utf-8")
    assert "| 3 | point | success (ep 1-5) | varibad short − long | no effect (±0.1) | 0.800 | 0.900 | – | " \
           "paired, seeds 0 | – | – | **too few seeds** | – | – | ep 1: too few seeds; ep 2: too few seeds; " \
           "ep 2-5: too few seeds |" in text

def test_seeds_to_decide_grows_with_the_noise():
    a, b = [0.30, 0.50, 0.40], [0.25, 0.35, 0.45]
    few = analyze.seeds_to_decide(a, b, paired=False, margin=0.1)
    noisier = analyze.seeds_to_decide([0.1, 0.7, 0.4], [0.05, 0.55, 0.4], paired=False, margin=0.1, most=1000)
    assert few is not None and noisier is not None and 3 < few < noisier


def test_seeds_to_decide_has_the_power_of_the_noncentral_t():
    """Without a margin an effect claim is decided when the interval excludes 0: the simulated 80% matches
    the noncentral t's power, and a row with no effect is never decided."""
    from scipy import stats

    d = np.array([0.05, 0.10, 0.02, 0.08, -0.01])
    exact = next(n for n in range(6, 100) if stats.nct.sf(stats.t.ppf(0.975, n - 1), n - 1,
                                                          d.mean() / (d.std(ddof=1) / np.sqrt(n))) >= 0.8)
    simulated = analyze.seeds_to_decide(d, np.zeros(5), paired=True, margin=0.0)
    assert abs(simulated - exact) <= 1
    assert analyze.seeds_to_decide([0.3, 0.31, 0.29], [0.3, 0.3, 0.3], paired=True, margin=0.0,
                                   most=30) is None  # no effect and no margin: never decided


def test_plan_takes_a_flag_an_older_run_lacks_as_its_default(tmp_path, capsys):
    """A run from before --oracle existed ran without it: it counts for the default cell, not the oracle's."""
    results = tmp_path / "results"
    make_run(results, "point", "pearl", "short", 0, 0.5, [1] * 5)  # its config has no "oracle" key
    argv = ["plan", "--env", "point", "--algo", "pearl", "--memory", "short", "--seeds", "0", "--results", str(results)]
    assert analyze.main(argv) == 0 and capsys.readouterr().out == ""
    assert analyze.main(argv + ["--", "--oracle"]) == 0
    assert capsys.readouterr().out.strip().endswith("--seed 0 --threads 1 --out " + str(results) + " --oracle")


@pytest.mark.filterwarnings("ignore:Precision loss")  # planted runs: nearly equal values within a seed
def test_last_k_runs_are_drawn_against_k_not_as_more_legend_entries(tmp_path, monkeypatch):
    """K is a number: last-K groups go to dial_<env>.png (short = 1, long = all), not to arm figures, and
    their line styles follow K. The second panel is the representation shift, from the runs that measured it."""
    for seed in (0, 1):
        for k, (memory, success) in enumerate([("short", 0.3), ("last-2", 0.4), ("last-8", 0.5), ("long", 0.6)]):
            folder = make_run(tmp_path / "runs", "point", "pearl", memory, seed, success + 0.02 * seed, [1] * 5,
                              iterations=150, tasks_per_iter=5)
            if memory != "last-2":  # last-2: runs from before the measurement
                plant_shift(folder, k + 0.1 * seed)
    for memory in ("short", "long"):  # seed 2 is not on the dial: its short and long runs stay off the figure
        make_run(tmp_path / "runs", "point", "pearl", memory, 2, 0.95, [1] * 5, iterations=150, tasks_per_iter=5)
    drawn = {}
    real_save = analyze.save
    monkeypatch.setattr(analyze, "save", lambda fig, path: drawn.setdefault(path.name, fig) and real_save(fig, path))
    assert analyze.main([str(tmp_path / "runs"), "--out", str(tmp_path / "figures")]) == 0
    assert "dial_point.png" in drawn and not any(name.startswith("arm_") for name in drawn)
    line = drawn["dial_point.png"].axes[0].lines[0]
    assert list(line.get_xdata()) == [1, 2, 8, 1 + 150 * 5 / 80]  # long at the rounds a task holds at the end
    np.testing.assert_allclose(line.get_ydata(), [0.31, 0.41, 0.51, 0.61])
    shift = drawn["dial_point.png"].axes[1].lines[0]
    assert list(shift.get_xdata()) == [1, 8, 1 + 150 * 5 / 80]
    np.testing.assert_allclose(shift.get_ydata(), [0.05, 2.05, 3.05])
    memories = ["long", "short", "last-8", "last-2"]
    styles = [analyze.style(("point", "pearl", m, ""), memories)["linestyle"] for m in ("last-2", "last-8")]
    assert styles[0] != styles[1]


@pytest.mark.filterwarnings("ignore:Precision loss")  # planted runs: nearly equal values within a seed
def test_the_dial_verdicts_read_slopes_against_k_and_the_rank_correlation_of_shift_and_adaptation(tmp_path):
    """Planted: PEARL's success falls by 0.05 per doubling of K while its shift grows by 0.5; VariBAD's
    success and shift stay flat. Long memory sits at the rounds a task holds (PEARL: 1 + 150 * 5 / 80). The
    slopes, their labels and the per-seed Spearman row follow; seed 1's last two points swap their success."""
    held = np.log2(1 + 150 * 5 / 80)
    dial = [("short", 0), ("last-2", 1), ("last-4", 2), ("last-8", 3), ("long", held)]
    for seed in (0, 1, 2):
        for memory, x in dial:
            swapped = {3: held, held: 3}.get(x, x) if seed == 1 else x
            for algo, success, shift in (("pearl", 0.6 - 0.05 * swapped, 0.5 * x), ("varibad", 0.5, 0.2)):
                success += 0.001 * seed
                iterations = 150 if algo == "pearl" else 200  # each script's point default
                folder = make_run(tmp_path, "point", algo, memory, seed, success, [1] * 5, iterations=iterations,
                                  tasks_per_iter=5)
                plant_shift(folder, shift + 0.01 * seed)
    for memory, success in (("short", 0.1), ("long", 0.9)):  # seed 3: the paper's pair alone, not on the dial
        make_run(tmp_path, "point", "pearl", memory, 3, success, [1] * 5, iterations=150, tasks_per_iter=5)
    runs, _ = analyze.load_runs(tmp_path)
    rows = {(row["algo"], row["what"]): row for row in analyze.dial_rows(analyze.group_runs(runs))}
    falls = rows[("pearl", "adaptation per doubling of K")]
    assert len(falls["values"]) == 3 and "seeds 0,1,2" in falls["test"]
    assert falls["estimate"] == pytest.approx(-0.05, abs=0.004) and falls["label"] == "supported"
    grows = rows[("pearl", "shift per doubling of K")]
    assert grows["estimate"] == pytest.approx(0.5) and grows["label"] == "supported"
    assert "no run stored a noise floor" in grows["test"]
    spearman = rows[("pearl", "shift against adaptation (Spearman per seed)")]
    assert spearman["values"] == pytest.approx([-1.0, -0.9, -1.0]) and spearman["label"] == "supported"
    assert "seeds 0,1,2" in spearman["test"]
    flat = rows[("varibad", "adaptation per doubling of K")]
    assert flat["estimate"] == pytest.approx(0, abs=1e-9) and flat["label"] == "supported"
    assert rows[("varibad", "shift per doubling of K")]["label"] == "supported"
    table = analyze.dial_table(analyze.group_runs(runs))
    assert sum(line.startswith("| point |") for line in table) == len(rows) == 6
    analyze.write_dial_verdicts(analyze.group_runs(runs), tmp_path / "dial.md")  # its own file, not verdicts.md
    analyze.write_verdicts(analyze.group_runs(runs), tmp_path / "verdicts.md")
    assert (tmp_path / "dial.md").read_text(encoding="utf-8").count("| point |") == 6
    assert "per doubling of K" not in (tmp_path / "verdicts.md").read_text(encoding="utf-8")
    short_only = [run for run in runs if run["memory"] in ("short", "long")]
    analyze.write_dial_verdicts(analyze.group_runs(short_only), tmp_path / "dial.md")
    assert not (tmp_path / "dial.md").exists()  # no last-K runs, no dial verdicts (and no stale file)


def test_a_new_flag_recorded_at_its_resolved_default_pools_with_runs_from_before_it(tmp_path):
    """--critic-lr resolves to --lr: a run recording 3e-4 is the same experiment as one from before the flag."""
    make_run(tmp_path, "point", "pearl", "short", 0, 0.4, [1] * 5)  # no critic_lr key
    make_run(tmp_path, "point", "pearl", "short", 1, 0.4, [1] * 5, critic_lr=3e-4)
    make_run(tmp_path, "point", "pearl", "short", 2, 0.4, [1] * 5, critic_lr=1e-3)
    groups = analyze.group_runs(analyze.load_runs(tmp_path)[0])
    assert {key: [run["seed"] for run in runs] for key, runs in groups.items()} == {
        ("point", "pearl", "short", ""): [0, 1], ("point", "pearl", "short", "critic_lr=0.001"): [2]}


def test_a_run_from_before_a_flag_holds_the_value_it_had_not_todays_default(tmp_path):
    """The ant's tests sample their actions by default now; a run from before --sample-test-actions tested
    the mean action, so it is the arm sample_test_actions=False, and a run of today's defaults is the cell."""
    make_run(tmp_path, "ant", "pearl", "short", 0, 0.4, [1] * 5)  # no sample_test_actions key
    make_run(tmp_path, "ant", "pearl", "short", 1, 0.4, [1] * 5)
    make_run(tmp_path, "ant", "pearl", "short", 2, 0.4, [1] * 5, sample_test_actions=True)
    groups = analyze.group_runs(analyze.load_runs(tmp_path)[0])
    assert {key: [run["seed"] for run in runs] for key, runs in groups.items()} == {
        ("ant", "pearl", "short", ""): [2], ("ant", "pearl", "short", "sample_test_actions=False"): [0, 1]}


def test_the_per_run_table_shows_the_cpu_time_where_the_run_logged_it(tmp_path):
    folder = make_run(tmp_path, "point", "pearl", "long", 0, 0.5, [1] * 5)
    with open(folder / "progress.csv", newline="") as file:
        rows = list(csv.DictReader(file))
    for i, row in enumerate(rows):
        row["cpu_time_s"] = f"{3.0 * (i + 1):.2f}"
    with open(folder / "progress.csv", "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    analyze.write_summary(analyze.group_runs(analyze.load_runs(tmp_path)[0]), tmp_path / "summary.md")
    line = [row for row in (tmp_path / "summary.md").read_text(encoding="utf-8").splitlines() if row.startswith("| pearl")]
    assert line[-1].endswith(f" | {3.0 * len(rows):.0f} |")


def test_the_paths_figure_names_its_one_goal_once_and_each_panel_its_episodes(tmp_path, monkeypatch):
    """paths_<env>.png shows one goal in every panel: its angle goes in the figure's title, so the panels'
    titles (group, success and final distance per episode) stay short enough not to run into each other."""
    for memory in ("long", "short"):
        make_run(tmp_path / "runs", "ant", "pearl", memory, 0, success=0.5, returns=[1] * 5)
    drawn = {}
    real_save = analyze.save
    monkeypatch.setattr(analyze, "save", lambda fig, path: drawn.setdefault(path.name, fig) and real_save(fig, path))
    assert analyze.main([str(tmp_path / "runs"), "--out", str(tmp_path / "figures"), "--all-figures"]) == 0
    figure = drawn["paths_ant.png"]
    middle = np.degrees(np.linspace(0.1, np.pi - 0.1, TASKS))[TASKS // 2]  # the planted median goal
    assert f"goal angle {middle:.0f}°" in figure.get_suptitle()
    titles = [ax.get_title() for ax in figure.axes if ax.get_title()]
    assert len(titles) == 2 and all("goal angle" not in title and "success 0.5 0.5" in title for title in titles)
    behaviour = drawn["behaviour_ant_pearl_long.png"]  # there each panel is another goal: each names its own
    assert all("goal angle" in ax.get_title() for ax in behaviour.axes if ax.get_title())


def test_the_ant_study_tables_hold_each_seed_its_periodic_evaluations_and_its_retest(tmp_path):
    """ant_study.md: today's-default ant runs only (an older setting stays out), a "–" for a seed a group
    lacks, the evaluation nearest B/4 and B (B: the configured iterations), and each training run beside the
    mean-action retest of its own model.pt."""
    today = dict(iterations=8, sample_test_actions=True, oracle=False)  # 6 progress rows: B's evaluation is the last
    make_run(tmp_path, "ant", "pearl", "long", 0, 0.3, [1] * 5, **today)
    short = make_run(tmp_path, "ant", "pearl", "short", 0, 0.5, [1] * 5, **today)
    make_run(tmp_path, "ant", "pearl", "short", 1, 0.7, [1] * 5, **today)
    make_run(tmp_path, "ant", "pearl", "short", 0, 0.1, [1] * 5, **{**today, "sample_test_actions": False},
             eval_only=str(short / "model.pt"))
    make_run(tmp_path, "ant", "pearl", "short", 0, 0.9, [1] * 5, **{**today, "iterations": 3})  # an older arm
    groups = analyze.group_runs(analyze.load_runs(tmp_path)[0])
    lines = analyze.ant_study_tables(groups)
    first, evals = lines[:lines.index("")], lines[lines.index("") + 1:]
    rows = {line.split(" | ")[0].strip("| "): line for line in first if line.startswith("| PEARL")}
    assert lines[0].startswith("| run | seed 0 | seed 1 | mean ± std") and len(rows) == 3  # not iterations=3
    # the planted paths end (4 - e) * 0.15 from the goal in episode e (0-based), for every task and run
    assert rows["PEARL long"].startswith("| PEARL long | 0.600 0.450 0.300 0.150 0.000 | – | 0.600 / 0.450 / 0.000 | 0.300 |")
    # no CPU time column: these runs' progress.csv does not log it
    assert rows["PEARL short `sample_test_actions=False`"].endswith("| 0.100 0.100 0.100 0.100 0.100 | 8 |")
    assert rows["PEARL short"].endswith("| 0.600 0.600 0.600 0.600 0.600 | 8 |")  # success (0.5 + 0.7) / 2
    evals = [line for line in evals if line.startswith("| PEARL short | ")]
    # seed 0: eval rows after iterations 2, 4, 6 with success (2, 4, 6) / 6 * 0.5 and distance 1 - success
    assert evals[0] == ("| PEARL short | 0 | 8 | – | 2, – s: 0.833 (0.17) | 4, – s: 0.667 (0.33) | "
                        "6, – s: 0.500 (0.50) | 0.450 (0.500) | 0.450 (0.100) |")
    assert evals[1].endswith("| 0.450 (0.700) | – |")  # seed 1 has no retest
    analyze.write_ant_study(groups, tmp_path / "ant_study.md")
    assert (tmp_path / "ant_study.md").exists()
    analyze.write_ant_study(analyze.group_runs([]), tmp_path / "ant_study.md")
    assert not (tmp_path / "ant_study.md").exists()  # no ant study runs, no (stale) file


def test_results_tables_split_the_study_from_the_tuning_runs_and_name_each_departure(tmp_path):
    """tables.md: the study's table per env holds seeds below 100 only, with each seed's planted success and
    its mean ± std; the dial lists its runs by K; a tuning run (seed >= 100) is listed with the flags in which
    it departs from today's defaults, whose values a config lacks being the ones it had then."""
    for seed, level in ((0, 0.2), (1, 0.4), (100, 0.9)):
        make_run(tmp_path, "point", "pearl", "short", seed, level, [1] * 5)
        make_run(tmp_path, "point", "pearl", "long", seed, level / 2, [1] * 5)
    make_run(tmp_path, "point", "pearl", "last-2", 0, 0.3, [1] * 5)
    make_run(tmp_path, "point", "pearl", "short", 101, 0.6, [1] * 5, gamma=0.5, dense_critic=True)
    make_run(tmp_path, "ant", "pearl", "short", 100, 0.7, [1] * 5, oracle=True, iterations=9)
    groups = analyze.group_runs(analyze.load_runs(tmp_path)[0])
    study = analyze.study_tables(groups)
    assert sorted(study) == ["dial-point", "point"]
    assert study["point"][0] == "| run | seed 0 | seed 1 | mean ± std over seeds: ep 1 / 2 / 5 | mean of ep 1-5 | wall s per run |"
    assert study["point"][2:] == [  # sorted groups: long, last-2, short; 0.3 and 0.2: std of (0.1, 0.2), (0.2, 0.4)
        "| PEARL long | 0.100 0.100 0.100 0.100 0.100 | 0.200 0.200 0.200 0.200 0.200 | 0.150 ± 0.071 / 0.150 ± 0.071 / "
        "0.150 ± 0.071 | 0.150 ± 0.071 | 8 |",
        "| PEARL short | 0.200 0.200 0.200 0.200 0.200 | 0.400 0.400 0.400 0.400 0.400 | 0.300 ± 0.141 / 0.300 ± 0.141 / "
        "0.300 ± 0.141 | 0.300 ± 0.141 | 8 |"]
    dial = [line.split(" | ")[:3] for line in study["dial-point"][2:]]
    assert dial == [["| pearl", "1 (short)", "0"], ["| pearl", "2", "0"], ["| pearl", "all (long)", "0"]]  # seed 1: no last-K
    tuning = analyze.tuning_tables(groups)
    assert sorted(tuning) == ["tune-ant", "tune-ant-evals", "tune-point"]
    departures = {line.split(" | ")[2]: line.split(" | ")[3] for line in tuning["tune-point"][2:] if "| short |" in line}
    assert departures == {"100": "`defaults`", "101": "`--gamma 0.5 --dense-critic`"}
    # the ant's test default is sampled actions; a config from before the flag ran on the mean action
    assert tuning["tune-ant"][2].split(" | ")[3] == "`--oracle --iterations 9 --no-sample-test-actions`"
    # its evaluations (distance 1 - success, success (1, 2, 3) / 3 * 0.7) on the wall clock: no CPU time logged
    assert tuning["tune-ant-evals"][2].split(" | ")[2:4] == ["wall", "0: 0.767 (0.23), 0: 0.533 (0.47), 0: 0.300 (0.70)"]
    analyze.write_results_tables(groups, tmp_path / "tables.md")
    text = (tmp_path / "tables.md").read_text()
    assert text.count("<!-- table ") == 2 * 5 and "<!-- table tune-point: begin -->\n| algo | memory | seed |" in text
    analyze.write_results_tables(analyze.group_runs([]), tmp_path / "tables.md")
    assert not (tmp_path / "tables.md").exists()


def test_a_truncated_progress_csv_is_skipped_with_its_reason(tmp_path, capsys):
    """A progress.csv cut in its last row would report a wrong cost (env steps, wall time) as if finished."""
    whole = make_run(tmp_path, "point", "pearl", "short", 0, 0.5, [1] * 5)
    cut = make_run(tmp_path, "point", "pearl", "short", 1, 0.5, [1] * 5)
    text = (cut / "progress.csv").read_bytes()
    (cut / "progress.csv").write_bytes(text[:-6])  # the last row loses its end
    fields = make_run(tmp_path, "point", "pearl", "short", 2, 0.5, [1] * 5)
    lines = (fields / "progress.csv").read_text().splitlines()
    (fields / "progress.csv").write_text("\n".join(lines[:-1] + [",".join(lines[-1].split(",")[:3])]) + "\n")
    runs, skipped = analyze.load_runs(tmp_path)
    assert [run["folder"] for run in runs] == [whole]
    reasons = dict(skipped)
    assert "partial row" in reasons[cut] and "partial row" in reasons[fields], reasons


def test_a_partial_retest_is_skipped_and_plan_does_not_count_it(tmp_path, capsys):
    """A retest of a stopped run's checkpoint records the iterations its agent trained: not a finished run."""
    results = tmp_path / "results"
    make_run(results, "point", "pearl", "long", 0, 0.5, [1] * 5, iterations=150, trained_iterations=40)
    runs, skipped = analyze.load_runs(results)
    assert not runs and "a partial retest: its agent trained 40 of 150 iterations" in skipped[0][1]
    assert analyze.main(["plan", "--env", "point", "--algo", "pearl", "--memory", "long", "--seeds", "0",
                         "--results", str(results), "--out", str(tmp_path / "runs")]) == 0
    assert capsys.readouterr().out.startswith("python pearl.py --env point --memory long --seed 0 ")


def test_a_retest_with_the_settings_of_its_run_is_not_another_seed(tmp_path):
    make_run(tmp_path, "point", "pearl", "long", 0, 0.5, [1] * 5)
    make_run(tmp_path, "point", "pearl", "long", 0, 0.5, [1] * 5, eval_only="runs/x/model.pt")
    groups = analyze.group_runs(analyze.load_runs(tmp_path)[0])
    assert sorted(key[3] for key in groups) == ["", "retest"] and all(len(g) == 1 for g in groups.values())
