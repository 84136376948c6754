"""The documents agree with the store: the README's verdict table is figures/verdicts.md, and that file is
what analyze.py computes from results/ today."""

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import analyze  # noqa: E402

BLOCK = re.compile(r"<!-- figures/verdicts.md: begin -->\n(.*?)<!-- figures/verdicts.md: end -->", re.S)


def test_the_readme_verdict_table_is_figures_verdicts_md():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    blocks = BLOCK.findall(readme)
    assert len(blocks) == 1, "the README needs exactly one figures/verdicts.md block"
    assert blocks[0] == (ROOT / "figures" / "verdicts.md").read_text(encoding="utf-8"), (
        "the README's verdict table differs from figures/verdicts.md: paste the file between the markers")


def test_figures_verdicts_md_is_what_the_store_gives(tmp_path):
    """Regenerated from results/ with the study seeds, byte for byte (analyze.py results --seeds 0-4)."""
    runs, _ = analyze.load_runs(ROOT / "results", set(range(5)))
    analyze.write_verdicts(analyze.group_runs(runs), tmp_path / "verdicts.md")
    assert (tmp_path / "verdicts.md").read_bytes() == (ROOT / "figures" / "verdicts.md").read_bytes(), (
        "figures/verdicts.md is stale: run python analyze.py results --seeds 0-4 --out figures")


def test_the_documents_speak_for_themselves():
    """No references a reader of the repository cannot follow (issue trackers, a spec that is not here)."""
    pattern = re.compile(r"\b(issue \d+|part \d+|(?-i:[S]PEC))", re.I)  # [S]: this line is no hit itself
    for path in [ROOT / "README.md", ROOT / "RESULTS.md", ROOT / "results" / "README.md"]:
        hits = pattern.findall(path.read_text(encoding="utf-8"))
        assert not hits, f"{path.name} refers to {hits}"


def test_the_readme_stays_a_ten_minute_read():
    """250 lines at most: the study's detail lives in RESULTS.md and the store's format in results/README.md."""
    assert len((ROOT / "README.md").read_text(encoding="utf-8").splitlines()) <= 250
