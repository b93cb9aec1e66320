"""The paper's qualitative closed-loop behaviour (§V-A) on the default scenario, in the
default (``code``) and the ``paper`` variant. The replays of the authors' recorded runs are
in tests/test_reference.py.

Slow: run with ``pytest -m slow``.
"""

import pandas as pd
import pytest

from mcjax.config import load_config
from mcjax.episode import run_episode
from mcjax.planners import build_planner
from mcjax.traffic.phase import episode_slice, traffic_batch

pytestmark = pytest.mark.slow

PLANNERS = ("proposed", "dmpc", "rmpc")
EPISODES = range(5)


def _config(variant):
    return load_config(None, {"variant": variant})  # as `mcjax ... --set variant=...`


@pytest.fixture(scope="module", params=["code", "paper"])
def study(request):
    """Metrics per planner, f[episodes] dicts, on common random numbers."""
    cfg = _config(request.param)
    batch = traffic_batch(cfg, EPISODES)
    objs = {p: build_planner(cfg, p, cfg.scenario.n_svs) for p in PLANNERS}
    out = {p: [] for p in PLANNERS}
    for i in range(len(EPISODES)):
        traffic = episode_slice(batch, i)
        for p in PLANNERS:
            out[p].append(run_episode(cfg, p, traffic, planner_obj=objs[p]).metrics)
    return request.param, {p: pd.DataFrame(m) for p, m in out.items()}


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
    above). The paper variant: P and D do; RMPC may not (spec §9 row 6)."""
    variant, m = study
    for p in PLANNERS if variant == "code" else ("proposed", "dmpc"):
        assert m[p]["success"].all(), p
        assert (m[p]["failure_cause"] == "").all()


def test_proposed_needs_the_smallest_acceleration(study):
    _, m = study
    p = m["proposed"]["max_abs_acc"]
    assert (p < m["dmpc"]["max_abs_acc"]).all() and (p < m["rmpc"]["max_abs_acc"]).all()
