"""analysis/studies.py's helpers that need no run: the dense section carried over verbatim
and the note for a run shorter than its sweep file."""

import sys
from pathlib import Path

import pandas as pd
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "analysis"))
import studies  # noqa: E402

PAGE = """# Studies

- `section5b`: section5b, 400 rows, mcjax commit `aaaaaaa`, host h, wall 1 s
- `dense`: dense, 600 rows, mcjax commit `bbbbbbb`, host h, wall 2 s

## Section V-B

text

## Dense lane 2: 5 IDM SVs, 200 episodes

| a | b |
![p](figures/dense_p_1.png)
"""


def test_dense_section_carried_over_verbatim(tmp_path):
    page = tmp_path / "s.md"
    page.write_text(PAGE)
    line, sec = studies._kept_dense(page)
    assert line == "- `dense`: dense, 600 rows, mcjax commit `bbbbbbb`, host h, wall 2 s"
    assert sec == PAGE[PAGE.index("## Dense lane 2"):]
    page.write_text(PAGE[:PAGE.index("## Dense lane 2")])
    with pytest.raises(SystemExit, match="no dense section"):
        studies._kept_dense(page)


def test_fewer_episodes_than_the_sweep_file_is_said():
    """sweeps/section5b.toml asks for its episodes; a run with fewer says so, one with as
    many says nothing."""
    import tomllib

    want = tomllib.loads((studies.HERE.parent / "sweeps" / "section5b.toml").read_text())[
        "episodes"]
    m = {"sweep": {"name": "section5b"}}
    few = pd.DataFrame({"episode": range(want - 1)})
    assert f"{want - 1} episodes, fewer than the {want}" in studies._fewer(few, m)
    assert studies._fewer(pd.DataFrame({"episode": range(want)}), m) == ""
    assert studies._fewer(few, {"sweep": {"name": "no_such_sweep"}}) == ""
