"""``mcjax estimate`` is honest in every corner (docs/design.md §6): the interval of an
estimate without an event, a probability's interval inside [0, 1], a score undefined in
every episode, the budget as a hard cap, expression errors before any episode.

References: Clopper and Pearson's interval from scipy's beta quantiles, the worst case of
the zero-event bound computed by hand, the episode counts of a budget by hand.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from mcjax.rare.estimate import summarise

MCJAX = [sys.executable, "-m", "mcjax.cli"]


def _cli(*args, **kw):
    return subprocess.run([*MCJAX, *map(str, args)], capture_output=True, text=True, **kw)


# ------------------------------------------------------------------ the interval's corners


@pytest.mark.parametrize("n", [2, 50, 1000])
def test_no_event_of_plain_draws_gives_clopper_pearsons_upper_end(n):
    """Plain MC (every weight 1) without an event: [0, the Clopper-Pearson upper end for 0
    of n], which is the beta(1, n) quantile 0.975 (scipy), never [0, 0]."""
    e = summarise(np.zeros(n), np.zeros(n), 0.5, max_weight=1.0)
    assert (e.p, e.lo) == (0.0, 0.0)
    assert e.hi == pytest.approx(stats.beta.ppf(0.975, 1, n), rel=1e-9)


@pytest.mark.parametrize("alpha, n", [(0.1, 200), (0.25, 40)])
def test_no_event_of_weighted_draws_bounds_p_through_the_weights_bound(alpha, n):
    """Weights <= M = 1/alpha: at p = hi, the failure domain can carry at most M per draw,
    so a draw is an event with probability >= hi / M, and n draws miss it all with
    probability <= (1 - hi / M)^n, which must be 0.025 (by hand) at the bound."""
    rng = np.random.default_rng(1)
    lw = np.log(rng.uniform(0.05, 1 / alpha, n))
    e = summarise(lw, np.zeros(n), 0.5, max_weight=1 / alpha)
    assert e.lo == 0.0 and 0.0 < e.hi <= 1.0
    assert (1 - e.hi * alpha) ** n == pytest.approx(0.025, rel=1e-9)
    # without a bound on the weights only the trivial end holds
    assert summarise(lw, np.zeros(n), 0.5).hi == 1.0


@pytest.mark.parametrize("n, k", [(5, 4), (10, 9), (20, 19)])
def test_a_probabilitys_interval_never_ends_above_one(n, k):
    """k events of n plain draws (p near 1): Hall's interval would end above 1."""
    f = np.zeros(n)
    f[:k] = 1.0
    e = summarise(np.zeros(n), f, 0.5, max_weight=1.0)
    assert e.p == pytest.approx(k / n)
    assert 0.0 <= e.lo <= e.p <= e.hi <= 1.0
    # every draw an event of weight 1: Clopper-Pearson's lower end for n of n
    e = summarise(np.zeros(n), np.ones(n), 0.5, max_weight=1.0)
    assert e.hi == 1.0 and e.lo == pytest.approx(stats.beta.ppf(0.025, n, 1), rel=1e-9)


def test_subset_intervals_never_end_above_one():
    from mcjax.estimation import combine_subset

    runs = [{"p": p, "cov": 0.9, "levels": [{"level": 0, "p_level": p, "chain_factor": 0.0,
                                             "accept": None}],
             "warnings": [], "n_per_level": 50} for p in (0.9, 0.5, 0.97, 0.8)]
    e = combine_subset(runs, 100, 200)
    assert 0.0 <= e["lo"] <= e["p"] <= e["hi"] <= 1.0
    none = combine_subset([{**runs[0], "p": 0.0, "cov": math.inf}], 0, 50)
    assert (none["lo"], none["hi"]) == (0.0, 1.0)


# ------------------------------------------------------------------ end to end

UNDEFINED = """name = "undefined"
planners = ["dmpc"]
episodes = 1
seed = 3
[base]
"scenario.steps" = 5
[estimate]
event = "min_d_sv0 < 1.0"
method = "design"
per_level = 50
batch = 200
budget = 300
max_levels = 3
rel_error = 0.5
"""


@pytest.fixture(scope="module")
def undefined_run(tmp_path_factory):
    """5 steps: SV 0 is never beside the EV, so min_d_sv0 is NaN in every episode; a budget
    of 300 episodes, 50 a level, batches of 200."""
    d = tmp_path_factory.mktemp("undef")
    sw = d / "undefined.toml"
    sw.write_text(UNDEFINED)
    r = _cli("estimate", sw, "--out", d / "out", "--executor", "serial", "--json")
    return d, r


def test_an_undefined_score_is_never_past_the_threshold_and_says_what_to_do(undefined_run):
    d, r = undefined_run
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Traceback" not in r.stderr
    obj = json.loads(next(x for x in r.stdout.splitlines() if x.startswith("{")))
    # the first warning names the cause and what to do, in one line
    w = obj["warnings"][0]
    assert "undefined (NaN) in every episode" in w and "--score" in w and "\n" not in w
    assert not obj["trusted"] and obj["failures"] == 0 and obj["p_hat"] == 0.0
    # the keys for users: the method, the relative half-width (none at p = 0), whether the
    # target was reached (no: the budget ended the run)
    assert (obj["method"], obj["rel_error"], obj["reached"]) == ("design", None, False)
    man = json.loads((d / "out" / "manifest.json").read_text())
    assert man["status"] == "complete"
    # never "reached": every adaptation level's score stayed below the threshold
    assert man["estimate"]["adaptation"][0]["reached"] == [False]
    assert "undefined (NaN)" in r.stdout  # the report's trusted column says why
    assert (d / "out" / "estimate.png").stat().st_size > 5_000


def test_no_event_gives_a_valid_upper_end_on_the_command_line(undefined_run):
    d, r = undefined_run
    obj = json.loads(next(x for x in r.stdout.splitlines() if x.startswith("{")))
    n = obj["estimation_episodes"]
    man = json.loads((d / "out" / "manifest.json").read_text())
    m = 1.0 if not man["estimate"]["results"][0]["proposal"]["thetas"] else 1 / 0.1
    assert obj["ci_low"] == 0.0
    assert obj["ci_high"] == pytest.approx(min(1.0, m * (1 - 0.025 ** (1 / n))), rel=1e-9)


def test_the_budget_is_a_hard_cap(undefined_run):
    """--budget 300 --per-level 50 --batch 200: the adaptation may take 2 levels (100), one
    batch of 200 is left; 3 levels (as half the budget would allow) and a batch is 350."""
    d, r = undefined_run
    obj = json.loads(next(x for x in r.stdout.splitlines() if x.startswith("{")))
    assert obj["episodes"] == obj["adaptation_episodes"] + obj["estimation_episodes"] <= 300
    assert (obj["adaptation_episodes"], obj["estimation_episodes"]) == (100, 200)
    from mcjax.io import load

    assert len(load(d / "out")) == obj["episodes"]


@pytest.mark.parametrize("method, budget, per_level, batch, most", [
    ("design", 300, 50, 200, 2), ("design", 20_000, 500, 500, 10), ("ice", 1000, 100, 100, 5),
    ("design", 250, 50, 50, 2), ("subset-is", 400, 50, 200, 3), ("subset-is", 1000, 100, 100, 4),
])
def test_the_adaptation_leaves_a_batch_and_half_the_budget(method, budget, per_level, batch,
                                                           most):
    """By hand: importance sampling adapts in levels of per_level (subset-is: per_level,
    then 0.9 per_level a level) within min(budget / 2, budget - batch), at most 10 levels."""
    from mcjax.estimation import adaptation_levels, options_from

    o = options_from({"event": "a < 1", "method": method, "budget": budget,
                      "per_level": per_level, "batch": batch}, {})
    assert adaptation_levels(o) == most


def test_subset_is_refuses_a_budget_that_cannot_hold_a_level_and_a_batch():
    from mcjax.estimation import EstimateError, options_from

    with pytest.raises(EstimateError, match="estimate.budget = 240: must be >= 245 with "
                       "method subset-is"):
        options_from({"event": "a < 1", "method": "subset-is", "budget": 240,
                      "per_level": 50, "batch": 150}, {})


# ------------------------------------------------------------------ expressions, typed

BAD = [
    ("failure_cause + 1 > 0", "'failure_cause' is a string: arithmetic needs numbers"),
    ("(1-1)/(2-2) < 1", "divides by '2 - 2', which is 0"),
    ("not " * 5000 + "failed", "more than 10000"),
    ("+".join(["min_d_sv0"] * 11_000) + " > 0", "more than 10000"),
    ("not " * 1500 + "failed", "nested more than 200 deep"),
    ("failure_cause == 3", "'failure_cause' is a string and '3' a number"),
    ("approach in (1, 2)", "'approach' is a string and '1' a number"),
    ("min_d_sv0 / 0 < 1", "divides by '0', which is 0"),
    ("failure_cause < 'a'", "orders strings"),
    ("min_d_sv0 < 1e308 * 10", "is not a finite number"),
    ("failure_cause and min_d_sv0 < 1", "is a string, not a condition"),
    ("abs(planner) < 1", "abs() needs numbers"),
]


def _sweep_of(tmp_path: Path, event: str) -> Path:
    p = tmp_path / "s.toml"
    p.write_text(UNDEFINED.replace('event = "min_d_sv0 < 1.0"', f"event = {json.dumps(event)}"))
    return p


@pytest.mark.parametrize("event, needle", BAD)
def test_expression_errors_are_one_line_before_any_episode(tmp_path, event, needle):
    """Each bad expression is refused by run_estimate before it makes --out (so before
    any episode), with one line naming the problem."""
    from mcjax.config import ConfigError
    from mcjax.estimation import options_from, run_estimate
    from mcjax.sweep import load_sweep

    sw = load_sweep(_sweep_of(tmp_path, event))
    with pytest.raises(ConfigError) as e:
        run_estimate(sw, tmp_path / "out", options_from(sw.estimate, {}), executor="serial",
                     quiet=True)
    assert needle in str(e.value) and "\n" not in str(e.value)
    assert not (tmp_path / "out").exists()


def test_a_string_score_is_refused():
    from mcjax.estimation import EstimateOptions, _columns, _score
    from mcjax.rare.event import EventError, parse_event
    from mcjax.sweep import from_data

    cols = _columns(from_data({"planners": ["dmpc"], "episodes": 1}, "s"), 2)
    o = EstimateOptions(event="min_d_sv0 < 1", score="failure_cause", threshold=1.0,
                        direction="below")
    with pytest.raises(EventError, match="a score is a number"):
        _score(o, parse_event(o.event, cols), cols)


def test_the_command_line_types_the_expression_before_any_episode(tmp_path):
    sw = _sweep_of(tmp_path, "min_d_sv0 < 1")
    r = _cli("estimate", sw, "--out", tmp_path / "o", "--executor", "serial",
             "--event", "failure_cause + 1 > 0")
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and "is a string: arithmetic needs numbers" in r.stderr
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------ what the estimate computes


def _hall_by_root(p: float, sd: float, gamma: float, n: int) -> tuple[float, float]:
    """Hall's (1992) interval by root finding on (E2) itself, g(T) = T + gamma T^2 / 3 +
    gamma^2 T^3 / 27 + gamma / (6 n) = +-z / sqrt(n) (g is increasing), not by its closed
    form: [p - sd T_hi, p - sd T_lo]."""
    from scipy.optimize import brentq

    z = stats.norm.ppf(0.975)

    def g(t):
        return t + gamma * t * t / 3 + gamma * gamma * t ** 3 / 27 + gamma / (6 * n)

    t_hi = brentq(lambda t: g(t) - z / math.sqrt(n), -50, 50, xtol=1e-14)
    t_lo = brentq(lambda t: g(t) + z / math.sqrt(n), -50, 50, xtol=1e-14)
    return p - sd * t_hi, p - sd * t_lo


@pytest.mark.parametrize("gamma, n", [(2.5, 10), (-1.5, 8), (0.8, 400), (4.0, 30)])
def test_halls_interval_solves_its_equation(gamma, n):
    from mcjax.rare.estimate import interval

    want = _hall_by_root(0.3, 0.2, gamma, n)
    assert interval(0.3, 0.2, gamma, n) == pytest.approx(want, rel=1e-9, abs=1e-12)


def test_subset_replicates_interval_is_students_t_on_their_spread():
    """Four replicates (the smallest count that uses their spread): the mean, the sample sd
    (n - 1, Python's statistics.stdev) and Student's t with 3 degrees of freedom (its table
    value) on the log-normal scale, by hand."""
    import statistics

    from mcjax.estimation import combine_subset

    ps = [1e-4, 2.2e-4, 1.5e-4, 0.6e-4]
    runs = [{"p": p, "cov": 0.3, "n_evaluated": 500,
             "levels": [{"level": 0, "p_level": 0.1, "chain_factor": 0.0, "accept": None},
                        {"level": 1, "p_level": p * 10, "chain_factor": 1.0, "accept": 0.5}],
             "warnings": [], "n_per_level": 250} for p in ps]
    e = combine_subset(runs, 100, 2000)
    m = sum(ps) / 4
    cov = statistics.stdev(ps) / (2 * m)
    sl = math.sqrt(math.log(1 + cov * cov))
    t3 = 3.182446305284263  # Student's t, 3 degrees of freedom, 0.975
    assert e["p"] == pytest.approx(m, rel=1e-12)
    assert (e["lo"], e["hi"]) == pytest.approx((m * math.exp(-t3 * sl), m * math.exp(t3 * sl)),
                                               rel=1e-9)
    assert not any(w.startswith("coverage not validated") for w in e["warnings"])
    # three replicates: Au & Beck's c.o.v., sqrt(sum cov_r^2) / R, and the mark
    e3 = combine_subset(runs[:3], 100, 1500)
    m3 = sum(ps[:3]) / 3
    sl3 = math.sqrt(math.log(1 + (math.sqrt(3 * 0.3 ** 2) / 3) ** 2))
    assert e3["hi"] == pytest.approx(m3 * math.exp(stats.norm.ppf(0.975) * sl3), rel=1e-9)
    assert any(w.startswith("coverage not validated: 3 replicates") and "--budget to about 2000"
               in w for w in e3["warnings"])


def test_subset_stops_from_four_replicates_on():
    from mcjax.estimation import subset_done

    assert [subset_done(r, 0.1, 0.2) for r in (1, 3, 4, 5)] == [False, False, True, True]
    assert not subset_done(4, 0.21, 0.2) and subset_done(4, 0.2, 0.2)


def test_a_subset_replicate_starts_exactly_when_the_budget_holds_the_dearest():
    """By hand, n = 50: 50 plain draws, then 45 a level; the dearest replicate so far used
    185 (3 levels)."""
    from mcjax.estimation import subset_next_levels

    runs = [{"n_evaluated": 140}, {"n_evaluated": 185}]
    assert subset_next_levels(185, runs, 50, 10) == 3      # holds it exactly: starts
    assert subset_next_levels(184, runs, 50, 10) == 0      # one short: does not
    assert subset_next_levels(94, [], 50, 10) == 0         # not one MCMC level
    assert subset_next_levels(95, [], 50, 10) == 1
    assert subset_next_levels(10_000, [], 50, 4) == 4      # max_levels


def test_the_estimation_has_the_budget_less_the_adaptation():
    from mcjax.estimation import estimation_budget, options_from

    o = options_from({"event": "a < 1", "budget": 1000, "per_level": 100, "batch": 100}, {})
    assert [estimation_budget(o, u) for u in (0, 100, 500)] == [1000, 900, 500]


def test_subset_simulation_stops_at_a_level_that_ties_the_threshold():
    """margin 0 (exactly the threshold) for z_0 > 0.5, below it otherwise: about 31 % of the
    plain draws tie at the threshold, so the first level's quantile is 0, the failure
    level, and p is the share of plain draws with z_0 > 0.5 (counted by hand)."""
    import jax

    from mcjax.rare.subset import SubsetConfig, subset_simulation

    seen = []

    def evaluate(z):
        seen.append(np.array(z))
        return np.where(z[:, 0] > 0.5, 0.0, z[:, 0] - 0.5)

    res = subset_simulation(jax.random.PRNGKey(4), evaluate, 3, 0.0,
                            SubsetConfig(n_per_level=100, max_levels=4))
    assert len(seen) == 1 and res.reached and len(res.levels) == 1
    assert res.p == pytest.approx(float(np.mean(seen[0][:, 0] > 0.5)), rel=1e-12)


def test_run_until_sizes_its_second_stage_from_the_squared_ratio():
    """Every 20th episode an event (weight 1): the pilot stops at 50 events (1000
    episodes); the second stage is 1.2 n_pilot (rel_pilot / rel_error)^2 rounded up to
    batches, with rel_pilot from Clopper and Pearson's interval for 50 of 1000 (scipy: the
    draws are plain); its events are again every 20th, so it reaches rel_error at once. An
    event-free run spends exactly the budget."""
    from mcjax.rare import MixtureProposal, run_until

    count = {"n": 0}

    def every_20th(z, _lw=None):
        i = np.arange(count["n"], count["n"] + len(z))
        count["n"] += len(z)
        return (i % 20 == 0).astype(float)

    prop = MixtureProposal.nominal(2)
    import jax

    est = run_until(jax.random.PRNGKey(0), prop, every_20th, 0.5, rel_error=0.1,
                    budget=100_000, batch=100)
    p = 50 / 1000
    lo, hi = stats.beta.ppf(0.025, 50, 951), stats.beta.ppf(0.975, 51, 950)
    want = math.ceil(1.2 * 1000 * ((hi - lo) / (2 * p) / 0.1) ** 2 / 100) * 100
    assert est.n == want and est.n_spent == 1000 + want and est.rel_half_width <= 0.1
    none = run_until(jax.random.PRNGKey(0), prop, lambda z, _lw=None: np.zeros(len(z)), 0.5,
                     rel_error=0.1, budget=500, batch=100)
    assert none.n_spent == 500 and none.failures == 0 and 0 < none.hi < 1


@pytest.mark.parametrize("before, now", [({"a": "1"}, {"a": "1", "b": "2"}),
                                          ({"a": "1", "b": "2"}, {"a": "1"})])
def test_resume_refuses_an_input_only_one_side_recorded(before, now):
    """An input present now but absent from the manifest (or the other way round) is a
    change: the check runs over the union of the two key sets, not their intersection."""
    from mcjax.io import OutputError
    from mcjax.study import _check_resume
    from mcjax.sweep import from_data

    sw = from_data({"planners": ["dmpc"], "episodes": 1}, "s")
    old = {"sweep": json.loads(json.dumps(sw.to_dict())), "inputs": before}
    with pytest.raises(OutputError, match="b changed since the run started"):
        _check_resume(old, sw, now, {"traces": False, "format": "parquet"}, "out")
    _check_resume({**old, "inputs": now}, sw, now, {"traces": False, "format": "parquet"},
                  "out")


# ------------------------------------------------------------------ the Python API


def test_the_python_api_checks_like_the_command_line_and_writes_nothing(tmp_path):
    import mcjax
    from mcjax.config import ConfigError

    data = {"planners": ["dmpc"], "episodes": 1, "base": {"scenario.steps": 5}}
    for kw, needle in [({"bugdet": 10}, "estimate.bugdet: unknown option"),
                       ({"budget": 10}, "estimate.budget = 10: must be >= batch = 500"),
                       ({"rel_error": 2.0}, "estimate.rel_error = 2.0: must be in (0, 1)")]:
        with pytest.raises(ConfigError, match=re.escape(needle)):
            mcjax.estimate(data, tmp_path / "o", event="min_d_sv0 < 1", **kw)
    with pytest.raises(ConfigError, match="'failure_cause' is a string"):
        mcjax.estimate(data, tmp_path / "o", event="failure_cause * 2 > 1")
    with pytest.raises(ConfigError, match="--event: required"):
        mcjax.estimate(data, tmp_path / "o")
    assert not (tmp_path / "o").exists()


def test_the_python_api_returns_the_command_lines_result_and_rows(undefined_run, tmp_path,
                                                                  capfd):
    """mcjax.estimate on the same sweep and options is the command line's --json object,
    and its rows are the output's; progress=True draws a bar that ends at the episodes
    used (the budget here)."""
    import mcjax
    from mcjax.io import load

    d, r = undefined_run
    want = json.loads(next(x for x in r.stdout.splitlines() if x.startswith("{")))
    (got,), rows = mcjax.estimate(d / "undefined.toml", tmp_path / "o", executor="serial",
                                  progress=True, quiet=False)
    assert got == want
    assert rows.equals(load(tmp_path / "o")) and len(rows) == got["episodes"]
    err = capfd.readouterr().err
    assert "300/300" in err and "episode" in err


# ------------------------------------------------------------------ --method auto


def test_auto_chooses_splitting_only_where_it_beats_plain_mc_by_the_margin():
    """By hand: plain MC's relative variance (1 - p) / (p B) against splitting's ideal
    L (1 + 0.1 L / kappa) / B, L = ln(1 / p), kappa = -ln(0.9) (the default kill 0.1)."""
    from mcjax.estimation import AUTO_MARGIN, auto_choice, options_from

    o = options_from({"event": "a < 1"}, {})            # budget 20,000, 8 x 100 first draws

    def ratio(p):
        big = math.log(1 / p)
        return ((1 - p) / p) / (big * (1 + 0.1 * big / -math.log(0.9)))

    assert AUTO_MARGIN == 10.0
    # p = 0.015 (DMPC's collisions): ratio 3.1, plain MC; 3e-3: 8.8, plain; 1e-3: 19
    for events, n, want in ((15, 1000, "plain"), (3, 1000, "plain"), (1, 1000, "splitting"),
                            (0, 500, "splitting")):
        method, why = auto_choice(events, n, o)
        assert method == want, (events, n, why)
        if events:
            assert (ratio(events / n) >= AUTO_MARGIN) == (want == "splitting")
    assert ratio(3e-3) < AUTO_MARGIN < ratio(1e-3)
    # no room for splitting's first draws: plain MC, and the reason says why
    small = options_from({"event": "a < 1", "budget": 1000, "batch": 500}, {})
    method, why = auto_choice(0, 500, small)
    assert method == "plain" and "cannot hold" in why


def test_auto_leaves_splitting_out_when_the_budget_cannot_take_it_to_the_pilots_p():
    """By hand: a pilot of 200 without an event bounds p by 1 - 0.025^(1/200) = 0.01827
    (Clopper-Pearson), which the ideal splitting reaches in ceil(ln(1 / 0.01827) / -ln 0.9)
    = 38 iterations of 10 clones: 8 replicates x (100 + 380) = 3,840 episodes after the
    pilot. A budget of 4,040 holds them, 4,039 does not (plain MC, and the reason says so)."""
    from mcjax.estimation import auto_choice, options_from

    def opts(budget):
        return options_from({"event": "a < 1", "budget": budget, "batch": 200}, {})

    assert auto_choice(0, 200, opts(4040))[0] == "splitting"
    method, why = auto_choice(0, 200, opts(4039))
    assert method == "plain" and "3840 episodes" in why and "38 iterations" in why
    # with pilot events: p = 2 / 2000 = 1e-3 needs ceil(6.908 / 0.10536) = 66 iterations,
    # 8 x (100 + 660) = 6,080 after the pilot
    assert auto_choice(2, 2000, opts(8080))[0] == "splitting"
    assert auto_choice(2, 2000, opts(8079))[0] == "plain"


def test_auto_stays_plain_mc_when_the_event_is_not_rare(tmp_path):
    """12 steps, min_d_sv0 < 4.37 (about one plain episode in five): a pilot of 50 chooses
    plain MC, and the estimate is plain MC from every episode it ran: p = events / episodes
    counted from the rows, with the pilot's reason in --json."""
    from mcjax.io import load

    sw = tmp_path / "auto.toml"
    sw.write_text(UNDEFINED.replace('"scenario.steps" = 5', '"scenario.steps" = 12')
                  .replace('method = "design"\n', "")
                  .replace("min_d_sv0 < 1.0", "min_d_sv0 < 4.37")
                  .replace("batch = 200", "batch = 50"))
    r = _cli("estimate", sw, "--out", tmp_path / "o", "--executor", "serial", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    obj = json.loads(next(x for x in r.stdout.splitlines() if x.startswith("{")))
    assert obj["method"] == "plain" and obj["method_reason"].startswith("auto: plain MC")
    df = load(tmp_path / "o")
    k = int((df.min_d_sv0 < 4.37).sum())
    assert (np.exp(df.log_weight) == 1.0).all() and len(df) == obj["episodes"] <= 300
    assert obj["p_hat"] == pytest.approx(k / len(df), rel=1e-12) and obj["failures"] == k
    assert 0 <= obj["ci_low"] < obj["p_hat"] < obj["ci_high"] <= 1


def test_auto_falls_back_to_plain_mc_when_its_splitting_is_not_validated(tmp_path):
    """A pilot of 50 without an event chooses splitting (4 replicates of 10); it stops as
    soon as its interval can no longer be validated, and the rest of the budget of 300 goes to
    plain draws in whole batches of 50. The answer is plain MC from every plain episode run:
    the pilot and the draws after splitting (stage "estimate") and splitting's 4 x 10 first
    draws (split_parent -1), counted from the rows, with Clopper and Pearson's interval from
    scipy; --json counts every episode run, and `mcjax report` recomputes the same answer."""
    from mcjax.io import load

    sw = tmp_path / "fb.toml"
    sw.write_text(UNDEFINED.replace('"scenario.steps" = 5', '"scenario.steps" = 12')
                  .replace('method = "design"\n', "")
                  .replace("min_d_sv0 < 1.0", "min_d_sv0 < 3.9")
                  .replace("batch = 200", "batch = 50\npopulation = 10\nreplicates = 4"))
    r = _cli("estimate", sw, "--out", tmp_path / "o", "--executor", "serial", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    obj = json.loads(next(x for x in r.stdout.splitlines() if x.startswith("{")))
    df = load(tmp_path / "o")
    assert obj["method"] == "plain" and "stopped early" in obj["method_reason"]
    est = df[df.stage == "estimate"]
    first = df[(df.stage == "splitting") & (df.split_parent == -1)]
    assert len(first) == 40 and len(est) % 50 == 0 and len(est) > 50
    assert obj["episodes"] == len(df) and 0 <= 300 - len(df) < 50
    plain = pd.concat([est, first])
    n, k = len(plain), int((plain.min_d_sv0 < 3.9).sum())
    assert obj["failures"] == k and obj["p_hat"] == pytest.approx(k / n, rel=1e-12)
    assert obj["ci_high"] == pytest.approx(stats.beta.ppf(0.975, k + 1, n - k), rel=1e-9)
    lo = stats.beta.ppf(0.025, k, n - k + 1) if k else 0.0
    assert obj["ci_low"] == pytest.approx(lo, rel=1e-9, abs=1e-15)
    rep = _cli("report", tmp_path / "o")
    assert rep.returncode == 0, rep.stderr[-2000:]
    assert f"{obj['p_hat']:.3g} [{obj['ci_low']:.3g}, {obj['ci_high']:.3g}]" in rep.stdout


SHORT = (UNDEFINED.replace('"scenario.steps" = 5', '"scenario.steps" = 12')
         .replace('method = "design"\n', "")
         .replace("min_d_sv0 < 1.0", "min_d_sv0 < 3.5")
         .replace("batch = 200", "batch = 50\npopulation = 20\nreplicates = 4")
         .replace("budget = 300", "budget = 400"))


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """Auto on an event whose splitting levels rise too slowly for its budget, serial."""
    d = tmp_path_factory.mktemp("short")
    (d / "short.toml").write_text(SHORT)
    r = _cli("estimate", d / "short.toml", "--out", d / "o", "--executor", "serial",
             "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    return d, json.loads(next(x for x in r.stdout.splitlines() if x.startswith("{")))


def test_auto_stops_splitting_projected_short_of_its_budget_and_report_replays_it(short_run):
    """Auto's splitting (4 replicates of 20, 350 episodes after a pilot of 50) on an event
    its levels approach too slowly: once ten levels show that even their mean rise cannot
    bring a replicate to the threshold within its share, every replicate stops (the
    recorded levels say so, recomputed here), the rest of the budget goes to plain draws,
    and the replay of its rows (what `mcjax report` recomputes the answer from) stops where
    the run did: the same levels, every replicate stopped; the report gives the same answer."""
    from mcjax.estimation import replay_splitting
    from mcjax.io import load

    d, obj = short_run
    assert obj["method"] == "plain" and "would need about" in obj["method_reason"]
    man = json.loads((d / "o" / "manifest.json").read_text())
    res = man["estimate"]["results"][0]
    so = res["splitting"]["options"]
    assert so["abort_short"] is True and so["budget"] == 350
    share = so["budget"] // 4
    for x in res["splitting"]["replicates"]:
        assert x["aborted"] and len(x["levels"]) >= 10
        lv, kl = x["levels"], x["killed"]
        rise = (lv[-1] - lv[0]) / (len(lv) - 1)
        assert math.ceil((-3.5 - lv[-1]) / rise) * np.mean(kl) > share - x["episodes"]
    df = load(d / "o")
    assert obj["episodes"] == len(df) and len(df[df.stage == "estimate"]) > 50
    x = replay_splitting(man, df, res)
    assert [y.levels for y in x.replicates] == \
        [tuple(y["levels"]) for y in res["splitting"]["replicates"]]
    assert all(y.aborted for y in x.replicates)
    rep = _cli("report", d / "o")
    assert rep.returncode == 0, rep.stderr[-2000:]
    assert f"{obj['p_hat']:.3g} [{obj['ci_low']:.3g}, {obj['ci_high']:.3g}]" in rep.stdout


def test_auto_interrupted_in_its_plain_draws_after_splitting_resumes_to_the_same_answer(
        short_run, tmp_path):
    """The same estimate SIGTERMed once the first batch of plain draws after the stopped
    splitting is written (waited for with a deadline), then resumed: the resume reuses the
    stored rows and ends with the uninterrupted run's rows (inputs, stages and outcomes) and
    answer, exactly."""
    import signal
    import time

    from mcjax.io import load, read_manifest

    d, obj = short_run
    want = load(d / "o")
    est = want[want.stage == "estimate"]
    first_after = int(est.episode.min()) + 50   # the pilot is the first 50 plain draws
    n_after = len(est) - 50
    assert n_after >= 100   # two batches or more: the first written, the next not
    out = tmp_path / "o"
    p = subprocess.Popen([*MCJAX, "estimate", str(d / "short.toml"), "--out", str(out),
                          "--executor", "serial"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 600

    def rows_after() -> int:
        n = 0
        for f in (out / "episodes").glob("planner=*/part-*.parquet"):
            try:
                st = pd.read_parquet(f, columns=["stage", "episode"])
            except Exception:   # a part being written
                continue
            n += int(((st.stage == "estimate") & (st.episode >= first_after)).sum())
        return n

    while time.monotonic() < deadline and p.poll() is None and rows_after() < 50:
        time.sleep(0.05)
    assert p.poll() is None, "the run ended before it could be interrupted"
    p.send_signal(signal.SIGTERM)
    assert p.wait(timeout=120) == 143
    assert read_manifest(out)["status"] == "interrupted"
    r = _cli("estimate", d / "short.toml", "--out", out, "--executor", "serial",
             "--resume", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    got = json.loads(next(x for x in r.stdout.splitlines() if x.startswith("{")))
    assert {k: got[k] for k in ("p_hat", "ci_low", "ci_high", "episodes", "failures",
                                "method", "method_reason")} == \
        {k: obj[k] for k in ("p_hat", "ci_low", "ci_high", "episodes", "failures",
                             "method", "method_reason")}
    a = want.sort_values(["stage", "episode"]).reset_index(drop=True)
    b = load(out).sort_values(["stage", "episode"]).reset_index(drop=True)
    cols = ["point", "planner", "stage", "episode", "z_sha", "min_d_sv0"]
    pd.testing.assert_frame_equal(a[cols], b[cols])


def test_auto_never_chooses_splitting_that_cannot_be_validated():
    """Fewer than 4 replicates are never the validated rule: auto stays plain MC."""
    from mcjax.estimation import auto_choice, options_from

    o = options_from({"event": "a < 1", "replicates": 3}, {})
    method, why = auto_choice(0, 500, o)
    assert method == "plain" and "3 replicates" in why


@pytest.mark.parametrize("n, k", [(1000, 22), (70, 3), (200, 1), (50, 49)])
def test_plain_draws_get_clopper_pearsons_interval_and_no_weight_warning(n, k):
    """Every weight 1 (plain MC): the interval is Clopper and Pearson's for k of n (scipy's
    beta quantiles), which covers at any count, so no 'too few failures' warning."""
    f = np.zeros(n)
    f[:k] = 1.0
    e = summarise(np.zeros(n), f, 0.5, max_weight=1.0)
    assert e.p == pytest.approx(k / n, rel=1e-12)
    assert e.lo == pytest.approx(stats.beta.ppf(0.025, k, n - k + 1), rel=1e-9)
    assert e.hi == pytest.approx(stats.beta.ppf(0.975, k + 1, n - k), rel=1e-9)
    assert e.warnings == ()
    # weighted draws with as few events keep the warning
    lw = np.log(np.full(n, 0.5))
    assert any("failures seen" in w for w in summarise(lw, f, 0.5, max_weight=2.0).warnings)
