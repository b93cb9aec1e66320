"""The paper's qualitative closed-loop behaviour (§V-A) on the default scenario, and the
``code`` variant against the authors' recorded runs (tests/data/reference_runs).

Slow: run with ``pytest -m slow``.
"""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mcjax.config import load_config
from mcjax.episode import compute_metrics, read_replay, run_episode
from mcjax.montecarlo import episode_slice, traffic_batch, traffic_from_record
from mcjax.planners import build_planner

pytestmark = pytest.mark.slow

PLANNERS = ("proposed", "dmpc", "rmpc")
EPISODES = range(5)
REFERENCE = Path(__file__).parent / "data" / "reference_runs"  # golden copies


def _config(variant):
    return load_config(None, {"variant": variant})  # as `mcjax ... --set variant=...`


@pytest.fixture(scope="module", params=["paper", "code"])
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


def test_code_variant_is_applied():
    cfg = _config("code")
    assert cfg.decision.k_lon[1] == 0.3487 and cfg.reachability.method == "coarse_spline"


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


def test_proposed_needs_the_smallest_acceleration(study):
    _, m = study
    p = m["proposed"]["max_abs_acc"]
    assert (p < m["dmpc"]["max_abs_acc"]).all() and (p < m["rmpc"]["max_abs_acc"]).all()


# ----------------------------------------------------------------------------- reference runs

# Max |x - x_ref|, |y - y_ref| over the 52 states: about twice what was observed (proposed
# 1.3e-5 / 2.1e-7 m, rmpc 1.3e-5 / 3.3e-8 m, dmpc 0.61 / 1.2e-3 m). DMPC differs more because
# its VT2 QP is infeasible at many steps, where the reference keeps IPOPT's last iterate and
# mcjax the documented minimal-violation speed (e.g. 63.70 vs 64.20 m/s at k = 20).
TOLERANCE = {"proposed": (3e-5, 5e-7), "dmpc": (1.25, 2.5e-3), "rmpc": (3e-5, 1e-7)}


def _replay_csv(ref: pd.DataFrame, path: Path) -> Path:
    rows = [{"t": 0.25 * r.k, "sv": s, "x": getattr(r, f"sv{s}_x"), "v": getattr(r, f"sv{s}_v"),
             "a": getattr(r, f"sv{s}_a")} for r in ref.itertuples() for s in (0, 1)]
    pd.DataFrame(rows).to_csv(path, index=False)  # k = 51 has no a: written empty
    return path


def _replay(planner, path):
    """What `mcjax episode --replay FILE --set variant=code` runs."""
    cfg = _config("code")
    sv_x, sv_v, sv_a = read_replay(path, cfg.scenario.dt_s)
    cfg = cfg.replace(**{"scenario.steps": int(sv_a.shape[0]),
                         "scenario.sv_x0_m": [float(v) for v in sv_x[0]],
                         "scenario.sv_v0_mps": [float(v) for v in sv_v[0]]})
    return cfg, run_episode(cfg, planner, traffic_from_record(cfg, sv_x, sv_v, sv_a),
                            trace=True)


@pytest.mark.parametrize("planner", PLANNERS)
def test_code_variant_reproduces_the_authors_runs(tmp_path, planner):
    ref = pd.read_csv(REFERENCE / f"{planner}_seed2.csv")
    assert len(ref) == 52
    cfg, res = _replay(planner, _replay_csv(ref, tmp_path / "replay.csv"))
    tr = res.trace
    assert len(tr) == len(ref)
    steps = len(ref) - 1
    np.testing.assert_array_equal(tr["maneuver"].to_numpy()[:steps],
                                  ref["maneuver"].to_numpy()[:steps])
    ref_m = compute_metrics(cfg, ref[["ev_x", "ev_y", "ev_phi", "ev_v", "ev_a"]].to_numpy(),
                            ref[["sv0_x", "sv1_x"]].to_numpy())
    assert res.metrics["approach"] == ref_m["approach"]
    assert res.metrics["success"] == ref_m["success"]
    dx = np.abs(tr["ev_x"].to_numpy() - ref["ev_x"].to_numpy()).max()
    dy = np.abs(tr["ev_y"].to_numpy() - ref["ev_y"].to_numpy()).max()
    tol_x, tol_y = TOLERANCE[planner]
    assert dx <= tol_x and dy <= tol_y, (dx, dy)
