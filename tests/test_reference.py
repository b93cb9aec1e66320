"""``variant = "reference"`` against the authors' recorded runs (tests/data/reference_runs):
the replay of each shipped seed-2 run must follow the recorded EV step for step, with the
same IPOPT status (and iteration count) at every NMPC call, and give the metrics that the
same metric code computes from the recorded trace.

dmpc is the hard case: its VT2 reference-speed QP is infeasible at k = 20-24, where the
authors' loop keeps IPOPT's last iterate; only the authors' exact QP layout
(docs/design.md §3.3) returns the same iterate.

Tolerances are what the README claims ("replay to ~1e-12 m, with the same IPOPT status and
iteration count at every step") with a small margin over what was measured on the three
shipped runs (values below, CasADi's IPOPT with MUMPS, interpreted NLP functions).
"""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mcjax.config import load_config
from mcjax.episode import read_replay, run_episode
from mcjax.metrics import EpisodeLog, compute_metrics
from mcjax.traffic.phase import traffic_from_record

REFERENCE = Path(__file__).parent / "data" / "reference_runs"
PLANNERS = ("proposed", "dmpc", "rmpc")
# |x - x_ref|, |y - y_ref| at every step; measured max 1.14e-12 m (dmpc ev_x; proposed
# 4.5e-13, rmpc 0.0): about 5 ulp at x ~ 1000 m
TOL_M = 1e-11
# the rest of the state; measured max 3.4e-16 rad (phi), 1.14e-12 m/s (v, dmpc) and
# 9.8e-12 m/s^2 (a, dmpc)
TOL_STATE = {"ev_phi": 1e-14, "ev_v": 1e-11, "ev_a": 1e-10}
# the geometric metrics (m, m/s, m/s^2, m/s^3, s); measured max 8.4e-13 (dmpc final_speed)
TOL_METRIC = 1e-11
# reference speeds [m/s]: measured max 1.4e-10 on steps whose QP IPOPT solved (dmpc k = 39)
# and 5.4e-8 on IPOPT's last iterate of an infeasible QP (rmpc VT1, k = 32, an iterate of
# -635 m/s, i.e. 8e-11 relative; dmpc's infeasible steps 20-24, 40-41: <= 6.4e-11)
TOL_REF_SPEED = 1e-9
TOL_REF_SPEED_INFEASIBLE = 2e-7
# metrics that are functions of the states alone (timings and solver counts are not)
GEOMETRIC = ("success", "failure_cause", "collision_sv", "lane_end", "approach", "merge_slot",
             "merge_time_s", "lane2_time_s", "min_d_sv0", "min_d_sv1", "min_box_sv0",
             "min_box_sv1", "min_center_sv0", "min_center_sv1", "max_abs_acc", "max_abs_jerk",
             "min_speed", "final_speed", "nmpc_failures")


def replay_file(ref: pd.DataFrame, path: Path) -> Path:
    """The recorded SV columns as a replay file (t, sv, x, v, a)."""
    rows = [{"t": 0.25 * r.k, "sv": s, "x": getattr(r, f"sv{s}_x"), "v": getattr(r, f"sv{s}_v"),
             "a": getattr(r, f"sv{s}_a")} for r in ref.itertuples() for s in (0, 1)]
    pd.DataFrame(rows).to_csv(path, index=False)  # k = 51 has no a: written empty
    return path


def replay(planner: str, path: Path, variant: str = "reference"):
    """What `mcjax episode --replay FILE --set variant=reference --planner P` runs."""
    cfg = load_config(None, {"variant": variant})
    sv_x, sv_v, sv_a = read_replay(path, cfg.scenario.dt_s)
    cfg = cfg.replace(**{"scenario.steps": int(sv_a.shape[0]),
                         "scenario.sv_x0_m": [float(v) for v in sv_x[0]],
                         "scenario.sv_v0_mps": [float(v) for v in sv_v[0]]})
    res = run_episode(cfg, planner, traffic_from_record(cfg, sv_x, sv_v, sv_a), trace=True)
    return cfg, res


@pytest.fixture(scope="module", params=PLANNERS)
def replayed(request, tmp_path_factory):
    ref = pd.read_csv(REFERENCE / f"{request.param}_seed2.csv")
    path = replay_file(ref, tmp_path_factory.mktemp("replay") / "replay.csv")
    cfg, res = replay(request.param, path)
    return request.param, ref, cfg, res


def test_every_step_follows_the_recorded_run(replayed):
    _, ref, _, res = replayed
    tr = res.trace
    assert len(tr) == len(ref) == 52
    for c in ("ev_x", "ev_y"):
        err = np.abs(tr[c].to_numpy() - ref[c].to_numpy())
        assert err.max() <= TOL_M, (c, int(err.argmax()), err.max())
    for c, tol in TOL_STATE.items():
        err = np.abs(tr[c].to_numpy() - ref[c].to_numpy())
        assert err.max() <= tol, (c, int(err.argmax()), err.max())
    steps = len(ref) - 1
    np.testing.assert_array_equal(tr["maneuver"].to_numpy()[:steps],
                                  ref["maneuver"].to_numpy()[:steps])


def test_every_solver_status_is_the_recorded_one(replayed):
    _, ref, _, res = replayed
    steps = len(ref) - 1
    assert list(res.trace["nmpc_status"][:steps]) == list(ref["nmpc_status"][:steps])
    np.testing.assert_array_equal(res.trace["nmpc_iter"][:steps].astype(int),
                                  ref["nmpc_iter"][:steps].astype(int))


def test_reference_speeds_follow_the_recorded_ones(replayed):
    """Both maneuvers' reference speeds, sentinels included, to TOL_REF_SPEED where IPOPT
    solved the QP, and on the infeasible QP steps (dmpc's, and rmpc's) IPOPT's last iterate
    to TOL_REF_SPEED_INFEASIBLE (measured values beside the constants)."""
    planner, ref, _, res = replayed
    steps = len(ref) - 1
    for c in ("ref_vt1", "ref_vt2"):
        got, want = res.trace[c][:steps].to_numpy(float), ref[c][:steps].to_numpy(float)
        infeasible = (res.trace[f"qp_status_{c[-3:]}"][:steps] == "Infeasible_Problem_Detected"
                      ).to_numpy()
        tol = np.where(infeasible, TOL_REF_SPEED_INFEASIBLE, TOL_REF_SPEED)
        err = np.abs(got - want)
        assert np.all(err <= tol), (c, int(np.argmax(err - tol)), err.max())
    if planner == "dmpc":  # the case that needs the authors' layout
        infeasible = res.trace["qp_status_vt2"][:steps] == "Infeasible_Problem_Detected"
        assert {20, 21, 22, 23, 24} <= set(np.flatnonzero(infeasible))


def test_metrics_equal_those_of_the_recorded_trace(replayed):
    _, ref, cfg, res = replayed
    want = compute_metrics(EpisodeLog.from_trace(ref, cfg), cfg)
    for m in GEOMETRIC:
        got, exp = res.metrics[m], want[m]
        if isinstance(exp, float):
            assert got == pytest.approx(exp, abs=TOL_METRIC), m
        else:
            assert got == exp, m
