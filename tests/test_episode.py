"""One closed-loop episode: metrics, trace, replay (docs/design.md §1.7, §3.5)."""

import math

import numpy as np
import pandas as pd
import pytest

from mcjax.config import Config, ConfigError
from mcjax.dynamics import ev_step
from mcjax.episode import ReplayError, read_replay, run_episode
from mcjax.metrics import EpisodeLog, box_distance, compute_metrics
from mcjax.traffic.phase import episode_slice, traffic_batch, traffic_from_record

CFG = Config()
PLANNERS = ("proposed", "dmpc", "rmpc")
TIMING = ("_ms_mean", "_ms_max", "_ms_std")
TRACE_COLUMNS = [
    "k", "t", "ev_x", "ev_y", "ev_phi", "ev_v", "ev_a", "delta", "eta",
    "sv0_x", "sv0_v", "sv0_a", "sv1_x", "sv1_v", "sv1_a", "sv0_acc_lo", "sv0_acc_hi",
    "maneuver", "v_ref", "y_ref", "ref_vt1", "ref_vt2", "J_vt1", "J_vt2", "mu_vt1", "mu_vt2",
    "vt2_gap_case", "qp_infeasible", "nmpc_success", "nmpc_status", "nmpc_iter", "fallback",
    "t_decision_ms", "t_nmpc_ms", "t_step_ms", "in_lane2", "gap_sv0", "gap_sv1",
    "lat_overlap_sv0", "box_sv0", "center_sv1", "qp_status_vt1", "qp_status_vt2",
]
METRIC_COLUMNS = [
    "success", "failure_cause", "approach", "merge_slot", "collision", "collision_sv",
    "lane_end", "merge_time_s", "lane2_time_s", "max_abs_acc", "max_abs_jerk", "min_speed",
    "final_speed", "qp_infeasible", "nmpc_failures", "fallbacks", "relaxed_steps",
    "nmpc_iter_mean", "decision_ms_mean", "decision_ms_max", "nmpc_ms_mean", "nmpc_ms_max",
    "step_ms_mean", "step_ms_max", "steps", "min_d_sv0", "min_d_sv1", "min_box_sv0",
    "min_center_sv1",
]
EV = ["ev_x", "ev_y", "ev_phi", "ev_v", "ev_a"]


@pytest.fixture(scope="module")
def traffic():
    return episode_slice(traffic_batch(CFG, [0]), 0)


@pytest.fixture(scope="module")
def results(traffic):
    return {p: run_episode(CFG, p, traffic, trace=True) for p in PLANNERS}


@pytest.mark.parametrize("name", PLANNERS)
def test_metrics_and_trace_columns(results, name):
    r = results[name]
    m, tr = r.metrics, r.trace
    assert set(METRIC_COLUMNS) <= set(m)
    assert m["steps"] == CFG.scenario.steps
    assert m["approach"] in ("ahead", "between", "after", "none")
    assert m["collision"] == (m["collision_sv"] or m["lane_end"])
    assert set(TRACE_COLUMNS) <= set(tr.columns)
    assert len(tr) == CFG.scenario.steps + 1
    np.testing.assert_array_equal(tr["k"], np.arange(len(tr)))
    np.testing.assert_allclose(tr["t"], 0.25 * np.arange(len(tr)))
    np.testing.assert_array_equal(tr[EV].iloc[0], CFG.scenario.ev_init)
    last = tr.iloc[-1]
    assert math.isnan(last["delta"]) and math.isnan(last["sv0_a"])


@pytest.mark.parametrize("name", PLANNERS)
def test_trace_is_consistent_with_the_metrics(results, traffic, name):
    m, tr = results[name].metrics, results[name].trace
    ev = tr[EV].to_numpy()
    # the plant (nmpc.advance = "integrate"): x_{k+1} = f(x_k, u_k)
    for k in range(len(tr) - 1):
        u = tr[["delta", "eta"]].iloc[k].to_numpy(float)
        np.testing.assert_allclose(ev[k + 1], ev_step(ev[k], u, 0.25, 1.65, 1.65), atol=1e-12)
    np.testing.assert_array_equal(tr[["sv0_x", "sv1_x"]].to_numpy(), traffic.sv_x)
    in2 = np.abs(ev[:, 1] - 6.0) <= 0.75
    np.testing.assert_array_equal(tr["in_lane2"], in2)
    assert m["max_abs_acc"] == np.max(np.abs(ev[:, 4]))
    for s in (0, 1):
        dx, dy = ev[:, 0] - traffic.sv_x[:, s], ev[:, 1] - 6.0
        np.testing.assert_allclose(tr[f"box_sv{s}"], box_distance(dx, dy, 4.3, 1.8))
        np.testing.assert_allclose(tr[f"gap_sv{s}"], np.abs(dx) - 4.3)
        lat = np.abs(dy) < 1.8
        np.testing.assert_array_equal(tr[f"lat_overlap_sv{s}"], lat)
        if lat.any():
            assert m[f"min_d_sv{s}"] == (np.abs(dx) - 4.3)[lat].min()
        else:
            assert math.isnan(m[f"min_d_sv{s}"])
    cross = np.flatnonzero(ev[:, 1] >= 4.0)
    if cross.size:
        assert m["merge_time_s"] == cross[0] * 0.25
    sub = tr.iloc[:-1]
    assert m["nmpc_failures"] == int((~sub["nmpc_success"].astype(bool)).sum())
    assert m["fallbacks"] == int((sub["fallback"] != "").sum())
    assert m["qp_infeasible"] == int(sub["qp_infeasible"].sum())
    assert m["nmpc_iter_mean"] == pytest.approx(sub["nmpc_iter"].mean())


@pytest.mark.parametrize("name", PLANNERS)
def test_metrics_recomputed_from_the_trace_are_the_episode_metrics(results, name):
    r = results[name]
    again = compute_metrics(EpisodeLog.from_trace(r.trace, CFG), CFG)
    assert set(again) == set(r.metrics)
    for k, v in r.metrics.items():
        assert _same(again[k], v), k


def _write_replay(path, traffic, with_a=True):
    rows = []
    k_max = traffic.sv_x.shape[0]
    for k in range(k_max):
        for s in range(traffic.sv_x.shape[1]):
            row = {"t": 0.25 * k, "sv": s, "x": traffic.sv_x[k, s], "v": traffic.sv_v[k, s]}
            if with_a:
                row["a"] = traffic.sv_a[k, s] if k < k_max - 1 else math.nan
            rows.append(row)
    pd.DataFrame(rows).to_csv(path, index=False)
    return path


def _same(a, b, tol=0.0):
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or abs(a - b) <= tol
    return a == b


@pytest.mark.parametrize("name", PLANNERS)
def test_replay_of_a_sampled_episode_reproduces_it(tmp_path, traffic, results, name):
    path = _write_replay(tmp_path / "rec.csv", traffic)
    sv_x, sv_v, sv_a = read_replay(path, 0.25)
    np.testing.assert_array_equal(sv_x, traffic.sv_x)
    np.testing.assert_array_equal(sv_v, traffic.sv_v)
    np.testing.assert_array_equal(sv_a, traffic.sv_a)
    replayed = traffic_from_record(CFG, sv_x, sv_v, sv_a)
    np.testing.assert_array_equal(replayed.acc_bounds, traffic.acc_bounds)
    for policy, occ in traffic.occupancy.items():  # jit/vmap vs eager: rounding only
        np.testing.assert_allclose(replayed.occupancy[policy], occ, rtol=0, atol=1e-9)
    again = run_episode(CFG, name, replayed, trace=True)
    orig = results[name]
    # the occupancies differ by rounding (above), which the NMPC passes on at ~1e-12 m
    for key, value in orig.metrics.items():
        if not key.endswith(TIMING):
            assert _same(again.metrics[key], value, 1e-9), key
    np.testing.assert_allclose(again.trace[EV].to_numpy(), orig.trace[EV].to_numpy(), rtol=0,
                               atol=1e-9)
    np.testing.assert_array_equal(again.trace["maneuver"].to_numpy(),
                                  orig.trace["maneuver"].to_numpy())


def test_replay_without_a_derives_it_from_the_speeds(tmp_path, traffic):
    path = _write_replay(tmp_path / "rec.csv", traffic, with_a=False)
    _, sv_v, sv_a = read_replay(path, 0.25)
    np.testing.assert_allclose(sv_a, np.diff(sv_v, axis=0) / 0.25)
    np.testing.assert_allclose(sv_a, traffic.sv_a, atol=1e-9)


def _frame(k=5, dt=0.25):
    return pd.DataFrame([{"t": dt * i, "sv": s, "x": 800.0 + 7.5 * i - 40 * s, "v": 30.0,
                          "a": 0.0} for i in range(k) for s in (0, 1)])


@pytest.mark.parametrize("edit,needle", [
    (lambda df: df.drop(columns="v"), "missing column(s) ['v']"),
    (lambda df: df.drop(columns=["t", "x"]), "missing column(s) ['t', 'x']"),
    (lambda df: df.assign(t=np.where(df["t"] >= 0.75, df["t"] + 0.05, df["t"])), "time step"),
    (lambda df: df.assign(t=df["t"] * 2), "time step"),  # uniform but not dt
    (lambda df: df.assign(x=np.where(df.index == 3, np.nan, df["x"])), "x at row 5"),
    (lambda df: df.assign(v=np.where(df.index == 2, np.inf, df["v"])), "v at row 4"),
    (lambda df: df.assign(a=np.where(df.index == 4, np.nan, df["a"])), "a of sv 0"),
    (lambda df: df.assign(sv=df["sv"] + 1), "must be 0..S-1"),
    (lambda df: df[df["t"] < 0.2], "at least 2 time steps"),
    (lambda df: df.drop(index=5), "sv 1 has other times"),
])
def test_bad_replay_files_name_the_problem(tmp_path, edit, needle):
    path = tmp_path / "bad.csv"
    edit(_frame()).to_csv(path, index=False)
    with pytest.raises(ReplayError) as e:
        read_replay(path, 0.25)
    assert needle in str(e.value) and "bad.csv" in str(e.value)
    assert isinstance(e.value, ConfigError)


def test_unknown_or_unreadable_replay_file(tmp_path):
    with pytest.raises(ReplayError, match="not found"):
        read_replay(tmp_path / "nope.csv", 0.25)
    bad = tmp_path / "bad.parquet"
    bad.write_text("not parquet")
    with pytest.raises(ReplayError, match="unreadable"):
        read_replay(bad, 0.25)


# ----------------------------------------------------------------------------- distances


def _boundary(cx, cy, length, width, h):
    xs = np.arange(-length / 2, length / 2 + h / 2, h)
    ys = np.arange(-width / 2, width / 2 + h / 2, h)
    pts = [np.column_stack([xs, np.full_like(xs, y)]) for y in (-width / 2, width / 2)]
    pts += [np.column_stack([np.full_like(ys, x), ys]) for x in (-length / 2, length / 2)]
    return np.concatenate(pts) + [cx, cy]


def test_box_distance_against_point_sampling():
    rng = np.random.default_rng(30)
    h = 0.025
    a = _boundary(0.0, 0.0, 4.3, 1.8, h)
    for _ in range(100):
        dx, dy = rng.uniform(-12, 12), rng.uniform(-5, 5)
        b = _boundary(dx, dy, 4.3, 1.8, h)
        brute = np.sqrt(np.min(np.sum((a[:, None, :] - b[None, :, :]) ** 2, axis=-1)))
        d = float(box_distance(dx, dy, 4.3, 1.8))
        if abs(dx) < 4.3 and abs(dy) < 1.8:
            assert d == 0.0  # overlap (the sampled boundaries cross)
            assert brute < h
        else:
            assert d <= brute + 1e-12 and brute - d < h


def test_box_distance_is_symmetric_and_vectorised():
    dx = np.array([-10.0, -4.3, 0.0, 4.3, 7.3])
    dy = np.array([0.0, 1.8, 5.8, -5.8, 5.8])
    d = box_distance(dx, dy, 4.3, 1.8)
    np.testing.assert_allclose(d, [5.7, 0.0, 4.0, 4.0, 5.0])
    np.testing.assert_array_equal(d, box_distance(-dx, -dy, 4.3, 1.8))
