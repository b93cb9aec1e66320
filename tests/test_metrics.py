"""Episode metrics (docs/design.md §3.5) on hand-built episodes, checked against the
definitions written out step by step here, and the metric registry."""

import math
import sys
import textwrap

import numpy as np
import pytest

from mcjax.config import Config, ConfigError
from mcjax.metrics import (
    EpisodeLog,
    compute_metrics,
    register_metric,
    registered_metrics,
    resolve_metric,
    step_geometry,
)

CFG = Config()
L, W, DT = 4.3, 1.8, 0.25
K = 16
T = DT * np.arange(K + 1)
SV_X = np.column_stack([900.0 + 30 * T, 860.0 + 30 * T])  # SV0 ahead of SV1, both at 30 m/s


def _log(x, y, sv_x=SV_X, phi=None, v=None, a=None, step=None) -> EpisodeLog:
    n = len(x)
    ev = np.zeros((n, 5))
    ev[:, 0], ev[:, 1] = x, y
    ev[:, 2] = 0.0 if phi is None else phi
    ev[:, 3] = 30.0 if v is None else v
    ev[:, 4] = 0.0 if a is None else a
    sv_x = np.asarray(sv_x, float)[:n]
    return EpisodeLog(DT, ev, sv_x, np.full_like(sv_x, 30.0), np.full_like(sv_x, 6.0),
                      step or {})


def _gap_by_definition(x, y, sv_x, mask_fn):
    """min over the steps k with mask_fn(k, s) of |x_k - x^s_k| - l, NaN if none."""
    out = []
    for s in range(sv_x.shape[1]):
        gaps = [abs(x[k] - sv_x[k, s]) - L for k in range(len(x)) if mask_fn(k, s)]
        out.append(min(gaps) if gaps else math.nan)
    return out


def _lane_change(k_start, k_end, n=K + 1, y0=2.0, y1=6.0):
    """y rising linearly from y0 at k_start to y1 at k_end."""
    k = np.arange(n)
    return y0 + (y1 - y0) * np.clip((k - k_start) / (k_end - k_start), 0.0, 1.0)


def test_closest_approach_mid_lane_change_counts():
    """The EV cuts in 1.2 m ahead of SV0's bumper while still changing lanes (y = 4.5 at
    that step, |dy| = 1.5 < w), then pulls away: the gap is 1.2 m, not the larger gap
    measured once it is in lane 2 (the first reading of §1.5)."""
    y = _lane_change(2, 8)  # y = 4.67 at k = 6: laterally overlapping, not yet in lane 2
    x = SV_X[:, 0] + L + 1.2 + np.maximum(0.0, np.arange(K + 1) - 6) * 1.0
    log = _log(x, y)
    m = compute_metrics(log, CFG)
    lat = lambda k, s: abs(y[k] - 6.0) < W  # noqa: E731
    in2 = lambda k, s: abs(y[k] - 6.0) <= 0.75  # noqa: E731
    want = _gap_by_definition(x, y, SV_X, lat)
    assert m["min_d_sv0"] == pytest.approx(want[0]) and m["min_d_sv1"] == pytest.approx(want[1])
    assert m["min_d_sv0"] == pytest.approx(1.2)
    lane2 = compute_metrics(log, CFG.replace(**{"metrics.gap": "lane2"}))
    assert lane2["min_d_sv0"] == pytest.approx(_gap_by_definition(x, y, SV_X, in2)[0])
    assert lane2["min_d_sv0"] == pytest.approx(2.2)  # from k = 7 on: it skips k = 6
    assert m["min_d_lane2_sv0"] == lane2["min_d_sv0"]  # reported beside the default
    assert m["success"] and m["failure_cause"] == "" and m["approach"] == "ahead"


def test_merge_and_lane2_times_are_the_first_step_times():
    y = _lane_change(3, 9)  # y = 2 + 4 (k - 3)/6: >= 4 from k = 6, |y - 6| <= 0.75 from k = 8
    m = compute_metrics(_log(920.0 + 30 * T, y), CFG)
    assert m["merge_time_s"] == 6 * DT
    assert m["lane2_time_s"] == 8 * DT


def test_steer_back_past_the_lane_end_fails_on_the_lane_end():
    """Merged (y = 6 from k = 6), then steered back below y = 4 beyond x = 1000 and back into
    lane 2 at the end: condition (c) fails, (a) and (b) hold."""
    x = 960.0 + 10.0 * np.arange(K + 1)  # passes 1000 at k = 4
    y = _lane_change(1, 6)
    y[10:13] = 3.5  # x = 1060..1080, below the lane border
    m = compute_metrics(_log(x, y, sv_x=SV_X - 200.0), CFG)
    assert abs(y[-1] - 6.0) <= 0.75  # (a) holds
    assert not m["collision_sv"] and m["lane_end"]
    assert not m["success"] and m["failure_cause"] == "lane_end"


@pytest.mark.parametrize("y_before,violates", [(3.5, False), (3.0, True)])
def test_lane_end_crossing_between_steps_is_interpolated(y_before, violates):
    """x: 998 -> 1003 between k = 3 and 4 while y climbs from y_before to 4.9: y at x = 1000
    is y_before + 1.4 * 2/5 (4.06 or 3.56); no step itself has x >= 1000 with y < 4."""
    x = np.array([980.0, 986.0, 992.0, 998.0] + [1003.0 + 6 * i for i in range(K - 3)])
    y = np.concatenate([[2.0, 2.5, 3.0, y_before, 4.9], np.full(K - 4, 6.0)])
    assert not np.any((x >= 1000) & (y < 4))
    m = compute_metrics(_log(x, y, sv_x=SV_X - 300.0), CFG)
    assert m["lane_end"] == violates
    assert m["success"] == (not violates)


def test_lane_end_at_a_step():
    x = 990.0 + 5.0 * np.arange(K + 1)
    y = np.full(K + 1, 2.0)
    y[-3:] = 6.0  # ends in lane 2 after driving past 1000 in lane 1
    m = compute_metrics(_log(x, y, sv_x=SV_X - 300.0), CFG)
    assert m["lane_end"] and m["failure_cause"] == "lane_end"


def test_never_merging_ev():
    ev_x = 850.0 + 20 * T
    a = np.zeros(K + 1)
    a[3] = -3.5
    m = compute_metrics(_log(ev_x, np.full(K + 1, 2.0), a=a), CFG)
    assert m["approach"] == "none" and m["merge_slot"] == -1
    assert not m["success"] and m["failure_cause"] == "not_in_lane2"
    assert math.isnan(m["merge_time_s"]) and math.isnan(m["lane2_time_s"])
    assert math.isnan(m["min_d_sv0"]) and math.isnan(m["min_d_sv1"])
    assert m["max_abs_acc"] == 3.5
    # box and centre distances are defined at every step: by definition, over all steps
    for s in (0, 1):
        dx, dy = ev_x - SV_X[:, s], 2.0 - 6.0
        box = [math.hypot(max(abs(dx[k]) - L, 0), max(abs(dy) - W, 0)) for k in range(K + 1)]
        assert m[f"min_box_sv{s}"] == pytest.approx(min(box))
        assert m[f"min_center_sv{s}"] == pytest.approx(min(math.hypot(d, dy) for d in dx))


def test_overlap_at_one_step_only_is_a_collision():
    """A single step with |dx| < l and |dy| < w: collision, whatever the end state."""
    y = _lane_change(2, 6)
    x = SV_X[:, 0] + L + 0.5
    x[4] = SV_X[4, 0] + L - 0.2  # 0.2 m of overlap at k = 4, where y = 4 (|dy| = 2 > w?)
    y[4] = 4.5  # |dy| = 1.5 < w: the boxes overlap at this step only
    g = step_geometry(_log(x, y), CFG)
    assert int(g["overlap"].sum()) == 1 and g["overlap"][4, 0]
    m = compute_metrics(_log(x, y), CFG)
    assert m["collision_sv"] and m["collision"] and not m["lane_end"]
    assert not m["success"] and m["failure_cause"] == "collision_sv"
    assert m["min_d_sv0"] == pytest.approx(-0.2) and m["min_box_sv0"] == 0.0


def test_lateral_overlap_needs_abs_dy_below_the_width():
    """Level with SV0, just outside |dy| < w: no overlap; just inside: a collision."""
    x = SV_X[:, 0].copy()
    m = compute_metrics(_log(x, np.full(K + 1, 6.0 - W - 1e-9)), CFG)
    assert not m["collision_sv"] and math.isnan(m["min_d_sv0"])
    m = compute_metrics(_log(x, np.full(K + 1, 6.0 - W + 1e-9)), CFG)
    assert m["collision_sv"] and m["min_d_sv0"] == pytest.approx(-L)


@pytest.mark.parametrize("x0,approach,slot", [(920.0, "ahead", 0), (880.0, "between", 1),
                                              (840.0, "after", 2)])
def test_approach_at_the_first_lane2_step(x0, approach, slot):
    m = compute_metrics(_log(x0 + 30 * T, _lane_change(0, 5)), CFG)
    assert m["approach"] == approach and m["merge_slot"] == slot


def test_in_lane_2_threshold():
    y = np.full(K + 1, 2.0)
    y[6:] = 5.25  # |y - 6| = 0.75: counts as lane 2
    m = compute_metrics(_log(920.0 + 30 * T, y), CFG)
    assert m["lane2_time_s"] == 1.5 and m["success"]
    y[6:] = 5.2499
    m = compute_metrics(_log(920.0 + 30 * T, y), CFG)
    assert m["approach"] == "none" and not m["success"]


def test_motion_metrics_by_definition():
    rng = np.random.default_rng(3)
    a = rng.normal(0, 1, K + 1)
    v = 30 + np.cumsum(rng.normal(0, 0.5, K + 1))
    m = compute_metrics(_log(920.0 + 30 * T, np.full(K + 1, 6.0), v=v, a=a), CFG)
    assert m["max_abs_jerk"] == pytest.approx(max(abs(a[k + 1] - a[k]) / DT for k in range(K)))
    assert m["min_speed"] == v.min() and m["final_speed"] == v[-1]
    assert m["max_abs_acc"] == np.abs(a).max()


def test_rotated_ev_box_option():
    ev_y = np.full(K + 1, 6.0 - 1.85)  # 0.05 m below the SV boxes' lower side
    phi = np.full(K + 1, 0.1)  # a rotated EV box reaches up by ~0.3 m more
    x = 900.0 + 30 * T
    assert not compute_metrics(_log(x, ev_y, phi=phi), CFG)["collision_sv"]
    rot = CFG.replace(**{"metrics.rotated_ev_box": True})
    assert compute_metrics(_log(x, ev_y, phi=phi), rot)["collision_sv"]
    assert not compute_metrics(_log(x, ev_y, phi=0 * phi), rot)["collision_sv"]


def test_any_number_of_svs_gets_its_own_columns():
    sv_x = np.column_stack([950.0 - 40 * s + 30 * T for s in range(5)])
    x = 915.0 + 30 * T
    y = _lane_change(0, 5)
    m = compute_metrics(_log(x, y, sv_x=sv_x), CFG)
    want = _gap_by_definition(x, y, sv_x, lambda k, s: abs(y[k] - 6.0) < W)
    for s in range(5):
        assert m[f"min_d_sv{s}"] == pytest.approx(want[s])
        assert f"min_box_sv{s}" in m and f"min_center_sv{s}" in m
    assert "min_d_sv5" not in m
    assert m["approach"] == "between" and m["merge_slot"] == 1


def test_solver_and_timing_metrics_from_the_step_columns():
    step = {"nmpc_success": np.array([True, False, True, False]),
            "fallback": np.array(["", "shift_previous", "relaxed", "emergency_brake"]),
            "nmpc_iter": np.array([4, 10, 6, 0]), "qp_infeasible": np.array([0, 1, 2, 0]),
            "t_decision_ms": np.array([0.1, 0.2, 0.3, 0.4]),
            "t_nmpc_ms": np.array([1.0, 2.0, 3.0, 6.0])}
    m = compute_metrics(_log(920.0 + 30 * T[:5], np.full(5, 6.0), step=step), CFG)
    assert m["nmpc_failures"] == 2 and m["fallbacks"] == 2 and m["relaxed_steps"] == 1
    assert m["qp_infeasible"] == 3 and m["nmpc_iter_mean"] == 5.0 and m["steps"] == 4
    tot = np.array([1.1, 2.2, 3.3, 6.4])
    assert m["step_ms_mean"] == pytest.approx(tot.mean())
    assert m["step_ms_max"] == pytest.approx(6.4)
    assert m["step_ms_std"] == pytest.approx(tot.std())
    assert m["decision_ms_mean"] == pytest.approx(0.25)


# ----------------------------------------------------------------------------- registry


def test_a_registered_metric_becomes_columns():
    @register_metric("test_ev_lateral_span")
    def span(log, cfg):
        return float(log.ev[:, 1].max() - log.ev[:, 1].min())

    @register_metric("test_sv_mean_x")
    def sv_mean(log, cfg):
        return log.sv_x.mean(axis=0)

    try:
        m = compute_metrics(_log(920.0 + 30 * T, _lane_change(0, 5)), CFG)
        assert m["test_ev_lateral_span"] == pytest.approx(4.0)
        assert m["test_sv_mean_x_sv0"] == pytest.approx(SV_X[:, 0].mean())
        assert m["test_sv_mean_x_sv1"] == pytest.approx(SV_X[:, 1].mean())
    finally:
        from mcjax import metrics

        metrics._REGISTRY.pop("test_ev_lateral_span")
        metrics._REGISTRY.pop("test_sv_mean_x")


def test_user_metric_by_module_and_function(tmp_path, monkeypatch):
    (tmp_path / "user_metrics_mod.py").write_text(textwrap.dedent("""
        def final_y(log, cfg):
            return float(log.ev[-1, 1])
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        name = resolve_metric("user_metrics_mod:final_y")
        assert name == "final_y" and "final_y" in registered_metrics()
        m = compute_metrics(_log(920.0 + 30 * T, _lane_change(0, 5)), CFG, ("final_y",))
        assert m == {"final_y": 6.0}
    finally:
        from mcjax import metrics

        metrics._REGISTRY.pop("final_y", None)
        sys.modules.pop("user_metrics_mod", None)
    with pytest.raises(ConfigError, match="cannot import"):
        resolve_metric("no_such_module_xyz:fn")
    with pytest.raises(ConfigError, match="module:function"):
        resolve_metric("no_such_metric")


def test_a_metric_of_the_wrong_shape_is_an_error():
    register_metric("test_bad_shape", lambda log, cfg: np.zeros((2, 2)))
    try:
        with pytest.raises(ValueError, match="test_bad_shape"):
            compute_metrics(_log(920.0 + 30 * T, np.full(K + 1, 6.0)), CFG)
    finally:
        from mcjax import metrics

        metrics._REGISTRY.pop("test_bad_shape")


def test_lateral_overlap_is_strict_at_exactly_the_width():
    """|dy| = w exactly (1.8 - 3.6 is exact in binary) is not an overlap."""
    x = SV_X[:, 0].copy()
    log = _log(x, np.full(K + 1, 1.8))
    log = EpisodeLog(DT, log.ev, log.sv_x, log.sv_v, np.full_like(log.sv_x, 3.6))
    assert np.all(np.abs(log.ev[:, 1][:, None] - log.sv_y) == W)
    m = compute_metrics(log, CFG)
    assert not m["collision_sv"] and math.isnan(m["min_d_sv0"])


def test_a_collision_is_the_cause_even_past_the_lane_end():
    x = 990.0 + 5.0 * np.arange(K + 1)
    y = np.full(K + 1, 2.0)
    y[-3:] = 6.0
    sv_x = np.column_stack([x + 1.0, x - 50.0])  # SV0 overlaps the EV once it is in lane 2
    m = compute_metrics(_log(x, y, sv_x=sv_x), CFG)
    assert m["lane_end"] and m["collision_sv"]
    assert m["failure_cause"] == "collision_sv"


def test_approach_compares_positions_exactly():
    """0.5 m ahead of SV0's centre when it arrives in lane 2 is 'ahead' (a collision, too)."""
    m = compute_metrics(_log(SV_X[:, 0] + 0.5, _lane_change(0, 5)), CFG)
    assert m["approach"] == "ahead" and m["merge_slot"] == 0
    m = compute_metrics(_log(SV_X[:, 0] - 0.5, _lane_change(0, 5)), CFG)
    assert m["approach"] == "between" and m["merge_slot"] == 1


@pytest.mark.parametrize("n_svs", [2, 3])
def test_approach_tie_with_the_last_sv_is_between(n_svs):
    """An exact tie constructed by hand: when the EV arrives in lane 2 its centre is level
    with the last SV's (the same float), with every other SV ahead. Level is not behind:
    the last SV is not ahead of it (merge_slot = S - 1), so the approach is 'between', not
    'after' (docs/design.md §3.5: 'after' every SV; the slot counts the SVs ahead). The
    EV's centre coincides with an SV's, so this is also a collision; approach is defined
    regardless."""
    x = 880.0 + 30 * T  # exactly representable: the tie holds bit for bit at every step
    sv_x = np.column_stack([x + 40.0 * (n_svs - 1 - s) for s in range(n_svs)])
    y = _lane_change(0, 5)
    first = int(np.flatnonzero(np.abs(y - 6.0) <= 0.75)[0])
    assert sv_x[first, -1] == x[first] and np.all(sv_x[first, :-1] > x[first])
    m = compute_metrics(_log(x, y, sv_x=sv_x), CFG)
    assert m["merge_slot"] == n_svs - 1
    assert m["approach"] == "between"
    # the same log with the EV a nanometre behind the last SV: 'after' every SV
    m = compute_metrics(_log(x - 1e-9, y, sv_x=sv_x), CFG)
    assert m["approach"] == "after" and m["merge_slot"] == n_svs
