"""analyze.py on small synthetic run folders with planted numbers (SPEC section 7)."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import analyze  # noqa: E402

TASKS, RUNS, EPISODES = 8, 5, 5  # 40 latents per run for the t-SNE


def make_run(root, env, algo, memory, seed, success, returns, eval_rows=3, progress=True, adaptation=True):
    """A run folder whose final test has success[..., k] == success and returns[..., k] == returns[k]."""
    folder = root / f"{env}__{algo}__{memory}__s{seed}__{1700000000 + seed}"
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps({"env": env, "algo": algo, "memory": memory, "seed": seed}))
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
        np.savez(folder / "adaptation.npz", returns=planted, success=np.full((TASKS, RUNS, EPISODES), success),
                 latents=latents, tasks=tasks, positions=positions)
    lines = []
    if progress:
        columns = ["iteration", "env_steps", "updates", "wall_time_s", "q_loss"]
        columns += [f"eval_return_ep{k}" for k in range(1, 6)] + [f"eval_success_ep{k}" for k in range(1, 6)]
        lines.append(",".join(columns))
        for it in range(2 * eval_rows):
            cells = [it, 1000 * (it + 1), 50 * (it + 1), 1.5 * it, 0.1]
            if it % 2 == 1:  # every second row is an evaluation row
                level = min(1.0, (it + 1) / (2 * eval_rows)) * (success if env != "cheetah" else 1.0)
                cells += [10 * level + k for k in range(5)] + [level] * 5
            else:
                cells += [""] * 10
            lines.append(",".join(str(c) for c in cells))
    (folder / "progress.csv").write_text("\n".join(lines) + ("\n" if lines else ""))
    return folder


def build_runs(root):
    """2 seeds of point/pearl/long (success 0.2 and 0.4), point/varibad/short, one cheetah run."""
    make_run(root, "point", "pearl", "long", 0, success=0.2, returns=[1, 2, 3, 4, 5])
    make_run(root, "point", "pearl", "long", 1, success=0.4, returns=[3, 4, 5, 6, 7], eval_rows=2)  # fewer eval rows
    make_run(root / "nested", "point", "varibad", "short", 0, success=0.5, returns=[10, 20, 30, 40, 50])
    make_run(root, "cheetah", "pearl", "long", 0, success=0.75, returns=[-100, -90, -80, -70, -60])
    return root


FIGURES = ["training_curves.png", "adaptation.png", "tsne_point_pearl.png", "tsne_point_varibad.png",
           "tsne_cheetah_pearl.png", "behaviour_point_pearl_long.png", "behaviour_point_varibad_short.png",
           "behaviour_cheetah_pearl_long.png"]


@pytest.fixture(scope="module")
def output(tmp_path_factory):
    runs = build_runs(tmp_path_factory.mktemp("runs"))
    out = tmp_path_factory.mktemp("figures")
    assert analyze.main([str(runs), "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("name", FIGURES + ["summary.md"])
def test_every_output_is_written(output, name):
    size = (output / name).stat().st_size
    assert 0 < size < 300_000


def test_summary_holds_the_planted_numbers(output):
    text = (output / "summary.md").read_text(encoding="utf-8")
    rows = {tuple(cell.strip() for cell in line.strip("|").split("|")[:3]): line
            for line in text.splitlines() if line.startswith("| ") and "---" not in line}
    pearl = rows[("point", "pearl", "long")]
    assert "| 2 |" in pearl  # two seeds
    assert pearl.count("0.30 ± 0.10") == 5  # success 0.2 and 0.4 in every episode
    for k in range(5):  # returns k+1 and k+3: mean k+2, std 1
        assert f"{k + 2:.2f} ± 1.00" in pearl
    varibad = rows[("point", "varibad", "short")]
    assert varibad.count("0.50 ± 0.00") == 5 and "50.00 ± 0.00" in varibad
    cheetah = rows[("cheetah", "pearl", "long")]
    assert cheetah.count("0.75 ± 0.00") == 5 and "-100.00 ± 0.00" in cheetah
    assert r"\|v-v*\| ep 1" in text and "success ep 5" in text and "return ep 5" in text
    assert text.index("| cheetah |") < text.index("| point | pearl") < text.index("| point | varibad")
    # A valid markdown table: every row of a section has as many cells as its header.
    for line in text.splitlines():
        if line.startswith("|"):
            assert len(line.replace(r"\|", "").strip("|").split("|")) == 4 + 2 * 5


def test_half_written_runs_are_skipped_with_a_message(tmp_path, capsys):
    runs = tmp_path / "runs"
    make_run(runs, "point", "pearl", "short", 0, success=1.0, returns=[5] * 5)  # a single valid run
    no_npz = make_run(runs, "point", "pearl", "short", 1, 1.0, [5] * 5, adaptation=False)
    empty = make_run(runs, "point", "pearl", "short", 2, 1.0, [5] * 5, progress=False)
    bad_config = make_run(runs, "point", "pearl", "short", 3, 1.0, [5] * 5)
    (bad_config / "config.json").write_text('{"env": "point", "alg')
    bad_npz = make_run(runs, "point", "pearl", "short", 4, 1.0, [5] * 5)
    (bad_npz / "adaptation.npz").write_bytes(b"PK\x03\x04 truncated")
    no_latents = make_run(runs, "point", "pearl", "short", 5, 1.0, [5] * 5)
    with np.load(no_latents / "adaptation.npz") as data:
        arrays = {key: data[key] for key in data.files if key != "latents"}
    np.savez(no_latents / "adaptation.npz", **arrays)

    out = tmp_path / "figures"
    assert analyze.main([str(runs), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert f"skipping {no_npz}: no adaptation.npz" in err
    assert f"skipping {empty}: progress.csv is empty" in err
    assert f"skipping {bad_config}: config.json unreadable" in err
    assert f"skipping {bad_npz}: adaptation.npz unreadable" in err
    assert f"skipping {no_latents}: adaptation.npz lacks the array(s) latents" in err
    assert "found 1 runs in 1 groups" in err
    for name in ["training_curves.png", "adaptation.png", "tsne_point_pearl.png", "behaviour_point_pearl_short.png"]:
        assert (out / name).stat().st_size > 0
        assert f"wrote {out / name}" in err
    assert "| point | pearl | short | 1 | 1.00 ± 0.00 |" in (out / "summary.md").read_text(encoding="utf-8")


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
    err = capsys.readouterr().err
    assert "no adaptation.npz" in err and "none of the 1 run folder(s)" in err


def test_command_line_exit_code(tmp_path):
    result = subprocess.run([sys.executable, str(ROOT / "analyze.py"), str(tmp_path)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert "error: no run folders" in result.stderr and "usage:" in result.stderr
