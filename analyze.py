"""Figures, tables and a study plan from run folders (their format: results/README.md; the outputs: README.md).

    python analyze.py RUNS_DIR [--out RUNS_DIR/figures] [--seeds 0-9] [--all-figures]
    python analyze.py plan --env point --algo pearl varibad --memory long short --seeds 0-4 \
        [--results results] [-- FLAGS]

Runs of one env and algo are grouped across seeds by memory and by every config value in which they differ (the
bookkeeping aside), so that an ablation is never pooled with the default; a group is named by its departure from
today's defaults. `plan` prints a command for each (seed, env, algo, memory) cell without a finished run.
"""
import argparse
import contextlib
import csv
import functools
import hashlib
import io
import itertools
import json
import os
import re
import shlex
import subprocess
import sys
import tempfile
import textwrap
from collections import Counter, defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: files only
import matplotlib.pyplot as plt
import numpy as np
from PIL import Image  # installed with matplotlib: the figures are saved in 256 colours
from scipy import stats  # installed with scikit-learn: the t tests and their confidence intervals
from sklearn.manifold import TSNE
from threadpoolctl import threadpool_limits  # a scikit-learn dependency

from buffers import MEMORY_MODES, memory_rounds  # numpy only: the memory modes and their number of rounds
from envs import ENV_NAMES, GOAL_RADIUS, make_task_sets  # names, the goal disc (point, ant), the task sets

CHEETAH_DT = 0.05  # HalfCheetah-v5: frame_skip 5 x timestep 0.01 s
SPEED_BAND = 0.5  # the cheetah's sparse bonus band |v - v*| <= 0.5 (envs.VELOCITY_BAND)
EXTRA_METRICS = {"cheetah": ("speed_error", "speed error |v - v*| (2nd half)"),  # beside return and success
                 "ant": ("final_distance", "distance to the goal at the end")}
METRIC_NAMES = {"success": "success", "returns": "return", "final_distance": "final distance",
                "speed_error": "speed error", "latent_order": "latent order"}
# Config fields that never make two runs different experiments (besides the seed): evaluating never changes training.
BOOKKEEPING = {"seed", "out", "threads", "device", "eval_only", "resume", "checkpoint_every", "versions",
               "command_line", "eval_every", "eval_runs", "final_runs", "trained_iterations",
               "resumed_on_other_threads"}
PAPER_MEMORIES = ("long", "short")  # the paper's cells, at the defaults; every other group is an arm or on the dial
TUNING_SEEDS = 100  # the defaults were tuned on seeds >= 100; the study's seeds lie below


def log(message):
    print(message, flush=True)  # progress and skipped folders; usage errors go to stderr (argparse)


def count_seeds(n):
    return f"{n} seed" + "s" * (n != 1)


def markdown_table(header, rows):
    return ["| " + " | ".join(row) + " |" for row in [header, ["---"] * len(header), *rows]]


def sample_std(values, axis=0):
    """The spread over seeds everywhere in this file: the sample std (ddof 1, NaN left out), 0 for one seed."""
    values = np.asarray(values, dtype=float)
    count = np.sum(np.isfinite(values), axis=axis)
    centred = values - np.nanmean(values, axis=axis, keepdims=True)
    return np.sqrt(np.nansum(centred**2, axis=axis) / np.maximum(count - 1, 1))


def mean_and_spread(values, digits):
    """A table cell: "mean ± sample std" over seeds; a single seed has no spread, so none is written."""
    values = np.asarray(values, dtype=float)
    return f"{values.mean():.{digits}f}" + (f" ± {sample_std(values):.{digits}f}" if len(values) > 1 else "")


def episode_means(runs, key):
    """[seeds, episodes]: each seed's final-test metric per episode, mean over tasks and runs."""
    means = [run["adaptation"][key].mean(axis=(0, 1)) for run in runs]
    episodes = min(len(m) for m in means)
    return np.array([m[:episodes] for m in means])


def is_oracle(key):  # a group of `pearl.py --oracle` runs: the ceiling, which knows the task instead of inferring it
    return "oracle=True" in key[3].split()


def is_retest(run):  # an `--eval-only` retest of a saved model: its progress.csv is a copy of its training run's
    return bool(run["config"]["eval_only"])


def is_dial(memory):
    return memory.startswith("last-")


def dial_position(memory):
    """Where a memory sits on the dial of rounds kept: last-K at K (short: 1), long after every K, other modes last."""
    try:
        kept = memory_rounds(memory)
    except ValueError:  # a mode an assignment added to buffers.py under another name
        return (2, 0, memory)
    return (1, 0, memory) if kept is None else (0, kept, memory)


# ============================================================================= 1. read the run folders
def load_run(folder):
    """One run folder as a dict, or a one-line reason (never the file's bytes) why it is skipped."""
    try:
        config = json.loads((folder / "config.json").read_text())
        env, algo, memory, seed = (config[key] for key in ("env", "algo", "memory", "seed"))
    except (OSError, ValueError, TypeError, KeyError) as error:
        return f"config.json unreadable ({type(error).__name__})"
    for key, kind, allowed in (("env", str, ENV_NAMES), ("algo", str, ("pearl", "varibad")), ("memory", str, None),
                               ("seed", int, None), ("episodes_per_task", int, None)):  # the fields computed with
        value = config.get(key, 1)
        if type(value) is not kind or (allowed and value not in allowed) or (kind is int and value < 0):
            expected = f"one of {', '.join(allowed)}" if allowed else "an integer >= 0" if kind is int else "a string"
            return f"config.json has {key} = {json.dumps(value)[:40]}, expected {expected}"
    if config.get("trained_iterations", config.get("iterations")) != config.get("iterations"):
        return f"a partial retest: its agent trained {config['trained_iterations']} of {config.get('iterations')} " \
            "iterations"
    try:
        with np.load(folder / "adaptation.npz") as data:
            adaptation = {key: data[key] for key in data.files}
    except FileNotFoundError:
        return "no adaptation.npz"
    except Exception as error:  # noqa: BLE001  (not a zip, truncated, corrupt member, pickled objects, ...)
        return f"adaptation.npz unreadable ({type(error).__name__}: not a complete .npz file)"
    required = ["returns", "success", "latents", "tasks", "positions"] + ["speed_error"] * (env == "cheetah")
    missing = [key for key in required if key not in adaptation]
    if missing:
        return f"adaptation.npz lacks the array(s) {', '.join(missing)}"
    not_numeric = [key for key, array in adaptation.items() if array.dtype.kind not in "biuf"]
    if not_numeric:
        return f"adaptation.npz array {not_numeric[0]} is not numeric ({adaptation[not_numeric[0]].dtype.kind})"
    shape = adaptation["returns"].shape  # [tasks, runs, episodes]
    # {array: (its dimensions, how many leading ones it shares with returns)}
    dims = dict(returns=(3, 3), success=(3, 3), latents=(3, 2), positions=(5, 3), tasks=(2, 1), speed_error=(3, 3),
                final_distance=(3, 3))
    wrong = [key for key, (ndim, lead) in dims.items()
             if key in adaptation and (adaptation[key].ndim != ndim or adaptation[key].shape[:lead] != shape[:lead])]
    if len(shape) != 3 or 0 in shape or wrong:
        bad = (wrong or ["returns"])[0]
        return f"adaptation.npz arrays have inconsistent shapes (returns {shape}, {bad} {adaptation[bad].shape})"
    last_dims = {"positions": 2, "tasks": 1 if env == "cheetah" else 2}  # xy; v* or the goal's xy
    odd = [key for key, size in last_dims.items() if adaptation[key].shape[-1] != size]
    odd += ["latents"] * (adaptation["latents"].shape[-1] == 0)
    if odd:
        return f"adaptation.npz array {odd[0]} has shape {adaptation[odd[0]].shape}, an unexpected last dimension"
    try:
        text = (folder / "progress.csv").read_text(encoding="utf-8")
        rows = list(csv.DictReader(io.StringIO(text, newline="")))
    except (OSError, csv.Error, UnicodeDecodeError) as error:
        return f"progress.csv unreadable ({type(error).__name__})"
    if not rows:
        return "progress.csv is empty"
    partial = [i for i, row in enumerate(rows) if None in row or None in row.values()]
    if partial or not text.endswith("\n"):  # rows are written whole: a cut file would report a wrong cost
        return f"progress.csv has a partial row (row {partial[0] if partial else len(rows) - 1})"
    try:
        cost = {key: float(rows[-1][key]) for key in ("env_steps", "wall_time_s")}
    except (KeyError, TypeError, ValueError):
        return "progress.csv lacks a numeric env_steps / wall_time_s in its last row"
    if not all(np.isfinite(value) and value >= 0 for value in cost.values()):
        return f"progress.csv's last row has env_steps {cost['env_steps']} and wall_time_s {cost['wall_time_s']}"
    fill_in_older_run(config, adaptation, rows)
    return dict(folder=folder, env=env, algo=algo, memory=memory, seed=seed, config=config, adaptation=adaptation,
                curve=read_eval_rows(rows), cpu_time_s=float(rows[-1]["cpu_time_s"]), **cost)


def read_eval_rows(rows):
    """progress.csv's evaluation rows as arrays: its clocks [n], and [n, episodes] for every metric it logs."""
    episodes = sum(1 for column in rows[0] if column and column.startswith("eval_return_ep"))
    metrics = {"returns": "return", "success": "success"}
    metrics.update({c[5:-4]: c[5:-4] for c in rows[0] if c and c.startswith("eval_") and c.endswith("_ep1")
                    and c[5:-4] not in ("return", "success")})
    clocks = dict(steps="env_steps", iteration="iteration", wall_time_s="wall_time_s", cpu_time_s="cpu_time_s")
    evals = []
    for row in rows:
        with contextlib.suppress(KeyError, TypeError, ValueError):  # the rows without an evaluation have empty cells
            evals.append({key: [float(row[f"eval_{name}_ep{k + 1}"]) for k in range(episodes)]
                          for key, name in metrics.items()} | {key: float(row[name]) for key, name in clocks.items()})
    curve = {key: np.array([values[key] for values in evals]).reshape(len(evals), episodes) for key in metrics}
    curve.update({key: np.array([values[key] for values in evals]) for key in clocks})
    curve["iteration"] = curve["iteration"] + 1  # progress.csv counts from 0
    return curve


# What analyze.py asks an algorithm script in a child process (analyze.py itself never imports one, nor torch): for
# each command line of a JSON list, the settings it resolves to or the script's error, as JSON on the last line.
ASK_SCRIPT = """import contextlib, io, json, sys
import {algo} as script
answers = []
for argv in json.loads(sys.argv[1]):
    errors = io.StringIO()
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(errors):
            answers.append(vars(script.parse_args(argv)[1]))
    except SystemExit:
        answers.append(errors.getvalue().strip().splitlines()[-1].partition("error: ")[2])
print(json.dumps(answers))"""


class ScriptRefused(ValueError):
    """An algorithm script could not answer (it failed to start, or rejected a command line)."""


def ask_script(algo, command_lines):
    """What `python ALGO.py ARGV` resolves its settings to today, for each ARGV: {key: value} or the script's error."""
    answer = subprocess.run([sys.executable, "-c", ASK_SCRIPT.format(algo=algo), json.dumps(command_lines)],
                            capture_output=True, text=True, cwd=Path(__file__).resolve().parent)
    if answer.returncode != 0:
        raise ScriptRefused((answer.stderr.strip().splitlines() or [f"exit code {answer.returncode}"])[-1])
    return json.loads(answer.stdout.strip().splitlines()[-1])


@functools.cache
def script_defaults(algo):
    """{env: the settings a run of `algo` on env resolves to when no flag is given}."""
    answers = ask_script(algo, [["--env", env] for env in ENV_NAMES])
    refused = [answer for answer in answers if isinstance(answer, str)]
    if refused:
        raise ScriptRefused(f"{algo}.py: {refused[0]}")
    return dict(zip(ENV_NAMES, answers))


# What a run had before a flag existed, where that is not the flag's default today: the ant's tests took the
# policy's mean action, VariBAD refreshed its beliefs every iteration.
BEFORE_THE_FLAG = {"sample_test_actions": False, "refresh_every": 1}


def fill_in_older_run(config, adaptation=None, rows=()):
    """Every branch for run folders from before a change: a flag added since, the CPU time, the ant's final distance
    and the shift's noise floor, filled in with what the run had (for plan, an unfinished run's config alone)."""
    defaults = script_defaults(config["algo"])[config["env"]]
    for key in sorted(defaults.keys() - config.keys()):  # by name: departures reads alike whatever the flags' order
        config[key] = BEFORE_THE_FLAG.get(key, defaults[key])
    if adaptation is None:
        return
    for row in rows:
        row["cpu_time_s"] = row.get("cpu_time_s") or "nan"
    if config["env"] == "ant" and "final_distance" not in adaptation:
        final_xy = adaptation["positions"][..., -1, :]  # [tasks, runs, episodes, 2]
        adaptation["final_distance"] = np.linalg.norm(final_xy - adaptation["tasks"][:, None, None, :2], axis=-1)
    if "shift_train_latents" in adaptation and "shift_floor_latents" not in adaptation:
        adaptation["shift_floor_latents"] = np.full_like(adaptation["shift_train_latents"], np.nan)


def load_runs(runs_dir, wanted_seeds=None):
    """Every complete run under runs_dir (recursively), and the folders skipped with their reasons."""
    runs, skipped = [], []
    for folder in sorted(path.parent for path in runs_dir.rglob("config.json")):
        run = load_run(folder)
        if isinstance(run, str):
            skipped.append((folder, run))
        elif wanted_seeds is None or run["seed"] in wanted_seeds:
            runs.append(run)
    return runs, skipped


def group_runs(runs):
    """{(env, algo, memory, setting): runs sorted by seed}; `setting` names the config values (bookkeeping and the
    seed aside) in which a run departs from the flag's default (where no run holds it: from the most common value)."""
    families, groups = defaultdict(list), defaultdict(list)
    for run in runs:
        families[(run["env"], run["algo"])].append(run)
    for (env, algo), members in families.items():
        keys = sorted({key for run in members for key in run["config"]} - BOOKKEEPING - {"env", "algo", "memory"})
        values = {key: Counter(json.dumps(run["config"].get(key)) for run in members).most_common() for key in keys}
        common = {}  # the flag's default where a run holds it, else the value held by the most runs
        for key, counts in values.items():
            default, tied = json.dumps(script_defaults(algo)[env].get(key)), [v for v, n in counts if n == counts[0][1]]
            common[key] = default if default in dict(counts) else tied[0] if len(tied) == 1 else None
        placed = [(run, " ".join(f"{key}={run['config'].get(key)}" for key in keys
                                 if len(values[key]) > 1 and json.dumps(run["config"].get(key)) != common[key]))
                  for run in members]
        trained = {(run["memory"], setting, run["seed"]) for run, setting in placed if not is_retest(run)}
        for run, setting in placed:
            if is_retest(run) and (run["memory"], setting, run["seed"]) in trained:
                setting = f"{setting} retest".strip()  # the same test of a run in the group: not another seed
            groups[(env, algo, run["memory"], setting)].append(run)
    return {key: sorted(members, key=lambda run: (run["seed"], str(run["folder"])))
            for key, members in sorted(groups.items())}


# ============================================================================= 2. figures
# The main figures show the paper's cells (long and short at the defaults, the oracle ceiling): a colour per
# algorithm, a line style and marker per memory. Every other group is an arm, in its own figure against the defaults.
ALGO_COLOURS, ARM_COLOUR = {"pearl": "tab:blue", "varibad": "tab:red"}, "tab:green"
LINE_STYLES = ("-", "--", ":", "-.", (0, (5, 1)), (0, (3, 1, 1, 1, 1, 1)), (0, (1, 3)), (0, (8, 2, 2, 2)))
MARKERS = "osD^vP*"  # 7 markers against 8 line styles: 56 memories before a (style, marker) pair repeats


def save(fig, path):
    """A PNG in 256 colours: line plots look the same and the committed file is about a third the size."""
    rendered = io.BytesIO()
    fig.savefig(rendered, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    Image.open(rendered).convert("RGB").quantize(256).save(path, optimize=True)
    log(f"wrote {path}")


def style(key, memories, colour=None):
    """Colour by algorithm (or `colour`), line style and marker by memory: the modes of buffers.py in their order,
    then any other memory the runs name, so that a new mode gets its own style without an edit here."""
    if is_oracle(key):  # one look for the ceiling, whatever its memory
        return dict(color="black", linestyle=(0, (1, 1)), marker="*")
    i = (list(MEMORY_MODES) + sorted(set(memories) - set(MEMORY_MODES), key=dial_position)).index(key[2])
    return dict(color=colour or ALGO_COLOURS[key[1]], linestyle=LINE_STYLES[i % len(LINE_STYLES)],
                marker=MARKERS[i % len(MARKERS)])


def group_label(key, width=None):
    _, algo, memory, setting = key
    label = f"{algo} / {memory}" + (f" / {setting}" if setting else "")
    if is_oracle(key):
        rest = " ".join(part for part in setting.split() if part != "oracle=True")
        label = f"oracle ceiling ({algo} / {memory}{' / ' + rest if rest else ''})"
    return textwrap.fill(label, width, subsequent_indent="    ") if width else label


def setting_slug(setting):
    """A file-name part for a setting: its arm's name (ARM_TITLES), else the setting when short, else a stable hash."""
    slug = re.sub(r"[^A-Za-z0-9.=-]+", "_", ARM_TITLES.get(setting, setting))
    return "_" + (slug if len(slug) <= 60 else hashlib.sha1(setting.encode()).hexdigest()[:10]) if setting else ""


def figure_legend(fig, axes):
    """One legend for the whole figure, below the plots (group names can be long)."""
    entries = {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            entries.setdefault(label, handle)
    if entries:
        fig.legend(entries.values(), entries.keys(), loc="outside lower center", fontsize=7,
                   ncols=1 + (len(entries) > 4))


def arms(groups):
    """(env, algo, arm name, the arm's groups, the default groups it is drawn against) for every group that is not a
    paper cell: a setting (against the defaults of the same memories) or another memory (against long and short)."""
    found = []
    for env, algo, setting in sorted({(k[0], k[1], k[3]) for k in groups if not is_oracle(k)}):
        members = [k for k in groups if k[:2] == (env, algo) and k[3] == setting]
        if setting:
            base = [(env, algo, k[2], "") for k in members if (env, algo, k[2], "") in groups]
            found.append((env, algo, setting, members, base))
        else:
            base = [k for k in members if k[2] in PAPER_MEMORIES]
            found += [(env, algo, f"memory={k[2]}", [k], base) for k in members
                      if k[2] not in PAPER_MEMORIES and not is_dial(k[2])]  # last-K: plot_memory_dial
    return found


def env_metrics(env):
    """(metric, axis label) of an env's panels: return, success, and its extra metric where it has one."""
    success = "success (band |v - v*| <= 0.5 held, 2nd half)" if env == "cheetah" else "success (goal reached)"
    return [("returns", "return"), ("success", success)] + ([EXTRA_METRICS[env]] if env in EXTRA_METRICS else [])


def finish_axis(ax, metric, label, xlabel, prefix=""):
    ax.set_xlabel(xlabel)
    ax.set_ylabel(prefix + label, fontsize=8 if len(label) > 25 else None)
    if metric == "success":
        ax.set_ylim(-0.05, 1.05)
    ax.grid(alpha=0.3)


def draw_curves(ax, members, metric, label, styles, seed_counts=True):
    """Periodic evaluation of `metric` (mean over the episodes) against env steps, mean ± std over seeds on the union
    of the seeds' steps (a seed counts where it has data)."""
    for key, runs in members:
        curves = [run["curve"] for run in runs if len(run["curve"]["steps"]) and metric in run["curve"]]
        if not curves:  # no evaluation rows yet, or a progress.csv from before the metric was logged
            continue
        grid = np.unique(np.concatenate([curve["steps"] for curve in curves]))
        values = np.full((len(curves), len(grid)), np.nan)
        for i, curve in enumerate(curves):
            x, y = curve["steps"], curve[metric].mean(axis=1)
            inside, order = (grid >= x.min()) & (grid <= x.max()), np.argsort(x)
            values[i, inside] = np.interp(grid[inside], x[order], y[order])
        mean, std = np.nanmean(values, axis=0), sample_std(values)
        kwargs = dict(styles[key], markersize=4, markevery=max(1, len(grid) // 6))
        ax.plot(grid, mean, label=group_label(key, 75) + f" ({count_seeds(len(curves))})" * seed_counts, **kwargs)
        ax.fill_between(grid, mean - std, mean + std, color=kwargs["color"], alpha=0.15, linewidth=0)
    ax.xaxis.set_major_formatter(lambda x, _: f"{x / 1e6:g}M" if abs(x) >= 1e6 else f"{x / 1e3:g}k" if x else "0")
    finish_axis(ax, metric, label, "env steps", prefix="eval ")


def draw_adaptation(ax, members, metric, label, styles, seed_counts=True):
    """The final test's `metric` per episode, mean over seeds with the std as error bars. Where a VariBAD cell drawn
    here trained on fewer episodes than the test has, its trained horizon is shaded: its later beliefs are past it."""
    episodes = max(episode_means(runs, "returns").shape[1] for _, runs in members)
    horizons = {run["config"]["episodes_per_task"] for key, runs in members if key[1] == "varibad" for run in runs}
    for horizon in sorted(h for h in horizons if h < episodes):
        ax.axvspan(0.5, horizon + 0.5, color="0.9", zorder=0, label=f"VariBAD's trained horizon ({horizon} episodes)")
    for i, (key, runs) in enumerate(members):
        per_seed = episode_means(runs, metric)
        x = np.arange(1, per_seed.shape[1] + 1) + 0.08 * (i - (len(members) - 1) / 2)  # dodge
        ax.errorbar(x, per_seed.mean(axis=0), yerr=sample_std(per_seed), capsize=3,
                    label=group_label(key, 75) + f" ({count_seeds(len(runs))})" * seed_counts, **styles[key])
    ax.set_xticks(range(1, episodes + 1))
    finish_axis(ax, metric, label, "episode of the test run")


def plot_by_env(groups, path, training):
    """The paper's Fig. 4-5 (training: the periodic evaluation) or Fig. 8 (the final test per episode): a column per
    env in the paper's order, a row per metric; the columns' titles give the seeds per cell."""
    envs = sorted({key[0] for key in groups}, key=ENV_NAMES.index)
    styles = {key: style(key, [k[2] for k in groups]) for key in groups}
    rows = max(len(env_metrics(env)) for env in envs)
    fig, axes = plt.subplots(rows, len(envs), figsize=(4.5 * len(envs), 3.2 * rows), squeeze=False,
                             layout="constrained")
    for col, env in enumerate(envs):
        members = [(key, runs) for key, runs in groups.items() if key[0] == env]
        for ax, (metric, label) in zip(axes[:, col], env_metrics(env)):
            (draw_curves if training else draw_adaptation)(ax, members, metric, label, styles, seed_counts=False)
        for ax in axes[len(env_metrics(env)):, col]:
            ax.axis("off")
        counts = sorted({len(runs) for _, runs in members})
        per_cell = count_seeds(counts[0]) if len(counts) == 1 else f"{counts[0]}-{counts[-1]} seeds"
        axes[0, col].set_title(f"{env} ({per_cell} per cell)")
        if not axes[0, col].lines:
            axes[0, col].text(0.5, 0.5, "no evaluation rows yet", transform=axes[0, col].transAxes, ha="center")
    figure_legend(fig, axes[0])
    fig.suptitle("Training: periodic evaluation on the test tasks (mean over episodes; mean ± sample std over seeds)"
                 if training else "Final adaptation test: mean over tasks and runs, error bars = sample std over seeds")
    save(fig, path)


def plot_arm(groups, env, algo, name, members, base, out):
    """An arm against the defaults it departs from: the final test per episode (top) and the training curves
    (bottom), a column per metric; the arm in its own colour, memories by line style."""
    memories = [key[2] for key in groups]
    styles = {**{key: style(key, memories) for key in base},
              **{key: style(key, memories, ARM_COLOUR) for key in members}}
    chosen = [(key, groups[key]) for key in base + members]
    # A retest of saved models has no training of its own: its copied curves would hide the base's.
    trained = [(key, runs) for key, runs in chosen if not all(is_retest(run) for run in runs)]
    metrics = env_metrics(env)
    fig, axes = plt.subplots(2, len(metrics), figsize=(4.3 * len(metrics), 6.2), squeeze=False, layout="constrained")
    for col, (metric, label) in enumerate(metrics):
        draw_adaptation(axes[0, col], chosen, metric, label, styles)
        draw_curves(axes[1, col], trained, metric, label, styles)
    figure_legend(fig, axes[0])
    fig.suptitle(f"{env} / {algo}: the arm {name} (green) against the defaults\ntop: final adaptation test per "
                 "episode; bottom: periodic evaluation during training"
                 + (" (none for a retest of saved models)" if len(trained) < len(chosen) else ""), fontsize=10)
    save(fig, out / f"arm_{env}_{algo}{setting_slug(name)}.png")


def plot_memory_dial(groups, out):
    """Per env with last-K runs at the defaults: the main metric over the 5 test episodes and the final test's
    representation shift against K (dial_points), mean and 95% t interval over the seeds, a line per algorithm."""
    for env in sorted({key[0] for key in groups if is_dial(key[2]) and not key[3]}):
        dials = {algo: dial for algo in ALGO_COLOURS if (dial := dial_points(groups, env, algo))[1]}
        if not dials:  # no long runs yet: nothing to place "all" by
            continue
        metric = "returns" if env == "cheetah" else "success"
        held_at = sorted({all_at for all_at, _ in dials.values()})  # "all": the rounds a task holds, per algorithm
        finite = sorted({k for _, points in dials.values() for rows in points.values() for k, *_ in rows}
                        - set(held_at))
        held = ", ".join(f"{algo} {all_at:.1f}" for algo, (all_at, _) in dials.items())
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), layout="constrained")
        panels = ((1, f"{METRIC_NAMES[metric]} (episodes 1-5)", (-0.02, 1.02) if metric == "success" else (None, None)),
                  (2, "shift (between-task spreads)", (0, None)))
        for ax, (column, ylabel, limits) in zip(axes, panels):
            for algo, (_, points) in dials.items():
                by_k = defaultdict(list)
                for row in (row for rows in points.values() for row in rows if np.isfinite(row[column])):
                    by_k[row[0]].append(row[column])  # a run from before the shift was measured has none
                if by_k:
                    xs = sorted(by_k)
                    bands = np.array([t_interval(by_k[k]) if np.std(by_k[k]) > 0 else [np.mean(by_k[k])] * 3
                                      for k in xs])
                    ax.plot(xs, bands[:, 0], marker="o", color=ALGO_COLOURS[algo], label=algo)
                    ax.fill_between(xs, bands[:, 1], bands[:, 2], color=ALGO_COLOURS[algo], alpha=0.15, linewidth=0)
            ax.set_xscale("log", base=2)
            ax.set_xticks(finite + held_at, [f"{k:g}" for k in finite] + [""] * (len(held_at) - 1) + ["all"])
            ax.minorticks_off()
            ax.set_xlabel("K: latest collection rounds in the inference window\n"
                          f"(all: the rounds a task holds, {held})")
            ax.set_ylabel(ylabel)
            ax.set_ylim(*limits)  # the band is cut where the quantity ends: success in [0, 1], shift >= 0
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8)
        fig.suptitle(f"{env}: adaptation and representation shift against the memory length (mean and 95% interval "
                     "over seeds)", fontsize=10)
        save(fig, out / f"dial_{env}.png")


def plot_tsne(groups, out):
    """Per env, the t-SNE of each group's final latents (lowest seed), PEARL's and VariBAD's side by side on one colour
    scale, the task parameter. The oracle infers nothing and stays out."""
    for env in sorted({key[0] for key in groups if not is_oracle(key)}):
        members = [key for key in groups if key[0] == env and not is_oracle(key)]
        fig, axes = plt.subplots(1, len(members), figsize=(3.4 * len(members) + 1.2, 3.9), squeeze=False,
                                 layout="constrained")
        drawn = []
        for ax, key in zip(axes[0], members):
            run = groups[key][0]
            latents, tasks = run["adaptation"]["latents"], run["adaptation"]["tasks"]
            points, colours, label = final_latents(latents, tasks, env)
            title = textwrap.fill(f"{key[1]} / {key[2]} memory{' / ' + key[3] if key[3] else ''}", 40)
            ax.set_title(f"{title}\n(seed {run['seed']}, {tasks.shape[0]} tasks x {latents.shape[1]} runs, "
                         f"latent order {latent_order(latents, tasks, env):.2f})", fontsize=8)
            ax.set_xticks([]), ax.set_yticks([])
            if len(points) < 5:
                ax.text(0.5, 0.5, f"too few latents for t-SNE ({len(points)})", transform=ax.transAxes, ha="center")
                continue
            tsne = TSNE(perplexity=min(30, len(points) - 1), random_state=0,
                        init="pca" if points.shape[1] >= 2 else "random")
            with threadpool_limits(1, user_api="openmp"):  # OpenMP threads on busy cores spin: 100x slower
                drawn.append((ax, tsne.fit_transform(points), colours))
        if drawn:
            low, high = min(c.min() for *_, c in drawn), max(c.max() for *_, c in drawn)
            for ax, embedded, colours in drawn:
                scatter = ax.scatter(*embedded.T, c=colours, cmap="viridis", s=10, vmin=low, vmax=high)
            fig.colorbar(scatter, ax=axes[0].tolist(), label=label, shrink=0.9)
        fig.suptitle(f"{env}: t-SNE of the latent after the last test episode")
        save(fig, out / f"tsne_{env}.png")


def draw_episodes(ax, adaptation, task, env, goal_in_title=True):
    """Run 0's test episodes of one task: the xy paths with the goal disc (point, ant), or the forward velocity
    against time with the target band (cheetah); the title names each episode's success and distance (or error)."""
    paths = adaptation["positions"][task, 0]
    colours = plt.cm.plasma(np.linspace(0, 0.85, len(paths)))
    if env == "cheetah":
        target = float(adaptation["tasks"][task, 0])
        velocity = np.diff(paths[:, :, 0].astype(np.float64), axis=1) / CHEETAH_DT  # [episodes, H - 1]
        ax.axhspan(target - SPEED_BAND, target + SPEED_BAND, color="0.9", label=f"v* ± {SPEED_BAND}")
        for e, v in enumerate(velocity):
            ax.plot(np.arange(1, len(v) + 1) * CHEETAH_DT, v, color=colours[e], linewidth=1, label=f"ep {e + 1}")
        ax.axhline(target, color="k", linestyle="--", label="target v*")
        ax.set_xlabel("time in episode (s)"), ax.set_ylabel("forward velocity v (dx/dt)")
        ax.set_title(f"v* = {target:.2f}\nspeed error |v-v*| (2nd half) per ep: "
                     + " ".join(f"{x:.2f}" for x in adaptation["speed_error"][task, 0]), fontsize=8)
    else:
        goal = adaptation["tasks"][task, :2]
        theta = np.linspace(0, np.pi, 100)
        ax.plot(np.cos(theta), np.sin(theta), color="0.6", linestyle=":", label="goal semicircle")
        ax.add_patch(plt.Circle(goal, GOAL_RADIUS, color="tab:green", alpha=0.3, label="goal disc"))
        for e, path in enumerate(paths):
            ax.plot(path[:, 0], path[:, 1], color=colours[e], linewidth=1.2, label=f"ep {e + 1}")
            ax.plot(*path[0], "o", color=colours[e], markersize=3)  # start
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x"), ax.set_ylabel("y")
        angle, distance = np.degrees(np.arctan2(goal[1], goal[0])), np.linalg.norm(paths[:, -1, :2] - goal, axis=-1)
        ax.set_title((f"goal angle {angle:.0f}°, per ep: " if goal_in_title else "per ep: ") + "success "
                     + " ".join(f"{s:.2g}" for s in adaptation["success"][task, 0]) + "\nfinal distance "
                     + " ".join(f"{d:.2f}" for d in distance), fontsize=8)
    ax.grid(alpha=0.3)


def plot_behaviour(groups, out, num_tasks=3):
    """Per group (lowest seed, run 0): the test episodes of three tasks spread over the task range."""
    for (env, algo, memory, setting), runs in groups.items():
        adaptation = runs[0]["adaptation"]
        order = np.argsort(task_parameter(adaptation["tasks"], env)[0])
        picks = order[np.unique(np.linspace(0, len(order) - 1, min(num_tasks, len(order))).round().astype(int))]
        fig, axes = plt.subplots(1, len(picks), figsize=(4.2 * len(picks), 4), squeeze=False, layout="constrained")
        for ax, task in zip(axes[0], picks):
            draw_episodes(ax, adaptation, task, env)
        axes[0, -1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1))
        name = group_label((env, algo, memory, setting)) + ("" if setting else " memory")  # "pearl / short memory"
        fig.suptitle(textwrap.fill(f"{env} / {name} (seed {runs[0]['seed']}): test tasks, run 0, episodes "
                                   f"1-{adaptation['positions'].shape[2]}", 110), fontsize=10)
        save(fig, out / f"behaviour_{env}_{algo}_{memory}{setting_slug(setting)}.png")


def plot_goal_paths(groups, out):
    """The paper's Fig. 9-10: every group's test episodes (lowest seed, run 0) for the goal of median success (mean
    over the groups; among equal ones, of median angle), a row per algorithm."""
    for env in sorted({key[0] for key in groups} - {"cheetah"}):
        members = [(key, runs) for key, runs in groups.items() if key[0] == env]
        angles = task_parameter(members[0][1][0]["adaptation"]["tasks"], env)[0]
        success = np.mean([runs[0]["adaptation"]["success"].mean(axis=(1, 2)) for _, runs in members], axis=0)
        by_angle = np.argsort(angles)
        task = by_angle[np.argsort(success[by_angle], kind="stable")[len(angles) // 2]]
        rows = [[(key, runs) for key, runs in members if key[1] == algo] for algo in sorted({k[1] for k, _ in members})]
        columns = max(len(row) for row in rows)
        fig, axes = plt.subplots(len(rows), columns, figsize=(3 * columns, 3.3 * len(rows)), squeeze=False,
                                 layout="constrained")  # small panels: the tuning store has one per setting
        for axes_row, row in zip(axes, rows):
            for ax in axes_row[len(row):]:
                ax.axis("off")
            for ax, (key, runs) in zip(axes_row, row):
                draw_episodes(ax, runs[0]["adaptation"], task, env, goal_in_title=False)
                ax.set_title(f"{group_label(key, 45)} (seed {runs[0]['seed']})\n{ax.get_title()}", fontsize=8)
        axes[0, len(rows[0]) - 1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1))
        fig.suptitle(f"{env}: the test episodes of a goal of median success ({success[task]:.2f} over the groups; goal "
                     f"angle {angles[task]:.0f}°), per algorithm and memory", fontsize=10)
        save(fig, out / f"paths_{env}.png")


# ============================================================================= 3. the shift statistics
def task_parameter(tasks, env):
    """The colour of a task: goal angle in degrees (point, ant) or target velocity (cheetah)."""
    if tasks.shape[1] >= 2:
        return np.degrees(np.arctan2(tasks[:, 1], tasks[:, 0])), "goal angle (deg)"
    return tasks[:, 0], "target velocity v*" if env == "cheetah" else "task parameter"


def final_latents(latents, tasks, env):
    """A run's final latents [tasks, runs, latent] as points with their task's parameter, NaN (not stored) left out."""
    param, label = task_parameter(tasks, env)
    points, values = latents.reshape(-1, latents.shape[-1]), np.repeat(param, latents.shape[1])
    keep = np.isfinite(points).all(axis=1)
    return points[keep], values[keep], label


def latent_order(latents, tasks, env, neighbours=10):
    """How well the final latents sort the tasks: 1 - (mean |task parameter difference| to each latent's `neighbours`
    nearest latents) / (the same over all pairs). 1: neighbours share the task; 0: chance."""
    points, values, _ = final_latents(latents, tasks, env)
    if len(points) <= neighbours:
        return float("nan")
    squared_distances = ((points[:, None] - points[None]) ** 2).sum(axis=-1)
    np.fill_diagonal(squared_distances, np.inf)  # a latent is not its own neighbour
    nearest = np.argsort(squared_distances, axis=1, kind="stable")[:, :neighbours]
    differences = np.abs(values[:, None] - values[None])
    to_neighbours = np.take_along_axis(differences, nearest, axis=1).mean()
    to_all = differences.sum() / (len(values) * (len(values) - 1))
    return float(1 - to_neighbours / to_all) if to_all > 0 else float("nan")


def shift_measures(adaptation):
    """The shift (results/README.md): the distance of a task's test-time latent from its training-style one in
    between-task spreads, the same between two training-style draws (the noise floor), the share nearest their own
    task (chance 1/20) and the MMD²."""
    train, test = adaptation["shift_train_latents"], adaptation["shift_test_latents"]
    spread = np.sqrt(((train - train.mean(0)) ** 2).sum(1).mean())  # rms distance from the centre
    with np.errstate(divide="ignore", invalid="ignore"):  # a spread of 0: z ignores the task, NaN
        shift = float(np.mean(np.linalg.norm(train - test, axis=1) / spread))
        floor = float(np.mean(np.linalg.norm(train - adaptation["shift_floor_latents"], axis=1) / spread))
    nearest = np.argmin(((test[:, None] - train[None]) ** 2).sum(-1), axis=1)
    # MMD² of the training-style and test-time latents: Gretton et al.'s (2012) unbiased estimate for paired samples
    # (no i = j terms: it can be negative), a Gaussian kernel as wide as the median training-style distance.
    pooled = np.concatenate([train, test]).astype(np.float64)
    squared, n = ((pooled[:, None] - pooled[None]) ** 2).sum(-1), len(train)
    width2 = np.median(squared[:n, :n][np.triu_indices(n, 1)]) or 1.0  # all latents equal: any width gives 0
    kernel = np.exp(-squared / (2 * width2))
    aa, bb, ab = ((block.sum() - np.trace(block)) / (n * (n - 1)) for block in (kernel[:n, :n], kernel[n:, n:],
                                                                                  kernel[:n, n:]))
    return dict(shift=shift, floor=floor, own=float(np.mean(nearest == np.arange(len(train)))),
                mmd=float(aa + bb - 2 * ab))


def shift_values(runs):
    """{seed: the final test's shift less its noise floor (the raw shift without a floor)} of the runs measuring it."""
    measured = {run["seed"]: shift_measures(run["adaptation"]) for run in runs
                if "shift_train_latents" in run["adaptation"]}
    return {seed: m["shift"] - m["floor"] if np.isfinite(m["floor"]) else m["shift"] for seed, m in measured.items()}


# ============================================================================= 4. verdicts and the dial
# One protocol for every finding of the paper, as verdicts.md states it (write_verdicts): two cells' per-seed values
# compared by the difference of their means (paired within an algorithm, Welch between), one rule (`label`).
CONFIDENCE = 0.95
# The no-effect margins, declared before looking at the differences: a tenth of the success scale; a tenth of the
# ant's 1.0 distance from start to goal; for the cheetah's return, 20 = 0.1 per step of the 200-step episode, a tenth
# of the velocity band's bonus and about 4% of the range from a policy that stands still (-290 on average over the
# test tasks) to one that holds the band all episode (at most +200).
MARGINS = {"success": 0.1, "final_distance": 0.1, "returns": 20.0}
LOWER_IS_BETTER = {"final_distance", "speed_error"}
ALL_EPISODES, AFTER_THE_FIRST = (1, 2, 3, 4, 5), (2, 3, 4, 5)
WINDOWS = ((1,), (2,), ALL_EPISODES, AFTER_THE_FIRST)  # the standard episode windows of the sensitivity column
SOLVED = 0.1  # declared before looking: below this mean success over the row's episodes a cell fails the task
POWER, SIMULATIONS = 0.8, 4000  # seeds to decide: the n at which 80% of simulated studies decide
COURSE = dict(budget="course", iterations=100, rl_updates_per_iter=100)  # --budget course: the scripts' COURSE_BUDGET
# The arms the findings compare besides the defaults: per algorithm, the config values in which their runs depart
# from today's defaults (RESULTS.md, "Where we differ"); the CPU-hour study: the ant's settings before its budget grew.
ARMS = {
    "posterior context": {"pearl": dict(posterior_episodes=15, rl_episodes=0)},
    "5 rollouts": {"varibad": dict(initial_rollouts=5, rollouts_per_task=5)},
    "stale beliefs": {"varibad": dict(stale_beliefs=True)},
    "CPU-hour study": {"pearl": dict(iterations=300, sample_test_actions=False),
                       "varibad": dict(autotune=True, batch_size=32, iterations=280, refresh_every=1,
                                       rl_updates_per_iter=1000, sample_test_actions=False, tasks_per_iter=3)},
    "course budget": {algo: COURSE for algo in ("pearl", "varibad")},
}
NAMED_ARMS = ("CPU-hour study", "course budget")  # tables and file names call these by name, other arms by setting
# (finding, [(env, metric, episodes, cell a, cell b, claim[, arm])]): cells "algo memory" of the arm's runs (none: of
# the defaults'); claim ">" = a is better than b, "=" = no effect.
FINDINGS = [
    ("1. PEARL and VariBAD reach similar returns; VariBAD is far ahead on the point robot (Fig. 4)", [
        ("point", "success", ALL_EPISODES, "varibad long", "pearl long", ">"),
        ("cheetah", "returns", ALL_EPISODES, "varibad long", "pearl long", "="),
        ("ant", "final_distance", (2,), "varibad long", "pearl long", "="),
        ("ant", "final_distance", (2,), "varibad long", "pearl long", "=", "CPU-hour study")]),
    ("2. PEARL is sensitive to memory: short memory beats long (Fig. 5, 8-9)", [
        ("point", "success", ALL_EPISODES, "pearl short", "pearl long", ">"),
        ("point", "success", ALL_EPISODES, "pearl short-all", "pearl long", ">"),
        ("point", "success", ALL_EPISODES, "pearl short", "pearl long", ">", "posterior context"),
        ("cheetah", "returns", ALL_EPISODES, "pearl short", "pearl long", ">"),
        ("ant", "final_distance", (2,), "pearl short", "pearl long", ">"),
        ("ant", "final_distance", (2,), "pearl short", "pearl long", ">", "CPU-hour study")]),
    ("3. VariBAD is robust to memory (Fig. 5, 8, 10)", [
        ("point", "success", ALL_EPISODES, "varibad short", "varibad long", "="),
        ("point", "success", ALL_EPISODES, "varibad short-all", "varibad long", "="),
        ("point", "success", ALL_EPISODES, "varibad short", "varibad long", "=", "5 rollouts"),
        ("point", "success", ALL_EPISODES, "varibad short", "varibad long", "=", "stale beliefs"),
        ("cheetah", "returns", ALL_EPISODES, "varibad short", "varibad long", "="),
        ("ant", "final_distance", (2,), "varibad short", "varibad long", "="),
        ("ant", "final_distance", (2,), "varibad short", "varibad long", "=", "CPU-hour study")]),
    ("4. VariBAD adapts from the first episode, PEARL's first episode explores (Fig. 8)", [
        ("point", "success", (1,), "varibad long", "pearl long", ">"),
        ("cheetah", "returns", (1,), "varibad long", "pearl long", ">"),
        ("ant", "final_distance", (1,), "varibad long", "pearl long", ">"),
        ("ant", "final_distance", (1,), "varibad long", "pearl long", ">", "CPU-hour study")]),
    ("5. Long memory keeps PEARL from adapting in navigation: short reaches the goal after episode 1 (Fig. 9)", [
        ("point", "success", AFTER_THE_FIRST, "pearl short", "pearl long", ">"),
        ("point", "success", AFTER_THE_FIRST, "pearl short", "pearl long", ">", "posterior context"),
        ("ant", "success", AFTER_THE_FIRST, "pearl short", "pearl long", ">"),
        ("ant", "success", AFTER_THE_FIRST, "pearl short", "pearl long", ">", "CPU-hour study")]),
    ("6. t-SNE: VariBAD's latents order the tasks better than PEARL's (Fig. 6-7)", [
        ("point", "latent_order", (), "varibad long", "pearl long", ">"),
        ("cheetah", "latent_order", (), "varibad long", "pearl long", ">"),
        ("ant", "latent_order", (), "varibad long", "pearl long", ">"),
        ("ant", "latent_order", (), "varibad long", "pearl long", ">", "CPU-hour study")]),
    ("7. VariBAD with short memory explores better on the point robot (Fig. 8)", [
        ("point", "success", (1,), "varibad short", "varibad long", ">"),
        ("point", "success", (1,), "varibad short", "varibad long", ">", "5 rollouts")]),
]


def arm_setting(algo, arm=""):
    """The setting group_runs gives the runs of `arm` of `algo` ("" for the defaults)."""
    return " ".join(f"{key}={value}" for key, value in sorted(ARMS[arm][algo].items())) if arm else ""


ARM_TITLES = {arm_setting(algo, arm): arm for arm in NAMED_ARMS for algo in ARMS[arm]}


def seed_values(runs, env, metric, episodes):
    """{seed: the metric's mean over tasks, runs and `episodes` (1-based)} for each run of a cell."""
    if metric == "latent_order":
        return {run["seed"]: latent_order(run["adaptation"]["latents"], run["adaptation"]["tasks"], env)
                for run in runs}
    return {run["seed"]: float(run["adaptation"][metric][..., [k - 1 for k in episodes]].mean()) for run in runs}


def t_interval(values):
    """The mean of `values` and its CONFIDENCE t interval (scipy)."""
    interval = stats.ttest_1samp(values, 0.0).confidence_interval(CONFIDENCE)
    return float(np.mean(values)), float(interval.low), float(interval.high)


def t_test(a, b, paired, margin):
    """a - b, its CONFIDENCE t interval (scipy: ttest_rel, or Welch's ttest_ind) and the two p of the label's decision:
    of a - b = 0 (two-sided) and of the equivalence test (twice the larger one-sided p against ±margin; 1 without)."""
    test = stats.ttest_rel(a, b) if paired else stats.ttest_ind(a, b, equal_var=False)
    interval = test.confidence_interval(CONFIDENCE)
    a, b = np.asarray(a, float), np.asarray(b, float)
    if paired:
        difference, se, df = (a - b).mean(), (a - b).std(ddof=1) / np.sqrt(len(a)), len(a) - 1.0
    else:  # Welch-Satterthwaite
        v_a, v_b = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
        difference, se = a.mean() - b.mean(), np.sqrt(v_a + v_b)
        df = (v_a + v_b) ** 2 / (v_a ** 2 / (len(a) - 1) + v_b ** 2 / (len(b) - 1))
    with np.errstate(divide="ignore", invalid="ignore"):
        zero = float(2 * stats.t.sf(abs(difference / se), df))
        equivalence = float(min(1.0, 2 * max(stats.t.sf((difference + margin) / se, df),
                                              stats.t.cdf((difference - margin) / se, df)))) if margin else 1.0
    return float(a.mean() - b.mean()), float(interval.low), float(interval.high), zero, equivalence


def exact_p(a, b, paired):
    """The exact two-sided p of a - b = 0 over every relabelling: the 2^n sign flips of the paired differences, or
    every split of the pooled values into cells of the observed sizes (Welch's rows)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if paired:
        flips = np.array(list(itertools.product((1.0, -1.0), repeat=len(a))))
        statistics, observed = np.abs(flips @ (a - b)) / len(a), abs(np.mean(a - b))
    else:
        pooled = np.concatenate([a, b])
        chosen = np.array(list(itertools.combinations(range(len(pooled)), len(a))))  # every split: a's indices
        in_a = np.zeros((len(chosen), len(pooled)), bool)
        np.put_along_axis(in_a, chosen, True, axis=1)
        statistics, observed = np.abs(in_a @ pooled / len(a) - ~in_a @ pooled / len(b)), abs(a.mean() - b.mean())
    return float(np.mean(statistics >= observed - 1e-12))


def label(low, high, claim, sign, margin):
    """The one rule (verdicts.md); `sign` is the claimed direction of a - b, `margin` the no-effect margin."""
    inside = margin > 0 and -margin <= low and high <= margin
    if claim == "=" and inside:
        return "supported"
    if inside:
        return "not reproduced (below the margin)"
    if claim != "=" and sign * low > 0 and sign * high > 0:
        return "supported"
    return "contradicted" if low > 0 or high < 0 else "inconclusive"


def seeds_to_decide(a, b, paired, margin, most=100):
    """The seeds per cell at which POWER of SIMULATIONS studies (normal seeds with the observed means and sample stds;
    paired: of the differences) decide an inconclusive row, None beyond `most`; fixed draws: the same on every run."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    draws = np.random.default_rng(0).standard_normal((2, SIMULATIONS, most))
    n = np.arange(1, most + 1)
    moments = []  # per cell, of the first n draws of every study, for every n at once: the mean, its variance
    with np.errstate(divide="ignore", invalid="ignore"):  # n = 1 has no sample variance
        for x, z in [(a - b, draws[0])] if paired else [(a, draws[0]), (b, draws[1])]:
            values = x.mean() + x.std(ddof=1) * z
            means = np.cumsum(values, 1) / n
            moments.append((means, np.maximum(np.cumsum(values ** 2, 1) - n * means ** 2, 0) / (n - 1) / n))
        if paired:
            [(difference, v)] = moments
            se, df = np.sqrt(v), n - 1.0
        else:
            (mean_a, v_a), (mean_b, v_b) = moments
            difference, se = mean_a - mean_b, np.sqrt(v_a + v_b)
            df = (v_a + v_b) ** 2 / ((v_a ** 2 + v_b ** 2) / (n - 1))
        half = stats.t.ppf(0.5 + CONFIDENCE / 2, df) * se
    low, high = difference - half, difference + half
    inside = (-margin <= low) & (high <= margin) if margin else False
    decided = np.mean(inside | (low > 0) | (high < 0), axis=0)  # every label but inconclusive decides
    later = [k for k in n[max(len(a), len(b)):] if decided[k - 1] >= POWER]
    return int(later[0]) if later else None


def comparison(runs_a, runs_b, paired, env, metric, episodes, claim):
    """One comparison of two cells on `episodes`: the per-seed values, the interval, the label and what stands
    beside it. Fewer than two seeds (paired: in common) or a non-finite value get no interval."""
    values_a, values_b = (seed_values(runs, env, metric, episodes) for runs in (runs_a, runs_b))
    seeds_a, seeds_b = [sorted(set(values_a) & set(values_b))] * 2 if paired else (sorted(values_a), sorted(values_b))
    a, b = [values_a[s] for s in seeds_a], [values_b[s] for s in seeds_b]
    sign, margin = -1 if metric in LOWER_IS_BETTER else 1, MARGINS.get(metric, 0.0)
    row = dict(a=a, b=b, seeds=(seeds_a, seeds_b), paired=paired, margin=margin, difference=None, low=None, high=None,
               decide=None, p=None, exact=None)
    if min(len(a), len(b)) < 2 or not np.all(np.isfinite(a + b)):
        return dict(row, label="too few seeds" if min(len(a), len(b)) < 2 else "not finite")
    difference, low, high, zero, equivalence = t_test(a, b, paired, margin)
    verdict = label(low, high, claim, sign, margin)
    p = {"inconclusive": min(zero, equivalence), "not reproduced (below the margin)": equivalence}.get(
        verdict, equivalence if claim == "=" and verdict == "supported" else zero)
    row = dict(row, difference=difference, low=low, high=high, p=p, exact=exact_p(a, b, paired))
    if max(np.mean(list(seed_values(runs, env, "success", episodes or ALL_EPISODES).values()))
           for runs in (runs_a, runs_b)) < SOLVED:
        return dict(row, label="not applicable (neither solves the task)")
    return dict(row, label=verdict, decide=seeds_to_decide(a, b, paired, margin)
                if verdict == "inconclusive" else None)


def holm(rows):
    """Holm's step-down at 5% over the rows with an interval that apply: per row whether its label's decision
    survives, None where there is no decision to keep; and the family's size."""
    family = sorted((row["p"], i) for i, row in enumerate(rows)
                    if row["p"] is not None and not row["label"].startswith("not applicable"))
    survives, going = [None] * len(rows), True
    for rank, (p, i) in enumerate(family):
        going = going and p <= 0.05 / (len(family) - rank)
        if rows[i]["label"] != "inconclusive":
            survives[i] = going
    return survives, len(family)


def verdict_rows(groups):
    """A row per (finding, env) whose two cells have runs: the comparison on the finding's episodes, the labels on
    the other standard windows, and whether the row survives Holm's correction."""
    rows = []
    for finding, comparisons in FINDINGS:
        for env, metric, episodes, a, b, claim, *arm in comparisons:
            cell_a, cell_b = ((algo, memory, arm_setting(algo, *arm)) for algo, memory in (a.split(), b.split()))
            runs_a, runs_b = groups.get((env, *cell_a), []), groups.get((env, *cell_b), [])
            if runs_a and runs_b:  # else a comparison this store holds no runs for
                paired = cell_a[0] == cell_b[0]
                windows = {window: comparison(runs_a, runs_b, paired, env, metric, window, claim)["label"]
                           for window in WINDOWS if episodes and window != episodes}
                rows.append(dict(comparison(runs_a, runs_b, paired, env, metric, episodes, claim), finding=finding,
                                 env=env, metric=metric, episodes=episodes, cell_a=cell_a, cell_b=cell_b, claim=claim,
                                 windows=windows))
    survives, family = holm(rows)
    return [dict(row, holm=kept, family=family) for row, kept in zip(rows, survives)]


def compared_cells(cell_a, cell_b):
    """ "pearl short − long (setting)" when the cells differ in memory only, "varibad long − pearl long (setting)"
    when in algorithm and memory only, else both cells in full; the CPU-hour study goes by its name."""
    (algo_a, memory_a, setting_a), (algo_b, memory_b, setting_b) = cell_a, cell_b
    setting_a, setting_b = ARM_TITLES.get(setting_a, setting_a), ARM_TITLES.get(setting_b, setting_b)
    if setting_a != setting_b:
        return " − ".join(f"{algo} {memory}" + (f" ({setting})" if setting else "")
                          for algo, memory, setting in ((algo_a, memory_a, setting_a), (algo_b, memory_b, setting_b)))
    in_common = f" ({setting_a})" if setting_a else ""
    return f"{algo_a} {memory_a} − {memory_b if algo_a == algo_b else f'{algo_b} {memory_b}'}{in_common}"


def window_name(episodes):
    if not episodes:
        return "final latents"
    return f"ep {episodes[0]}" if len(episodes) == 1 else f"ep {episodes[0]}-{episodes[-1]}"


SCORE_WORDS = {"supported": "supported", "contradicted": "contradicted", "not reproduced (below the margin)":
               "not reproduced", "not applicable (neither solves the task)": "not applicable"}  # the rest: undecided


def write_verdicts(groups, path):
    """verdicts.md: the findings, the rule, and a table row per verdict_rows row (RESULTS.md holds a copy)."""
    rows, verdicts = [], verdict_rows(groups)
    for row in verdicts:
        seeds_a, seeds_b = (",".join(map(str, seeds)) for seeds in row["seeds"])
        better = "lower" if row["metric"] in LOWER_IS_BETTER else "higher"
        interval = "–" if row["low"] is None else f"{row['difference']:+.3f} [{row['low']:+.3f}, {row['high']:+.3f}]"
        windows = "; ".join(f"{window_name(window)}: {SCORE_WORDS.get(verdict, verdict)}"
                            for window, verdict in row["windows"].items())
        rows.append([row["finding"].split(".")[0], row["env"],
                     f"{METRIC_NAMES[row['metric']]} ({window_name(row['episodes'])})",
                     compared_cells(row["cell_a"], row["cell_b"]),
                     f"a better ({better})" if row["claim"] == ">" else f"no effect (±{row['margin']:g})",
                     " ".join(f"{x:.3f}" for x in row["a"]) or "–", " ".join(f"{x:.3f}" for x in row["b"]) or "–",
                     interval, f"paired, seeds {seeds_a}" if row["paired"] else f"Welch, seeds {seeds_a} / {seeds_b}",
                     "–" if row["p"] is None else f"{row['p']:.3g}",
                     "–" if row["exact"] is None else f"{row['exact']:.3g}",
                     f"**{row['label']}**", {None: "–", True: "survives", False: "does not survive"}[row["holm"]],
                     "–" if row["label"] != "inconclusive" else str(row["decide"]) if row["decide"] else "> 100",
                     windows or "–"])
    rule = ("A cell's value per seed is the metric's mean over the test tasks, the test runs and the episodes named "
            "(latent order: of the final latents). a − b is paired by seed within an algorithm (its long and short "
            "runs of a seed share the initial networks and the env seeds), Welch's unpaired t test between "
            f"algorithms, with scipy's {CONFIDENCE:.0%} t interval. When neither cell solves the task (mean success "
            f"below {SOLVED:g} over the episodes named; latent order: over episodes 1-5, a threshold declared before "
            "looking) the row is **not applicable (neither solves the task)**. A claim of an effect whose interval "
            "lies inside ±margin is **not reproduced (below the margin)**; else it is **supported** when the "
            "interval excludes 0 in the claimed direction, **contradicted** when it excludes 0 in the other, else "
            "**inconclusive**. A claim of no effect is **supported** when the interval lies inside ±margin, "
            "**contradicted** when it excludes 0, else **inconclusive**. With fewer than two seeds in a cell "
            "(paired: in common) there is no interval: **too few seeds** (with a non-finite value: **not finite**). "
            "p is the t test's p of the label's decision: of a − b = 0, or of the equivalence test against ±margin "
            "(twice the larger one-sided p), so that p < 0.05 exactly when the interval decides; for an inconclusive "
            "row, the smaller of the two. Holm: Holm's step-down at 5% over the "
            f"{verdicts[0]['family'] if verdicts else 0} rows with an interval that apply; a decided label that does "
            "not survive is still shown. Exact p: of a − b = 0 over every sign flip of the paired differences (with "
            "5 seeds no sign-flip p is below 2/32 = 0.0625, with 3 none below 0.25) or every split of the pooled "
            f"values into the two cells (Welch's rows). Seeds to decide: the seeds per cell at which {POWER:.0%} of "
            f"{SIMULATIONS} simulated studies would decide an inconclusive row, seeds drawn from normals with the "
            "observed means and sample stds (paired: of the differences). Other windows: the label of the same "
            "comparison on the other standard episode windows (the finding's own window, named first, is the one "
            "declared).")
    header = ["finding", "env", "metric (episodes)", "a − b", "claim", "per-seed a", "per-seed b", "a − b [95% CI]",
              "test", "p", "exact p", "verdict", "Holm", "seeds to decide", "other windows"]
    write_copied_table([*[f"- {finding}" for finding, _ in FINDINGS], "", textwrap.fill(rule, 110), "",
                        *markdown_table(header, rows)], path)


def write_scorecard(groups, path):
    """scorecard.md: the findings x envs in one word, the label of the finding's first comparison on the env (the
    paper's cells at the defaults); "–" where the paper makes no claim or the store has no runs."""
    first = {}
    for row in verdict_rows(groups):
        first.setdefault((row["finding"], row["env"]), SCORE_WORDS.get(row["label"], "undecided"))
    envs = ("point", "cheetah", "ant")
    table = [[finding] + [first.get((finding, env), "–") for env in envs] for finding, _ in FINDINGS]
    write_copied_table(markdown_table(["finding", *envs], table), path)


# Checks beside the paper's findings, by the same rule (`comparison`) and outside Holm's family. {file: [(env,
# metric, episodes, cell a, cell b, claim, config of a, config of b)]}: cells "algo memory" of runs with that config.
STUDY, FP32, BF16 = dict(budget="study"), dict(precision="fp32"), dict(precision="bf16")
CHECKS = {
    "course.md": [  # the study's two largest effects at the defaults and at --budget course (README, Quickstart)
        ("point", "success", (1,), "varibad long", "pearl long", ">", STUDY, STUDY),
        ("point", "success", (1,), "varibad long", "pearl long", ">", COURSE, COURSE),
        ("point", "success", ALL_EPISODES, "varibad long", "varibad short", ">", STUDY, STUDY),
        ("point", "success", ALL_EPISODES, "varibad long", "varibad short", ">", COURSE, COURSE)],
    "precision.md": [  # --precision bf16 learns as fp32 does: a claim of no effect
        ("point", "success", ALL_EPISODES, "pearl short", "pearl short", "=", BF16, FP32),
        ("point", "success", ALL_EPISODES, "varibad long", "varibad long", "=", BF16, FP32),
        ("cheetah", "returns", ALL_EPISODES, "pearl short", "pearl short", "=", BF16, FP32)],
}


def check_runs(groups, env, cell, config):
    """The runs of a check's cell: of its env, algo and memory, holding `config`, in a group that departs from the
    defaults in `config`'s keys alone (a folder of course runs only is its own defaults)."""
    algo, memory = cell.split()
    return [run for (env_, algo_, memory_, setting), runs in groups.items() for run in runs
            if (env_, algo_, memory_) == (env, algo, memory)
            and all(run["config"].get(key) == value for key, value in config.items())
            and {part.split("=")[0] for part in setting.split()} <= config.keys()]


def write_checks(groups, path, checks):
    """course.md, precision.md: a row per check whose cells have runs, labelled by verdicts.md's rule, with the
    CPU-minutes of a training run per cell; then, for checks between two configs of one cell, every pair of runs."""
    rows, pairs = [], []
    for env, metric, episodes, a, b, claim, config_a, config_b in checks:
        runs_a, runs_b = check_runs(groups, env, a, config_a), check_runs(groups, env, b, config_b)
        if not (runs_a and runs_b):
            continue
        row = comparison(runs_a, runs_b, a.split()[0] == b.split()[0], env, metric, episodes, claim)
        name_a, name_b = (next(f"{key}={value}" for key, value in config.items()) for config in (config_a, config_b))
        compared = f"{a}: {name_a} − {name_b}" if a == b else f"{a} − {b} ({name_a})"
        minutes = []  # of CPU time, or wall time where a progress.csv predates the CPU time
        for runs, seeds in zip((runs_a, runs_b), row["seeds"]):
            compared_runs = [{run["seed"]: run for run in runs}[seed] for seed in seeds]  # a seed's last, as compared
            cpu = np.mean([run["cpu_time_s"] for run in compared_runs]) / 60
            wall = np.mean([run["wall_time_s"] for run in compared_runs]) / 60
            minutes.append(f"{cpu:.1f}" if np.isfinite(cpu) else f"{wall:.1f} wall")
        interval = "–" if row["low"] is None else f"{row['difference']:+.3f} [{row['low']:+.3f}, {row['high']:+.3f}]"
        seeds_a, seeds_b = (",".join(map(str, seeds)) for seeds in row["seeds"])
        rows.append([env, f"{METRIC_NAMES[metric]} ({window_name(episodes)})", compared,
                     "a better" if claim == ">" else f"no effect (±{row['margin']:g})",
                     " ".join(f"{x:.3f}" for x in row["a"]), " ".join(f"{x:.3f}" for x in row["b"]), interval,
                     f"paired, seeds {seeds_a}" if row["paired"] else f"Welch, seeds {seeds_a} / {seeds_b}",
                     f"**{row['label']}**", " / ".join(minutes)])
        for seed in row["seeds"][0] if a == b else ():
            run_a, run_b = ([run for run in runs if run["seed"] == seed][-1] for runs in (runs_a, runs_b))
            ratio = run_a["cpu_time_s"] / run_b["cpu_time_s"]
            pairs.append([env, compared, str(seed), *(episode_values(run["adaptation"][key].mean(axis=(0, 1)), key)
                                                      for key in ("success", "returns") for run in (run_a, run_b)),
                          cpu_seconds(run_a["cpu_time_s"]), cpu_seconds(run_b["cpu_time_s"]),
                          f"{ratio:.2f}" if np.isfinite(ratio) else "–"])
    header = ["env", "metric (episodes)", "a − b", "claim", "per-seed a", "per-seed b", "a − b [95% CI]", "test",
              "verdict", "CPU-min per run, a / b"]
    pair_header = ["env", "a − b", "seed", "success ep 1-5, a", "success ep 1-5, b", "return ep 1-5, a",
                   "return ep 1-5, b", "CPU s, a", "CPU s, b", "CPU a / b"]
    pair_lines = ["", *markdown_table(pair_header, pairs)] if pairs else []
    write_copied_table(rows and [*markdown_table(header, rows), *pair_lines], path)


def write_copied_table(lines, path):
    """A file that RESULTS.md holds a copy of: `lines` below a do-not-edit line; no file without lines."""
    if not lines:
        path.unlink(missing_ok=True)  # a file from an earlier store would be stale
        return
    path.write_text("\n".join(["<!-- written by analyze.py from the run folders; regenerate, do not edit -->", *lines,
                               ""]), encoding="utf-8")
    log(f"wrote {path}")


# The memory dial (last-K runs at the defaults; short = 1, long = all, at the rounds a task holds), as dial.md states
# it. The paper predicts that PEARL adapts worse and shifts more as K grows, VariBAD not. The shift's margin over the
# dial's range (in between-task spreads; another task is about 1.4 off) was declared before any K other than 1 ran.
SHIFT_MARGIN = 0.2
DIAL_CLAIMS = {"pearl": {"adaptation": "<", "shift": ">"}, "varibad": {"adaptation": "=", "shift": "="}}


def dial_seeds(cells):
    """{(algo, seed)} with a last-K run among `cells`: only these seeds are on the dial (a seed with short and long
    alone is the paper's comparison, not the dial)."""
    return {(key[1], run["seed"]) for key, runs in cells.items() if is_dial(key[2]) for run in runs}


def dial_points(groups, env, algo):
    """(K of long: the mean rounds a train task holds at the end of training, {seed: [(K, adaptation, shift or NaN),
    ...]}) of the dial runs of (env, algo) at the defaults, for the seeds on the dial; (None, {}) without a dial."""
    cells = {key: runs for key, runs in groups.items() if key[:2] == (env, algo) and not key[3]
             and (is_dial(key[2]) or key[2] in PAPER_MEMORIES)}
    if not any(is_dial(key[2]) for key in cells) or (env, algo, "long", "") not in cells:
        return None, {}
    # Every train task has its first round at iteration 0, then --tasks-per-iter tasks get one each iteration.
    all_at = float(np.mean([1 + run["config"]["iterations"] * run["config"]["tasks_per_iter"]
                            / len(make_task_sets(env)[0]) for run in cells[(env, algo, "long", "")]]))
    points, on_dial = defaultdict(list), dial_seeds(cells)
    for key, runs in cells.items():
        shift = shift_values(runs)
        for seed, value in seed_values(runs, env, "returns" if env == "cheetah" else "success", ALL_EPISODES).items():
            if (algo, seed) in on_dial:
                points[seed].append((memory_rounds(key[2]) or all_at, value, shift.get(seed, np.nan)))
    return all_at, dict(points)


def dial_rows(groups):
    """The dial's verdicts per (env, algo): adaptation and the shift against log2 K (a slope per seed), and the shift
    against adaptation (Spearman's rho per seed over its runs of every K): t intervals over the seeds, the units."""
    rows = []
    for env, algo in sorted({key[:2] for key in groups if is_dial(key[2]) and not key[3]}):
        points = dial_points(groups, env, algo)[1]
        if not points:
            continue
        doublings = np.ptp([float(np.log2(k)) for seed_points in points.values() for k, *_ in seed_points])
        floored = any(np.isfinite(shift_measures(run["adaptation"])["floor"]) for key, runs in groups.items()
                      if key[:2] == (env, algo) and not key[3] and (is_dial(key[2]) or key[2] in PAPER_MEMORIES)
                      for run in runs if run["seed"] in points and "shift_train_latents" in run["adaptation"])
        metric_margin = MARGINS["returns" if env == "cheetah" else "success"]
        measured = []  # (quantity, claim, {seed: value}, margin, test)
        for what, column, margin in (("adaptation", 1, metric_margin / doublings),
                                     ("shift", 2, SHIFT_MARGIN / doublings)):  # the margin per doubling of K
            slopes = {}
            for seed, seed_points in sorted(points.items()):
                xs = np.array([float(np.log2(point[0])) for point in seed_points])
                ys = np.array([point[column] for point in seed_points])
                keep = np.isfinite(ys)
                if keep.sum() >= 2 and np.ptp(xs[keep]) > 0:
                    slopes[seed] = float(np.polyfit(xs[keep], ys[keep], 1)[0])
            raw = " (raw shift: no run stored a noise floor)" if what == "shift" and not floored else ""
            measured.append((f"{what} per doubling of K", DIAL_CLAIMS[algo][what], slopes, margin,
                             "slope per seed, t interval over seeds {}" + raw))
        rhos = {}  # per seed over its runs of every K: the seeds are the units, not the runs
        for seed, seed_points in sorted(points.items()):
            pairs = [(shift, adaptation) for _, adaptation, shift in seed_points if np.isfinite(shift)]
            if len(pairs) >= 3:
                rhos[seed] = float(stats.spearmanr(*zip(*pairs)).statistic)
        measured.append(("shift against adaptation (Spearman per seed)", "-", rhos, 0.0, "t interval over seeds {}"))
        for what, claim, values, margin, test in measured:
            if len(values) >= 2:
                mean, low, high = t_interval(list(values.values()))
                verdict = label(low, high, "=" if claim == "=" else ">", 1 if claim == ">" else -1, margin)
                rows.append(dict(env=env, algo=algo, what=what, claim=claim, values=list(values.values()),
                                 estimate=mean, low=low, high=high, margin=margin, label=verdict,
                                 test=test.format(",".join(map(str, values)))))
    return rows


def dial_table(groups):
    """dial.md's lines: the rule and the verdict table ([] without dial runs)."""
    rows = dial_rows(groups)
    rule = ("The memory dial (last-K runs at the defaults; short is K = 1, long is all, placed at the mean number of "
            "collection rounds a task holds at the end of training): the metric over episodes 1-5 and the final "
            "test's representation shift (in between-task spreads, less its noise floor where the runs stored one). "
            "Per seed, the least-squares slope against log2 K, with the t interval over seeds; the margin, spread "
            "over the dial's doublings, is per doubling. The shift against adaptation: Spearman's rho over each "
            "seed's runs of every K, with the t interval over seeds. The labels follow the rule of verdicts.md.")
    names = {"<": "falls", ">": "grows", "=": "no effect", "-": "negative"}
    table = [[row["env"], row["algo"], row["what"],
              names[row["claim"]] + (f" (±{row['margin']:.3g})" if row["margin"] else ""),
              " ".join(f"{v:+.3f}" for v in row["values"]) or "–",
              f"{row['estimate']:+.3f} [{row['low']:+.3f}, {row['high']:+.3f}]", row["test"], f"**{row['label']}**"]
             for row in rows]
    header = ["env", "algo", "quantity", "claim", "per seed", "estimate [95% CI]", "test", "verdict"]
    return [textwrap.fill(rule, 110), "", *markdown_table(header, table)] if rows else []


def write_dial_verdicts(groups, path):
    write_copied_table(dial_table(groups), path)


# ============================================================================= 5. the tables RESULTS.md shows
# RESULTS.md holds a copy of each table of tables.md between its markers: `--seeds 0-9` gives the study's tables,
# `--seeds 100-199` the tuning runs'.
TABLE_METRICS = {"point": "success", "cheetah": "returns", "ant": "final_distance"}
DIGITS = {"returns": 1}  # 3 for the others
ALGO_NAMES = {"pearl": "PEARL", "varibad": "VariBAD"}


def episode_values(values, metric):
    return " ".join(f"{value:.{DIGITS.get(metric, 3)}f}" for value in values)


def cpu_seconds(value):
    return f"{value:,.0f}" if np.isfinite(value) else "–"  # NaN: a progress.csv from before the CPU time


def distance_and_success(arrays, index=..., digits=3):
    """ "0.450 (0.500)": the mean final distance (success) of a final test or of the evaluation rows, at `index`."""
    return f"{arrays['final_distance'][index].mean():.3f} ({arrays['success'][index].mean():.{digits}f})"


def run_name(key, shared=""):
    """"PEARL short `oracle=True`": the algorithm, the memory and the group's setting less the `shared` parts."""
    rest = " ".join(part for part in key[3].split() if part not in shared.split())
    return f"{ALGO_NAMES[key[1]]} {key[2]}" + (f" `{rest}`" if rest else "")


def in_ant_study(key):
    """The ant study's groups: today's defaults, with the oracle and the mean-action retests."""
    return key[0] == "ant" and set(key[3].split()) <= {"oracle=True", "sample_test_actions=False"}


def retests_by_model(runs):
    """{the folder of a training run: the retest of its saved model} among `runs`."""
    return {Path(run["config"]["eval_only"]).parent.name: run for run in runs if is_retest(run)}


def write_summary(groups, path):
    """summary.md: per env a line per group, the final test per episode as mean ± std over seeds; then every run."""
    lines = ["# Final adaptation test", "",
             "Per episode of the final test (adaptation.npz): mean over tasks and runs for each seed, then mean ± "
             "sample std (ddof 1; 0 for one seed) over seeds. Success: the goal region was reached (point, ant); the "
             "velocity band |v - v*| <= 0.5 was held over the episode's second half (cheetah, whose mean |v - v*| "
             "there is the speed error, lower is better). A group's setting names the config values in which it "
             "departs from the most common value among the runs of its env and algo (default: none).", ""]
    for env in sorted({key[0] for key in groups}):
        members = [(key, runs) for key, runs in groups.items() if key[0] == env]
        episodes = max(episode_means(runs, "returns").shape[1] for _, runs in members)
        per_run = ["success"] + ([EXTRA_METRICS[env][0]] if env in EXTRA_METRICS else [])  # and returns per group
        names = [f"{METRIC_NAMES[metric]} ep {k + 1}" for metric in [*per_run, "returns"] for k in range(episodes)]
        group_rows, run_rows = [], []
        for (_, algo, memory, setting), runs in members:
            group_rows.append([env, algo, memory, setting or "default", ", ".join(str(run["seed"]) for run in runs)])
            for metric in [*per_run, "returns"]:
                per_seed = episode_means(runs, metric)
                group_rows[-1] += [mean_and_spread(per_seed[:, k], 2) if k < per_seed.shape[1] else "–"
                                   for k in range(episodes)]
            for run in runs:
                adaptation, cpu = run["adaptation"], run["cpu_time_s"]
                run_rows.append([algo, memory, setting or "default", str(run["seed"]),
                                 str(adaptation["success"].shape[1])])
                for values in (adaptation[metric].mean(axis=(0, 1)) for metric in per_run):
                    run_rows[-1] += [f"{values[k]:.3f}" if k < len(values) else "–" for k in range(episodes)]
                run_rows[-1] += [f"{latent_order(adaptation['latents'], adaptation['tasks'], env):.3f}",
                                 f"{run['env_steps']:,.0f}", f"{run['wall_time_s']:.0f}",
                                 f"{cpu:.0f}" if np.isfinite(cpu) else "–"]
        runs = [run for _, group in members for run in group]
        retests = sum(1 for run in runs if is_retest(run))
        total = sum(run["wall_time_s"] for run in runs if not is_retest(run))  # a retest's training is its run's
        counted = f"{len(runs)} runs" + (f" ({retests} of them retests of a saved model)" if retests else "")
        # a resume on other --threads summed in another order: its numbers do not follow from its command line
        resumed = [f"{algo} {memory} {setting or 'default'} seed {run['seed']}" for (_, algo, memory, setting), group
                   in members for run in group if run["config"].get("resumed_on_other_threads")]
        resumed = f" Resumed on other --threads, not bit-reproducible: {'; '.join(resumed)}." if resumed else ""
        run_header = ["algo", "memory", "setting", "seed", "test runs", *names[:episodes * len(per_run)],
                      "latent order", "env steps", "wall s", "CPU s"]
        lines += [f"## {env}", "", *markdown_table(["env", "algo", "memory", "setting", "seeds", *names], group_rows),
                  "", f"### {env}: every run", "", *markdown_table(run_header, run_rows), "",
                  f"{counted}, {total:,.0f} s of training wall time in all ({total / 3600:.2f} h; with --threads 1 "
                  f"about the CPU time).{resumed}", ""]
    path.write_text("\n".join(lines), encoding="utf-8")
    log(f"wrote {path}")


def seed_table(cells, metric, shared=None):
    """A line per group: the final test's metric per seed and episode, mean ± std over seeds, the success (where the
    metric is another) and the cost; `shared`: {algo: setting parts left out of every name}."""
    digits, seeds = DIGITS.get(metric, 3), sorted({run["seed"] for runs in cells.values() for run in runs})
    costs = ["wall_time_s"]
    if all(np.isfinite(run["cpu_time_s"]) for runs in cells.values() for run in runs):
        costs.append("cpu_time_s")
    header = (["run"] + [f"seed {seed}" for seed in seeds] + ["mean ± std over seeds: ep 1 / 2 / 5", "mean of ep 1-5"]
              + ["success ep 1-5 (mean over seeds)"] * (metric != "success")
              + ["wall s per run", "CPU s per run"][:len(costs)])
    rows = []
    for key, runs in cells.items():
        values, success = episode_means(runs, metric), episode_means(runs, "success")
        by_seed = {run["seed"]: episode_values(row, metric) for run, row in zip(runs, values)}
        rows.append([run_name(key, (shared or {}).get(key[1], ""))] + [by_seed.get(seed, "–") for seed in seeds]
                    + [" / ".join(mean_and_spread(values[:, k], digits) for k in (0, 1, 4)),
                       mean_and_spread(values.mean(axis=1), digits)]
                    + [episode_values(success.mean(axis=0), "success")] * (metric != "success"))
        for cost in costs:  # a retest's progress.csv is its training run's
            low, high = (f"{f(run[cost] for run in runs):,.0f}" for f in (min, max))
            rows[-1].append(low if low == high else f"{low}-{high}")
    return markdown_table(header, rows)


def ant_study_tables(groups):
    """The ant study's runs (in_ant_study): final distance per seed and episode, then each training run's periodic
    evaluations nearest B/4, B/2 and B (B: its iterations) beside its final test and its retest, episode 2."""
    study = {key: runs for key, runs in groups.items() if in_ant_study(key)}
    if not study:
        return []
    retests, rows = retests_by_model(run for runs in study.values() for run in runs), []
    for key, runs in study.items():
        for run in (run for run in runs if not is_retest(run)):
            curve, iterations = run["curve"], run["config"]["iterations"]
            rows.append([run_name(key), str(run["seed"]), f"{iterations:,}", cpu_seconds(run["cpu_time_s"])])
            for fraction in (0.25, 0.5, 1.0):
                if "final_distance" not in curve or not len(curve["steps"]):  # not logged (yet)
                    rows[-1].append("–")
                    continue
                i = int(np.argmin(np.abs(curve["iteration"] - fraction * iterations)))
                rows[-1].append(f"{curve['iteration'][i]:.0f}, {cpu_seconds(curve['cpu_time_s'][i])} s: "
                                + distance_and_success(curve, (i, 1), 2))
            retest = retests.get(run["folder"].name)
            rows[-1] += [distance_and_success(run["adaptation"], (..., 1)),
                         distance_and_success(retest["adaptation"], (..., 1)) if retest else "–"]
    header = ["run", "seed", "iterations", "CPU s", "≈ B/4", "≈ B/2", "≈ B", "final test", "mean-action retest"]
    return seed_table(study, "final_distance") + [""] + markdown_table(header, rows)


def write_ant_study(groups, path):
    write_copied_table(ant_study_tables(groups), path)


def departures(run):
    """The command-line flags in which a run departs from today's defaults of its script and env, or "defaults"."""
    defaults, flags = script_defaults(run["algo"])[run["env"]], []
    for key, value in run["config"].items():
        flag = "--" + key.replace("_", "-")
        if key not in BOOKKEEPING | {"env", "algo", "memory"} and value != defaults.get(key):
            flags.append(flag if value is True else f"--no-{flag[2:]}" if value is False else f"{flag} {value}")
    return " ".join(flags) or "defaults"


def study_tables(groups):
    """{name: lines}: per env a line per group with its seeds (the ant: the groups ant_study.md leaves out, the
    CPU-hour study, "ant-hour"), each dial run of the point robot and the cheetah, and the shift per group."""
    tables = {}
    study = {key: [run for run in runs if run["seed"] < TUNING_SEEDS] for key, runs in groups.items()}
    for env, metric in TABLE_METRICS.items():
        cells = {key: runs for key, runs in study.items() if runs and key[0] == env and not is_dial(key[2])
                 and not in_ant_study(key)}
        if cells:  # a setting every group of an algorithm shares names the table, not its lines
            shared = {algo: " ".join(set.intersection(*[set(key[3].split()) for key in cells if key[1] == algo]))
                      for algo in {key[1] for key in cells}}
            tables["ant-hour" if env == "ant" else env] = seed_table(cells, metric, shared)
        dialled = {key: runs for key, runs in study.items() if runs and key[0] == env and not key[3]
                   and (is_dial(key[2]) or key[2] in PAPER_MEMORIES)}
        on_dial, rows = dial_seeds(dialled), []
        for key, runs in sorted(dialled.items(), key=lambda item: (item[0][1], dial_position(item[0][2]))):
            k = {"short": "1 (short)", "long": "all (long)"}.get(key[2], str(memory_rounds(key[2])))
            for run in (run for run in runs if (key[1], run["seed"]) in on_dial):
                adaptation = run["adaptation"]  # runs from before the shift was measured lack it
                measured = shift_measures(adaptation) if "shift_train_latents" in adaptation else {}
                shift = [f"{measured[name]:.{digits}f}" if measured else "–"
                         for name, digits in (("shift", 3), ("mmd", 4))]
                rows.append([key[1], k, str(run["seed"]), episode_values(adaptation[metric].mean(axis=(0, 1)), metric),
                             *shift, cpu_seconds(run["cpu_time_s"])])
        if rows:
            header = ["algo", "K", "seed", f"{METRIC_NAMES[metric]} ep 1-5", "shift (between-task spreads)", "MMD²",
                      "CPU s"]
            tables[f"dial-{env}"] = markdown_table(header, rows)
    # The shift per group that measured it: its noise floor, the shift less the floor, the nearest own task's share.
    rows = []
    for key, runs in sorted(study.items(), key=lambda item: (ENV_NAMES.index(item[0][0]), item[0][1],
                                                              dial_position(item[0][2]), item[0][3])):
        measured = [shift_measures(run["adaptation"]) for run in runs if "shift_train_latents" in run["adaptation"]]
        floored = [m for m in measured if np.isfinite(m["floor"])]
        if measured and not is_oracle(key):
            floors = [[m["floor"] for m in floored], [m["shift"] - m["floor"] for m in floored]]
            rows.append([key[0], run_name(key), count_seeds(len(measured)),
                         mean_and_spread([m["shift"] for m in measured], 3),
                         *(mean_and_spread(values, 3) if floored else "–" for values in floors),
                         mean_and_spread([m["own"] for m in measured], 2)])
    if rows:
        header = ["env", "run", "seeds", "shift", "noise floor", "shift − floor", "nearest own task"]
        tables["shift"] = markdown_table(header, rows)
    return tables


def tuning_tables(groups):
    """{name: lines}: per env every tuning run (seed >= 100) with its departures from today's defaults; for the ant
    the periodic evaluations of its oracle runs and (episode 2) of PEARL short at today's defaults but the budget."""
    tuning, tables = [run for runs in groups.values() for run in runs if run["seed"] >= TUNING_SEEDS], {}
    for env, metric in TABLE_METRICS.items():
        runs = sorted((run for run in tuning if run["env"] == env),
                      key=lambda run: (run["algo"], run["seed"], run["folder"].name))
        shown = [metric] * (metric != "success") + ["success"]
        header = (["algo", "memory", "seed", "departures from today's defaults", "env steps", "wall s"]
                  + [f"{METRIC_NAMES[m]} ep 1-5" for m in shown])
        if runs:
            tables[f"tune-{env}"] = markdown_table(header, [
                [run["algo"], run["memory"], str(run["seed"]), f"`{departures(run)}`", f"{run['env_steps']:,.0f}",
                 f"{run['wall_time_s']:,.0f}",
                 *(episode_values(run["adaptation"][m].mean(axis=(0, 1)), m) for m in shown)]
                for run in runs])
    ant = sorted((run for run in tuning if run["env"] == "ant" and not is_retest(run)),
                 key=lambda run: run["folder"].name)
    retests = retests_by_model(run for run in tuning if run["config"]["sample_test_actions"])

    def clock(curve):  # the CPU time where progress.csv logged it, else the wall time, in minutes
        cpu = np.all(np.isfinite(curve["cpu_time_s"]))
        return "CPU" if cpu else "wall", (curve["cpu_time_s"] if cpu else curve["wall_time_s"]) / 60
    rows = []
    for run in (run for run in ant if run["config"].get("oracle")):  # --oracle is pearl.py's
        (name, minutes), curve, retest = clock(run["curve"]), run["curve"], retests.get(run["folder"].name)
        evals = ", ".join(f"{m:.0f}: {distance_and_success(curve, i, 2)}" for i, m in enumerate(minutes))
        rows.append([f"`{departures(run)}`", f"{run['config']['iterations']:,}", name, evals,
                     distance_and_success(run["adaptation"]),
                     distance_and_success(retest["adaptation"]) if retest else "–"])
    if rows:
        header = ["departures from today's defaults", "iterations", "clock", "periodic evaluations, CPU-minutes: "
                  "final distance (success), mean over episodes 1-5", "final test: final distance (success)",
                  "final test, sampled actions"]
        tables["tune-ant-evals"] = markdown_table(header, rows)
    budget = [run for run in ant if run["algo"] == "pearl" and run["memory"] == "short"
              and re.fullmatch(r"--iterations \d+", departures(run))]
    if budget:
        tables["tune-ant-budget"] = [line for run in budget for line in textwrap.wrap(", ".join(
            f"{m:.0f}: {distance_and_success(run['curve'], (i, 1), 2)}" for i, m in enumerate(clock(run["curve"])[1]))
            + ".", 110)]
    return tables


def write_results_tables(groups, path):
    """tables.md: RESULTS.md's tables of these runs, each between its markers; no file without one."""
    write_copied_table([line for name, lines in {**study_tables(groups), **tuning_tables(groups)}.items()
                        for line in [f"<!-- table {name}: begin -->", *lines, f"<!-- table {name}: end -->"]], path)


# ============================================================================= 6. plan
MAX_SEEDS = 10_000  # a typo such as 0-1000000000 is refused instead of building a list of a billion seeds
# Flags that plan sets itself: after "--" they would send a cell's run elsewhere or train another cell.
PLAN_OWN_FLAGS = ("--env", "--algo", "--memory", "--seed", "--seeds", "--out", "--results", "--threads", "--resume",
                  "--eval-only")


def parse_seeds(text):
    """ "0-4" or "0,2,5-7" -> [0, 1, 2, 3, 4] / [0, 2, 5, 6, 7]."""
    seeds, count = [], 0
    for part in text.split(","):
        low, _, high = part.partition("-")
        if not low.isdigit() or (high and not high.isdigit()) or (high and int(high) < int(low)):
            raise argparse.ArgumentTypeError(f"seeds must look like 0-4 or 0,2,5-7, got {text!r}")
        count += int(high or low) - int(low) + 1
        if count > MAX_SEEDS or int(high or low) >= 2**32:
            raise argparse.ArgumentTypeError(f"at most {MAX_SEEDS} seeds, each below 2^32, got {text!r}")
        seeds += list(range(int(low), int(high or low) + 1))
    return sorted(set(seeds))


def threads_per_run(text):
    """The scripts' own bound on --threads, so that plan never prints a command they reject."""
    if not text.isdigit() or not 1 <= int(text) <= 256:
        raise argparse.ArgumentTypeError(f"must be an integer in [1, 256], got {text}")
    return int(text)


def unfinished_runs(out):
    """Run folders under `out` with a checkpoint.pt but no final test yet, newest checkpoint first."""
    found, cell = [], ("env", "algo", "memory", "seed")
    for checkpoint in sorted(out.rglob("checkpoint.pt"), key=lambda path: -path.stat().st_mtime):
        folder = checkpoint.parent
        with contextlib.suppress(OSError, ValueError):
            config = json.loads((folder / "config.json").read_text())
            if not (folder / "adaptation.npz").exists() and isinstance(config, dict) and all(k in config for k in cell):
                found.append(dict(folder=folder, config=config, **{key: config[key] for key in cell}))
    return found


def plan(argv):
    parser = argparse.ArgumentParser(prog="analyze.py plan", description="Print one command per study cell (seed x "
                                     "env x algo x memory) that has no finished run under --results: --resume RUN_DIR "
                                     "where a run of the cell has a checkpoint, else a new run.")
    parser.add_argument("--env", nargs="+", required=True, choices=ENV_NAMES, help="envs of the study")
    parser.add_argument("--algo", nargs="+", required=True, choices=("pearl", "varibad"), help="algorithms")
    parser.add_argument("--memory", nargs="+", required=True,
                        help="memory modes: long short short-all, or a mode added to buffers.MEMORY_MODES")
    parser.add_argument("--seeds", type=parse_seeds, required=True, help="e.g. 0-4 or 0,2,5-7")
    parser.add_argument("--results", type=Path, default=Path("results"), help="the results store (default: results)")
    parser.add_argument("--out", type=Path, help="where new runs go and unfinished ones are looked for (default: "
                        "--results); a run finished there counts as done too")
    parser.add_argument("--threads", type=threads_per_run, default=1, help="torch threads per run, 1-256 (default 1: "
                        "runs in parallel)")
    split = argv.index("--") if "--" in argv else len(argv)
    args, extra = parser.parse_args(argv[:split]), argv[split + 1:]
    own = [flag for flag in extra if flag.split("=")[0] in PLAN_OWN_FLAGS]
    if own:
        parser.error(f"{', '.join(own)} after -- : give plan's own --env --algo --memory --seeds --out --threads "
                     "before the --; after it go only the settings of the study")
    args.out = args.out or args.results
    for flag, folder in (("--results", args.results), ("--out", args.out)):
        if folder.exists() and not folder.is_dir():
            parser.error(f"{flag} {folder} is not a directory")
    cells = [(env, algo, memory) for env in args.env for algo in args.algo for memory in args.memory]
    expected = {}  # per cell: what its command resolves to with today's defaults, from the scripts' own parse_args
    for algo in sorted(set(args.algo)):
        mine = [(env, memory) for env, cell_algo, memory in cells if cell_algo == algo]
        command_lines = [["--env", env, "--memory", memory, *extra] for env, memory in mine]
        try:
            answers = ask_script(algo, command_lines)
        except ScriptRefused as reason:
            parser.error(f"asking {algo}.py for its settings failed: {reason}")
        for (env, memory), command_line, answer in zip(mine, command_lines, answers):
            if isinstance(answer, str):
                parser.error(f"{shlex.join([f'{algo}.py', *command_line])}: {answer}")
            expected[(env, algo, memory)] = {key: value for key, value in answer.items() if key not in BOOKKEEPING}

    def counts_for(run):  # a run counts for its cell when every setting equals what the cell resolves to today
        cell = (run["env"], run["algo"], run["memory"])
        return cell in expected and all(run["config"][key] == value for key, value in expected[cell].items())
    try:  # reading runs fills in what older configs lack from the scripts' defaults
        done = {(run["env"], run["algo"], run["memory"], run["seed"]) for folder in {args.results, args.out}
                if folder.is_dir() for run in load_runs(folder)[0] if counts_for(run)}
        resumable = {}
        for run in unfinished_runs(args.out) if args.out.is_dir() else []:
            if (run["env"], run["algo"], run["memory"]) in expected:
                fill_in_older_run(run["config"])
                if counts_for(run):
                    resumable.setdefault((run["env"], run["algo"], run["memory"], run["seed"]), run["folder"])
    except ScriptRefused as reason:
        parser.error(f"asking the algorithm scripts for their defaults failed: {reason}")
    for seed in args.seeds:  # seed-major: a study cut short still has every cell's first seeds
        for env, algo, memory in cells:
            if (env, algo, memory, seed) in resumable:
                print(shlex.join(["python", f"{algo}.py", "--resume", str(resumable[(env, algo, memory, seed)])]))
            elif (env, algo, memory, seed) not in done:
                print(shlex.join(["python", f"{algo}.py", "--env", env, "--memory", memory, "--seed", str(seed),
                                  "--threads", str(args.threads), "--out", str(args.out), *extra]))
    return 0


# ============================================================================= 7. main
def checked_out_dir(parser, out, create=True):
    """Reject --out before any run is read (a file, a dangling link, a name the OS refuses, a folder that cannot be
    written); create it only once there is something to write."""
    try:
        if out.is_symlink() and not out.exists():
            parser.error(f"--out {out} is a dangling symlink")
        if out.exists() and not out.is_dir():
            parser.error(f"--out {out} exists and is not a directory")
        existing = next(folder for folder in (out, *out.parents) if folder.exists())
        if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
            parser.error(f"--out {out} is not writable (Permission denied)")
        if create:
            out.mkdir(parents=True, exist_ok=True)
            tempfile.TemporaryFile(dir=out).close()
    except OSError as error:
        parser.error(f"--out {out} is not writable ({error.strerror or type(error).__name__})")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["plan"]:
        return plan(argv[1:])
    parser = argparse.ArgumentParser(description="Figures and tables from run folders (or: analyze.py plan --help).")
    parser.add_argument("runs_dir", type=Path, metavar="RUNS_DIR", help="folder searched recursively for runs")
    parser.add_argument("--out", type=Path, help="output folder (default: RUNS_DIR/figures; the study's own "
                        "figures: --out figures)")
    parser.add_argument("--seeds", type=parse_seeds, help="only these run seeds, e.g. 0-4 (default: all)")
    parser.add_argument("--all-figures", action="store_true", help="also draw behaviour_*.png (three test goals per "
                        "group), which no document shows")
    args = parser.parse_args(argv)
    if not args.runs_dir.is_dir():
        parser.error(f"RUNS_DIR {args.runs_dir} {'is not a directory' if args.runs_dir.exists() else 'does not exist'}")
    if not any(args.runs_dir.rglob("config.json")):
        parser.error(f"no run folders (directories with config.json) under {args.runs_dir}")
    args.out = args.out or args.runs_dir / "figures"  # never over figures it did not write
    checked_out_dir(parser, args.out, create=False)
    try:  # reading and grouping the runs asks the scripts for their defaults
        runs, skipped = load_runs(args.runs_dir)
        for folder, reason in skipped:
            log(f"skipping {folder}: {reason}")
        chosen = [run for run in runs if args.seeds is None or run["seed"] in args.seeds]
        if not chosen:
            parser.error(f"none of the {len(runs) + len(skipped)} run folder(s) under {args.runs_dir} is complete"
                         + (f" and has a seed in {args.seeds[0]}-{args.seeds[-1]} ({len(runs)} complete)" if args.seeds
                            else " (see above)"))
        groups = group_runs(chosen)
    except ScriptRefused as reason:
        parser.error(f"asking the algorithm scripts for their defaults failed: {reason}")
    checked_out_dir(parser, args.out)
    log(f"found {len(chosen)} runs in {len(groups)} groups")
    for key, members in groups.items():
        seeds = [run["seed"] for run in members]
        log(f"  {key[0]} / {group_label(key)}: seeds {seeds}")
        if len(set(seeds)) < len(seeds):
            log(f"  note: {key[0]} / {group_label(key)} has a seed more than once; each run counts")
    for pattern in ("behaviour_*.png", "tsne_*.png", "paths_*.png", "arm_*.png", "dial_*.png"):
        for stale in args.out.glob(pattern):
            stale.unlink()  # this run's groups decide which of these exist; the other outputs are overwritten
    # The main figures: the paper's cells, long and short memory at the defaults, and the oracle ceiling.
    cells = {key: runs for key, runs in groups.items()
             if (key[2] in PAPER_MEMORIES and not key[3]) or key[3] == "oracle=True"} or groups
    plot_by_env(cells, args.out / "training_curves.png", training=True)
    plot_by_env(cells, args.out / "adaptation.png", training=False)
    for env, algo, name, members, base in arms(groups):
        plot_arm(groups, env, algo, name, members, base, args.out)
    plot_memory_dial(groups, args.out)
    plot_tsne(cells, args.out)
    plot_goal_paths(cells, args.out)
    if args.all_figures:
        plot_behaviour(groups, args.out)
    for write, name in ((write_summary, "summary.md"), (write_verdicts, "verdicts.md"),
                        (write_scorecard, "scorecard.md"), (write_dial_verdicts, "dial.md"),
                        (write_ant_study, "ant_study.md"), (write_results_tables, "tables.md")):
        write(groups, args.out / name)
    for name, checks in CHECKS.items():
        write_checks(groups, args.out / name, checks)
    return 0


if __name__ == "__main__":
    sys.exit(main())
