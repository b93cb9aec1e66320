"""``variant = "reference"`` against the authors' recorded runs (tests/data/reference_runs):
the replay of each shipped seed-2 run must follow the recorded EV step for step, with the
same IPOPT status (and iteration count) at every NMPC call, and give the metrics that the
same metric code computes from the recorded trace.

dmpc is the hard case: its VT2 reference-speed QP is infeasible at k = 20-24, where the
authors' loop keeps IPOPT's last iterate; only the authors' exact QP layout (spec §5.1)
returns the same iterate.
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
TOL_M = 1e-3  # the bound on |x - x_ref|, |y - y_ref| at every step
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
    """Both maneuvers' reference speeds, sentinels included, and on dmpc's infeasible QP
    steps IPOPT's last iterate (recorded to ~1e-11 m/s; the tolerance allows 1e-6)."""
    planner, ref, _, res = replayed
    steps = len(ref) - 1
    for c in ("ref_vt1", "ref_vt2"):
        np.testing.assert_allclose(res.trace[c][:steps], ref[c][:steps], rtol=0, atol=1e-6)
    if planner == "dmpc":  # the case that needs the authors' layout
        infeasible = res.trace["qp_status_vt2"][:steps] == "Infeasible_Problem_Detected"
        assert {20, 21, 22, 23, 24} <= set(np.flatnonzero(infeasible))


def test_metrics_equal_those_of_the_recorded_trace(replayed):
    _, ref, cfg, res = replayed
    want = compute_metrics(EpisodeLog.from_trace(ref, cfg), cfg)
    for m in GEOMETRIC:
        got, exp = res.metrics[m], want[m]
        if isinstance(exp, float):
            assert got == pytest.approx(exp, abs=TOL_M), m
        else:
            assert got == exp, m
