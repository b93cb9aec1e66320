"""``mcjax estimate --method splitting``: adaptive multilevel splitting along the episode's
time with the planner in the loop (docs/design.md §6.7).

References: the running score computed by hand from an episode's log (the bumper and box
gaps of its first k states), the input layout's positions by hand, and the estimate
recomputed from the stored rows alone by the estimator's definition: each replicate's kill
counts are the clones of each iteration, its final population the episodes whose maximum
running score lies above its last level, p = prod (1 - K_i / N) x their share in the event.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

MCJAX = [sys.executable, "-m", "mcjax.cli"]
_THR = -5.529  # the oriented threshold of the fixture's event

SWEEP = """name = "split"
planners = ["dmpc"]
episodes = 1
seed = 3
[base]
"scenario.steps" = 8
[estimate]
event = "min_box_sv0 < 5.529"
method = "splitting"
population = 50
kill = 0.1
replicates = 4
time_scaled = true
budget = 2000
rel_error = 0.5
"""


def _cli(*args, **kw):
    return subprocess.run([*MCJAX, *map(str, args)], capture_output=True, text=True, **kw)


# ------------------------------------------------------------------ the pieces, by hand


def _episode(steps=8, index=0):
    from mcjax.config import load_config
    from mcjax.episode import run_episode
    from mcjax.traffic.phase import episode_slice, traffic_batch

    cfg = load_config(None, {"scenario.steps": steps})
    tr = episode_slice(traffic_batch(cfg, [index]), 0)
    return cfg, run_episode(cfg, "dmpc", tr)


def test_prefix_metrics_are_the_metrics_of_the_first_states():
    """Entry k: the log up to state k + 1. The box gap to SV 0 over states 0..k+1, by hand
    from the log's positions (axis-aligned boxes), and the last entry the whole episode's."""
    from mcjax.metrics import prefix_metrics

    cfg, res = _episode()
    log, veh = res.log, cfg.vehicle
    pm = prefix_metrics(log, cfg)
    assert len(pm) == len(log.ev) - 1
    dx = np.abs(log.ev[:, 0] - log.sv_x[:, 0]) - veh.length_m
    dy = np.abs(log.ev[:, 1] - log.sv_y[:, 0]) - veh.width_m
    box = np.hypot(np.maximum(dx, 0), np.maximum(dy, 0))
    for k, m in enumerate(pm):
        assert m["min_box_sv0"] == pytest.approx(box[:k + 2].min(), abs=1e-9)
    for c, v in res.metrics.items():   # the last prefix is the whole episode
        if "_ms" not in c:
            assert pm[-1][c] == v or (v != v and pm[-1][c] != pm[-1][c]), c


def test_the_anticipated_gap_by_hand():
    """An EV ahead of SV 0 in its lane, SV 0 closing at 2 m/s with the gap 5 m, then 3 m
    at 0 m/s, then the EV behind SV 1 closing at 1 m/s: gap - 1 s x closing speed."""
    from mcjax.config import load_config
    from mcjax.metrics import EpisodeLog, min_d, min_dpred

    cfg = load_config(None, {"metrics.anticipation_s": 1.0})
    length = cfg.vehicle.length_m
    y = cfg.scenario.lane_center_m(1)
    ev = np.array([[100.0, y, 0.0, 20.0, 0.0], [120.0, y, 0.0, 20.0, 0.0],
                   [140.0, y, 0.0, 20.0, 0.0]])
    sv_x = np.array([[100.0 - length - 5.0, 200.0], [120.0 - length - 3.0, 220.0],
                     [140.0 - length - 4.0, 140.0 + length + 6.0]])
    sv_v = np.array([[22.0, 20.0], [20.0, 20.0], [19.0, 19.0]])
    log = EpisodeLog(0.2, ev, sv_x, sv_v, np.full((3, 2), y))
    # SV 0 behind: 5 - 2, 3 - 0, 4 - 0 (opening at -1 m/s); SV 1 ahead: 100 - l at equal
    # speeds twice, then 6 - 1 (the EV at 20 m/s closing on it at 19)
    want0 = min(5.0 - 2.0, 3.0, 4.0)
    want1 = min(100.0 - length - 0.0, 100.0 - length, 6.0 - 1.0)
    got = min_dpred(log, cfg)
    assert got == pytest.approx([want0, want1])
    assert (got <= min_d(log, cfg) + 1e-12).all()
    none = min_dpred(log, load_config(None, {"metrics.anticipation_s": 0.0}))
    assert none == pytest.approx(min_d(log, cfg))


def test_the_running_margin_is_the_score_so_far_below_the_threshold_and_the_event_last():
    from mcjax.estimation import running_margin
    from mcjax.rare.event import parse_event, parse_score

    cols = ["min_d_sv0", "failed"]
    event = parse_event("min_d_sv0 < 0.5", cols)
    score = parse_score("min_d_sv0", cols, 0.5, "below")
    prefixes = [{"min_d_sv0": v} for v in (math.nan, 2.0, 0.4, 0.3)]
    row = {"min_d_sv0": 0.3, "failed": False}
    m = running_margin(score, event, row, prefixes, 4)
    # oriented: -gap; kept below -0.5 before the last step, by -0.5 - d / (1 + (x - x0) / d)
    # past x0 = -0.5 - d, d = 1e-3; the last: the event's
    d = 1e-3
    assert np.isnan(m[0]) and m[1] == -2.0 and m[3] == -0.3
    assert m[2] == pytest.approx(-0.5 - d / (1 + (-0.4 + 0.5 + d) / d), rel=1e-12)
    assert m[2] < -0.5 and np.nanmax(m) >= -0.5
    # an episode outside the event never reaches the threshold, even if a prefix did
    m = running_margin(score, event, {"min_d_sv0": 0.6, "failed": False},
                       [{"min_d_sv0": 0.45}, {"min_d_sv0": 0.3}, {"min_d_sv0": 0.1}] * 2, 4)
    assert np.nanmax(m) < -0.5 and m[-1] == -0.6
    assert m[0] < m[1] < m[2] < -0.5          # past the threshold, still ranked
    # a failed episode (no prefixes): NaN until its last entry, which is its row's
    m = running_margin(score, event, {"min_d_sv0": math.nan, "failed": True}, None, 4)
    assert np.isnan(m).all()


def test_the_split_layout_puts_step_k_of_every_sv_in_row_k_and_the_initial_inputs_in_row_0():
    from mcjax.estimation import split_shape, split_to_flat
    from mcjax.traffic.phase import InputLayout

    lay = InputLayout(steps=5, n_svs=2, init_set=4, states=0)
    steps, dk, sv = split_shape(lay)
    assert (steps, dk, sv) == (5, 6, 2)
    z3 = np.arange(2 * steps * dk, dtype=float).reshape(2, steps, dk)
    flat = split_to_flat(z3, sv)
    assert flat.shape == (2, lay.d)
    idx = lay.sv_index()
    for k in range(steps):
        for s in range(sv):
            assert (flat[:, idx[k, s]] == z3[:, k, s]).all()
    assert (flat[:, steps * sv:] == z3[:, 0, sv:]).all()


def test_prefix_check_counts_a_clone_whose_past_differs_from_its_parents():
    from mcjax.estimation import prefix_check

    base = {"point": 0, "planner": "p", "stage": "splitting", "split_replicate": 0}
    rows = [{**base, "split_episode": 0, "split_parent": -1, "split_branch_step": -1,
             "split_score": [1.0, 2.0, 3.0]},
            {**base, "split_episode": 1, "split_parent": 0, "split_branch_step": 1,
             "split_score": [1.0, 2.0, 0.0]},       # the same up to step 1: fine
            {**base, "split_episode": 2, "split_parent": 0, "split_branch_step": 1,
             "split_score": [1.0, 2.5, 3.0]}]       # differs at step 1 <= its branch step
    assert prefix_check(pd.DataFrame(rows), {"point": 0, "planner": "p"}) == (2, 1)


def test_bad_splitting_options_are_one_line():
    from mcjax.estimation import EstimateError, options_from

    for table, needle in (({"kill": 1.5}, "estimate.kill = 1.5"),
                          ({"kill": 0.001, "population": 100}, "estimate.kill = 0.001"),
                          ({"population": 1}, "estimate.population = 1"),
                          ({"replicates": 0}, "estimate.replicates = 0"),
                          ({"method": "splitting", "budget": 1000, "population": 500,
                            "replicates": 4}, "estimate.budget = 1000: must be >= 2000"),
                          ({"time_scaled": "yes"}, "estimate.time_scaled = 'yes'")):
        with pytest.raises(EstimateError, match=needle.replace(".", r"\.")):
            options_from({"event": "a < 1", **table}, {})


# ------------------------------------------------------------------ end to end


def _scale_by_hand(s: np.ndarray) -> np.ndarray:
    """The pilot's time scale, one step at a time: the sample standard deviation of what
    the running margin still rises from step t on, plus 1e-9 of the largest."""
    q = []
    for t in range(s.shape[1]):
        rise = [np.nanmax(np.where(np.isnan(row[t:]), -np.inf, row[t:])) - row[t]
                for row in s if np.isfinite(row[t])]
        q.append(np.std(rise, ddof=1) if len(rise) > 1 else 0.0)
    q = np.asarray(q)
    return q + 1e-9 * q.max()


def _by_definition(df: pd.DataFrame, n: int, thr: float, levels_of, scale=None
                   ) -> list[float]:
    """Each replicate's p from its rows: K_i = its clones of iteration i, the final
    population = its episodes whose max running margin (scaled: (m - thr) / scale, against
    0) exceeds the last level."""
    out = []
    if scale is not None:
        thr = 0.0
    for r, g in df[df["split_replicate"] >= 0].groupby("split_replicate"):
        s = np.stack([np.asarray(v, float) for v in g["split_score"]])
        if scale is not None:
            s = (s - _THR) / scale
        mx = np.where(np.isnan(s), -np.inf, s).max(axis=1)
        kills = g["level"].value_counts().sort_index()
        kills = kills[kills.index > 0].to_numpy()
        levels, extinct = levels_of(int(r))
        if extinct:  # its last level killed all N (all tied): p = 0
            assert len(kills) == len(levels) - 1 and (mx <= levels[-1]).sum() >= n
            out.append(0.0)
            continue
        assert len(kills) == len(levels)
        final = mx > levels[-1] if len(levels) else np.ones(len(g), bool)
        assert final.sum() == n
        out.append(float(np.prod(1 - kills / n) * np.mean(mx[final] >= thr)))
    return out


@pytest.fixture(scope="module")
def split_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("split")
    (d / "s.toml").write_text(SWEEP)
    r = _cli("estimate", d / "s.toml", "--out", d / "o", "--executor", "serial", "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    obj = json.loads(next(x for x in r.stdout.splitlines() if x.startswith("{")))
    return d, r, obj


def test_a_splitting_estimate_is_its_definition_computed_from_its_rows(split_run):
    from scipy import stats

    from mcjax.io import load, read_manifest

    d, r, obj = split_run
    df = load(d / "o")
    man = read_manifest(d / "o")
    res = man["estimate"]["results"][0]
    reps = res["splitting"]["replicates"]
    assert obj["method"] == "splitting" and len(reps) == 4
    # a time-scaled interval is never the validated rule, and says so
    assert not obj["trusted"] and any("time-scaled" in w for w in obj["warnings"])
    assert set(df["stage"]) == {"splitting"} and len(df) == obj["episodes"] <= 2000
    pilot = df[df["split_replicate"] == -1]
    assert len(pilot) == 50 and (pilot["split_parent"] == -1).all()
    scale = np.asarray(res["splitting"]["diagnostics"]["time_scale"])
    hand = _scale_by_hand(np.stack([np.asarray(v, float) for v in pilot["split_score"]]))
    assert scale == pytest.approx(hand, rel=1e-9, abs=1e-15)
    ps = _by_definition(df, 50, _THR, lambda i: (reps[i]["levels"], reps[i]["extinct"]),
                        scale)
    assert obj["p_hat"] == pytest.approx(np.mean(ps), rel=1e-12)
    # Cox's interval for a log-normal mean over the 4 replicates, by hand
    assert min(ps) > 0
    lg = np.log(ps)
    m, s2 = lg.mean(), lg.var(ddof=1)
    half = stats.t.ppf(0.975, 3) * math.sqrt(s2 / 4 + s2 ** 2 / 6)
    lo, hi = math.exp(m + s2 / 2 - half), math.exp(m + s2 / 2 + half)
    assert obj["ci_low"] == pytest.approx(min(lo, np.mean(ps)), rel=1e-9)
    assert obj["ci_high"] == pytest.approx(min(1.0, max(hi, np.mean(ps))), rel=1e-9)
    # the events counted are the rows in the event
    rep_rows = df[df["split_replicate"] >= 0]
    assert obj["failures"] == int((rep_rows["min_box_sv0"] < 5.529).sum())
    # each clone kept its parent's past: the same margins up to its branch step
    assert res["splitting"]["clones_prefix_differs"] == 0
    assert res["splitting"]["clones_checked"] == int((df["split_parent"] >= 0).sum()) > 0
    # and the report, recomputed from the rows, says the same
    rep = _cli("report", d / "o")
    assert rep.returncode == 0, rep.stderr
    assert f"{obj['p_hat']:.3g} [{obj['ci_low']:.3g}, {obj['ci_high']:.3g}]" in rep.stdout


def test_splitting_keeps_every_planner_on_the_same_first_draws():
    from mcjax.estimation import options_from, splitting_options

    o = options_from({"event": "a < 1", "method": "splitting", "population": 50,
                      "replicates": 4, "budget": 1000}, {})
    a, b = splitting_options(o, 3, 0), splitting_options(o, 3, 1)
    assert a == splitting_options(o, 3, 0) and a.seed != b.seed
    assert (a.n, a.k, a.replicates, a.budget) == (50, 0.1, 4, 1000)


@pytest.mark.slow
def test_an_interrupted_splitting_estimate_resumes_on_the_pool_to_the_same_result(split_run,
                                                                                  tmp_path):
    """SIGTERM once 3 parts are written (serial), then --resume on the process pool: the
    stored rows are reused (their inputs and genealogy checked) and the estimate, its
    replicates and its rows are the uninterrupted serial run's, exactly."""
    from test_rare_estimate import _interrupt_then_resume

    from mcjax.io import load, read_manifest

    d, _, _ = split_run
    out = tmp_path / "o"
    _interrupt_then_resume(d / "s.toml", out)
    want = read_manifest(d / "o")["estimate"]["results"][0]
    got = read_manifest(out)["estimate"]["results"][0]
    assert got["estimate"] == want["estimate"]
    assert got["splitting"]["replicates"] == want["splitting"]["replicates"]
    cols = ["point", "planner", "episode", "z_sha", "split_replicate", "split_parent",
            "split_branch_step", "min_box_sv0"]
    pd.testing.assert_frame_equal(load(d / "o")[cols], load(out)[cols])


def test_every_split_column_is_reserved_and_written():
    """The genealogy columns a splitting row carries are the reserved ones (a metric cannot
    return them), and each row of the estimate has them."""
    from mcjax.metrics import WEIGHT_COLUMNS, column_clash

    split = {"split_replicate", "split_episode", "split_parent", "split_branch_step",
             "split_root", "split_score"}
    assert split <= set(WEIGHT_COLUMNS) and all(column_clash(c) for c in split)


def test_only_the_metrics_the_score_and_event_read_run_on_every_prefix():
    """Built-in columns map to their metric (a per-SV column to its stem's, a mapping's
    key to the metric that returns it), keys and bookkeeping to none; a column that may be
    a user metric's key keeps every metric."""
    from mcjax.metrics import BUILTIN, metrics_of_columns

    assert metrics_of_columns(["min_d_sv0", "failure_cause", "point", "failed"],
                              BUILTIN) == ("outcome", "min_d")
    assert metrics_of_columns(["min_dpred_sv1"], BUILTIN) == ("min_dpred",)
    assert metrics_of_columns(["min_d_sv0", "mine"], (*BUILTIN, "other")) == \
        (*BUILTIN, "other")
    assert metrics_of_columns(["mine_sv1"], (*BUILTIN, "mine")) == ("mine",)
