"""Figures, a summary table and a study plan from run folders (their format: results/README.md).

    python analyze.py RUNS_DIR [--out figures] [--seeds 0-4]
    python analyze.py plan --env point --algo pearl varibad --memory long short --seeds 0-4 \
        [--results results] [-- FLAGS]

Finds every run folder under RUNS_DIR (a directory holding config.json) and groups the runs across
seeds by env, algo, memory and every other config value in which runs of the same env and algo differ
(except the seed and bookkeeping such as --out or --threads), so that an ablation is never pooled with
the default as if it were another seed; each group is named by those values. Writes into --out:
  training_curves.png               eval return, success (and the extra metric where logged) against env
                                    steps, mean and std over seeds
  adaptation.png                    return, success (and the cheetah's speed error, the ant's final distance)
                                    per test episode
  tsne_<env>_<algo>.png             t-SNE of the final latents, one panel per group, with its latent order
  behaviour_<env>_<algo>_<group>.png  xy paths (point, ant) or velocity (cheetah) over the 5 test episodes
  paths_<env>.png                   point, ant: every group's paths for one test goal (the paper's Fig. 9-10)
  summary.md                        the final test per episode as mean ± sample std over seeds, and every run
  verdicts.md, dial.md              the computed verdicts of the paper's findings and of the memory dial
  scorecard.md                      the findings x envs, one word each, from verdicts.md
  ant_study.md                      the ant study's tables: final distance per seed, periodic evaluations
  tables.md                         the other tables RESULTS.md copies: per env a line per group and seed
                                    (seeds < 100), the dial's runs, and every tuning run (seeds >= 100)
Success is "the goal region was reached" (point, ant) or "the velocity band was held over the episode's
second half" (cheetah, whose mean |v - v*| there is the separate `speed_error`); the ant also gets
`final_distance`, the distance to the goal at an episode's last step (standing still: 1). Half-written run
folders are skipped with a message (reports go to stdout, errors to stderr). `plan` prints one command per
(seed, env, algo, memory) cell that has no finished run under --results yet (one whose settings equal what
the cell's command resolves to with today's defaults), for xargs, GNU parallel or a Slurm array.
"""
import argparse
import contextlib
import csv
import errno
import functools
import hashlib
import io
import itertools
import json
import math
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
import matplotlib.ticker
import numpy as np
from PIL import Image  # installed with matplotlib: the figures are saved in 256 colours
from scipy import stats  # installed with scikit-learn: the t tests and their confidence intervals
from sklearn.manifold import TSNE
from threadpoolctl import threadpool_limits  # a scikit-learn dependency

from buffers import MEMORY_MODES, memory_rounds  # numpy only: the memory modes and their number of rounds

from envs import ENV_NAMES, GOAL_RADIUS, make_task_sets  # names, the goal disc (point, ant), the task sets

CHEETAH_DT = 0.05  # HalfCheetah-v5: frame_skip 5 x timestep 0.01 s
SPEED_BAND = 0.5  # the cheetah's sparse bonus band |v - v*| <= 0.5 (envs.VELOCITY_BAND)
ADAPTATION_KEYS = ("returns", "success", "latents", "tasks", "positions")
# The metric an env adds to success and return: the cheetah stores its speed error; the ant's distance to
# the goal at the end of an episode is computed from the stored positions (how far it walked).
EXTRA_METRICS = {"cheetah": ("speed_error", "speed error", "speed error |v - v*| (2nd half)"),
                 "ant": ("final_distance", "final distance", "distance to the goal at the end")}
# Config fields that never make two runs different experiments (besides the seed); the evaluation
# sample sizes are among them because evaluating never changes the training run (tested).
BOOKKEEPING = {"seed", "out", "threads", "device", "eval_only", "resume", "checkpoint_every", "versions",
               "command_line", "eval_every", "eval_runs", "final_runs"}
# The main figures show the paper's cells (both algorithms x long / short at the defaults, and the oracle
# ceiling): one colour per algorithm, one line style and marker per memory. Every other group is an arm,
# drawn in its own figure against the defaults of its algorithm.
PAPER_MEMORIES = ("long", "short")
ALGO_COLOURS = {"pearl": "tab:blue", "varibad": "tab:red"}
ARM_COLOUR = "tab:green"
LINE_STYLES = ("-", "--", ":", "-.", (0, (5, 1)), (0, (3, 1, 1, 1, 1, 1)), (0, (1, 3)), (0, (8, 2, 2, 2)))
MARKERS = "osD^vP*"  # 7 markers against 8 line styles: 56 memories before a (style, marker) pair repeats
DPI = 100


def log(message):
    print(message, flush=True)  # progress and skipped folders; usage errors go to stderr (argparse)


def metric_label(env):
    return "success (band |v - v*| <= 0.5 held, 2nd half)" if env == "cheetah" else "success (goal reached)"


def seeds(n):
    return f"{n} seed" + "s" * (n != 1)


def markdown_table(header, rows):
    return ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]


def group_label(key, width=None):
    _, algo, memory, setting = key
    label = f"{algo} / {memory}" + (f" / {setting}" if setting else "")
    if is_oracle(key):
        rest = " ".join(part for part in setting.split() if part != "oracle=True")
        label = f"oracle ceiling ({algo} / {memory}{' / ' + rest if rest else ''})"
    return textwrap.fill(label, width, subsequent_indent="    ") if width else label


def figure_legend(fig, axes):
    """One legend for the whole figure, below the plots (group names can be long)."""
    entries = {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            entries.setdefault(label, handle)
    if entries:
        fig.legend(entries.values(), entries.keys(), loc="outside lower center", fontsize=7,
                   ncols=1 + (len(entries) > 4))


def is_oracle(key):
    """A group of `pearl.py --oracle` runs: the ceiling, which knows the task instead of inferring it."""
    return "oracle=True" in key[3].split()


def is_retest(run):
    """A `--eval-only` run: a retest of a saved model, whose progress.csv is a copy of its training run's."""
    return bool(run["config"].get("eval_only"))


def style(key, memories, colour=None):
    """Colour by algorithm (or `colour`), line style and marker by memory: the modes of buffers.py in their
    order, then any other memory the runs name, so a new mode gets its own style without an edit here."""
    if is_oracle(key):  # one look for the ceiling, whatever its memory
        return dict(color="black", linestyle=(0, (1, 1)), marker="*")
    order = list(MEMORY_MODES) + sorted(set(memories) - set(MEMORY_MODES), key=dial_position)
    i = order.index(key[2])
    return dict(color=colour or ALGO_COLOURS.get(key[1], "tab:gray"), linestyle=LINE_STYLES[i % len(LINE_STYLES)],
                marker=MARKERS[i % len(MARKERS)])


def dial_position(memory):
    """Where a memory sits on the dial of rounds kept: K for last-K (short: 1), long after every K."""
    try:
        kept = memory_rounds(memory)
    except ValueError:  # a mode an assignment added to buffers.py under another name
        return (2, 0, memory)
    return (1, 0, memory) if kept is None else (0, kept, memory)


def dial_seeds(cells):
    """{(algo, seed)} with a last-K run among `cells`: only these seeds are on the dial (a seed with short and
    long alone is the paper's comparison, not the dial)."""
    return {(key[1], run["seed"]) for key, runs in cells.items() if is_dial(key[2]) for run in runs}


def is_dial(memory):
    return memory.startswith("last-")


def paper_cells(groups):
    """The groups of the main figures: long and short memory at the defaults, and the oracle ceiling."""
    return {key: runs for key, runs in groups.items()
            if (key[2] in PAPER_MEMORIES and not key[3]) or key[3] == "oracle=True"}


def arms(groups):
    """(env, algo, arm name, the arm's groups, the default groups it is drawn against) for every group that
    is not a paper cell: a setting (against the defaults of the same memories) or another memory at the
    defaults (against long and short)."""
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


def save(fig, path):
    """Save a PNG in 256 colours: line plots look the same and the file is about a third the size (the
    figures are committed)."""
    rendered = io.BytesIO()
    fig.savefig(rendered, format="png", dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    Image.open(rendered).convert("RGB").quantize(256).save(path, optimize=True)
    log(f"wrote {path}")


# ----------------------------------------------------------------------------- reading run folders
def read_eval_rows(rows):
    """Evaluation rows of progress.csv as arrays: steps, iteration (1-based), wall_time_s and cpu_time_s
    (NaN where not logged) [n], and [n, episodes] for every metric it logs: returns, success and the env's
    extra one (the cheetah's speed_error, the ant's final_distance)."""
    episodes = sum(1 for column in rows[0] if column and column.startswith("eval_return_ep"))
    columns = {"returns": "return", "success": "success"}
    columns.update({c[5:-4]: c[5:-4] for c in rows[0] if c and c.startswith("eval_") and c.endswith("_ep1")
                    and c[5:-4] not in ("return", "success")})
    clocks, values = {"steps": [], "iteration": [], "wall_time_s": [], "cpu_time_s": []}, {key: [] for key in columns}
    for row in rows:
        try:  # non-eval rows have empty cells; a half-written last line has missing ones
            row_values = {key: [float(row[f"eval_{name}_ep{k + 1}"]) for k in range(episodes)]
                          for key, name in columns.items()}
            row_clocks = dict(steps=float(row["env_steps"]), wall_time_s=float(row["wall_time_s"]),
                              iteration=float(row.get("iteration") or "nan") + 1)
        except (KeyError, TypeError, ValueError):
            continue
        try:  # runs from before progress.csv logged the CPU time lack it
            row_clocks["cpu_time_s"] = float(row["cpu_time_s"])
        except (KeyError, TypeError, ValueError):
            row_clocks["cpu_time_s"] = float("nan")
        for key, value in (*row_clocks.items(), *row_values.items()):
            (clocks if key in clocks else values)[key].append(value)
    shape = (len(clocks["steps"]), episodes)
    return {**{key: np.array(value) for key, value in clocks.items()},
            **{key: np.array(value).reshape(shape) for key, value in values.items()}}


def load_run(folder):
    """One run folder as a dict, or a short string (one line, never the file's bytes) saying why it is skipped."""
    try:
        config = json.loads((folder / "config.json").read_text())
        env, algo, memory, seed = (config[key] for key in ("env", "algo", "memory", "seed"))
    except (OSError, ValueError, TypeError) as error:
        return f"config.json unreadable ({type(error).__name__})"
    except KeyError as error:
        return f"config.json lacks the key {error}"
    expected_types = {"env": (str, ENV_NAMES), "algo": (str, ("pearl", "varibad")), "memory": (str, None),
                      "seed": (int, None), "episodes_per_task": (int, None)}  # the fields analyze.py computes with
    for key, (kind, allowed) in expected_types.items():
        value = config.get(key, 1)
        if type(value) is not kind or (allowed and value not in allowed) or (kind is int and value < 0):
            expected = f"one of {', '.join(allowed)}" if allowed else ("an integer >= 0" if kind is int else "a string")
            return f"config.json has {key} = {json.dumps(value)[:40]}, expected {expected}"

    if not (folder / "adaptation.npz").is_file():
        return "no adaptation.npz"
    try:
        with np.load(folder / "adaptation.npz") as data:
            missing = [key for key in ADAPTATION_KEYS if key not in data.files]
            if missing:
                return f"adaptation.npz lacks the array(s) {', '.join(missing)}"
            adaptation = {key: data[key] for key in data.files}
    except Exception as error:  # noqa: BLE001  (not a zip, truncated, corrupt member, pickled objects, ...)
        return f"adaptation.npz unreadable ({type(error).__name__}: not a complete .npz file)"
    if env == "cheetah" and "speed_error" not in adaptation:
        return "adaptation.npz lacks the array(s) speed_error"
    not_numeric = [key for key, array in adaptation.items() if array.dtype.kind not in "biuf"]
    if not_numeric:
        return f"adaptation.npz array {not_numeric[0]} is not numeric ({adaptation[not_numeric[0]].dtype.kind})"
    shape = adaptation["returns"].shape  # [tasks, runs, episodes]
    expected = {"returns": 3, "success": 3, "latents": 2, "positions": 3, "tasks": 1, "speed_error": 3,
                "final_distance": 3}
    wrong = [key for key, lead in expected.items() if key in adaptation and (
        adaptation[key].ndim != {"latents": 3, "positions": 5, "tasks": 2}.get(key, 3)
        or adaptation[key].shape[:lead] != shape[:lead])]
    if len(shape) != 3 or 0 in shape or wrong:
        bad = (wrong or ["returns"])[0]
        return f"adaptation.npz arrays have inconsistent shapes (returns {shape}, {bad} {adaptation[bad].shape})"
    last_dims = {"positions": (2,), "tasks": (1,) if env == "cheetah" else (2,)}  # xy; v* or the goal's xy
    odd = [key for key, allowed in last_dims.items() if adaptation[key].shape[-1] not in allowed]
    if odd or adaptation["latents"].shape[-1] == 0:
        bad = (odd or ["latents"])[0]
        return f"adaptation.npz array {bad} has shape {adaptation[bad].shape}, an unexpected last dimension"

    if env == "ant" and "final_distance" not in adaptation:  # runs from before envs.py stored it
        final_xy = adaptation["positions"][..., -1, :]  # [tasks, runs, episodes, 2]
        adaptation["final_distance"] = np.linalg.norm(final_xy - adaptation["tasks"][:, None, None, :2], axis=-1)

    try:
        with open(folder / "progress.csv", newline="") as file:
            rows = list(csv.DictReader(file))
    except (OSError, csv.Error, UnicodeDecodeError) as error:
        return f"progress.csv unreadable ({type(error).__name__})"
    if not rows:
        return "progress.csv is empty"
    try:
        cost = {key: float(rows[-1][key]) for key in ("env_steps", "wall_time_s")}
    except (KeyError, TypeError, ValueError):
        return "progress.csv lacks a numeric env_steps / wall_time_s in its last row"
    if not all(np.isfinite(value) and value >= 0 for value in cost.values()):
        return f"progress.csv's last row has env_steps {cost['env_steps']} and wall_time_s {cost['wall_time_s']}"
    try:  # runs from before progress.csv logged the CPU time lack it
        cost["cpu_time_s"] = float(rows[-1]["cpu_time_s"])
    except (KeyError, TypeError, ValueError):
        cost["cpu_time_s"] = float("nan")
    return dict(folder=folder, env=str(env), algo=str(algo), memory=str(memory), seed=seed, config=config,
                curve=read_eval_rows(rows), adaptation=adaptation, **cost)


# What analyze.py asks an algorithm script, in a child process: it reads run folders and never imports an
# algorithm file itself (nor torch). The child gets a JSON list of command lines and prints, as JSON on its
# last line, [an answer per command line: the settings it resolves to or the script's error, ADDED_LATER].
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
print(json.dumps([answers, script.ADDED_LATER]))"""


class ScriptRefused(ValueError):
    """An algorithm script could not answer (it failed to start, or rejected a command line)."""


def ask_script(algo, command_lines):
    """What `python ALGO.py ARGV` resolves its settings to today, for each ARGV, from one child process: the
    answers ({key: value}, or the script's error message) and the script's ADDED_LATER."""
    answer = subprocess.run([sys.executable, "-c", ASK_SCRIPT.format(algo=algo), json.dumps(command_lines)],
                            capture_output=True, text=True, cwd=Path(__file__).resolve().parent)
    if answer.returncode != 0:
        raise ScriptRefused((answer.stderr.strip().splitlines() or [f"exit code {answer.returncode}"])[-1])
    return json.loads(answer.stdout.strip().splitlines()[-1])


@functools.cache
def script_defaults(algo):
    """({env: the settings a run of env resolves to when no flag is given}, {key: the value the script records
    for configs from before its flag existed}): what a run had before a flag existed."""
    answers, added_later = ask_script(algo, [["--env", env] for env in ENV_NAMES])
    refused = [answer for answer in answers if isinstance(answer, str)]
    if refused:
        raise ScriptRefused(f"{algo}.py: {refused[0]}")
    return dict(zip(ENV_NAMES, answers)), added_later


def flag_defaults(algo, env):
    """{config key: the value a run of `env` resolves it to today when the flag is not given}."""
    return script_defaults(algo)[0][env]


def recorded_setting(run, key, defaults):
    """A run's value of config key `key`. A config from before a flag existed lacks it: the run had the value
    its script records for that time (ADDED_LATER), else the flag's default (`defaults`, resolved today)."""
    if key in run["config"]:
        return run["config"][key]
    before_flag = script_defaults(run["algo"])[1].get(key)
    return defaults.get(key) if before_flag is None else before_flag


def group_runs(runs):
    """{(env, algo, memory, setting): runs sorted by seed}. Runs of one env and algo that differ in a config
    value (bookkeeping and the seed aside) are in different groups; `setting` names the values in which a
    group departs from the flag's default (where no run holds it: from the value most runs hold), e.g.
    "stale_beliefs=True" ("" for none).
    A key that an older run's config lacks holds the value that run had (recorded_setting)."""
    families = defaultdict(list)
    for run in runs:
        families[(run["env"], run["algo"])].append(run)
    groups = defaultdict(list)
    for (env, algo), members in families.items():
        keys = sorted({key for run in members for key in run["config"]} - BOOKKEEPING - {"env", "algo", "memory"})
        defaults = flag_defaults(algo, env)

        def value(run, key):
            return json.dumps(recorded_setting(run, key, defaults))
        values = {key: Counter(value(run, key) for run in members).most_common() for key in keys}
        common = {}  # the flag's default where a run holds it, else the value held by the most runs
        for key, counts in values.items():
            tied = [value for value, count in counts if count == counts[0][1]]
            default = json.dumps(defaults.get(key))
            if default in dict(counts):
                common[key] = default
            elif len(tied) == 1:
                common[key] = tied[0]
        for run in members:
            setting = " ".join(f"{key}={json.loads(value(run, key))}" for key in keys
                               if len(values[key]) > 1 and value(run, key) != common.get(key))
            groups[(env, algo, run["memory"], setting)].append(run)
    return {key: sorted(members, key=lambda run: (run["seed"], str(run["folder"])))
            for key, members in sorted(groups.items())}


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


def sample_std(values, axis=0):
    """The spread over seeds everywhere in this file: the sample standard deviation (ddof 1), 0 for one seed."""
    values = np.asarray(values, dtype=float)
    count = np.sum(np.isfinite(values), axis=axis)
    centred = values - np.nanmean(values, axis=axis, keepdims=True)
    return np.sqrt(np.nansum(centred**2, axis=axis) / np.maximum(count - 1, 1))


def mean_and_spread(values, digits):
    """A table cell: "mean ± sample std" over seeds; a single seed has no spread, so none is written."""
    values = np.asarray(values, dtype=float)
    if len(values) < 2:
        return f"{values.mean():.{digits}f}"
    return f"{values.mean():.{digits}f} ± {sample_std(values):.{digits}f}"


def episode_means(runs, key):
    """[seeds, episodes]: each seed's final-test metric per episode, mean over tasks and runs."""
    means = [run["adaptation"][key].mean(axis=(0, 1)) for run in runs]
    episodes = min(len(m) for m in means)
    return np.array([m[:episodes] for m in means])


def mean_over_seeds(curves):
    """Mean and std over seeds of (x, y) curves on the union of their x; a seed counts where it has data."""
    grid = np.unique(np.concatenate([x for x, _ in curves]))
    values = np.full((len(curves), len(grid)), np.nan)
    for i, (x, y) in enumerate(curves):
        order = np.argsort(x)
        inside = (grid >= x.min()) & (grid <= x.max())
        values[i, inside] = np.interp(grid[inside], x[order], y[order])
    return grid, np.nanmean(values, axis=0), sample_std(values)


# ----------------------------------------------------------------------------- figures
def env_metrics(env):
    """(metric, axis label) of an env's panels: return, success, and its extra metric where it has one."""
    return [("returns", "return"), ("success", metric_label(env))] + (
        [EXTRA_METRICS[env][::2]] if env in EXTRA_METRICS else [])


def draw_curves(ax, members, metric, styles, seed_counts=True):
    """Periodic evaluation of `metric` (mean over the 5 episodes) against env steps, mean ± std over seeds."""
    for key, runs in members:
        curves = [run["curve"] for run in runs if len(run["curve"]["steps"]) and metric in run["curve"]]
        if not curves:  # no evaluation rows yet, or runs from before the metric was logged
            continue
        grid, mean, std = mean_over_seeds([(c["steps"], c[metric].mean(axis=1)) for c in curves])
        kwargs = dict(styles[key], markersize=4, markevery=max(1, len(grid) // 6))
        ax.plot(grid, mean, label=group_label(key, 75) + (f" ({seeds(len(curves))})" if seed_counts else ""), **kwargs)
        ax.fill_between(grid, mean - std, mean + std, color=kwargs["color"], alpha=0.15, linewidth=0)
    ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda x, _: f"{x / 1000:g}k"))
    ax.set_xlabel("env steps")
    ax.grid(alpha=0.3)


def draw_adaptation(ax, members, metric, styles, seed_counts=True):
    """The final test's `metric` per episode, mean over seeds with the std as error bars; VariBAD's trained
    horizon (the episodes of its training rollouts) is shaded, because later beliefs are past it."""
    num_episodes = max(episode_means(runs, "returns").shape[1] for _, runs in members)
    horizons = sorted({run["config"]["episodes_per_task"] for key, runs in members if key[1] == "varibad"
                       for run in runs if run["config"].get("episodes_per_task", num_episodes) < num_episodes})
    for horizon in horizons:
        ax.axvspan(0.5, horizon + 0.5, color="0.9", zorder=0, label=f"VariBAD's trained horizon ({horizon} episodes)")
    for i, (key, runs) in enumerate(members):
        per_seed = episode_means(runs, metric)
        episodes = np.arange(1, per_seed.shape[1] + 1) + 0.08 * (i - (len(members) - 1) / 2)  # dodge
        ax.errorbar(episodes, per_seed.mean(axis=0), yerr=sample_std(per_seed), capsize=3,
                    label=group_label(key, 75) + (f" ({seeds(len(runs))})" if seed_counts else ""), **styles[key])
    ax.set_xticks(range(1, num_episodes + 1))
    ax.set_xlabel("episode of the test run")
    ax.grid(alpha=0.3)


def label_axis(ax, metric, label, prefix=""):
    ax.set_ylabel(prefix + label, fontsize=8 if len(label) > 25 else None)
    if metric == "success":
        ax.set_ylim(-0.05, 1.05)


def plot_by_env(groups, path, styles, draw, title, prefix=""):
    """One column per env, one row per metric (return, success, the env's extra metric); the legend names the
    cells and each column's title their numbers of seeds."""
    envs = sorted({key[0] for key in groups})
    rows = max(len(env_metrics(env)) for env in envs)
    fig, axes = plt.subplots(rows, len(envs), figsize=(4.5 * len(envs), 3.2 * rows), squeeze=False,
                             layout="constrained")
    for col, env in enumerate(envs):
        members = [(key, runs) for key, runs in groups.items() if key[0] == env]
        metrics = env_metrics(env)
        for ax, (metric, label) in zip(axes[:, col], metrics):
            draw(ax, members, metric, styles, seed_counts=False)
            label_axis(ax, metric, label, prefix)
        for ax in axes[len(metrics):, col]:
            ax.axis("off")
        counts = sorted({len(runs) for _, runs in members})
        axes[0, col].set_title(f"{env} ({seeds(counts[0]) if len(counts) == 1 else f'{counts[0]}-{counts[-1]} seeds'}"
                               " per cell)")
        if not axes[0, col].lines:
            axes[0, col].text(0.5, 0.5, "no evaluation rows yet", transform=axes[0, col].transAxes, ha="center")
    figure_legend(fig, axes[0])
    fig.suptitle(title)
    save(fig, path)


def group_styles(groups):
    return {key: style(key, [k[2] for k in groups]) for key in groups}


def plot_training_curves(groups, path):
    """The paper's Fig. 4-5: periodic evaluation (return, success, the extra metric) against env steps."""
    plot_by_env(groups, path, group_styles(groups), draw_curves, "Training: periodic evaluation on the test tasks "
                "(mean over episodes; mean ± sample std over seeds)", prefix="eval ")


def plot_adaptation(groups, path):
    """The paper's Fig. 8: the final test's return, success (and the extra metric) per test episode."""
    plot_by_env(groups, path, group_styles(groups), draw_adaptation,
                "Final adaptation test: mean over tasks and runs, error bars = sample std over seeds")


def plot_arm(groups, env, algo, name, members, base, out):
    """An arm against the defaults it departs from: the final test per episode (top) and the training
    curves (bottom), one column per metric; the arm in its own colour, memories by line style."""
    memories = [key[2] for key in groups]
    styles = {**{key: style(key, memories) for key in base},
              **{key: style(key, memories, ARM_COLOUR) for key in members}}
    chosen = [(key, groups[key]) for key in base + members]
    # A retest of saved models has no training of its own: its copied curves would hide the base's.
    trained = [(key, runs) for key, runs in chosen if not all(is_retest(run) for run in runs)]
    metrics = env_metrics(env)
    fig, axes = plt.subplots(2, len(metrics), figsize=(4.3 * len(metrics), 6.2), squeeze=False, layout="constrained")
    for col, (metric, label) in enumerate(metrics):
        draw_adaptation(axes[0, col], chosen, metric, styles)
        draw_curves(axes[1, col], trained, metric, styles)
        label_axis(axes[0, col], metric, label)
        label_axis(axes[1, col], metric, label, prefix="eval ")
    figure_legend(fig, axes[0])
    fig.suptitle(f"{env} / {algo}: the arm {name} (green) against the defaults\n"
                 "top: final adaptation test per episode; bottom: periodic evaluation during training"
                 + (" (none for a retest of saved models)" if len(trained) < len(chosen) else ""), fontsize=10)
    save(fig, out / f"arm_{env}_{algo}{setting_slug(name)}.png")


def shift_measures(adaptation):
    """The representation shift from a run's stored latents (results/README.md): per task the distance
    between its training-style and test-time latents in units of the spread between tasks (the root-mean-
    square distance of the training-style latents from their centre), its mean; the same between the two
    training-style draws, the measurement's noise floor (NaN for runs from before the second draw); and the
    share of tasks whose test-time latent lies nearest their own training-style latent (chance: 1/20)."""
    train, test = adaptation["shift_train_latents"], adaptation["shift_test_latents"]
    spread = np.sqrt(((train - train.mean(0)) ** 2).sum(1).mean())
    with np.errstate(divide="ignore", invalid="ignore"):  # a spread of 0: z ignores the task, NaN
        shift = float(np.mean(np.linalg.norm(train - test, axis=1) / spread))
        floor = (float(np.mean(np.linalg.norm(train - adaptation["shift_floor_latents"], axis=1) / spread))
                 if "shift_floor_latents" in adaptation else float("nan"))
    nearest = np.argmin(((test[:, None] - train[None]) ** 2).sum(-1), axis=1)
    return dict(shift=shift, floor=floor, own=float(np.mean(nearest == np.arange(len(train)))))


def shift_values(runs):
    """{seed: the final test's shift less its noise floor (the raw shift for runs without a floor)} for the
    runs that measured it."""
    measured = {run["seed"]: shift_measures(run["adaptation"]) for run in runs
                if "shift_train_latents" in run["adaptation"]}
    return {seed: m["shift"] - m["floor"] if np.isfinite(m["floor"]) else m["shift"] for seed, m in measured.items()}


def rounds_held(runs):
    """The mean number of collection rounds a train task holds at the end of training, over `runs`: every task
    has its first round at iteration 0, then --tasks-per-iter tasks get one each iteration. Long memory's
    place on the dial."""
    return float(np.mean([1 + run["config"]["iterations"] * run["config"]["tasks_per_iter"]
                          / len(make_task_sets(run["env"])[0]) for run in runs]))


def plot_memory_dial(groups, out):
    """Adaptation and the representation shift against K, the rounds of a task's history the inference
    network samples (short = 1, last-K = K, long = all), one figure per env with last-K runs at the
    defaults: the main metric over the 5 test episodes and in episode 2, and the final test's mean shift
    between training-style and test-time latents; mean and 95% t interval over the seeds with a last-K run
    (as dial_points counts them), a line per algorithm."""
    for env in sorted({key[0] for key in groups if is_dial(key[2]) and not key[3]}):
        cells = {key: runs for key, runs in groups.items() if key[0] == env and not key[3] and key[2] != "short-all"
                 and (is_dial(key[2]) or key[2] in PAPER_MEMORIES)}
        finite = [memory_rounds(key[2]) for key in cells if memory_rounds(key[2])]
        dialled_algos = {key[1] for key in cells if is_dial(key[2])}
        all_at = {key[1]: rounds_held(runs) for key, runs in cells.items()  # per algorithm on the dial
                  if key[2] == "long" and key[1] in dialled_algos}
        if not all_at:  # no long runs yet: nothing to place "all" by
            continue
        dialled = dial_seeds(cells)
        metric = "returns" if env == "cheetah" else "success"
        # success lies in [0, 1], its t interval need not
        value_range = (-0.02, 1.02) if metric == "success" else (None, None)
        panels = [(lambda runs: seed_values(runs, env, metric, ALL_EPISODES), f"{METRIC_NAMES[metric]} (episodes 1-5)",
                   value_range),
                  (lambda runs: seed_values(runs, env, metric, (2,)), f"{METRIC_NAMES[metric]} (episode 2)",
                   value_range),
                  (shift_values, "shift (between-task spreads)", (0, None))]
        fig, axes = plt.subplots(1, len(panels), figsize=(13, 3.6), squeeze=False, layout="constrained")
        for ax, (values_of, ylabel, (bottom, top)) in zip(axes[0], panels):
            for algo in sorted(all_at):
                points = sorted(((memory_rounds(key[2]) or all_at[algo], key, runs) for key, runs in cells.items()
                                 if key[1] == algo), key=lambda point: point[0])
                xs, means, lows, highs = [], [], [], []
                for x, key, runs in points:
                    values = [value for seed, value in values_of(runs).items() if (algo, seed) in dialled]
                    if not values:  # runs from before the shift was measured, or seeds not on the dial
                        continue
                    low = high = mean = float(np.mean(values))
                    if len(values) > 1 and np.std(values) > 0:  # scipy's t interval of the mean
                        interval = stats.ttest_1samp(values, 0.0).confidence_interval(CONFIDENCE)
                        low, high = float(interval.low), float(interval.high)
                    xs.append(x), means.append(mean), lows.append(low), highs.append(high)
                if not xs:  # no seed of this algorithm on the dial yet
                    continue
                ax.plot(xs, means, marker="o", color=ALGO_COLOURS.get(algo, "tab:gray"), label=algo)
                ax.fill_between(xs, lows, highs, color=ALGO_COLOURS.get(algo, "tab:gray"), alpha=0.15, linewidth=0)
            ax.set_xscale("log", base=2)
            held_at = sorted(set(all_at.values()))  # "all": the rounds a task holds, per algorithm
            ax.set_xticks(sorted(set(finite)) + held_at,
                          [str(k) for k in sorted(set(finite))] + [""] * (len(held_at) - 1) + ["all"])
            ax.minorticks_off()
            held = ", ".join(f"{algo} {x:.1f}" for algo, x in sorted(all_at.items()))
            ax.set_xlabel(f"K: latest collection rounds in the inference window\n(all: the rounds a task holds, {held})")
            ax.set_ylabel(ylabel)
            ax.set_ylim(bottom, top)  # the band is cut where the quantity ends: success in [0, 1], shift >= 0
            ax.grid(alpha=0.3)
        axes[0, 0].legend(fontsize=8)
        fig.suptitle(f"{env}: adaptation and representation shift against the memory length (mean and "
                     f"{CONFIDENCE:.0%} interval over seeds)", fontsize=10)
        save(fig, out / f"dial_{env}.png")


def task_parameter(tasks, env):
    """The colour of a task: goal angle in degrees (point, ant) or target velocity (cheetah)."""
    if tasks.shape[1] >= 2:
        return np.degrees(np.arctan2(tasks[:, 1], tasks[:, 0])), "goal angle (deg)"
    return tasks[:, 0], "target velocity v*" if env == "cheetah" else "task parameter"


def final_latents(latents, tasks, env):
    """A run's stored final latents [tasks, runs, latent] as points [tasks * runs, latent] with their task's
    parameter (the colour of the t-SNE), leaving out latents that were not stored (NaN)."""
    param, label = task_parameter(tasks, env)
    points = latents.reshape(-1, latents.shape[-1])
    values = np.repeat(param, latents.shape[1])
    keep = np.isfinite(points).all(axis=1)
    return points[keep], values[keep], label


def latent_order(latents, tasks, env, neighbours=10):
    """How well a run's final latents sort its tasks, as a number beside the t-SNE picture: 1 - (mean
    |task parameter difference| to each latent's `neighbours` nearest latents) / (the same over all pairs),
    in the latent space the t-SNE embeds (not the t-SNE plane). 1: neighbours share the task; 0: chance."""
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


def plot_tsne(groups, out):
    for env, algo in sorted({key[:2] for key in groups if not is_oracle(key)}):
        members = [key for key in groups if key[:2] == (env, algo) and not is_oracle(key)]  # the oracle infers nothing
        fig, axes = plt.subplots(1, len(members), figsize=(4.6 * len(members), 4.2), squeeze=False,
                                 layout="constrained")
        for ax, key in zip(axes[0], members):
            run = groups[key][0]  # the lowest seed
            latents, tasks = run["adaptation"]["latents"], run["adaptation"]["tasks"]
            points, colours, label = final_latents(latents, tasks, env)
            title = textwrap.fill(f"{key[2]} memory{' / ' + key[3] if key[3] else ''}", 40)
            order = latent_order(latents, tasks, env)
            ax.set_title(f"{title}\n(seed {run['seed']}, {tasks.shape[0]} tasks x {latents.shape[1]} runs, "
                         f"latent order {order:.2f})", fontsize=8)
            ax.set_xticks([]), ax.set_yticks([])
            if len(points) < 5:
                ax.text(0.5, 0.5, f"too few latents for t-SNE ({len(points)})", transform=ax.transAxes, ha="center")
                continue
            tsne = TSNE(n_components=2, perplexity=min(30, len(points) - 1), random_state=0,
                        init="pca" if points.shape[1] >= 2 else "random")
            with threadpool_limits(1, user_api="openmp"):  # OpenMP threads on busy cores spin: 100x slower
                embedded = tsne.fit_transform(points)
            scatter = ax.scatter(embedded[:, 0], embedded[:, 1], c=colours, cmap="viridis", s=14,
                                 vmin=colours.min(), vmax=colours.max())
            fig.colorbar(scatter, ax=ax, label=label)
        fig.suptitle(f"{env} / {algo}: t-SNE of the latent after the last test episode")
        save(fig, out / f"tsne_{env}_{algo}.png")


def draw_paths(ax, paths, goal, success, colours, goal_in_title=True):
    """Point robot / ant: the xy path of each episode, the semicircle of goals and the goal disc; the title
    gives each episode's success and its distance to the goal at the end (and the goal's angle, unless the
    figure's title gives it)."""
    theta = np.linspace(0, np.pi, 100)
    ax.plot(np.cos(theta), np.sin(theta), color="0.6", linestyle=":", label="goal semicircle")
    ax.add_patch(plt.Circle(goal, GOAL_RADIUS, color="tab:green", alpha=0.3, label="goal disc"))
    for e, path in enumerate(paths):
        ax.plot(path[:, 0], path[:, 1], color=colours[e], linewidth=1.2, label=f"ep {e + 1}")
        ax.plot(*path[0], "o", color=colours[e], markersize=3)  # start
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x"), ax.set_ylabel("y")
    angle = np.degrees(np.arctan2(goal[1], goal[0]))
    distance = np.linalg.norm(paths[:, -1, :2] - goal, axis=-1)
    ax.set_title((f"goal angle {angle:.0f}°, per ep: " if goal_in_title else "per ep: ")
                 + "success " + " ".join(f"{s:.2g}" for s in success)
                 + "\nfinal distance " + " ".join(f"{d:.2f}" for d in distance), fontsize=8)


def draw_velocity(ax, paths, target, error, colours):
    """Cheetah: forward velocity from finite differences of x, against time, with the target."""
    velocity = np.diff(paths[:, :, 0].astype(np.float64), axis=1) / CHEETAH_DT  # [episodes, H - 1]
    time = np.arange(1, velocity.shape[1] + 1) * CHEETAH_DT
    ax.axhspan(target - SPEED_BAND, target + SPEED_BAND, color="0.9", label=f"v* ± {SPEED_BAND}")
    for e, v in enumerate(velocity):
        ax.plot(time, v, color=colours[e], linewidth=1, label=f"ep {e + 1}")
    ax.axhline(target, color="k", linestyle="--", label="target v*")
    ax.set_xlabel("time in episode (s)"), ax.set_ylabel("forward velocity v (dx/dt)")
    ax.set_title(f"v* = {target:.2f}\nspeed error |v-v*| (2nd half) per ep: " + " ".join(f"{x:.2f}" for x in error),
                 fontsize=8)


def setting_slug(setting):
    """A file-name part for a group's setting: its arm's name where it has one (ARM_NAMES), else the setting
    itself when short, else a stable hash of it."""
    if not setting:
        return ""
    slug = re.sub(r"[^A-Za-z0-9.=-]+", "_", ARM_NAMES.get(setting, setting))
    return "_" + (slug if len(slug) <= 60 else hashlib.sha1(setting.encode()).hexdigest()[:10])


def plot_behaviour(groups, out, num_tasks=3):
    for key, runs in groups.items():
        env, algo, memory, setting = key
        run = runs[0]  # the lowest seed
        adaptation = run["adaptation"]
        tasks = adaptation["tasks"]
        order = np.argsort(task_parameter(tasks, env)[0])  # a few tasks spread over the task range
        picks = order[np.unique(np.linspace(0, len(order) - 1, min(num_tasks, len(order))).round().astype(int))]
        episodes = adaptation["positions"].shape[2]
        colours = plt.cm.plasma(np.linspace(0, 0.85, episodes))
        fig, axes = plt.subplots(1, len(picks), figsize=(4.2 * len(picks), 4), squeeze=False, layout="constrained")
        for ax, task in zip(axes[0], picks):
            paths = adaptation["positions"][task, 0]  # run 0
            if env == "cheetah":
                draw_velocity(ax, paths, float(tasks[task, 0]), adaptation["speed_error"][task, 0], colours)
            else:
                draw_paths(ax, paths, tasks[task, :2], adaptation["success"][task, 0], colours)
            ax.grid(alpha=0.3)
        axes[0, -1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1))
        name = group_label(key) + ("" if setting else " memory")  # "pearl / short memory", "pearl / short / arm"
        fig.suptitle(textwrap.fill(f"{env} / {name} (seed {run['seed']}): test tasks, run 0, "
                                   f"episodes 1-{episodes}", 110), fontsize=10)
        save(fig, out / f"behaviour_{env}_{algo}_{memory}{setting_slug(setting)}.png")


def plot_goal_paths(groups, out):
    """The paper's Fig. 9-10: for one test goal (the median goal angle), the paths of the test episodes of
    every group of an env side by side, one row per algorithm (lowest seed, run 0)."""
    for env in sorted({key[0] for key in groups} - {"cheetah"}):
        members = [(key, runs) for key, runs in groups.items() if key[0] == env]
        tasks = members[0][1][0]["adaptation"]["tasks"]
        angles = task_parameter(tasks, env)[0]
        task = np.argsort(angles)[len(tasks) // 2]
        algos = sorted({key[1] for key, _ in members})
        columns = max(sum(key[1] == algo for key, _ in members) for algo in algos)
        fig, axes = plt.subplots(len(algos), columns, figsize=(3 * columns, 3.3 * len(algos)), squeeze=False,
                                 layout="constrained")  # small panels: the tuning store has one per setting
        for row, algo in enumerate(algos):
            panels = [(key, runs) for key, runs in members if key[1] == algo]
            for col, ax in enumerate(axes[row]):
                if col >= len(panels):
                    ax.axis("off")
                    continue
                key, runs = panels[col]
                adaptation = runs[0]["adaptation"]
                paths = adaptation["positions"][task, 0]
                colours = plt.cm.plasma(np.linspace(0, 0.85, len(paths)))
                draw_paths(ax, paths, tasks[task, :2], adaptation["success"][task, 0], colours, goal_in_title=False)
                ax.set_title(f"{group_label(key, 45)} (seed {runs[0]['seed']})\n{ax.get_title()}", fontsize=8)
                ax.grid(alpha=0.3)
        first_row = sum(key[1] == algos[0] for key, _ in members)  # the legend goes right of its last panel
        axes[0, first_row - 1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1))
        fig.suptitle(f"{env}: the test episodes of one test goal (goal angle {angles[task]:.0f}°), per algorithm "
                     "and memory", fontsize=10)
        save(fig, out / f"paths_{env}.png")


# ----------------------------------------------------------------------------- summary table
def write_summary(groups, path):
    lines = ["# Final adaptation test", "",
             "Per episode of the final test (adaptation.npz): mean over tasks and runs for each seed, "
             "then mean ± sample std (ddof 1; 0 for one seed) over seeds. Success: the goal region was "
             "reached (point, ant); the velocity band |v - v*| <= 0.5 was held over the episode's second half "
             "(cheetah, whose mean |v - v*| there is the speed error, lower is better). A group's setting "
             "names the config values in which it departs from the most common value among the runs of its "
             "env and algo (default: none).", ""]
    for env in sorted({key[0] for key in groups}):
        members = [(key, runs) for key, runs in groups.items() if key[0] == env]
        episodes = max(episode_means(runs, "returns").shape[1] for _, runs in members)
        metrics = ["success"] + ([EXTRA_METRICS[env][0]] if env in EXTRA_METRICS else []) + ["returns"]
        names = {"success": "success", "returns": "return", **{m: name for m, name, _ in EXTRA_METRICS.values()}}
        header = ["env", "algo", "memory", "setting", "seeds"]
        header += [f"{names[metric]} ep {k + 1}" for metric in metrics for k in range(episodes)]
        rows = []
        for (_, algo, memory, setting), runs in members:
            cells = [env, algo, memory, setting or "default", ", ".join(str(run["seed"]) for run in runs)]
            for metric in metrics:
                per_seed = episode_means(runs, metric)
                cells += [mean_and_spread(per_seed[:, k], 2) if k < per_seed.shape[1] else "–"
                          for k in range(episodes)]
            rows.append(cells)
        lines += [f"## {env}", "", *markdown_table(header, rows), ""]
        lines += per_run_table(env, members, episodes)
    path.write_text("\n".join(lines), encoding="utf-8")
    log(f"wrote {path}")


def per_run_table(env, members, episodes):
    """Every run's final-test success (and the env's extra metric) per episode, the latent order of its
    final latents (see latent_order) and its cost (progress.csv's last row)."""
    extra = [EXTRA_METRICS[env][:2]] if env in EXTRA_METRICS else []
    header = ["algo", "memory", "setting", "seed", "test runs"] + [f"success ep {k + 1}" for k in range(episodes)]
    header += [f"{name} ep {k + 1}" for _, name in extra for k in range(episodes)]
    header += ["latent order"]
    header += ["env steps", "wall s", "CPU s"]
    rows = []
    for (_, algo, memory, setting), runs in members:
        for run in runs:
            success = run["adaptation"]["success"].mean(axis=(0, 1))
            cells = [algo, memory, setting or "default", str(run["seed"]), str(run["adaptation"]["success"].shape[1])]
            cells += [f"{success[k]:.3f}" if k < len(success) else "–" for k in range(episodes)]
            for metric, _ in extra:
                values = run["adaptation"][metric].mean(axis=(0, 1))
                cells += [f"{values[k]:.3f}" if k < len(values) else "–" for k in range(episodes)]
            cells.append(f"{latent_order(run['adaptation']['latents'], run['adaptation']['tasks'], env):.3f}")
            cpu = f"{run['cpu_time_s']:.0f}" if np.isfinite(run["cpu_time_s"]) else "–"  # not logged before
            cells += [f"{run['env_steps']:,.0f}", f"{run['wall_time_s']:.0f}", cpu]
            rows.append(cells)
    lines = [f"### {env}: every run", "", *markdown_table(header, rows)]
    # A retest's training is its training run's: counted once, there.
    runs = [run for _, group in members for run in group]
    retests = sum(1 for run in runs if is_retest(run))
    total = sum(run["wall_time_s"] for run in runs if not is_retest(run))
    counted = f"{len(runs)} runs" + (f" ({retests} of them retests of a saved model)" if retests else "")
    return lines + ["", f"{counted}, {total:,.0f} s of training wall time in all ({total / 3600:.2f} h; "
                    "with --threads 1 about the CPU time).", ""]


# ----------------------------------------------------------------------------- verdicts
# One protocol for every finding of the paper. A cell's value per seed is a metric's mean over the test
# tasks, runs and the finding's episodes. Two cells are compared by the difference of their means: paired
# by seed when both are runs of one algorithm (long and short runs of a seed share the initial networks
# and the env seeds; only the seeds both cells have count), Welch's unpaired t test between algorithms,
# with scipy's 95% t interval. One labelling rule (`label`):
#   neither cell solves the task (mean success below SOLVED over the row's episodes): not applicable;
#   a claim of an effect ("a beats b") whose interval lies inside +-margin: not reproduced (below the
#   margin); else supported when the interval excludes 0 in the claimed direction, contradicted when it
#   excludes 0 in the other, else inconclusive;
#   a claim of no effect is supported when the interval lies inside +-margin, else contradicted when it
#   excludes 0, else inconclusive.
# Beside it: the p of the decision the label makes (a - b = 0, or the equivalence test against +-margin,
# scaled so that p < 0.05 exactly when the 95% interval decides), Holm's step-down over the family of rows
# with an interval, the exact sign-flip (paired) or permutation (Welch) p of a - b = 0, the seeds that
# would decide an inconclusive row with 80% power, and the label on the other standard episode windows.
CONFIDENCE = 0.95
# The no-effect margins, declared before looking at the differences: a tenth of the success scale; a tenth
# of the ant's 1.0 distance from start to goal; for the cheetah's return, 20 = 0.1 per step of the
# 200-step episode, a tenth of the velocity band's bonus and about 4% of the range from a policy that
# stands still (-290 on average over the test tasks) to one that holds the band all episode (at most +200).
MARGINS = {"success": 0.1, "final_distance": 0.1, "returns": 20.0}
LOWER_IS_BETTER = {"final_distance", "speed_error"}
METRIC_NAMES = {"success": "success", "returns": "return", "final_distance": "final distance",
                "latent_order": "latent order"}
ALL_EPISODES, AFTER_THE_FIRST = (1, 2, 3, 4, 5), (2, 3, 4, 5)
WINDOWS = ((1,), (2,), ALL_EPISODES, AFTER_THE_FIRST)  # the standard episode windows of the sensitivity column
# Declared before looking at the rows: a cell solves the task when its mean success over the row's episodes
# (latent order: episodes 1-5) is at least the success margin; two cells below it compare failures.
SOLVED = 0.1
POWER, SIMULATIONS = 0.8, 4000  # seeds to decide: the n at which 80% of simulated studies decide
# The measured arms that depart from a default (RESULTS.md, "Where we differ"): oyster's posterior-heavy
# context for PEARL, BOReL's 5 rollouts per task and iteration and its stale beliefs for VariBAD.
POSTERIOR_ARM, FIVE_ROLLOUTS = "posterior_episodes=15 rl_episodes=0", "initial_rollouts=5 rollouts_per_task=5"
STALE = "stale_beliefs=True"
# The ant's CPU-hour study: the ant settings of the time before its defaults grew to a budget at which the
# ant walks to its goals (RESULTS.md, "Ant-Semi-Circle"); its verdicts stay, under this name.
ANT_HOUR_PEARL = "iterations=300 sample_test_actions=False"
ANT_HOUR_VARIBAD = ("autotune=True batch_size=32 iterations=280 refresh_every=1 rl_updates_per_iter=1000 "
                    "sample_test_actions=False tasks_per_iter=3")
ARM_NAMES = {ANT_HOUR_PEARL: "CPU-hour study", ANT_HOUR_VARIBAD: "CPU-hour study"}
# (finding, env, metric, episodes, cell a, cell b, claim): a cell is (algo, memory, setting as named by
# group_runs, "" for the defaults); claim ">" = a is better than b, "=" = no effect.
FINDINGS = [
    ("1. PEARL and VariBAD reach similar returns; VariBAD is far ahead on the point robot (Fig. 4)", [
        ("point", "success", ALL_EPISODES, ("varibad", "long", ""), ("pearl", "long", ""), ">"),
        ("cheetah", "returns", ALL_EPISODES, ("varibad", "long", ""), ("pearl", "long", ""), "="),
        ("ant", "final_distance", (2,), ("varibad", "long", ""), ("pearl", "long", ""), "="),
        ("ant", "final_distance", (2,), ("varibad", "long", ANT_HOUR_VARIBAD), ("pearl", "long", ANT_HOUR_PEARL), "=")]),
    ("2. PEARL is sensitive to memory: short memory beats long (Fig. 5, 8-9)", [
        ("point", "success", ALL_EPISODES, ("pearl", "short", ""), ("pearl", "long", ""), ">"),
        ("point", "success", ALL_EPISODES, ("pearl", "short-all", ""), ("pearl", "long", ""), ">"),
        ("point", "success", ALL_EPISODES, ("pearl", "short", POSTERIOR_ARM), ("pearl", "long", POSTERIOR_ARM), ">"),
        ("cheetah", "returns", ALL_EPISODES, ("pearl", "short", ""), ("pearl", "long", ""), ">"),
        ("ant", "final_distance", (2,), ("pearl", "short", ""), ("pearl", "long", ""), ">"),
        ("ant", "final_distance", (2,), ("pearl", "short", ANT_HOUR_PEARL), ("pearl", "long", ANT_HOUR_PEARL), ">")]),
    ("3. VariBAD is robust to memory (Fig. 5, 8, 10)", [
        ("point", "success", ALL_EPISODES, ("varibad", "short", ""), ("varibad", "long", ""), "="),
        ("point", "success", ALL_EPISODES, ("varibad", "short-all", ""), ("varibad", "long", ""), "="),
        ("point", "success", ALL_EPISODES, ("varibad", "short", FIVE_ROLLOUTS), ("varibad", "long", FIVE_ROLLOUTS), "="),
        ("point", "success", ALL_EPISODES, ("varibad", "short", STALE), ("varibad", "long", STALE), "="),
        ("cheetah", "returns", ALL_EPISODES, ("varibad", "short", ""), ("varibad", "long", ""), "="),
        ("ant", "final_distance", (2,), ("varibad", "short", ""), ("varibad", "long", ""), "="),
        ("ant", "final_distance", (2,), ("varibad", "short", ANT_HOUR_VARIBAD), ("varibad", "long", ANT_HOUR_VARIBAD), "=")]),
    ("4. VariBAD adapts from the first episode, PEARL's first episode explores (Fig. 8)", [
        ("point", "success", (1,), ("varibad", "long", ""), ("pearl", "long", ""), ">"),
        ("cheetah", "returns", (1,), ("varibad", "long", ""), ("pearl", "long", ""), ">"),
        ("ant", "final_distance", (1,), ("varibad", "long", ""), ("pearl", "long", ""), ">"),
        ("ant", "final_distance", (1,), ("varibad", "long", ANT_HOUR_VARIBAD), ("pearl", "long", ANT_HOUR_PEARL), ">")]),
    ("5. Long memory keeps PEARL from adapting in navigation: short reaches the goal after episode 1 (Fig. 9)", [
        ("point", "success", AFTER_THE_FIRST, ("pearl", "short", ""), ("pearl", "long", ""), ">"),
        ("point", "success", AFTER_THE_FIRST, ("pearl", "short", POSTERIOR_ARM), ("pearl", "long", POSTERIOR_ARM), ">"),
        ("ant", "success", AFTER_THE_FIRST, ("pearl", "short", ""), ("pearl", "long", ""), ">"),
        ("ant", "success", AFTER_THE_FIRST, ("pearl", "short", ANT_HOUR_PEARL), ("pearl", "long", ANT_HOUR_PEARL), ">")]),
    ("6. t-SNE: VariBAD's latents order the tasks better than PEARL's (Fig. 6-7)", [
        ("point", "latent_order", (), ("varibad", "long", ""), ("pearl", "long", ""), ">"),
        ("cheetah", "latent_order", (), ("varibad", "long", ""), ("pearl", "long", ""), ">"),
        ("ant", "latent_order", (), ("varibad", "long", ""), ("pearl", "long", ""), ">"),
        ("ant", "latent_order", (), ("varibad", "long", ANT_HOUR_VARIBAD), ("pearl", "long", ANT_HOUR_PEARL), ">")]),
    ("7. VariBAD with short memory explores better on the point robot (Fig. 8)", [
        ("point", "success", (1,), ("varibad", "short", ""), ("varibad", "long", ""), ">"),
        ("point", "success", (1,), ("varibad", "short", FIVE_ROLLOUTS), ("varibad", "long", FIVE_ROLLOUTS), ">")]),
]


def seed_values(runs, env, metric, episodes):
    """{seed: the metric's mean over tasks, runs and `episodes` (1-based)} for each run of a cell."""
    if metric == "latent_order":
        return {run["seed"]: latent_order(run["adaptation"]["latents"], run["adaptation"]["tasks"], env)
                for run in runs}
    return {run["seed"]: float(run["adaptation"][metric][..., [k - 1 for k in episodes]].mean()) for run in runs}


def difference_interval(a, b, paired):
    """The difference of means a - b and its CONFIDENCE t interval (scipy: ttest_rel / Welch's ttest_ind)."""
    test = stats.ttest_rel(a, b) if paired else stats.ttest_ind(a, b, equal_var=False)
    interval = test.confidence_interval(CONFIDENCE)
    return float(np.mean(a) - np.mean(b)), float(interval.low), float(interval.high)


def t_parts(a, b, paired):
    """a - b, its standard error and degrees of freedom (paired t, or Welch-Satterthwaite), rows of draws
    at once: a and b are [..., n]."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    n_a, n_b = a.shape[-1], b.shape[-1]
    if paired:
        d = a - b
        return d.mean(-1), d.std(-1, ddof=1) / np.sqrt(n_a), np.full(d.shape[:-1], n_a - 1.0)
    v_a, v_b = a.var(-1, ddof=1) / n_a, b.var(-1, ddof=1) / n_b
    df = (v_a + v_b) ** 2 / (v_a ** 2 / (n_a - 1) + v_b ** 2 / (n_b - 1))
    return a.mean(-1) - b.mean(-1), np.sqrt(v_a + v_b), df


def decision_p(a, b, paired, margin):
    """(p of a - b = 0, two-sided; p of the equivalence test: twice the larger of the two one-sided p's
    against -margin and +margin, 1 without a margin). Each is below 0.05 exactly when the 95% interval
    excludes 0 / lies inside +-margin, the two decisions the label makes."""
    difference, se, df = t_parts(a, b, paired)
    with np.errstate(divide="ignore", invalid="ignore"):
        zero = float(2 * stats.t.sf(abs(difference / se), df))
        equivalence = float(min(1.0, 2 * max(stats.t.sf((difference + margin) / se, df),
                                              stats.t.cdf((difference - margin) / se, df)))) if margin else 1.0
    return zero, equivalence


def exact_p(a, b, paired):
    """The exact two-sided p of a - b = 0 over every relabelling: the 2^n sign flips of the paired
    differences, or every split of the pooled values into cells of the observed sizes (Welch's rows)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if paired:
        flips = np.array(list(itertools.product((1.0, -1.0), repeat=len(a))))
        statistics, observed = np.abs(flips @ (a - b)) / len(a), abs(np.mean(a - b))
    else:
        pooled = np.concatenate([a, b])
        in_a = np.zeros((math.comb(len(pooled), len(a)), len(pooled)), bool)
        for row, chosen in enumerate(itertools.combinations(range(len(pooled)), len(a))):
            in_a[row, list(chosen)] = True
        statistics = np.abs(in_a @ pooled / len(a) - ~in_a @ pooled / len(b))
        observed = abs(a.mean() - b.mean())
    return float(np.mean(statistics >= observed - 1e-12))


def label(low, high, claim, sign, margin):
    """The one rule (see above); `sign` is the claimed direction of a - b, `margin` the no-effect margin."""
    inside = margin > 0 and -margin <= low and high <= margin
    if claim == "=":
        if inside:
            return "supported"
        return "contradicted" if low > 0 or high < 0 else "inconclusive"
    if inside:
        return "not reproduced (below the margin)"
    if sign * low > 0 and sign * high > 0:
        return "supported"
    return "contradicted" if low > 0 or high < 0 else "inconclusive"


def seeds_to_decide(a, b, paired, claim, sign, margin, most=100):
    """The seeds per cell at which an inconclusive row would be decided with POWER: the smallest n at which
    that share of SIMULATIONS studies, seeds drawn from normals with the observed means and sample stds
    (paired: of the differences), gets a label other than inconclusive; None beyond `most`. The draws are
    fixed (seed 0) and the studies of n + 1 seeds extend those of n, so the answer is the same on every run."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    draws_a, draws_b = np.random.default_rng(0).standard_normal((2, SIMULATIONS, most))
    n = np.arange(1, most + 1)

    def mean_and_variance(mean, std, draws):  # of the first n draws of every study, for every n at once
        values = mean + std * draws
        means = np.cumsum(values, 1) / n
        with np.errstate(divide="ignore", invalid="ignore"):  # n = 1 has no sample variance
            return means, np.maximum(np.cumsum(values ** 2, 1) - n * means ** 2, 0) / (n - 1)  # >= 0: rounding

    if paired:
        d = a - b
        difference, variance = mean_and_variance(d.mean(), d.std(ddof=1), draws_a)
        se, df = np.sqrt(variance / n), n - 1.0
    else:
        (mean_a, var_a), (mean_b, var_b) = (mean_and_variance(x.mean(), x.std(ddof=1), draws)
                                            for x, draws in ((a, draws_a), (b, draws_b)))
        difference, v_a, v_b = mean_a - mean_b, var_a / n, var_b / n
        se = np.sqrt(v_a + v_b)
        with np.errstate(divide="ignore", invalid="ignore"):
            df = (v_a + v_b) ** 2 / ((v_a ** 2 + v_b ** 2) / (n - 1))
    with np.errstate(invalid="ignore"):
        half = stats.t.ppf(0.5 + CONFIDENCE / 2, df) * se
        low, high = difference - half, difference + half
        inside = (-margin <= low) & (high <= margin) if margin else False
        decided = np.mean(inside | (low > 0) | (high < 0), axis=0)  # every label but inconclusive decides
    later = [k for k in n[max(len(a), len(b)):] if decided[k - 1] >= POWER]
    return int(later[0]) if later else None


def success_level(runs_a, runs_b, env, episodes):
    """The larger of the two cells' mean success over `episodes` (latent order: 1-5): below SOLVED, neither
    solves the task."""
    return max(float(np.mean(list(seed_values(runs, env, "success", episodes or ALL_EPISODES).values())))
               for runs in (runs_a, runs_b))


def comparison(runs_a, runs_b, paired, env, metric, episodes, claim):
    """One comparison of two cells on `episodes`: the per-seed values, the interval, the label and what
    stands beside it (see the rule above)."""
    values_a, values_b = (seed_values(runs, env, metric, episodes) for runs in (runs_a, runs_b))
    seeds_a = seeds_b = sorted(set(values_a) & set(values_b)) if paired else None
    if not paired:
        seeds_a, seeds_b = sorted(values_a), sorted(values_b)
    a, b = [values_a[s] for s in seeds_a], [values_b[s] for s in seeds_b]
    sign = -1 if metric in LOWER_IS_BETTER else 1  # "better" is lower for a distance
    margin = MARGINS.get(metric, 0.0)
    row = dict(a=a, b=b, seeds=(seeds_a, seeds_b), paired=paired, margin=margin, difference=None, low=None,
               high=None, decide=None, p=None, exact=None)
    if min(len(a), len(b)) < 2 or not np.all(np.isfinite(a + b)):
        return dict(row, label="too few seeds" if min(len(a), len(b)) < 2 else "not finite")
    difference, low, high = difference_interval(a, b, paired)
    zero, equivalence = decision_p(a, b, paired, margin)
    verdict = label(low, high, claim, sign, margin)
    p = {"inconclusive": min(zero, equivalence), "not reproduced (below the margin)": equivalence}.get(
        verdict, equivalence if claim == "=" and verdict == "supported" else zero)
    row = dict(row, difference=difference, low=low, high=high, p=p, exact=exact_p(a, b, paired))
    if success_level(runs_a, runs_b, env, episodes) < SOLVED:
        return dict(row, label="not applicable (neither solves the task)")
    return dict(row, label=verdict, decide=seeds_to_decide(a, b, paired, claim, sign, margin)
                if verdict == "inconclusive" else None)


def holm(rows):
    """Holm's step-down at 5% over the rows with an interval (not the not-applicable ones): per row whether
    its label's decision survives the family, None where there is no decision to keep."""
    family = sorted((row["p"], i) for i, row in enumerate(rows)
                    if row["p"] is not None and not row["label"].startswith("not applicable"))
    survives, going = [None] * len(rows), True
    for rank, (p, i) in enumerate(family):
        going = going and p <= 0.05 / (len(family) - rank)
        if rows[i]["label"] != "inconclusive":
            survives[i] = going
    return survives, len(family)


def verdict_rows(groups):
    """One row per (finding, env) whose two cells have runs: the comparison on the finding's episodes, the
    labels on the other standard windows, and whether the row survives Holm's correction. A comparison
    with fewer than two seeds (or, paired, two shared seeds) or a non-finite value gets no interval."""
    rows = []
    for finding, comparisons in FINDINGS:
        for env, metric, episodes, cell_a, cell_b, claim in comparisons:
            runs_a, runs_b = groups.get((env, *cell_a), []), groups.get((env, *cell_b), [])
            if not runs_a or not runs_b:
                continue  # a comparison this store holds no runs for
            paired = cell_a[0] == cell_b[0]
            windows = {window: comparison(runs_a, runs_b, paired, env, metric, window, claim)["label"]
                       for window in WINDOWS if episodes and window != episodes}
            rows.append(dict(comparison(runs_a, runs_b, paired, env, metric, episodes, claim), finding=finding, env=env,
                             metric=metric, episodes=episodes, cell_a=cell_a, cell_b=cell_b, claim=claim,
                             windows=windows))
    survives, family = holm(rows)
    return [dict(row, holm=kept, family=family) for row, kept in zip(rows, survives)]


# The memory dial (last-K runs at the defaults, short = 1, long = all): K is a number, so the question is
# how a value moves along K. Per seed, the least-squares slope of the value against log2 K over the dial's
# points (all = the mean number of rounds a task holds at the end of training), with the t interval over
# seeds, labelled by the rule above with the margin spread over the dial's doublings (per doubling: the
# whole range moving by less than the margin). The shift is the final test's, less its noise floor where
# the runs stored one. Whether the shift predicts adaptation: Spearman's rank correlation of the two over
# each seed's runs of every K, with the t interval over seeds (the seeds are the independent units), the
# claim (negative: a larger shift, a worse adaptation) labelled by the same rule. The paper's predictions:
# PEARL adapts worse and shifts more as K grows, VariBAD's belief is robust to K.
# The shift's margin across the dial's range, in between-task spreads (0: the test-time latent where training
# put the task; about 1.4: as far off as another task), declared before any run of a K other than 1.
SHIFT_MARGIN = 0.2
DIAL_CLAIMS = {"pearl": {"adaptation": "<", "shift": ">"}, "varibad": {"adaptation": "=", "shift": "="}}


def dial_points(groups, env, algo):
    """{seed: [(log2 K, adaptation, shift or NaN), ...]} of the dial runs of (env, algo) at the defaults, for
    the seeds with a last-K run (a seed with short and long alone is the paper's comparison, not the dial);
    long sits at K = the rounds a task holds at the end of training."""
    cells = {key: runs for key, runs in groups.items() if key[:2] == (env, algo) and not key[3]
             and (is_dial(key[2]) or key[2] in PAPER_MEMORIES)}
    if not any(is_dial(key[2]) for key in cells) or not any(key[2] == "long" for key in cells):
        return {}
    all_at = rounds_held(next(runs for key, runs in cells.items() if key[2] == "long"))
    metric = "returns" if env == "cheetah" else "success"
    points = defaultdict(list)
    for key, runs in cells.items():
        x = float(np.log2(memory_rounds(key[2]) or all_at))
        adaptation, shift = seed_values(runs, env, metric, ALL_EPISODES), shift_values(runs)
        for seed, value in adaptation.items():
            points[seed].append((x, value, shift.get(seed, np.nan)))
    dialled = dial_seeds(cells)
    return {seed: rows for seed, rows in points.items() if (algo, seed) in dialled}


def slope_interval(points, column):
    """Per seed the slope of `column` (1: adaptation, 2: shift) against log2 K: {seed: slope}, their mean
    and t interval (None below two seeds with two points each)."""
    slopes = {}
    for seed, rows in sorted(points.items()):
        xs, ys = np.array([r[0] for r in rows]), np.array([r[column] for r in rows])
        keep = np.isfinite(ys)
        if keep.sum() >= 2 and np.ptp(xs[keep]) > 0:
            slopes[seed] = float(np.polyfit(xs[keep], ys[keep], 1)[0])
    if len(slopes) < 2:
        return None
    interval = stats.ttest_1samp(list(slopes.values()), 0.0).confidence_interval(CONFIDENCE)
    return slopes, float(np.mean(list(slopes.values()))), float(interval.low), float(interval.high)


def dial_rows(groups):
    """The dial's verdicts per (env, algo): adaptation against K, the shift against K, and the shift against
    adaptation across runs."""
    rows = []
    for env, algo in sorted({key[:2] for key in groups if is_dial(key[2]) and not key[3]}):
        points = dial_points(groups, env, algo)
        metric = "returns" if env == "cheetah" else "success"
        claims = DIAL_CLAIMS.get(algo, {"adaptation": "=", "shift": "="})
        doublings = np.ptp([r[0] for rows_ in points.values() for r in rows_])  # from K = 1 to all
        floored = any("shift_floor_latents" in run["adaptation"] for key, runs in groups.items()
                      if key[:2] == (env, algo) and not key[3] for run in runs)
        for what, column, margin in (("adaptation", 1, MARGINS[metric] / doublings),
                                     ("shift", 2, SHIFT_MARGIN / doublings)):
            found = slope_interval(points, column)
            if found:
                slopes, mean, low, high = found
                sign = 1 if claims[what] == ">" else -1
                rows.append(dict(env=env, algo=algo, what=f"{what} per doubling of K", claim=claims[what],
                                 values=list(slopes.values()), estimate=mean, low=low, high=high, margin=margin,
                                 label=label(low, high, "=" if claims[what] == "=" else ">", sign, margin),
                                 test=f"slope per seed, t interval over seeds {','.join(map(str, slopes))}"
                                 + (" (raw shift: no run stored a noise floor)" if what == "shift" and not floored
                                    else "")))
        rhos = {}  # per seed over its runs of every K: the seeds are the units, not the runs
        for seed, rows_ in sorted(points.items()):
            pairs = [(r[2], r[1]) for r in rows_ if np.isfinite(r[2])]
            if len(pairs) >= 3:
                rhos[seed] = float(stats.spearmanr(*zip(*pairs)).statistic)
        if len(rhos) >= 2:
            interval = stats.ttest_1samp(list(rhos.values()), 0.0).confidence_interval(CONFIDENCE)
            low, high = float(interval.low), float(interval.high)
            rows.append(dict(env=env, algo=algo, what="shift against adaptation (Spearman per seed)",
                             claim="-", values=list(rhos.values()), estimate=float(np.mean(list(rhos.values()))),
                             low=low, high=high, margin=0.0, label=label(low, high, ">", -1, 0.0),
                             test=f"t interval over seeds {','.join(map(str, rhos))}"))
    return rows


def dial_table(groups):
    """The dial's verdict table (no lines without dial runs)."""
    rows = dial_rows(groups)
    if not rows:
        return []
    rule = ("The memory dial (last-K runs at the defaults; short is K = 1, long is all, placed at the mean number "
            "of collection rounds a task holds at the end of training): the metric over episodes 1-5 and the final "
            "test's representation shift (in between-task spreads, less its noise floor where the runs stored "
            "one). Per seed, the least-squares slope against log2 K, with the t interval over seeds; the margin, "
            "spread over the dial's doublings, is per doubling. The shift against adaptation: Spearman's rho over "
            "each seed's runs of every K, with the t interval over seeds. The labels follow the rule of "
            "verdicts.md.")
    header = ["env", "algo", "quantity", "claim", "per seed", "estimate [95% CI]", "test", "verdict"]
    names = {"<": "falls", ">": "grows", "=": "no effect", "-": "negative"}
    table = []
    for row in rows:
        claim = names[row["claim"]] + (f" (±{row['margin']:.3g})" if row["margin"] else "")
        table.append([row["env"], row["algo"], row["what"], claim, " ".join(f"{v:+.3f}" for v in row["values"]) or "–",
                      f"{row['estimate']:+.3f} [{row['low']:+.3f}, {row['high']:+.3f}]", row["test"],
                      f"**{row['label']}**"])
    return ["", textwrap.fill(rule, 110), "", *markdown_table(header, table)]


def compared_cells(cell_a, cell_b):
    """ "pearl short − long (setting)" when the cells differ in memory only, "varibad long − pearl long
    (setting)" when in algorithm and memory only, else both cells in full; a named arm goes by its name."""
    def cell(algo, memory, setting):
        return f"{algo} {memory}" + (f" ({setting})" if setting else "")
    (algo_a, memory_a, setting_a), (algo_b, memory_b, setting_b) = cell_a, cell_b
    setting_a, setting_b = ARM_NAMES.get(setting_a, setting_a), ARM_NAMES.get(setting_b, setting_b)
    in_common = f" ({setting_a})" if setting_a else ""
    if setting_a != setting_b:
        return f"{cell(algo_a, memory_a, setting_a)} − {cell(algo_b, memory_b, setting_b)}"
    if algo_a == algo_b:
        return f"{algo_a} {memory_a} − {memory_b}{in_common}"
    return f"{algo_a} {memory_a} − {algo_b} {memory_b}{in_common}"


def window_name(episodes):
    return (f"ep {episodes[0]}" if len(episodes) == 1 else f"ep {episodes[0]}-{episodes[-1]}") if episodes \
        else "final latents"


def write_verdicts(groups, path):
    """verdicts.md: the findings, the rule, and one table row per verdict_rows row (RESULTS.md holds a copy)."""
    def values(xs):
        return " ".join(f"{x:.3f}" for x in xs) or "–"

    header = ["finding", "env", "metric (episodes)", "a − b", "claim", "per-seed a", "per-seed b", "a − b [95% CI]",
              "test", "p", "exact p", "verdict", "Holm", "seeds to decide", "other windows"]
    rows, verdicts = [], verdict_rows(groups)
    for row in verdicts:
        better = "lower" if row["metric"] in LOWER_IS_BETTER else "higher"
        claim = (f"a better ({better})" if row["claim"] == ">" else f"no effect (±{row['margin']:g})")
        test = (f"paired, seeds {','.join(map(str, row['seeds'][0]))}" if row["paired"] else
                f"Welch, seeds {','.join(map(str, row['seeds'][0]))} / {','.join(map(str, row['seeds'][1]))}")
        decide = "–" if row["label"] != "inconclusive" else (str(row["decide"]) if row["decide"] else "> 100")
        holm_kept = {None: "–", True: "survives", False: "does not survive"}[row["holm"]]
        windows = "; ".join(f"{window_name(w)}: {SCORE_WORDS.get(verdict, verdict)}"
                            for w, verdict in row["windows"].items()) or "–"
        rows.append([row["finding"].split(".")[0], row["env"], f"{METRIC_NAMES[row['metric']]} ({window_name(row['episodes'])})",
                     compared_cells(row["cell_a"], row["cell_b"]), claim, values(row["a"]), values(row["b"]),
                     "–" if row["difference"] is None else
                     f"{row['difference']:+.3f} [{row['low']:+.3f}, {row['high']:+.3f}]", test,
                     "–" if row["p"] is None else f"{row['p']:.3g}", "–" if row["exact"] is None else f"{row['exact']:.3g}",
                     f"**{row['label']}**", holm_kept, decide, windows])
    family = verdicts[0]["family"] if verdicts else 0
    rule = ("A cell's value per seed is the metric's mean over the test tasks, the test runs and the episodes "
            "named (latent order: of the final latents). a − b is paired by seed within an algorithm (its long "
            "and short runs of a seed share the initial networks and the env seeds), Welch's unpaired t test "
            f"between algorithms, with scipy's {CONFIDENCE:.0%} t interval. When neither cell solves the task "
            f"(mean success below {SOLVED:g} over the episodes named; latent order: over episodes 1-5, a threshold "
            "declared before looking) the row is **not applicable (neither solves the task)**. A claim of an "
            "effect whose interval lies inside ±margin is **not reproduced (below the margin)**; else it is "
            "**supported** when the interval excludes 0 in the claimed direction, **contradicted** when it "
            "excludes 0 in the other, else **inconclusive**. A claim of no effect is **supported** when the "
            "interval lies inside ±margin, **contradicted** when it excludes 0, else **inconclusive**. With "
            "fewer than two seeds in a cell (paired: in common) there is no interval: **too few seeds** (with a "
            "non-finite value: **not finite**). p is the t test's p of the label's decision: of a − b = 0, or of "
            "the equivalence test against ±margin (twice the larger one-sided p), so that p < 0.05 exactly when "
            "the interval decides; for an inconclusive row, the smaller of the two. Holm: Holm's step-down at 5% "
            f"over the {family} rows with an interval that apply; a decided label that does not survive is still "
            "shown. Exact p: of a − b = 0 over every sign flip of the paired differences (with 5 seeds no "
            "sign-flip p is below 2/32 = 0.0625, with 3 none below 0.25) or every split of the pooled values "
            f"into the two cells (Welch's rows). Seeds to decide: the seeds per cell at which {POWER:.0%} of "
            f"{SIMULATIONS} simulated studies would decide an inconclusive row, seeds drawn from normals with the "
            "observed means and sample stds (paired: of the differences). Other windows: the label of the same "
            "comparison on the other standard episode windows (the finding's own window, named first, is the one "
            "declared).")
    text = "\n".join(["<!-- written by analyze.py from the run folders; regenerate, do not edit -->",
                      *[f"- {finding}" for finding, _ in FINDINGS], "", textwrap.fill(rule, 110), "",
                      *markdown_table(header, rows), ""])
    path.write_text(text, encoding="utf-8")
    log(f"wrote {path}")


SCORECARD_ENVS = ("point", "cheetah", "ant")
SCORE_WORDS = {"supported": "supported", "contradicted": "contradicted",
               "not reproduced (below the margin)": "not reproduced",
               "not applicable (neither solves the task)": "not applicable"}  # the rest: undecided


def scorecard_lines(groups):
    """The findings x envs in one word each: the label of the finding's first comparison on that env (the
    paper's cells at the defaults), "–" where the paper makes no claim or the store has no runs."""
    first = {}
    for row in verdict_rows(groups):
        first.setdefault((row["finding"], row["env"]), row["label"])
    table = [[finding] + [SCORE_WORDS.get(first[(finding, env)], "undecided") if (finding, env) in first else "–"
                          for env in SCORECARD_ENVS] for finding, _ in FINDINGS]
    return markdown_table(["finding", *SCORECARD_ENVS], table)


def write_scorecard(groups, path):
    """scorecard.md: one word per finding and env, from the rows of verdicts.md (RESULTS.md holds a copy)."""
    write_copied_table(scorecard_lines(groups), path)


def write_copied_table(lines, path):
    """A file that RESULTS.md holds a copy of: `lines` below a do-not-edit line; no file without lines."""
    if not lines:
        path.unlink(missing_ok=True)  # a file from an earlier store would be stale
        return
    path.write_text("\n".join(["<!-- written by analyze.py from the run folders; regenerate, do not edit -->",
                               *lines, ""]), encoding="utf-8")
    log(f"wrote {path}")


def write_dial_verdicts(groups, path):
    """dial.md: the memory dial's verdicts; no file without last-K runs."""
    write_copied_table(dial_table(groups)[1:], path)


# ----------------------------------------------------------------------------- RESULTS.md's tables
# RESULTS.md holds a copy of each table between <!-- table NAME: begin --> and <!-- table NAME: end -->, as
# tables.md has them: `--seeds 0-4` gives the study's tables, `--seeds 100-199` the tuning runs'.
TUNING_SEEDS = 100  # the defaults were tuned on seeds >= 100; the study's seeds lie below
TABLE_METRICS = {"point": "success", "cheetah": "returns", "ant": "final_distance"}
DIGITS = {"returns": 1}  # 3 for the others
ALGO_NAMES = {"pearl": "PEARL", "varibad": "VariBAD"}
SKIPPED_KEYS = BOOKKEEPING | {"env", "algo", "memory", "seed"}


def episode_values(values, metric):
    return " ".join(f"{value:.{DIGITS.get(metric, 3)}f}" for value in values)


def cpu_seconds(value):
    return f"{value:,.0f}" if np.isfinite(value) else "–"  # runs from before progress.csv logged the CPU time


def run_name(key, shared=""):
    """"PEARL short `oracle=True`": the algorithm, the memory and the group's setting less the `shared` parts."""
    rest = " ".join(part for part in key[3].split() if part not in shared.split())
    return f"{ALGO_NAMES[key[1]]} {key[2]}" + (f" `{rest}`" if rest else "")


def seed_table(cells, metric, shared=None):
    """Per group (a line): the final test's metric per seed and episode, its mean ± std over seeds in episodes
    1, 2 and 5 and over episodes 1-5, the success per episode (mean over seeds) where the metric is another,
    and the runs' cost (the CPU time where every run logged it). `shared`: {algo: setting parts left out of
    every name}."""
    digits = DIGITS.get(metric, 3)
    seeds_ = sorted({run["seed"] for runs in cells.values() for run in runs})
    header = (["run"] + [f"seed {seed}" for seed in seeds_] + ["mean ± std over seeds: ep 1 / 2 / 5", "mean of ep 1-5"]
              + ["success ep 1-5 (mean over seeds)"] * (metric != "success") + ["wall s per run"])
    costs = ["wall_time_s"]
    if all(np.isfinite(run["cpu_time_s"]) for runs in cells.values() for run in runs):
        header, costs = header + ["CPU s per run"], costs + ["cpu_time_s"]
    rows = []
    for key, runs in cells.items():
        values, success = episode_means(runs, metric), episode_means(runs, "success")
        by_seed = {run["seed"]: episode_values(row, metric) for run, row in zip(runs, values)}
        cells_ = [run_name(key, (shared or {}).get(key[1], ""))] + [by_seed.get(seed, "–") for seed in seeds_]
        cells_ += [" / ".join(mean_and_spread(values[:, k], digits) for k in (0, 1, 4)),
                   mean_and_spread(values.mean(axis=1), digits)]
        if metric != "success":
            cells_.append(episode_values(success.mean(axis=0), "success"))
        for cost in costs:  # a retest's progress.csv is its training run's
            low, high = (f"{f(run[cost] for run in runs):,.0f}" for f in (min, max))
            cells_.append(low if low == high else f"{low}-{high}")
        rows.append(cells_)
    return markdown_table(header, rows)


# ----------------------------------------------------------------------------- the ant study's tables
ANT_STUDY = ("", "oracle=True", "oracle=True sample_test_actions=False", "sample_test_actions=False")


def ant_study_tables(groups):
    """The ant's runs at today's defaults (with the oracle and the mean-action retests): final distance per
    seed and episode with its mean over seeds, then each training run's periodic evaluations nearest B/4,
    B/2 and B (B: its iterations) beside its final test and its retest, episode 2. [] without such runs."""
    study = {key: runs for key, runs in groups.items() if key[0] == "ant" and key[3] in ANT_STUDY}
    if not study:
        return []
    lines = seed_table(study, "final_distance")

    header = ["run", "seed", "iterations", "CPU s", "≈ B/4", "≈ B/2", "≈ B", "final test", "mean-action retest"]
    retests = {Path(run["config"]["eval_only"]).parent.name: run for runs in study.values() for run in runs
               if is_retest(run)}

    def episode_2(run):
        adaptation = run["adaptation"]
        return f"{adaptation['final_distance'][..., 1].mean():.3f} ({adaptation['success'][..., 1].mean():.3f})"
    rows = []
    for key, runs in study.items():
        for run in (run for run in runs if not is_retest(run)):
            curve = run["curve"]
            iterations = run["config"].get("iterations") or int(np.nanmax(curve["iteration"], initial=0))
            cells = [run_name(key), str(run["seed"]), f"{iterations:,}", cpu_seconds(run["cpu_time_s"])]
            for fraction in (0.25, 0.5, 1.0):
                if "final_distance" not in curve or not len(curve["steps"]):  # logged before the ant's distance was
                    cells.append("–")
                    continue
                i = int(np.argmin(np.abs(curve["iteration"] - fraction * iterations)))
                cells.append(f"{curve['iteration'][i]:.0f}, {cpu_seconds(curve['cpu_time_s'][i])} s: "
                             f"{curve['final_distance'][i, 1]:.3f} ({curve['success'][i, 1]:.2f})")
            retest = retests.get(run["folder"].name)
            rows.append(cells + [episode_2(run), episode_2(retest) if retest else "–"])
    return lines + [""] + markdown_table(header, rows)


def write_ant_study(groups, path):
    """ant_study.md: the ant study's two tables; no file without its runs."""
    write_copied_table(ant_study_tables(groups), path)


# ----------------------------------------------------------------------------- the other tables
def departures(run):
    """The command-line flags in which a run departs from today's defaults of its script and env, or
    "defaults"; a value its config lacks is the one it had then (recorded_setting)."""
    defaults = flag_defaults(run["algo"], run["env"])
    keys = [key for key in {**run["config"], **defaults} if key not in SKIPPED_KEYS]
    flags = []
    for key in keys:
        value, flag = recorded_setting(run, key, defaults), "--" + key.replace("_", "-")
        if value != defaults.get(key):
            flags.append(flag if value is True else f"--no-{flag[2:]}" if value is False else f"{flag} {value}")
    return " ".join(flags) or "defaults"


def study_tables(groups):
    """{name: lines}: per env a line per group with its seeds (the ant: the groups that ant_study.md leaves
    out, the CPU-hour study, "ant-hour"), and each dial run of the point robot and the cheetah."""
    tables = {}
    study = {key: [run for run in runs if run["seed"] < TUNING_SEEDS] for key, runs in groups.items()}
    for env, metric in TABLE_METRICS.items():
        cells = {key: runs for key, runs in study.items() if runs and key[0] == env and not is_dial(key[2])
                 and not (env == "ant" and key[3] in ANT_STUDY)}
        if cells:  # a setting every group of an algorithm shares names the table, not its lines
            shared = {algo: " ".join(set.intersection(*[set(key[3].split()) for key in cells if key[1] == algo]))
                      for algo in {key[1] for key in cells}}
            tables["ant-hour" if env == "ant" else env] = seed_table(cells, metric, shared)
        dialled = {key: runs for key, runs in study.items() if runs and key[0] == env and not key[3]
                   and (is_dial(key[2]) or key[2] in PAPER_MEMORIES)}
        on_dial = dial_seeds(dialled)
        rows = []
        for key, runs in sorted(dialled.items(), key=lambda item: (item[0][1], dial_position(item[0][2]))):
            k = {"short": "1 (short)", "long": "all (long)"}.get(key[2], str(memory_rounds(key[2])))
            for run in (run for run in runs if (key[1], run["seed"]) in on_dial):
                adaptation = run["adaptation"]  # runs from before the shift was measured lack it
                shift = [f"{adaptation[name].mean():.{digits}f}" if name in adaptation else "–"
                         for name, digits in (("shift_distance", 3), ("shift_mmd", 4))]
                rows.append([key[1], k, str(run["seed"]), episode_values(adaptation[metric].mean(axis=(0, 1)), metric),
                             *shift, cpu_seconds(run["cpu_time_s"])])
        if rows:
            header = ["algo", "K", "seed", f"{METRIC_NAMES[metric]} ep 1-5", "shift (between-task spreads)", "MMD²",
                      "CPU s"]
            tables[f"dial-{env}"] = markdown_table(header, rows)
    shifts = shift_table({key: runs for key, runs in study.items() if runs and not is_oracle(key)})
    if shifts:
        tables["shift"] = shifts
    return tables


def shift_table(study):
    """Per group of the study seeds that measured the representation shift: the final test's shift, its noise
    floor (two training-style draws; runs from before the second draw: –), the shift less the floor, and the
    share of tasks whose test-time latent lies nearest their own training-style latent (chance 0.05)."""
    rows = []
    for key, runs in sorted(study.items(), key=lambda item: (ENV_NAMES.index(item[0][0]), item[0][1],
                                                              dial_position(item[0][2]), item[0][3])):
        measured = [shift_measures(run["adaptation"]) for run in runs if "shift_train_latents" in run["adaptation"]]
        if not measured:
            continue
        floored = [m for m in measured if np.isfinite(m["floor"])]
        rows.append([key[0], run_name(key), seeds(len(measured)), mean_and_spread([m["shift"] for m in measured], 3),
                     mean_and_spread([m["floor"] for m in floored], 3) if floored else "–",
                     mean_and_spread([m["shift"] - m["floor"] for m in floored], 3) if floored else "–",
                     mean_and_spread([m["own"] for m in measured], 2)])
    header = ["env", "run", "seeds", "shift", "noise floor", "shift − floor", "nearest own task"]
    return markdown_table(header, rows) if rows else []


def tuning_tables(groups):
    """{name: lines}: per env every tuning run (seed >= 100) with its departures from today's defaults; the
    ant's also the periodic evaluations of its oracle runs (tune-ant-evals) and, at episode 2, of PEARL
    short at today's defaults but for the budget (tune-ant-budget)."""
    tuning = [run for runs in groups.values() for run in runs if run["seed"] >= TUNING_SEEDS]
    tables = {}
    for env, metric in TABLE_METRICS.items():
        runs = sorted((run for run in tuning if run["env"] == env),
                      key=lambda run: (run["algo"], run["seed"], run["folder"].name))
        if not runs:
            continue
        extra = [metric] if metric != "success" else []
        header = (["algo", "memory", "seed", "departures from today's defaults", "env steps", "wall s"]
                  + [f"{METRIC_NAMES[m]} ep 1-5" for m in extra + ["success"]])
        tables[f"tune-{env}"] = markdown_table(header, [
            [run["algo"], run["memory"], str(run["seed"]), f"`{departures(run)}`", f"{run['env_steps']:,.0f}",
             f"{run['wall_time_s']:,.0f}", *(episode_values(run["adaptation"][m].mean(axis=(0, 1)), m)
                                            for m in extra + ["success"])] for run in runs])
    ant = sorted((run for run in tuning if run["env"] == "ant" and not is_retest(run)), key=lambda run: run["folder"].name)
    retests = {Path(run["config"]["eval_only"]).parent.name: run for run in tuning
               if is_retest(run) and run["config"].get("sample_test_actions")}

    def clock(curve):  # the CPU time where progress.csv logged it, else the wall time
        return ("CPU", curve["cpu_time_s"]) if np.all(np.isfinite(curve["cpu_time_s"])) else ("wall", curve["wall_time_s"])

    def minutes(curve, i):
        return f"{clock(curve)[1][i] / 60:.0f}"

    def final_test(run):
        return f"{run['adaptation']['final_distance'].mean():.3f} ({run['adaptation']['success'].mean():.3f})"
    rows = []
    for run in (run for run in ant if run["config"].get("oracle")):
        curve, retest = run["curve"], retests.get(run["folder"].name)
        evals = ", ".join(f"{minutes(curve, i)}: {curve['final_distance'][i].mean():.3f} "
                          f"({curve['success'][i].mean():.2f})" for i in range(len(curve["steps"])))
        rows.append([f"`{departures(run)}`", f"{run['config']['iterations']:,}", clock(curve)[0], evals, final_test(run),
                     final_test(retest) if retest else "–"])
    if rows:
        header = ["departures from today's defaults", "iterations", "clock", "periodic evaluations, CPU-minutes: "
                  "final distance (success), mean over episodes 1-5", "final test: final distance (success)",
                  "final test, sampled actions"]
        tables["tune-ant-evals"] = markdown_table(header, rows)
    budget = [run for run in ant if run["algo"] == "pearl" and run["memory"] == "short"
              and re.fullmatch(r"--iterations \d+", departures(run))]
    if budget:
        tables["tune-ant-budget"] = [line for run in budget for line in textwrap.wrap(", ".join(
            f"{minutes(run['curve'], i)}: {run['curve']['final_distance'][i, 1]:.3f} ({run['curve']['success'][i, 1]:.2f})"
            for i in range(len(run["curve"]["steps"]))) + ".", 110)]
    return tables


def write_results_tables(groups, path):
    """tables.md: RESULTS.md's tables of these runs, each between its markers; no file without one."""
    tables = {**study_tables(groups), **tuning_tables(groups)}
    write_copied_table([line for name, lines in tables.items() for line in
                        [f"<!-- table {name}: begin -->", *lines, f"<!-- table {name}: end -->"]], path)


# ----------------------------------------------------------------------------- plan
MAX_SEEDS = 10_000  # a typo such as 0-1000000000 is refused instead of building a list of a billion seeds


def parse_seeds(text):
    """ "0-4" or "0,2,5-7" -> [0, 1, 2, 3, 4] / [0, 2, 5, 6, 7]."""
    seeds_, count = [], 0
    for part in text.split(","):
        low, _, high = part.partition("-")
        if not low.isdigit() or (high and not high.isdigit()) or (high and int(high) < int(low)):
            raise argparse.ArgumentTypeError(f"seeds must look like 0-4 or 0,2,5-7, got {text!r}")
        count += int(high or low) - int(low) + 1
        if count > MAX_SEEDS or int(high or low) >= 2**32:
            raise argparse.ArgumentTypeError(f"at most {MAX_SEEDS} seeds, each below 2^32, got {text!r}")
        seeds_ += list(range(int(low), int(high or low) + 1))
    return sorted(set(seeds_))


def resolved_configs(parser, cells, extra):
    """{(env, algo, memory): the settings the cell's command (with the flags `extra`) resolves to with today's
    defaults}, from the scripts' own parse_args (so a run made before a default changed does not count as done)."""
    resolved = {}
    for algo in sorted({algo for _, algo, _ in cells}):
        mine = [cell for cell in cells if cell[1] == algo]
        command_lines = [["--env", env, "--memory", memory, *extra] for env, _, memory in mine]
        try:
            answers, _ = ask_script(algo, command_lines)
        except ScriptRefused as reason:
            parser.error(f"asking {algo}.py for its settings failed: {reason}")
        for cell, argv, answer in zip(mine, command_lines, answers):
            if isinstance(answer, str):
                parser.error(f"{shlex.join([f'{algo}.py', *argv])}: {answer}")
            resolved[cell] = {key: value for key, value in answer.items() if key not in BOOKKEEPING}
    return resolved


def run_matches(run, expected, defaults):
    """A run counts for a plan cell when every setting it recorded equals what the cell's command resolves to
    today. A setting that an older run's config lacks (a flag added since) counts as the value the run had
    (recorded_setting): it matches a cell that keeps that value, not one that sets the new flag."""
    return all(recorded_setting(run, key, defaults) == value for key, value in expected.items())


# Flags that plan sets itself: after "--" they would send a cell's run elsewhere or train another cell.
PLAN_OWN_FLAGS = ("--env", "--algo", "--memory", "--seed", "--seeds", "--out", "--results", "--threads",
                  "--resume", "--eval-only")


def threads_per_run(text):
    """The scripts' own bound on --threads, so that plan never prints a command they reject."""
    if not text.isdigit() or not 1 <= int(text) <= 256:
        raise argparse.ArgumentTypeError(f"must be an integer in [1, 256], got {text}")
    return int(text)


def unfinished_runs(out):
    """Run folders under `out` with a checkpoint.pt but no final test yet, newest checkpoint first."""
    found = []
    for checkpoint in sorted(out.rglob("checkpoint.pt"), key=lambda path: -path.stat().st_mtime):
        folder = checkpoint.parent
        if (folder / "adaptation.npz").exists():
            continue
        with contextlib.suppress(OSError, ValueError):
            config = json.loads((folder / "config.json").read_text())
            cell = ("env", "algo", "memory", "seed")
            if isinstance(config, dict) and all(key in config for key in cell):
                found.append(dict(folder=folder, config=config, **{key: config[key] for key in cell}))
    return found


def plan(argv):
    parser = argparse.ArgumentParser(prog="analyze.py plan", description="Print one command per study cell "
                                     "(seed x env x algo x memory) that has no finished run under --results: "
                                     "--resume RUN_DIR where a run of the cell has a checkpoint, else a new run.")
    parser.add_argument("--env", nargs="+", required=True, choices=ENV_NAMES, help="envs of the study")
    parser.add_argument("--algo", nargs="+", required=True, choices=("pearl", "varibad"), help="algorithms")
    parser.add_argument("--memory", nargs="+", required=True,
                        help="memory modes: long short short-all, or a mode added to buffers.MEMORY_MODES")
    parser.add_argument("--seeds", type=parse_seeds, required=True, help="e.g. 0-4 or 0,2,5-7")
    parser.add_argument("--results", type=Path, default=Path("results"), help="the results store (default: results)")
    parser.add_argument("--out", type=Path, help="where new runs go and unfinished ones are looked for "
                        "(default: --results); a run finished there counts as done too")
    parser.add_argument("--threads", type=threads_per_run, default=1, help="torch threads per run, 1-256 "
                        "(default 1: runs in parallel)")
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    args = parser.parse_args(argv[:len(argv) - len(extra) - (1 if "--" in argv else 0)])
    own = [flag for flag in extra if flag.split("=")[0] in PLAN_OWN_FLAGS]
    if own:
        parser.error(f"{', '.join(own)} after -- : give plan's own --env --algo --memory --seeds --out --threads "
                     "before the --; after it go only the settings of the study")
    args.out = args.out or args.results
    for flag, folder in (("--results", args.results), ("--out", args.out)):
        if folder.exists() and not folder.is_dir():
            parser.error(f"{flag} {folder} is not a directory")
    cells = [(env, algo, memory) for env in args.env for algo in args.algo for memory in args.memory]
    expected = resolved_configs(parser, cells, extra)
    defaults = resolved_configs(parser, cells, []) if extra else expected  # the cells' commands without `extra`
    done, resumable = set(), {}
    for folder in {args.results, args.out}:
        if folder.is_dir():
            for run in load_runs(folder)[0]:
                cell = (run["env"], run["algo"], run["memory"])
                if cell in expected and run_matches(run, expected[cell], defaults[cell]):
                    done.add((*cell, run["seed"]))
    if args.out.is_dir():
        for run in unfinished_runs(args.out):
            cell = (run["env"], run["algo"], run["memory"])
            if cell in expected and run_matches(run, expected[cell], defaults[cell]):
                resumable.setdefault((*cell, run["seed"]), run["folder"])
    for seed in args.seeds:  # seed-major: a study cut short still has every cell's first seeds
        for env in args.env:
            for algo in args.algo:
                for memory in args.memory:
                    cell = (env, algo, memory, seed)
                    if cell in done:
                        continue
                    if cell in resumable:
                        print(shlex.join(["python", f"{algo}.py", "--resume", str(resumable[cell]),
                                          "--threads", str(args.threads)]))
                        continue
                    command = ["python", f"{algo}.py", "--env", env, "--memory", memory, "--seed", str(seed),
                               "--threads", str(args.threads), "--out", str(args.out)]
                    print(shlex.join(command + extra))
    return 0


# ----------------------------------------------------------------------------- main
def checked_out_dir(parser, out, create=True):
    """Reject --out before any run is read (a file, a dangling link, a name the OS refuses, a folder that
    cannot be written); create it only once there is something to write."""
    try:
        if out.is_symlink() and not out.exists():
            parser.error(f"--out {out} is a dangling symlink")
        if out.exists() and not out.is_dir():
            parser.error(f"--out {out} exists and is not a directory")
        existing = next(folder for folder in (out, *out.parents) if folder.exists())
        if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
            raise PermissionError(errno.EACCES, "Permission denied")
        if create:
            out.mkdir(parents=True, exist_ok=True)
            tempfile.TemporaryFile(dir=out).close()
    except OSError as error:
        parser.error(f"--out {out} is not writable ({error.strerror or type(error).__name__})")
    return out


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["plan"]:
        return plan(argv[1:])
    parser = argparse.ArgumentParser(description="Figures and a summary table from run folders "
                                     "(or: analyze.py plan --help).")
    parser.add_argument("runs_dir", type=Path, metavar="RUNS_DIR", help="folder searched recursively for runs")
    parser.add_argument("--out", type=Path, default=Path("figures"), help="output folder (default: figures)")
    parser.add_argument("--seeds", type=parse_seeds, help="only these run seeds, e.g. 0-4 (default: all)")
    args = parser.parse_args(argv)
    if not args.runs_dir.exists():
        parser.error(f"RUNS_DIR {args.runs_dir} does not exist")
    if not args.runs_dir.is_dir():
        parser.error(f"RUNS_DIR {args.runs_dir} is not a directory")
    if not any(args.runs_dir.rglob("config.json")):
        parser.error(f"no run folders (directories with config.json) under {args.runs_dir}")
    checked_out_dir(parser, args.out, create=False)

    runs, skipped = load_runs(args.runs_dir)
    for folder, reason in skipped:
        log(f"skipping {folder}: {reason}")
    complete = len(runs)
    runs = [run for run in runs if args.seeds is None or run["seed"] in args.seeds]
    if not runs:
        parser.error(f"none of the {complete + len(skipped)} run folder(s) under {args.runs_dir} is complete" +
                     (f" and has a seed in {args.seeds[0]}-{args.seeds[-1]} ({complete} complete)" if args.seeds else
                      " (see above)"))
    checked_out_dir(parser, args.out)
    try:
        groups = group_runs(runs)  # names each group by its departures from the scripts' defaults
    except ScriptRefused as reason:
        parser.error(f"asking the algorithm scripts for their defaults failed: {reason}")
    log(f"found {len(runs)} runs in {len(groups)} groups")
    for key, members in groups.items():
        seeds_ = [run["seed"] for run in members]
        log(f"  {key[0]} / {group_label(key)}: seeds {seeds_}")
        if len(set(seeds_)) < len(seeds_):
            log(f"  note: {key[0]} / {group_label(key)} has a seed more than once; each run counts")

    for pattern in ("behaviour_*.png", "tsne_*.png", "paths_*.png", "arm_*.png", "dial_*.png"):
        for stale in args.out.glob(pattern):
            stale.unlink()  # this run's groups decide which of these exist; the other outputs are overwritten
    cells = paper_cells(groups)
    plot_training_curves(cells or groups, args.out / "training_curves.png")
    plot_adaptation(cells or groups, args.out / "adaptation.png")
    for env, algo, name, members, base in arms(groups):
        plot_arm(groups, env, algo, name, members, base, args.out)
    plot_memory_dial(groups, args.out)
    plot_tsne(cells or groups, args.out)
    plot_behaviour(groups, args.out)
    plot_goal_paths(cells or groups, args.out)
    write_summary(groups, args.out / "summary.md")
    write_verdicts(groups, args.out / "verdicts.md")
    write_scorecard(groups, args.out / "scorecard.md")
    write_dial_verdicts(groups, args.out / "dial.md")
    write_ant_study(groups, args.out / "ant_study.md")
    write_results_tables(groups, args.out / "tables.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
