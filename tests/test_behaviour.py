"""The paper's qualitative closed-loop behaviour (Section V-A of the paper; docs/design.md
§2.6) on the default scenario, in the default (``code``) and the ``paper`` variant. The
replays of the authors' recorded runs are in tests/test_reference.py.

Every test runs on two sizes of the same study: 5 episodes (slow: ``pytest -m slow``) and
the first 2 of them (the fast suite; measured: about 5 s of CPU for both variants, half of
it compiling the traffic phase). The episodes keep their 51 steps: RMPC reaches lane 2
only at k = 40-43, and success needs the final state there. The fast size can still fail:
with RMPC's occupancy policy set to ``estimated`` in the planner registry (measured) RMPC
merges ahead of SV0 in both episodes, and test_rmpc_merges_after_sv1 and
test_proposed_needs_the_smallest_acceleration fail; every claim compares per-episode values
that differ by far more than rounding (proposed's min d_sv0 ~4 m against DMPC's 0.0-0.2 m,
max |a| 1.2-1.3 against 2.5 and 4.8 m/s^2).
"""

import pandas as pd
import pytest

from mcjax.config import load_config
from mcjax.episode import run_episode
from mcjax.planners import build_planner
from mcjax.traffic.phase import episode_slice, traffic_batch

PLANNERS = ("proposed", "dmpc", "rmpc")
EPISODES = range(5)
FAST_EPISODES = range(2)


def _config(variant):
    return load_config(None, {"variant": variant})  # as `mcjax ... --set variant=...`


@pytest.fixture(scope="module", params=[
    pytest.param(("code", EPISODES), id="code", marks=pytest.mark.slow),
    pytest.param(("paper", EPISODES), id="paper", marks=pytest.mark.slow),
    pytest.param(("code", FAST_EPISODES), id="code-fast"),
    pytest.param(("paper", FAST_EPISODES), id="paper-fast")])
def study(request):
    """Metrics per planner, f[episodes] dicts, on common random numbers."""
    variant, episodes = request.param
    cfg = _config(variant)
    batch = traffic_batch(cfg, episodes)
    objs = {p: build_planner(cfg, p, cfg.scenario.n_svs) for p in PLANNERS}
    out = {p: [] for p in PLANNERS}
    for i in range(len(episodes)):
        traffic = episode_slice(batch, i)
        for p in PLANNERS:
            out[p].append(run_episode(cfg, p, traffic, planner_obj=objs[p]).metrics)
    return variant, {p: pd.DataFrame(m) for p, m in out.items()}


def test_proposed_merges_ahead_of_sv0_with_a_margin(study):
    _, m = study
    p = m["proposed"]
    assert (p["approach"] == "ahead").all()
    assert p["success"].all() and not p["collision"].any()
    assert (p["min_d_sv0"] > 1.0).all()


def test_dmpc_merges_ahead_closer_than_proposed(study):
    _, m = study
    d, p = m["dmpc"], m["proposed"]
    assert (d["approach"] == "ahead").all()
    assert (d["min_d_sv0"] < p["min_d_sv0"]).all()  # paired: the same episodes


def test_rmpc_merges_after_sv1(study):
    variant, m = study
    r = m["rmpc"]
    assert (r["approach"] == "after").all()
    if variant == "code":
        # With the authors' 23 m terminal margin RMPC slows down early enough to merge;
        # with the paper's l_veh margin it mostly reaches the lane end first.
        assert r["success"].all()
    else:
        assert (r.loc[~r["success"], "failure_cause"] == "lane_end").all()


def test_the_default_tells_the_papers_story(study):
    """Default variant: every planner succeeds (P and D ahead of SV0, R after SV1, tested
    above). The paper variant: P and D do; RMPC may not (docs/design.md §3.1, row 6)."""
    variant, m = study
    for p in PLANNERS if variant == "code" else ("proposed", "dmpc"):
        assert m[p]["success"].all(), p
        assert (m[p]["failure_cause"] == "").all()


def test_proposed_needs_the_smallest_acceleration(study):
    _, m = study
    p = m["proposed"]["max_abs_acc"]
    assert (p < m["dmpc"]["max_abs_acc"]).all() and (p < m["rmpc"]["max_abs_acc"]).all()
