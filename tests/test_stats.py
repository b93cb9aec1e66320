"""mcjax.stats against independent references: scipy's Wilson interval, the exact bootstrap
distribution of small samples enumerated by brute force, scipy's percentile bootstrap,
moments pooled by hand from raw samples, and the Table III / IV renderers on a small
dataset whose every number is worked out here."""

import itertools
import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from mcjax.stats import bootstrap_mean_ci, paired, render, table3, table4, wilson


@pytest.mark.parametrize("n", [1, 2, 7, 24, 100, 300, 1000])
def test_wilson_equals_scipy(n):
    for k in sorted({0, 1, n // 3, n // 2, n - 1, n}):
        if not 0 <= k <= n:
            continue
        ref = sps.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        lo, hi = wilson(k, n)
        assert lo == pytest.approx(ref.low, abs=1e-12) and hi == pytest.approx(ref.high, abs=1e-12)


def test_wilson_of_nothing_is_undefined():
    assert all(math.isnan(v) for v in wilson(0, 0))


def _exact_percentile_interval(x, level=0.95):
    """The percentile interval of the exact bootstrap distribution of the mean: every one of
    the n^n equally likely resamples enumerated, its quantiles by the inverse CDF."""
    means = np.array([np.mean(c) for c in itertools.product(x, repeat=len(x))])
    a = (1 - level) / 2
    q = np.quantile(means, [a, 1 - a], method="inverted_cdf")
    return q[0], q[1], means


@pytest.mark.parametrize("x", [[1.0, 2.0, 4.0, 8.0], [0.3, 0.3, 1.7, 2.2, 5.0],
                               [-1.0, 0.0, 0.5, 10.0]])
def test_bootstrap_matches_the_exact_bootstrap_distribution(x):
    """Monte-Carlo vs exact: with B resamples, each end-point is a sample quantile of the
    exact distribution; its error is about sqrt(a(1-a)/B)/f. The tolerance (3 such standard
    errors, in units of the distribution's quantile spacing) is what B = 20000 claims."""
    lo, hi, means = _exact_percentile_interval(x)
    got = bootstrap_mean_ci(x, n_boot=20000, seed=1)
    b, a = 20000, 0.025
    se_p = 3 * math.sqrt(a * (1 - a) / b)  # 3 standard errors in probability
    for q, value in ((a, got[0]), (1 - a, got[1])):
        lo_q, hi_q = np.quantile(means, [max(q - se_p, 0), min(q + se_p, 1)])
        assert lo_q - 1e-12 <= value <= hi_q + 1e-12, (q, value, lo_q, hi_q)
    assert got[0] == pytest.approx(lo, abs=(hi - lo) * 0.05)
    assert got[1] == pytest.approx(hi, abs=(hi - lo) * 0.05)


def test_bootstrap_agrees_with_scipy_percentile_bootstrap():
    rng = np.random.default_rng(5)
    x = rng.gamma(2.0, 1.5, 60)
    ref = sps.bootstrap((x,), np.mean, n_resamples=20000, method="percentile",
                        confidence_level=0.95, random_state=np.random.default_rng(2))
    lo, hi = bootstrap_mean_ci(x, n_boot=20000, seed=3)
    width = ref.confidence_interval.high - ref.confidence_interval.low
    # two Monte-Carlo estimates of the same quantiles: within 5 % of the interval's width
    assert lo == pytest.approx(ref.confidence_interval.low, abs=0.05 * width)
    assert hi == pytest.approx(ref.confidence_interval.high, abs=0.05 * width)
    assert lo < x.mean() < hi


def test_bootstrap_edge_cases():
    assert all(math.isnan(v) for v in bootstrap_mean_ci([]))
    assert bootstrap_mean_ci([3.5]) == (3.5, 3.5)
    assert bootstrap_mean_ci([2.0, 2.0, 2.0]) == (2.0, 2.0)
    assert bootstrap_mean_ci([1.0, np.nan, 3.0], n_boot=4000) == bootstrap_mean_ci(
        [1.0, 3.0], n_boot=4000)


# ----------------------------------------------------------------------------- Table III


def _rows():
    """Two planners on the same 5 episodes; one crashed run (failed), NaN gaps where the EV
    never reached lane 2."""
    p = [dict(episode=e, planner="proposed", success=True, approach="ahead", failure_cause="",
              min_d_sv0=d0, min_d_sv1=d1, max_abs_acc=a, failed=False)
         for e, (d0, d1, a) in enumerate([(4.0, 45.0, 1.2), (4.2, 44.0, 1.3), (3.8, 46.0, 1.1),
                                          (4.1, 45.5, 1.25), (3.9, 44.5, 1.15)])]
    d = [dict(episode=0, planner="dmpc", success=True, approach="ahead", failure_cause="",
              min_d_sv0=0.1, min_d_sv1=44.0, max_abs_acc=2.5, failed=False),
         dict(episode=1, planner="dmpc", success=False, approach="ahead",
              failure_cause="lane_end", min_d_sv0=0.2, min_d_sv1=43.0, max_abs_acc=2.5,
              failed=False),
         dict(episode=2, planner="dmpc", success=False, approach="none",
              failure_cause="not_in_lane2", min_d_sv0=np.nan, min_d_sv1=np.nan,
              max_abs_acc=2.4, failed=False),
         dict(episode=3, planner="dmpc", failed=True, error="RuntimeError: boom"),
         dict(episode=4, planner="dmpc", success=True, approach="between", failure_cause="",
              min_d_sv0=0.3, min_d_sv1=42.0, max_abs_acc=2.5, failed=False)]
    df = pd.DataFrame(p + d)
    df.insert(0, "point", 0)
    return df


def test_table3_counts_and_moments_of_a_known_dataset():
    t = table3(_rows()).set_index("planner")
    d, p = t.loc["dmpc"], t.loc["proposed"]
    assert (p["episodes"], p["failed_runs"], p["success_rate"]) == (5, 0, 1.0)
    # dmpc: 5 episodes, one crashed (a failure, not in the moments), 2 successes
    assert (d["episodes"], d["failed_runs"], d["success_rate"]) == (5, 1, 0.4)
    ref = sps.binomtest(2, 5).proportion_ci(method="wilson")
    assert (d["success_ci_lo"], d["success_ci_hi"]) == pytest.approx((ref.low, ref.high))
    assert (d["ahead"], d["between"], d["after"]) == (1, 1, 0)  # among the successes
    assert (d["fail_collision_sv"], d["fail_lane_end"], d["fail_not_in_lane2"]) == (0, 1, 1)
    # gaps over the non-crashed episodes where defined: 0.1, 0.2, 0.3
    assert d["min_d_sv0_mean"] == pytest.approx(0.2)
    assert d["min_d_sv0_std"] == pytest.approx(0.1)  # sample std (ddof = 1)
    assert d["max_abs_acc_mean"] == pytest.approx((2.5 + 2.5 + 2.4 + 2.5) / 4)
    assert p["min_d_sv1_mean"] == pytest.approx(45.0)
    assert p["min_d_sv1_std"] == pytest.approx(np.std([45, 44, 46, 45.5, 44.5], ddof=1))
    lo, hi = d["min_d_sv0_ci_lo"], d["min_d_sv0_ci_hi"]
    assert 0.1 <= lo <= 0.2 <= hi <= 0.3


def test_table3_uses_every_sv_column_present():
    df = _rows()
    df["min_d_sv2"] = 7.0
    t = table3(df)
    assert "min_d_sv2_mean" in t and (t["min_d_sv2_mean"] == 7.0).all()
    assert "min d_sv2 mean±std" in render(t, "markdown", "3")


def test_table3_markdown_and_latex_show_the_numbers():
    t = table3(_rows())
    md = render(t, "markdown", "3").splitlines()
    assert md[0].startswith("| point | planner | success (95% CI) |")
    dm = next(r for r in md if "| dmpc |" in r)
    ref = sps.binomtest(2, 5).proportion_ci(method="wilson")
    assert f"40.0% [{100 * ref.low:.1f}, {100 * ref.high:.1f}]" in dm
    assert "| 1 | 1 | 0 | 0 / 1 / 1 |" in dm
    assert "0.200 ± 0.100" in dm
    tex = render(t, "latex", "3")
    assert tex.startswith("\\begin{tabular}") and "0.200 $\\pm$ 0.100" in tex
    assert "40.0\\%" in tex


def test_table3_of_a_run_where_every_episode_crashed():
    df = pd.DataFrame([{"point": 0, "planner": "dmpc", "episode": e, "failed": True,
                        "error": "x"} for e in range(3)])
    t = table3(df).iloc[0]
    assert (t["episodes"], t["failed_runs"], t["success_rate"]) == (3, 3, 0.0)


# ----------------------------------------------------------------------------- Table IV


def test_table4_pools_the_per_step_times_exactly():
    """Per-episode mean/std of the step times (population std, as the timing metric
    stores them) pooled into the mean/std of all steps of all episodes."""
    rng = np.random.default_rng(9)
    steps = {e: rng.gamma(2.0, 0.5, n) for e, n in enumerate((40, 40, 17, 51))}
    rows = []
    for e, x in steps.items():
        rows.append({"point": 0, "planner": "proposed", "episode": e, "failed": False,
                     "steps": len(x), "nmpc_failures": e % 2,
                     "step_ms_mean": x.mean(), "step_ms_std": x.std(),
                     "nmpc_ms_mean": 0.9 * x.mean(), "nmpc_ms_std": 0.9 * x.std(),
                     "decision_ms_mean": 0.1 * x.mean(), "decision_ms_std": 0.1 * x.std()})
        rows.append({**rows[-1], "planner": "dmpc", "step_ms_mean": 2 * x.mean(),
                     "step_ms_std": 2 * x.std()})
    t = table4(pd.DataFrame(rows)).set_index("planner")
    allx = np.concatenate(list(steps.values()))
    assert t.loc["proposed", "step_ms_mean"] == pytest.approx(allx.mean(), rel=1e-12)
    assert t.loc["proposed", "step_ms_std"] == pytest.approx(allx.std(), rel=1e-10)
    assert t.loc["dmpc", "step_ms_std"] == pytest.approx(2 * allx.std(), rel=1e-10)
    assert t.loc["proposed", "nmpc_failure_rate"] == pytest.approx(2 / allx.size)
    assert t.loc["dmpc", "ratio_to_proposed"] == pytest.approx(2.0)
    md = render(t.reset_index(), "markdown", "4")
    assert f"{allx.mean():.2f} ± {allx.std():.2f}" in md and "| 2.00 |" in md


def test_table4_decision_and_nmpc_columns_are_each_their_own():
    """Table IV's decision and NMPC columns, each against the mean/std of its own raw step
    times pooled by hand, in the frame and in the rendered table's column of that name. The
    two parts are drawn from distributions an order of magnitude apart (decision ~0.2 ms,
    NMPC ~5 ms, as in the paper's Table IV), so swapping them cannot go unnoticed."""
    rng = np.random.default_rng(17)
    dec = {e: rng.gamma(4.0, 0.05, n) for e, n in enumerate((40, 33, 51))}
    mpc = {e: rng.gamma(3.0, 1.7, len(dec[e])) for e in dec}
    rows = [{"point": 0, "planner": "proposed", "episode": e, "failed": False,
             "steps": len(dec[e]), "nmpc_failures": 0,
             "decision_ms_mean": dec[e].mean(), "decision_ms_std": dec[e].std(),
             "nmpc_ms_mean": mpc[e].mean(), "nmpc_ms_std": mpc[e].std(),
             "step_ms_mean": (dec[e] + mpc[e]).mean(), "step_ms_std": (dec[e] + mpc[e]).std()}
            for e in dec]
    t = table4(pd.DataFrame(rows)).iloc[0]
    all_dec, all_mpc = np.concatenate(list(dec.values())), np.concatenate(list(mpc.values()))
    assert all_mpc.mean() > 10 * all_dec.mean()  # the premise: the columns look different
    assert t["decision_ms_mean"] == pytest.approx(all_dec.mean(), rel=1e-12)
    assert t["decision_ms_std"] == pytest.approx(all_dec.std(), rel=1e-10)
    assert t["nmpc_ms_mean"] == pytest.approx(all_mpc.mean(), rel=1e-12)
    assert t["nmpc_ms_std"] == pytest.approx(all_mpc.std(), rel=1e-10)
    assert t["step_ms_mean"] == pytest.approx((all_dec + all_mpc).mean(), rel=1e-12)
    head, _, body = render(table4(pd.DataFrame(rows)), "markdown", "4").splitlines()
    cells = dict(zip([c.strip() for c in head.strip("|").split("|")],
                     [c.strip() for c in body.strip("|").split("|")], strict=True))
    assert cells["decision ms"] == f"{all_dec.mean():.3f} ± {all_dec.std():.3f}"
    assert cells["NMPC ms"] == f"{all_mpc.mean():.2f} ± {all_mpc.std():.2f}"


def test_table4_iterations_and_episodes_without_per_step_spread():
    """The NMPC iteration mean per planner (one decimal in the table); an output without
    the per-episode std columns pools the episode means alone (within-episode spread 0)."""
    rows = [{"point": 0, "planner": "dmpc", "episode": e, "failed": False, "steps": 10,
             "nmpc_failures": 0, "step_ms_mean": m, "nmpc_ms_mean": m, "decision_ms_mean": 0.1,
             "nmpc_iter_mean": it} for e, (m, it) in enumerate([(1.0, 4.0), (3.0, 7.5)])]
    t = table4(pd.DataFrame(rows)).iloc[0]
    assert t["nmpc_iter_mean"] == pytest.approx(5.75)
    assert t["step_ms_mean"] == pytest.approx(2.0) and t["step_ms_std"] == pytest.approx(1.0)
    md = render(table4(pd.DataFrame(rows)), "markdown", "4")
    assert "| 5.8 |" in md  # 5.75 to one decimal


def test_rendered_tables_name_each_sweep_point_by_its_parameters():
    """A grid column ("decision.d_min_m") labels its point "0 (d_min_m=0.5)" in Tables III
    and IV; the failure header reads as documented."""
    df = _rows()
    df["decision.d_min_m"] = 0.5
    t3 = table3(df)
    assert "decision.d_min_m" in t3.columns
    md3 = render(t3, "markdown", "3")
    assert "| failures (SV / lane end / not in lane 2) |" in md3.splitlines()[0]
    assert all(ln.startswith("| 0 (d_min_m=0.5) | ") for ln in md3.splitlines()[2:])
    rows = [{"point": 0, "planner": "dmpc", "episode": 0, "failed": False, "steps": 5,
             "nmpc_failures": 0, "step_ms_mean": 1.0, "step_ms_std": 0.0,
             "nmpc_ms_mean": 1.0, "nmpc_ms_std": 0.0, "decision_ms_mean": 0.1,
             "decision_ms_std": 0.0, "decision.d_min_m": 0.5}]
    md4 = render(table4(pd.DataFrame(rows)), "markdown", "4")
    assert md4.splitlines()[2].startswith("| 0 (d_min_m=0.5) | dmpc |")


# ----------------------------------------------------------------------------- paired


def test_paired_differences_on_common_episodes():
    t = paired(_rows(), "proposed", "dmpc").iloc[0]
    assert t["episodes"] == 4 and t["excluded"] == 1  # dmpc crashed in episode 3
    # successes: proposed every episode; dmpc episodes 0 and 4
    assert t["proposed_only_success"] == 2 and t["dmpc_only_success"] == 0
    want = np.array([4.0 - 0.1, 4.2 - 0.2, 3.9 - 0.3])  # episode 2: dmpc NaN, dropped
    assert t["min_d_sv0_diff_mean"] == pytest.approx(want.mean())
    assert t["min_d_sv0_n"] == 3
    exact_lo, exact_hi, _ = _exact_percentile_interval(list(want))
    assert t["min_d_sv0_diff_ci_lo"] == pytest.approx(exact_lo, abs=0.05)
    assert t["min_d_sv0_diff_ci_hi"] == pytest.approx(exact_hi, abs=0.05)
