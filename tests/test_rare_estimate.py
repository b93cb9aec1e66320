"""``mcjax estimate`` and the random inputs as data (docs/design.md §6).

References: the plain traffic phase (keys, validated elsewhere) for the z path; pandas and
numpy for the event expressions and the weighted estimate; an uninterrupted run for a
resumed one.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest

from mcjax.config import ConfigError
from mcjax.estimation import ESTIMATE_BASE, EstimateError, options_from
from mcjax.io import load, read_manifest
from mcjax.rare.event import EventError, parse_event, score_of
from mcjax.sweep import from_data
from mcjax.traffic.phase import (
    TrafficSpec,
    input_layout,
    standard_inputs,
    traffic_batch,
    traffic_batch_z,
)

MCJAX = [sys.executable, "-m", "mcjax.cli"]


def _leaves(t):
    return [np.asarray(a, float) for a in jax.tree_util.tree_leaves(t)]


def _cfg(base):
    return from_data({"planners": ["dmpc"], "episodes": 1, "base": base}).points()[0].config


@pytest.mark.parametrize("base, tol", [
    ({}, 0.0),                                                     # the default scenario
    ({"estimation.initial": "sampled", "estimation.initial_size": 7}, 0.0),
    ({"scenario.random.sv_x_m": {"dist": "uniform", "lo": -6.0, "hi": 6.0},
      "scenario.random.sv_v_mps": {"dist": "normal", "mean": 0.0, "std": 2.0, "lo": -5.0,
                                   "hi": 5.0},
      "scenario.random.min_gap_m": 5.0}, 1e-9),
])
def test_traffic_from_standard_inputs_is_the_plain_traffic(base, tol):
    """z = Phi^-1(u) of plain episodes gives their traffic back: bit for bit for the SV
    samples and a sampled I_0, to rounding for truncated-normal initial states."""
    cfg = _cfg(base)
    idx = np.arange(30)
    plain = traffic_batch(cfg, idx)
    z = standard_inputs(cfg, idx)
    assert z.shape == (30, input_layout(TrafficSpec.from_config(cfg)).d)
    again = traffic_batch_z(cfg, z)
    for a, b in zip(_leaves(plain), _leaves(again), strict=True):
        assert np.max(np.abs(a - b), initial=0.0) <= tol


def test_input_layout_and_a_shift_move_the_right_sample():
    """Raising one SV's input at one step raises that step's sample (the inverse CDF is
    monotone) and leaves every earlier step as it was."""
    cfg = _cfg({})
    lay = input_layout(TrafficSpec.from_config(cfg))
    assert lay.d == cfg.scenario.steps * cfg.scenario.n_svs and lay.init_set == lay.states == 0
    z = standard_inputs(cfg, [5])
    k, s = 30, 1
    z2 = z.copy()
    z2[0, lay.sv_index()[k, s]] += 3.0
    a, b = traffic_batch_z(cfg, z), traffic_batch_z(cfg, z2)
    np.testing.assert_array_equal(a.sv_a[0, :k], b.sv_a[0, :k])
    assert b.sv_a[0, k, s] >= a.sv_a[0, k, s]
    assert not np.array_equal(a.sv_x[0, k + 1:], b.sv_x[0, k + 1:])


def test_z_of_the_wrong_size_is_one_line():
    cfg = _cfg({})
    with pytest.raises(ConfigError, match=r"z: shape \(2, 3\), expected \[episodes, 102\]"):
        traffic_batch_z(cfg, np.zeros((2, 3)))


# ------------------------------------------------------------------ events


ROWS = pd.DataFrame({
    "failure_cause": ["collision_sv", "", "lane_end", "collision_sv"],
    "min_d_sv0": [0.1, 2.0, np.nan, 0.7], "min_d_sv1": [5.0, 0.3, 1.0, 0.2],
    "success": [False, True, False, False]})
COLS = list(ROWS.columns) + ["planner"]


@pytest.mark.parametrize("expr, truth", [
    ('failure_cause == "collision_sv"', ROWS.failure_cause == "collision_sv"),
    ("min_d_sv0 < 0.5", ROWS.min_d_sv0 < 0.5),
    ("min_d_sv0 < 0.5 or min_d_sv1 < 0.5", (ROWS.min_d_sv0 < 0.5) | (ROWS.min_d_sv1 < 0.5)),
    ("not success and min_d_sv1 <= 1.0", ~ROWS.success & (ROWS.min_d_sv1 <= 1.0)),
    ('failure_cause in ("collision_sv", "lane_end")',
     ROWS.failure_cause.isin(["collision_sv", "lane_end"])),
    ("0.0 < min_d_sv1 - 0.1 < 0.5", (ROWS.min_d_sv1 - 0.1 > 0) & (ROWS.min_d_sv1 - 0.1 < 0.5)),
    ("abs(min_d_sv0 - 1) > 0.5", (ROWS.min_d_sv0 - 1).abs() > 0.5),
])
def test_events_agree_with_pandas(expr, truth):
    got = parse_event(expr, COLS).evaluate(ROWS)
    np.testing.assert_array_equal(got, truth.to_numpy(bool))


@pytest.mark.parametrize("expr, needle", [
    ("min_dsv0 < 1", "'min_dsv0' is not a column"),
    ("__import__('os').system('true')", "the only calls allowed are abs"),
    ("success.real", "Attribute is not allowed"),
    ("min_d_sv0 <", "not an expression"),
    ("failure_cause in failure_cause", "'in' needs a list of constants"),
    ("", "an expression over the row's columns is required"),
    ("[x for x in (1,)]", "ListComp is not allowed"),
])
def test_bad_events_are_one_line(expr, needle):
    with pytest.raises(EventError) as e:
        parse_event(expr, COLS)
    assert needle in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("expr, want", [
    ("min_d_sv0 < 0.5", ("min_d_sv0", 0.5, "below")),
    ("0.5 > min_d_sv0", ("min_d_sv0", 0.5, "below")),
    ("min_d_sv1 >= -2", ("min_d_sv1", -2.0, "above")),
    ('failure_cause == "collision_sv"', None),
    ("min(min_d_sv0, min_d_sv1) < 0.2", ("min(min_d_sv0, min_d_sv1)", 0.2, "below")),
    ("min_d_sv0 < 0.5 or min_d_sv1 < 0.5", None),
])
def test_score_inferred_from_a_one_comparison_event(expr, want):
    s = score_of(parse_event(expr, COLS))
    assert (None if s is None else (s.text, s.threshold, s.direction)) == want


def test_a_score_expression_skips_undefined_values():
    from mcjax.rare.event import parse_score

    s = parse_score("min(min_d_sv0, min_d_sv1)", COLS, 0.5, "below")
    np.testing.assert_array_equal(s.raw(ROWS), np.fmin(ROWS.min_d_sv0, ROWS.min_d_sv1))
    np.testing.assert_array_equal(s.values(ROWS), -np.array([0.1, 0.3, 1.0, 0.2]))


@pytest.mark.parametrize("table, given, needle", [
    ({}, {}, "--event: required"),
    ({"event": "x", "rel_error": 1.5}, {}, "estimate.rel_error = 1.5: must be in (0, 1)"),
    ({"event": "x", "bugdet": 10}, {}, "estimate.bugdet: unknown option"),
    ({"event": "x", "method": "ice"}, {"budget": 10},
     "estimate.budget = 10: must be >= per_level + batch"),
    ({"event": "x"}, {"budget": 10}, "estimate.budget = 10: must be >= batch = 500"),
    ({"event": "x", "alpha": "0.1"}, {}, "estimate.alpha = '0.1': must be a number"),
    ({"event": "x", "method": "mc"}, {}, "estimate.method = 'mc'"),
])
def test_bad_options_are_one_line(table, given, needle):
    with pytest.raises(EstimateError) as e:
        options_from(table, given)
    assert needle in str(e.value)


def test_command_line_options_win_over_the_sweep_table():
    o = options_from({"event": "a < 1", "budget": 5000, "alpha": 0.2}, {"budget": 3000,
                                                                        "alpha": None})
    assert (o.event, o.budget, o.alpha) == ("a < 1", 3000, 0.2)


# ------------------------------------------------------------------ end to end

SMALL = """name = "tiny"
planners = {planners}
episodes = 1
seed = 3
[base]
"scenario.steps" = 12
[estimate]
event = "min_d_sv0 < 4.37"
method = "design"
per_level = 50
batch = 50
budget = 250
max_levels = 3
rel_error = 0.5
"""


def _sweep(tmp_path: Path, planners='["dmpc"]') -> Path:
    p = tmp_path / "tiny.toml"
    p.write_text(SMALL.format(planners=planners))
    return p


def _estimate(args, **kw):
    return subprocess.run([*MCJAX, "estimate", *map(str, args)], capture_output=True,
                          text=True, **kw)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("est")
    sw = _sweep(d, '["dmpc", "rmpc"]')
    r = _estimate([sw, "--out", d / "out", "--executor", "serial", "--json"])
    assert r.returncode == 0, r.stderr[-2000:]
    return d, sw, r


def test_estimate_json_rows_and_manifest(tiny_run):
    d, _, r = tiny_run
    objs = [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]
    assert [o["planner"] for o in objs] == ["dmpc", "rmpc"]
    for o in objs:
        for k in ("point", "planner", "p_hat", "ci_low", "ci_high", "rel_half_width",
                  "episodes", "failures", "ess", "gain_vs_mc"):
            assert k in o
        assert o["ci_low"] <= o["p_hat"] <= o["ci_high"]
    df = load(d / "out")
    assert {"stage", "level", "log_weight", "z_sha"} <= set(df.columns)
    man = read_manifest(d / "out")
    assert man["kind"] == "estimate" and man["status"] == "complete"
    assert (d / "out" / "estimate.png").stat().st_size > 10_000
    seen = {}
    for o, res in zip(objs, man["estimate"]["results"], strict=True):
        g = df[(df.planner == o["planner"])]
        assert len(g) == o["episodes"]  # every episode used has its row
        est = g[g.stage == "estimate"].sort_values("episode").iloc[-res["estimate"]["n"]:]
        # p_hat recomputed from the rows alone: mean of w 1_event
        y = np.exp(est.log_weight) * (est.min_d_sv0 < 4.37)
        assert o["p_hat"] == pytest.approx(float(y.mean()), rel=1e-12)
        assert (np.exp(g.log_weight) <= 1 / 0.1 * (1 + 1e-12)).all()
        assert (y > 0).sum() == o["failures"]
        seen[o["planner"]] = (o["failures"], np.ptp(est.log_weight))
        assert (g[g.stage == "adapt"].episode < ESTIMATE_BASE).all()
    # the fixture really sees weighted events: DMPC's estimate has events, of weights that
    # are not all 1 (a proposal moved off the nominal law)
    assert seen["dmpc"][0] > 0 and seen["dmpc"][1] > 0.1, seen
    # common random numbers: the estimation draws are the same for both planners
    e = df[df.stage == "estimate"]
    a = e[e.planner == "dmpc"].set_index("episode").z_sha
    b = e[e.planner == "rmpc"].set_index("episode").z_sha
    common = a.index.intersection(b.index)
    assert len(common) >= 50 and (a[common] == b[common]).all()


def test_report_weights_estimate_rows_and_plain_tables_refuse_them(tiny_run):
    d, _, _ = tiny_run
    r = subprocess.run([*MCJAX, "report", str(d / "out")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "p_hat (95% CI)" in r.stdout and "| 0 | dmpc |" in r.stdout
    r = subprocess.run([*MCJAX, "report", str(d / "out"), "--table", "4"], capture_output=True,
                       text=True)
    assert r.returncode == 2 and "importance-weighted" in r.stderr
    from mcjax.stats import table3

    with pytest.raises(ConfigError, match="importance-weighted"):
        table3(load(d / "out"))


def _interrupt_then_resume(sw: Path, out: Path, *flags: str) -> None:
    """A serial estimate SIGTERMed once 3 parts are written (waited for with a deadline),
    then resumed on the process pool: the interrupted run exits 143 with an interrupted
    manifest, and the resume reuses stored rows."""
    p = subprocess.Popen([*MCJAX, "estimate", str(sw), "--out", str(out), "--executor",
                          "serial", *flags], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and p.poll() is None:
        if len(list((out / "episodes").glob("planner=*/part-*.parquet"))) >= 3:
            break
        time.sleep(0.05)
    assert p.poll() is None, "the run ended before it could be interrupted"
    p.send_signal(signal.SIGTERM)
    assert p.wait(timeout=120) == 143
    assert read_manifest(out)["status"] == "interrupted"
    r = _estimate([sw, "--out", out, "--executor", "process", "--workers", "2", *flags,
                   "--resume"])
    assert r.returncode == 0, r.stderr[-2000:]
    assert "from the rows" in r.stderr


def test_an_interrupted_estimate_resumes_to_the_uninterrupted_result(tiny_run, tmp_path):
    """SIGTERM in the middle, then --resume on the process pool: the stored rows are reused
    (their inputs checked by digest) and the result is the uninterrupted serial run's,
    exactly."""
    d, sw, _ = tiny_run
    out = tmp_path / "out"
    _interrupt_then_resume(sw, out, "--json")
    want = read_manifest(d / "out")["estimate"]["results"]
    got = read_manifest(out)["estimate"]["results"]
    assert [g["estimate"] for g in got] == [w["estimate"] for w in want]
    a, b = load(d / "out"), load(out)
    cols = ["point", "planner", "episode", "z_sha", "log_weight", "min_d_sv0"]
    pd.testing.assert_frame_equal(a[cols], b[cols])


def test_resume_with_other_options_is_refused(tiny_run, tmp_path):
    d, sw, _ = tiny_run
    r = _estimate([sw, "--out", d / "out", "--resume", "--alpha", "0.2"])
    assert r.returncode == 2 and "estimate options differ" in r.stderr


@pytest.mark.parametrize("args, needle", [
    (["--event", "min_d_sv9 < 1"], "'min_d_sv9' is not a column"),
    (["--event", 'failure_cause == "collision_sv"'], "--score: required"),
    (["--event", 'failure_cause == "collision_sv"', "--score", "min_d_sv0"],
     "--threshold: required"),
    (["--rel-error", "0"], "estimate.rel_error = 0.0"),
])
def test_bad_estimate_commands_are_one_line_and_write_nothing(tmp_path, args, needle):
    sw = _sweep(tmp_path)
    r = _estimate([sw, "--out", tmp_path / "o", "--executor", "serial", *args])
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr and r.stderr.count("\n") == 1
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------ subset simulation

SUBSET = """name = "tiny_subset"
planners = ["dmpc"]
episodes = 1
seed = 3
[base]
"scenario.steps" = 12
[estimate]
event = "min_d_sv0 < 4.34"
method = "subset"
per_level = 50
batch = 50
budget = 200
max_levels = 3
rel_error = 0.5
"""


@pytest.fixture(scope="module")
def subset_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("sus")
    sw = d / "tiny_subset.toml"
    sw.write_text(SUBSET)
    r = _estimate([sw, "--out", d / "out", "--executor", "serial", "--json"])
    assert r.returncode == 0, r.stderr[-2000:]
    return d, sw, r


def _subset_by_hand(m: np.ndarray, ev: np.ndarray, n: int, max_levels: int):
    """Subset simulation's bookkeeping redone from one replicate's rows in episode order
    (margins m: the score's distance past its threshold, > 0 in the event ev): level 0 is
    the first n rows; every level's seeds are its population's n/10 most critical states;
    each later call of n/10 rows holds one candidate per chain, which replaces the chain's
    state iff its margin reaches the level's threshold (the midpoint of the n/10-th and
    n/10+1-th largest margins); the last level is the one whose threshold reaches the
    event. Each state's lineage is the level-0 row it descends from (a chain's states all
    descend from its seed). Returns (p, level of each row, rows used, lineages per level,
    lineages of the last level's events, whether the event was reached)."""
    nc, ns = n // 10, 10
    pop_m, pop_e, pop_r = m[:n], ev[:n], np.arange(n)
    lineages = []
    level = np.zeros(len(m), int)
    at, log_p = n, 0.0
    for lev in range(max_levels + 1):
        order = np.argsort(-pop_m, kind="stable")
        gamma = 0.5 * (pop_m[order[nc - 1]] + pop_m[order[nc]])
        lineages.append(len(set(pop_r.tolist())))
        if gamma >= 0 or lev == max_levels:  # the level's quantile reaches the event
            return (np.exp(log_p) * pop_e.mean(), level, at, lineages,
                    len(set(pop_r[pop_e].tolist())), bool(gamma >= 0))
        log_p += np.log(0.1)
        seed_r = pop_r[order[:nc]]
        cur_m, cur_e = pop_m[order[:nc]].copy(), pop_e[order[:nc]].copy()
        states_m, states_e = [cur_m.copy()], [cur_e.copy()]
        for _ in range(1, ns):
            cm, ce = m[at:at + nc], ev[at:at + nc]
            level[at:at + nc] = lev + 1
            ok = cm >= gamma
            cur_m, cur_e = np.where(ok, cm, cur_m), np.where(ok, ce, cur_e)
            states_m.append(cur_m.copy())
            states_e.append(cur_e.copy())
            at += nc
        pop_m, pop_e = np.concatenate(states_m), np.concatenate(states_e)
        pop_r = np.tile(seed_r, ns)
    raise AssertionError("unreachable")


def test_subset_estimate_is_subset_simulation_of_its_rows(subset_run):
    """The estimate, its levels and its failure count redone by hand from the rows: level 0
    is plain, the chains move by the level thresholds, p = 0.1^levels x the event's share of
    the last population, replicates averaged."""
    d, _, r = subset_run
    objs = [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]
    (o,) = objs
    for k in ("point", "planner", "p_hat", "ci_low", "ci_high", "rel_half_width",
              "episodes", "failures", "ess", "gain_vs_mc"):
        assert k in o
    assert o["ci_low"] < o["p_hat"] < o["ci_high"] and o["p_hat"] > 0
    df = load(d / "out").sort_values("episode")
    assert (df.stage == "subset").all() and df.log_weight.isna().all()
    assert len(df) == o["episodes"] and df.episode.tolist() == list(range(len(df)))
    man = read_manifest(d / "out")
    (res,) = man["estimate"]["results"]
    m = 4.34 - df.min_d_sv0.to_numpy(float)
    ev = m > 0
    at, ps = 0, []
    for x in res["subset"]:
        p, level, used, lineages, fail_lineages, reached = _subset_by_hand(
            m[at:], ev[at:], 50, x["max_levels"])
        assert df.level.to_numpy()[at:at + used].tolist() == level[:used].tolist()
        assert x["p"] == pytest.approx(p, rel=1e-12)
        assert [lv["lineages"] for lv in x["levels"]] == lineages
        assert x["failure_lineages"] == fail_lineages
        ps.append(p)  # every replicate counts, one the budget ended below the event too
        at += used
    assert at == len(df)
    assert o["p_hat"] == pytest.approx(np.mean(ps), rel=1e-12)
    assert o["failures"] == int(ev.sum())
    assert len(res["subset"]) >= 1 and len(res["subset"][0]["levels"]) >= 2  # MCMC ran


def test_a_replicate_the_budget_ends_below_the_event_still_counts(subset_run):
    """The tiny estimate's budget ends its second replicate one level before the event; that
    replicate's p (its level probabilities times the event's share of its last population)
    still counts in the mean, redone by hand from the rows, and its "stopped below the
    threshold" is a note, not a warning; `mcjax report`'s replay of the rows agrees."""
    d, _, r = subset_run
    out = d / "out"
    o = json.loads(r.stdout.splitlines()[-1])
    man = read_manifest(out)
    (res,) = man["estimate"]["results"]
    first, cut = res["subset"]
    cap = man["estimate"]["options"]["max_levels"]
    assert first["reached"] and not first["budget_cut"]
    assert not cut["reached"] and cut["budget_cut"] and cut["max_levels"] < cap
    assert res["estimate"]["budget_ended"] == [1]
    df = load(out).sort_values("episode")
    m = 4.34 - df.min_d_sv0.to_numpy(float)
    p0, _, used, _, _, reached = _subset_by_hand(m, m > 0, 50, first["max_levels"])
    p1, _, used1, _, _, reached1 = _subset_by_hand(m[used:], m[used:] > 0, 50,
                                                   cut["max_levels"])
    assert reached and not reached1 and used + used1 == len(df) == o["episodes"]
    assert o["p_hat"] == pytest.approx((p0 + p1) / 2, rel=1e-12)
    assert not any("stopped after" in w for w in res["estimate"]["warnings"])
    assert "the budget ended replicate 1 below the threshold" in r.stderr + r.stdout
    rep = subprocess.run([*MCJAX, "report", str(out)], capture_output=True, text=True)
    assert rep.returncode == 0, rep.stderr
    line = next(x for x in rep.stdout.splitlines() if x.startswith("| 0 | dmpc |"))
    assert f"| {o['p_hat']:.3g} [{o['ci_low']:.3g}, {o['ci_high']:.3g}] |" in line
    assert "stopped after" not in line


def test_a_replicate_starts_only_if_the_budget_holds_the_dearest_so_far(tmp_path):
    """Replicates of this case cost 95 or 140 episodes; after three (95, 140, 95) a budget of
    450 leaves 120: enough for the last one's cost, not for the dearest, so no fourth
    starts (it could only run a truncated level)."""
    sw = tmp_path / "s.toml"
    sw.write_text(SUBSET)
    out = tmp_path / "out"
    r = _estimate([sw, "--out", out, "--executor", "serial", "--budget", "450"])
    assert r.returncode == 0, r.stderr[-2000:]
    (res,) = read_manifest(out)["estimate"]["results"]
    assert [x["n_evaluated"] for x in res["subset"]] == [95, 140, 95]
    assert res["episodes"] == 330 == len(load(out))


def test_subset_report_replays_the_rows(subset_run):
    d, _, r = subset_run
    o = next(json.loads(line) for line in r.stdout.splitlines() if line.startswith("{"))
    rep = subprocess.run([*MCJAX, "report", str(d / "out")], capture_output=True, text=True)
    assert rep.returncode == 0, rep.stderr
    line = next(x for x in rep.stdout.splitlines() if x.startswith("| 0 | dmpc |"))
    assert f"{o['p_hat']:.3g} [{o['ci_low']:.3g}, {o['ci_high']:.3g}]" in line
    assert "no weights" in line
    assert (d / "out" / "estimate.png").stat().st_size > 10_000


def test_subset_margin_is_exactly_the_event():
    """Subset simulation's level function: the event's rows at or above the threshold,
    every other row strictly below, undefined scores the least critical."""
    from mcjax.estimation import subset_margin
    from mcjax.rare.event import parse_score

    df = pd.DataFrame({"a": [0.1, 0.6, np.nan, 0.4, 0.5], "b": [1, 0, 0, 1, 0]})
    ev = parse_event("b == 1", df.columns)
    sc = parse_score("a", df.columns, 0.5, "below")
    m = subset_margin(sc, ev, df)
    thr = sc.oriented_threshold
    assert (m[[0, 3]] >= thr).all() and (m[[1, 2, 4]] < thr).all()
    assert m[2] == m.min()
    assert m[1] == pytest.approx(-0.6) and m[0] == pytest.approx(-0.1)


@pytest.mark.slow  # the fast resume test is importance sampling's; the replay of subset
# rows is checked fast by test_subset_report_replays_the_rows
def test_an_interrupted_subset_estimate_resumes_to_the_uninterrupted_result(subset_run,
                                                                          tmp_path):
    d, sw, _ = subset_run
    out = tmp_path / "out"
    _interrupt_then_resume(sw, out)
    want = read_manifest(d / "out")["estimate"]["results"]
    got = read_manifest(out)["estimate"]["results"]
    assert [g["estimate"] for g in got] == [w["estimate"] for w in want]
    cols = ["episode", "z_sha", "level", "min_d_sv0"]
    pd.testing.assert_frame_equal(load(d / "out")[cols].sort_values("episode").reset_index(
        drop=True), load(out)[cols].sort_values("episode").reset_index(drop=True))


def test_every_method_is_a_command_line_choice_and_subset_levels_are_checked():
    import mcjax.cli
    from mcjax.estimation import METHODS

    opt = next(p for p in mcjax.cli.estimate_cmd.params if p.name == "method")
    assert tuple(opt.type.choices) == METHODS
    for method in ("subset", "subset-is"):
        with pytest.raises(EstimateError, match=r"estimate.per_level = 55: must be a multiple "
                                                 "of 10"):
            options_from({"event": "a < 1", "method": method, "per_level": 55}, {})
    assert options_from({"event": "a < 1", "method": "design", "per_level": 55}, {}).per_level \
        == 55


def test_a_corrupt_estimate_part_is_set_aside_and_recomputed_on_resume(subset_run, tmp_path):
    """A flipped byte in a stored part: report refuses it in one line; --resume moves it to
    quarantine/ and recomputes its episodes (their inputs follow from the seed and the rows
    before them), so the estimate is the untouched run's."""
    import shutil

    d, sw, _ = subset_run
    out = tmp_path / "out"
    shutil.copytree(d / "out", out)
    (part,) = list((out / "episodes").glob("planner=*/*.parquet"))
    b = bytearray(part.read_bytes())
    b[len(b) // 2] ^= 0x10
    part.write_bytes(bytes(b))
    rep = subprocess.run([*MCJAX, "report", str(out)], capture_output=True, text=True)
    assert rep.returncode == 2 and "fails its checksum" in rep.stderr
    assert rep.stderr.count("\n") == 1
    r = _estimate([sw, "--out", out, "--executor", "serial", "--resume"])
    assert r.returncode == 0, r.stderr[-2000:]
    assert list((out / "quarantine").rglob("*.parquet"))
    want = read_manifest(d / "out")["estimate"]["results"]
    got = read_manifest(out)["estimate"]["results"]
    assert [g["estimate"] for g in got] == [w["estimate"] for w in want]
    assert len(load(out)) == len(load(d / "out"))


@pytest.mark.slow  # the lock is OutputDir's, which test_reliability checks for mcjax run
def test_a_second_estimate_or_run_into_a_running_estimate_is_refused(subset_run, tmp_path):
    """While an estimate holds --out, another estimate (--resume or --overwrite) and a plain
    run are refused in one line naming the holder; the first (long: replicates up to a
    budget of 20,000) is then stopped and keeps its own manifest and rows."""
    _, sw, _ = subset_run
    out = tmp_path / "out"
    first = subprocess.Popen([*MCJAX, "estimate", str(sw), "--out", str(out), "--executor",
                              "serial", "--quiet", "--budget", "20000", "--rel-error", "0.01"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lock = out / ".mcjax.lock"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and first.poll() is None and not (
            lock.exists() and lock.read_text()):
        time.sleep(0.05)
    assert first.poll() is None, "the first estimate ended before the check"
    same = ["--budget", "20000", "--rel-error", "0.01"]
    for cmd, flags in (("estimate", ["--resume", *same]), ("estimate", ["--overwrite"]),
                       ("run", ["--overwrite"])):
        r = subprocess.run([*MCJAX, cmd, str(sw), "--out", str(out), *flags, "--executor",
                            "serial"], capture_output=True, text=True, timeout=300)
        assert r.returncode == 2 and "in use" in r.stderr and f"pid {first.pid}" in r.stderr
        assert r.stderr.count("\n") == 1, r.stderr
    assert first.poll() is None, "the first estimate ended before it was stopped"
    first.send_signal(signal.SIGTERM)
    assert first.wait(timeout=120) == 143
    man = read_manifest(out)
    assert man["kind"] == "estimate" and man["status"] == "interrupted"
    assert man["estimate"]["options"]["budget"] == 20000


@pytest.mark.parametrize("where", [".", "..", "link"])
def test_an_estimate_never_writes_into_a_folder_it_did_not_make(tmp_path, where):
    """--out naming the working folder, its parent, or a symlink to a folder of the user's:
    refused in one line before any episode, and nothing in them changes."""
    sw = _sweep(tmp_path)
    user = tmp_path / "mine" / "work"
    user.mkdir(parents=True)
    (user / "notes.txt").write_text("keep")
    (user.parent / "data.csv").write_text("1,2\n")
    out = where
    if where == "link":
        (tmp_path / "link").symlink_to(user)
        out = str(tmp_path / "link")
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    r = _estimate([sw, "--out", out, "--executor", "serial"], cwd=user)
    assert r.returncode == 2 and "mcjax never writes into it" in r.stderr
    assert r.stderr.count("\n") == 1, r.stderr
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before
    assert (user / "notes.txt").read_text() == "keep"


def test_an_axis_mixture_estimate_runs_end_to_end(tmp_path):
    """--method axes through mcjax estimate: the adapted mixture (one component per input and
    sign with block_steps 1) is the manifest's proposal, and p_hat is the rows' mean of
    w 1_event."""
    sw = _sweep(tmp_path)
    out = tmp_path / "out"
    r = _estimate([sw, "--out", out, "--executor", "serial", "--method", "axes",
                   "--block-steps", "1", "--json"])
    assert r.returncode == 0, r.stderr[-2000:]
    (o,) = [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]
    (res,) = read_manifest(out)["estimate"]["results"]
    lay = input_layout(TrafficSpec.from_config(_cfg({"scenario.steps": 12})))
    labels = res["proposal"]["labels"]
    assert len(labels) == 2 * lay.steps * lay.n_svs and {lb[-1] for lb in labels} == {"+", "-"}
    df = load(out)
    est = df[df.stage == "estimate"].sort_values("episode").iloc[-res["estimate"]["n"]:]
    y = np.exp(est.log_weight) * (est.min_d_sv0 < 4.37)
    assert o["p_hat"] == pytest.approx(float(y.mean()), rel=1e-12)
    assert o["episodes"] == len(df)


def test_the_replay_recovers_every_subset_rows_inputs(subset_run):
    """replay_subset: the inputs it recovers hash to the digest each row stored, every row is
    replayed once, and the result is the manifest's."""
    import hashlib

    from mcjax.estimation import replay_subset

    d, _, _ = subset_run
    man = read_manifest(d / "out")
    (res,) = man["estimate"]["results"]
    df = load(d / "out")
    out, rows, z, runs = replay_subset(man, df, res)
    sha = [hashlib.sha256(np.ascontiguousarray(v, "<f8").tobytes()).hexdigest()[:16]
           for v in z]
    assert sha == rows["z_sha"].tolist()
    assert sorted(rows["episode"]) == sorted(df["episode"])
    assert out["p"] == pytest.approx(res["estimate"]["p"], rel=1e-12)
    assert runs[-1]["rows"].stop == len(rows)
