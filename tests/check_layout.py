"""The maintainers' layout check (not a unit test: a student's harmless edit must not fail pytest).

    python tests/check_layout.py

Each algorithm file stays a few hundred lines: at most 750 in all, at most 470 above the plumbing banner
(the algorithm, read first) and at most 280 below it (the run machinery, the same text in both files);
analyze.py at most 850; the README at most 250. Prints every count; exits 1 if one is over."""
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BANNER = "# ============================================================================= plumbing"
LIMITS = {"total": 750, "above the banner": 470, "plumbing": 280}


def main():
    over = []
    for name in ("pearl.py", "varibad.py"):
        lines = (ROOT / name).read_text(encoding="utf-8").splitlines()
        banner = lines.index(BANNER)
        counts = {"total": len(lines), "above the banner": banner, "plumbing": len(lines) - banner}
        for what, count in counts.items():
            print(f"{name:11s} {what:17s} {count:5d} (limit {LIMITS[what]})")
            over += [f"{name} {what}"] if count > LIMITS[what] else []
    for name, limit in (("analyze.py", 850), ("README.md", 250)):
        count = len((ROOT / name).read_text(encoding="utf-8").splitlines())
        print(f"{name:11s} {'total':17s} {count:5d} (limit {limit})")
        over += [name] if count > limit else []
    print("over the limit: " + ", ".join(over) if over else "all within the limits")
    return 1 if over else 0


if __name__ == "__main__":
    sys.exit(main())
