"""analysis/splitting_runs.py's planner section: the answer a user may quote for each result
(the interval where trusted, Clopper and Pearson's bound where no event was seen in plain
episodes) and the pilot's paired outcomes on common random numbers, counted here by hand from
the rows (the same input digest for both planners)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from conftest import load_analysis
from scipy import stats

ROOT = Path(__file__).resolve().parents[1]

SWEEP = """name = "pair"
planners = ["dmpc", "proposed"]
episodes = 1
seed = 4
[base]
"scenario.steps" = 12
[estimate]
event = "min_d_sv0 < 4.8"
batch = 50
budget = 50
rel_error = 0.5
"""


@pytest.fixture(scope="module")
def mod():
    return load_analysis("splitting_runs")


@pytest.fixture(scope="module")
def pair_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("pair")
    (d / "pair.toml").write_text(SWEEP)
    r = subprocess.run([sys.executable, "-m", "mcjax.cli", "estimate", str(d / "pair.toml"),
                        "--out", str(d / "o"), "--executor", "serial", "--quiet"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    return d / "o"


@pytest.mark.slow
def test_paired_counts_the_pilots_common_inputs_by_hand(mod, pair_run):
    from mcjax.io import load

    df = load(pair_run)
    a = df[df.planner == "dmpc"].set_index("z_sha")
    b = df[df.planner == "proposed"].set_index("z_sha")
    assert set(a.index) == set(b.index) and len(a) == 50  # the same 50 inputs
    ea, eb = a.min_d_sv0 < 4.8, b.loc[a.index].min_d_sv0 < 4.8
    got = mod.paired(pair_run)
    assert got["planners"] == ["dmpc", "proposed"] and got["n"] == 50
    assert (got["both"], got["first"], got["second"], got["none"]) == (
        int((ea & eb).sum()), int((ea & ~eb).sum()), int((~ea & eb).sum()),
        int((~ea & ~eb).sum()))
    text = mod.planners_section([pair_run])
    assert "| dmpc |" in text and "| proposed |" in text


def test_answer_quotes_the_trusted_interval_or_the_zero_event_bound(mod):
    hi = float(stats.beta.ppf(0.975, 1, 1000))
    none = {"validated": True, "warnings": [], "p": 0.0, "lo": 0.0, "hi": hi,
            "method": "plain", "plain_n": 1000}
    # no event in plain draws: Clopper and Pearson's upper end as a bound
    want = f"rarer than {hi:.3g} at 95 % (no event in 1,000 plain episodes)"
    assert mod.answer(none) == want
    assert mod.answer({**none, "validated": False, "warnings": ["x"]}) == want
    # a trusted interval is quoted as it is
    some = {**none, "p": 0.022, "lo": 0.0138, "hi": 0.0329}
    assert mod.answer(some) == "p = 0.022 [0.0138, 0.0329]"
    split = {**none, "method": "splitting", "hi": 1.0, "validated": False,
             "warnings": ["extinct"]}
    assert mod.answer(split) == "not trusted: extinct"
