"""Figures and a summary table from run folders (SPEC section 7).

    python analyze.py RUNS_DIR [--out figures]

Finds every run folder under RUNS_DIR (a directory holding config.json), groups the runs by
(env, algo, memory) across seeds and writes into --out:
  training_curves.png               eval return and success against env steps (mean and std over seeds)
  adaptation.png                    return and success per episode of the final test (adaptation.npz)
  tsne_<env>_<algo>.png             t-SNE of the final latents, long and short memory side by side
  behaviour_<env>_<algo>_<mem>.png  xy paths (point, ant) or velocity (cheetah) over the 5 test episodes
  summary.md                        the final test per episode as mean ± std over seeds
For the cheetah the "success" arrays hold the mean |v - v*| over an episode's second half (lower is better).
Half-written run folders are skipped with a message on stderr.
"""
import argparse
import csv
import json
import sys
import zipfile
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: files only
import matplotlib.pyplot as plt
import matplotlib.ticker
import numpy as np
from sklearn.manifold import TSNE
from threadpoolctl import threadpool_limits  # a scikit-learn dependency

try:
    from envs import GOAL_RADIUS  # the success disc around the goal (point robot and ant)
except ImportError:  # envs needs gymnasium and mujoco; the figures do not
    GOAL_RADIUS = 0.2

CHEETAH_DT = 0.05  # HalfCheetah-v5: frame_skip 5 x timestep 0.01 s
SPEED_BAND = 0.5  # the cheetah's sparse bonus band |v - v*| <= 0.5 (SPEC section 2)
ADAPTATION_KEYS = ("returns", "success", "latents", "tasks", "positions")
MEMORY_COLOURS = {"long": "tab:blue", "short": "tab:orange"}
ALGO_STYLES = {"pearl": ("-", "o"), "varibad": ("--", "s")}  # line style, marker
DPI = 100


def log(message):
    print(message, file=sys.stderr)


def metric_label(env):
    return "mean |v - v*| (2nd half)" if env == "cheetah" else "success rate"


def seeds(n):
    return f"{n} seed" + "s" * (n != 1)


def style(algo, memory):
    line, marker = ALGO_STYLES.get(algo, (":", "^"))
    return dict(color=MEMORY_COLOURS.get(memory, "tab:gray"), linestyle=line, marker=marker)


def save(fig, path):
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    log(f"wrote {path}")


# ----------------------------------------------------------------------------- reading run folders
def read_eval_rows(rows):
    """Evaluation rows of progress.csv as arrays: steps [n], returns [n, episodes], success [n, episodes]."""
    episodes = sum(1 for column in rows[0] if column and column.startswith("eval_return_ep"))
    steps, returns, success = [], [], []
    for row in rows:
        try:  # non-eval rows have empty cells; a half-written last line has missing ones
            ret = [float(row[f"eval_return_ep{k + 1}"]) for k in range(episodes)]
            suc = [float(row[f"eval_success_ep{k + 1}"]) for k in range(episodes)]
            step = float(row["env_steps"])
        except (KeyError, TypeError, ValueError):
            continue
        steps.append(step), returns.append(ret), success.append(suc)
    shape = (len(steps), episodes)
    return {"steps": np.array(steps), "returns": np.array(returns).reshape(shape),
            "success": np.array(success).reshape(shape)}


def load_run(folder):
    """One run folder as a dict, or a string saying why it is skipped."""
    try:
        config = json.loads((folder / "config.json").read_text())
        env, algo, memory, seed = (config[key] for key in ("env", "algo", "memory", "seed"))
        seed = int(seed)
    except (OSError, ValueError, TypeError) as error:
        return f"config.json unreadable ({error})"
    except KeyError as error:
        return f"config.json lacks the key {error}"

    if not (folder / "adaptation.npz").is_file():
        return "no adaptation.npz"
    try:
        with np.load(folder / "adaptation.npz") as data:
            missing = [key for key in ADAPTATION_KEYS if key not in data.files]
            if missing:
                return f"adaptation.npz lacks the array(s) {', '.join(missing)}"
            adaptation = {key: data[key] for key in ADAPTATION_KEYS}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
        return f"adaptation.npz unreadable ({error})"
    shape = adaptation["returns"].shape  # [tasks, runs, episodes]
    ndims = {key: array.ndim for key, array in adaptation.items()}
    if (ndims != {"returns": 3, "success": 3, "latents": 3, "tasks": 2, "positions": 5} or 0 in shape
            or adaptation["success"].shape != shape or adaptation["latents"].shape[:2] != shape[:2]
            or adaptation["tasks"].shape[0] != shape[0] or adaptation["positions"].shape[:3] != shape):
        return "adaptation.npz arrays have inconsistent shapes " + str({k: v.shape for k, v in adaptation.items()})

    try:
        with open(folder / "progress.csv", newline="") as file:
            rows = list(csv.DictReader(file))
    except (OSError, csv.Error) as error:
        return f"progress.csv unreadable ({error})"
    if not rows:
        return "progress.csv is empty"
    return dict(folder=folder, env=str(env), algo=str(algo), memory=str(memory), seed=seed,
                curve=read_eval_rows(rows), adaptation=adaptation)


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
    return grid, np.nanmean(values, axis=0), np.nanstd(values, axis=0)


# ----------------------------------------------------------------------------- figures
def plot_training_curves(groups, path):
    envs = sorted({env for env, _, _ in groups})
    fig, axes = plt.subplots(2, len(envs), figsize=(4.5 * len(envs), 6.5), squeeze=False, sharex="col",
                             layout="constrained")
    for col, env in enumerate(envs):
        top, bottom = axes[:, col]
        for (group_env, algo, memory), runs in groups.items():
            curves = [run["curve"] for run in runs if len(run["curve"]["steps"])]
            if group_env != env or not curves:
                continue
            for ax, key in ((top, "returns"), (bottom, "success")):
                grid, mean, std = mean_over_seeds([(c["steps"], c[key].mean(axis=1)) for c in curves])
                kwargs = style(algo, memory)
                kwargs["marker"] = kwargs["marker"] if len(grid) == 1 else None  # a lone point needs a marker
                ax.plot(grid, mean, label=f"{algo} / {memory} ({seeds(len(curves))})", **kwargs)
                ax.fill_between(grid, mean - std, mean + std, color=kwargs["color"], alpha=0.2, linewidth=0)
        top.set_title(env)
        top.set_ylabel("eval return (mean over episodes)")
        bottom.set_ylabel(f"eval {metric_label(env)}")
        bottom.set_xlabel("env steps")
        bottom.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda x, _: f"{x / 1000:g}k"))
        if env != "cheetah":
            bottom.set_ylim(-0.05, 1.05)
        if top.lines:
            top.legend(fontsize=8)
        else:
            top.text(0.5, 0.5, "no evaluation rows yet", transform=top.transAxes, ha="center")
        for ax in (top, bottom):
            ax.grid(alpha=0.3)
    fig.suptitle("Training: periodic evaluation on the test tasks (mean ± std over seeds)")
    save(fig, path)


def plot_adaptation(groups, path):
    envs = sorted({env for env, _, _ in groups})
    fig, axes = plt.subplots(2, len(envs), figsize=(4.5 * len(envs), 6.5), squeeze=False, layout="constrained")
    for col, env in enumerate(envs):
        top, bottom = axes[:, col]
        members = [(key, runs) for key, runs in groups.items() if key[0] == env]
        for i, ((_, algo, memory), runs) in enumerate(members):
            for ax, key in ((top, "returns"), (bottom, "success")):
                per_seed = episode_means(runs, key)
                episodes = np.arange(1, per_seed.shape[1] + 1) + 0.08 * (i - (len(members) - 1) / 2)  # dodge
                ax.errorbar(episodes, per_seed.mean(axis=0), yerr=per_seed.std(axis=0), capsize=3,
                            label=f"{algo} / {memory} ({seeds(len(runs))})", **style(algo, memory))
        top.set_title(env)
        top.set_ylabel("return")
        bottom.set_ylabel(metric_label(env))
        bottom.set_xlabel("episode of the test run")
        if env != "cheetah":
            bottom.set_ylim(-0.05, 1.05)
        top.legend(fontsize=8)
        for ax in (top, bottom):
            ax.set_xticks(range(1, max(episode_means(runs, "returns").shape[1] for _, runs in members) + 1))
            ax.grid(alpha=0.3)
    fig.suptitle("Final adaptation test: mean over tasks and runs, error bars = std over seeds")
    save(fig, path)


def task_parameter(tasks, env):
    """The colour of a task: goal angle in degrees (point, ant) or target velocity (cheetah)."""
    if tasks.shape[1] >= 2:
        return np.degrees(np.arctan2(tasks[:, 1], tasks[:, 0])), "goal angle (deg)"
    return tasks[:, 0], "target velocity v*" if env == "cheetah" else "task parameter"


def plot_tsne(groups, out):
    for env, algo in sorted({(env, algo) for env, algo, _ in groups}):
        memories = sorted(memory for e, a, memory in groups if (e, a) == (env, algo))
        fig, axes = plt.subplots(1, len(memories), figsize=(4.6 * len(memories), 4.2), squeeze=False,
                                 layout="constrained")
        for ax, memory in zip(axes[0], memories):
            run = groups[(env, algo, memory)][0]  # the lowest seed
            latents, tasks = run["adaptation"]["latents"], run["adaptation"]["tasks"]
            param, label = task_parameter(tasks, env)
            points = latents.reshape(-1, latents.shape[-1])  # [tasks * runs, latent]
            colours = np.repeat(param, latents.shape[1])
            keep = np.isfinite(points).all(axis=1)
            points, colours = points[keep], colours[keep]
            ax.set_title(f"{memory} memory (seed {run['seed']}, {tasks.shape[0]} tasks x {latents.shape[1]} runs)",
                         fontsize=9)
            ax.set_xticks([]), ax.set_yticks([])
            if len(points) < 5:
                ax.text(0.5, 0.5, f"too few latents for t-SNE ({len(points)})", transform=ax.transAxes, ha="center")
                continue
            tsne = TSNE(n_components=2, perplexity=min(30, len(points) - 1), random_state=0,
                        init="pca" if points.shape[1] >= 2 else "random")
            with threadpool_limits(1, user_api="openmp"):  # OpenMP threads on busy cores spin: 100x slower
                embedded = tsne.fit_transform(points)
            scatter = ax.scatter(embedded[:, 0], embedded[:, 1], c=colours, cmap="viridis", s=14,
                                 vmin=param.min(), vmax=param.max())
            fig.colorbar(scatter, ax=ax, label=label)
        fig.suptitle(f"{env} / {algo}: t-SNE of the latent after the last test episode")
        save(fig, out / f"tsne_{env}_{algo}.png")


def draw_paths(ax, paths, goal, success, colours):
    """Point robot / ant: the xy path of each episode, the semicircle of goals and the goal disc."""
    theta = np.linspace(0, np.pi, 100)
    ax.plot(np.cos(theta), np.sin(theta), color="0.6", linestyle=":", label="goal semicircle")
    ax.add_patch(plt.Circle(goal, GOAL_RADIUS, color="tab:green", alpha=0.3, label="goal disc"))
    for e, path in enumerate(paths):
        ax.plot(path[:, 0], path[:, 1], color=colours[e], linewidth=1.2, label=f"ep {e + 1}")
        ax.plot(*path[0], "o", color=colours[e], markersize=3)  # start
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x"), ax.set_ylabel("y")
    angle = np.degrees(np.arctan2(goal[1], goal[0]))
    ax.set_title(f"goal angle {angle:.0f}°\nsuccess per ep: " + " ".join(f"{s:.2g}" for s in success), fontsize=9)


def draw_velocity(ax, paths, target, error, colours):
    """Cheetah: forward velocity from finite differences of x, against time, with the target."""
    velocity = np.diff(paths[:, :, 0], axis=1) / CHEETAH_DT  # [episodes, H - 1]
    time = np.arange(1, velocity.shape[1] + 1) * CHEETAH_DT
    ax.axhspan(target - SPEED_BAND, target + SPEED_BAND, color="0.9", label=f"v* ± {SPEED_BAND}")
    for e, v in enumerate(velocity):
        ax.plot(time, v, color=colours[e], linewidth=1, label=f"ep {e + 1}")
    ax.axhline(target, color="k", linestyle="--", label="target v*")
    ax.set_xlabel("time in episode (s)"), ax.set_ylabel("forward velocity v (dx/dt)")
    ax.set_title(f"v* = {target:.2f}\n|v-v*| (2nd half) per ep: " + " ".join(f"{x:.2f}" for x in error), fontsize=9)


def plot_behaviour(groups, out, num_tasks=3):
    for (env, algo, memory), runs in groups.items():
        run = runs[0]  # the lowest seed
        adaptation = run["adaptation"]
        tasks = adaptation["tasks"]
        order = np.argsort(task_parameter(tasks, env)[0])  # a few tasks spread over the task range
        picks = order[np.unique(np.linspace(0, len(order) - 1, min(num_tasks, len(order))).round().astype(int))]
        episodes = adaptation["positions"].shape[2]
        colours = plt.cm.plasma(np.linspace(0, 0.85, episodes))
        fig, axes = plt.subplots(1, len(picks), figsize=(4.2 * len(picks), 4), squeeze=False, layout="constrained")
        for ax, task in zip(axes[0], picks):
            paths, metric = adaptation["positions"][task, 0], adaptation["success"][task, 0]  # run 0
            if env == "cheetah":
                draw_velocity(ax, paths, float(tasks[task, 0]), metric, colours)
            else:
                draw_paths(ax, paths, tasks[task, :2], metric, colours)
            ax.grid(alpha=0.3)
        axes[0, -1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1))
        fig.suptitle(f"{env} / {algo} / {memory} memory (seed {run['seed']}): test tasks, run 0, episodes 1-{episodes}")
        save(fig, out / f"behaviour_{env}_{algo}_{memory}.png")


# ----------------------------------------------------------------------------- summary table
def write_summary(groups, path):
    lines = ["# Final adaptation test", "",
             "Per episode of the final test (adaptation.npz): mean over tasks and runs for each seed, "
             "then mean ± std (ddof=0) over seeds. Cheetah: mean |v - v*| over the episode's second half "
             "(lower is better) instead of the success rate.", ""]
    for env in sorted({env for env, _, _ in groups}):
        members = [(key, runs) for key, runs in groups.items() if key[0] == env]
        episodes = max(episode_means(runs, "returns").shape[1] for _, runs in members)
        metric = r"\|v-v*\|" if env == "cheetah" else "success"  # a bare | would split the cell
        header = ["env", "algo", "memory", "seeds"] + [f"{metric} ep {k + 1}" for k in range(episodes)]
        header += [f"return ep {k + 1}" for k in range(episodes)]
        lines += [f"## {env}", "", "| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
        for (_, algo, memory), runs in members:
            cells = [env, algo, memory, str(len(runs))]
            for key in ("success", "returns"):
                per_seed = episode_means(runs, key)
                cells += [f"{per_seed[:, k].mean():.2f} ± {per_seed[:, k].std():.2f}" if k < per_seed.shape[1]
                          else "–" for k in range(episodes)]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    path.write_text("\n".join(lines), encoding="utf-8")
    log(f"wrote {path}")


# ----------------------------------------------------------------------------- main
def main(argv=None):
    parser = argparse.ArgumentParser(description="Figures and a summary table from run folders.")
    parser.add_argument("runs_dir", type=Path, metavar="RUNS_DIR", help="folder searched recursively for runs")
    parser.add_argument("--out", type=Path, default=Path("figures"), help="output folder (default: figures)")
    args = parser.parse_args(argv)
    if not args.runs_dir.exists():
        parser.error(f"RUNS_DIR {args.runs_dir} does not exist")
    if not args.runs_dir.is_dir():
        parser.error(f"RUNS_DIR {args.runs_dir} is not a directory")

    folders = sorted(path.parent for path in args.runs_dir.rglob("config.json"))
    if not folders:
        parser.error(f"no run folders (directories with config.json) under {args.runs_dir}")
    runs = []
    for folder in folders:
        run = load_run(folder)
        if isinstance(run, str):
            log(f"skipping {folder}: {run}")
        else:
            runs.append(run)
    if not runs:
        parser.error(f"none of the {len(folders)} run folder(s) under {args.runs_dir} is complete (see above)")

    groups = defaultdict(list)
    for run in sorted(runs, key=lambda run: (run["seed"], str(run["folder"]))):
        groups[(run["env"], run["algo"], run["memory"])].append(run)
    groups = dict(sorted(groups.items()))
    log(f"found {len(runs)} runs in {len(groups)} groups")
    for (env, algo, memory), members in groups.items():
        seeds = [run["seed"] for run in members]
        log(f"  {env} / {algo} / {memory}: seeds {seeds}")
        if len(set(seeds)) < len(seeds):
            log(f"  note: {env} / {algo} / {memory} has a seed more than once; each run counts")

    args.out.mkdir(parents=True, exist_ok=True)
    plot_training_curves(groups, args.out / "training_curves.png")
    plot_adaptation(groups, args.out / "adaptation.png")
    plot_tsne(groups, args.out)
    plot_behaviour(groups, args.out)
    write_summary(groups, args.out / "summary.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
