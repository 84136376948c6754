"""Check that a change changes no number: run the same commands with two copies of the code and compare.

    python tests/same_numbers.py OLD_CODE_DIR NEW_CODE_DIR [--out DIR] [--only point cheetah ant]

Each copy runs every command below in its own folder (point: 12 iterations, stopped by SIGTERM after 6,
which checkpoints, and resumed; cheetah and ant: 3 iterations). Every progress.csv column except the
clocks, and every adaptation.npz array both runs wrote, must be equal; a column or key only one side wrote
fails, except a progress.csv column only the new code writes (listed).
Not a unit test: it needs two copies of the code and minutes of CPU."""
import argparse
import csv
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

CLOCKS = {"wall_time_s", "cpu_time_s"}
TINY = ["--final-runs", "2", "--threads", "1", "--eval-every", "4"]
COMMANDS = [  # (name, script, arguments); a name ending in "+resume" resumes that run to --iterations 12
    ("point", "pearl", ["--env", "point", "--iterations", "12", "--checkpoint-every", "6", *TINY]),
    ("point", "varibad", ["--env", "point", "--iterations", "12", "--checkpoint-every", "6", *TINY]),
    ("cheetah", "pearl", ["--env", "cheetah", "--iterations", "3", "--final-runs", "1", "--threads", "1"]),
    ("cheetah", "varibad", ["--env", "cheetah", "--iterations", "3", "--final-runs", "1", "--threads", "1"]),
    ("ant", "pearl", ["--env", "ant", "--iterations", "3", "--final-runs", "1", "--threads", "1"]),
    ("ant", "varibad", ["--env", "ant", "--iterations", "3", "--final-runs", "1", "--threads", "1"]),
]


def run(code, script, arguments, out):
    """Run one command in `code`; a point run is stopped by SIGTERM after 6 rows (it checkpoints that
    iteration and exits) and resumed to its end."""
    command = [sys.executable, f"{script}.py", *arguments, "--out", str(out)]
    if "--checkpoint-every" not in arguments:
        subprocess.run(command, cwd=code, check=True, capture_output=True)
        return next(out.iterdir())
    process = subprocess.Popen(command, cwd=code, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    while not list(out.glob("*/progress.csv")) or len(next(out.glob("*/progress.csv")).read_text().splitlines()) < 7:
        time.sleep(0.2)
    process.send_signal(signal.SIGTERM)
    process.communicate()
    folder = next(out.iterdir())
    subprocess.run([sys.executable, f"{script}.py", "--resume", str(folder)], cwd=code, check=True, capture_output=True)
    return folder


def compare(old, new):
    """Lines saying what differs between two run folders (none: equal)."""
    problems = []
    with open(old / "progress.csv") as a, open(new / "progress.csv") as b:
        rows_a, rows_b = list(csv.DictReader(a)), list(csv.DictReader(b))
    if len(rows_a) != len(rows_b):
        problems.append(f"progress.csv: {len(rows_a)} rows against {len(rows_b)}")
    columns = (set(rows_a[0]) & set(rows_b[0])) - CLOCKS
    for column in sorted(columns):
        if [r[column] for r in rows_a] != [r[column] for r in rows_b]:
            problems.append(f"progress.csv column {column} differs")
    for column in sorted(set(rows_a[0]) - set(rows_b[0])):
        problems.append(f"progress.csv column {column} only in old")
    with np.load(old / "adaptation.npz") as a, np.load(new / "adaptation.npz") as b:
        for key in sorted(set(a.files) | set(b.files)):
            if key not in a.files or key not in b.files:
                problems.append(f"adaptation.npz key {key} only in {'old' if key in a.files else 'new'}")
            elif not np.array_equal(a[key], b[key], equal_nan=True):
                problems.append(f"adaptation.npz {key} differs")
    return problems


def read_header(run_dir):
    return (run_dir / "progress.csv").read_text().splitlines()[0].split(",")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("old", type=Path)
    parser.add_argument("new", type=Path)
    parser.add_argument("--out", type=Path, default=Path("/tmp/same-numbers"))
    parser.add_argument("--only", nargs="*", help="envs to run (default: all)")
    args = parser.parse_args()
    failed = False
    for env, script, arguments in COMMANDS:
        if args.only and env not in args.only:
            continue
        folders = []
        for side, code in (("old", args.old), ("new", args.new)):
            out = args.out / side / f"{env}-{script}"
            subprocess.run(["rm", "-rf", str(out)], check=True)
            out.mkdir(parents=True)
            folders.append(run(code.resolve(), script, arguments, out.resolve()))
        problems = compare(*folders)
        failed |= bool(problems)
        added = [c for c in read_header(folders[1]) if c not in read_header(folders[0])]  # new columns change no number
        print(f"{env:8s} {script:8s} " + ("equal" if not problems else "; ".join(problems))
              + (f" (columns only in new: {', '.join(added)})" if added else ""), flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
