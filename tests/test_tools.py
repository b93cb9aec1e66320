"""The paths around the engine: an exception inside an episode, `mcjax traffic`, the
benchmarks in smoke mode, the figures and the analysis/ scripts on a tiny run (each writes
its file, and the file has the expected rows or panels)."""

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import load_analysis

import mcjax
from mcjax.config import Config
from mcjax.stats import table3
from mcjax.study import run_study
from mcjax.sweep import from_data
from mcjax.traffic.phase import traffic_batch

ROOT = Path(__file__).resolve().parent.parent


def _run(*args, timeout=300):
    return subprocess.run([sys.executable, *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def _mcjax(*args, timeout=300):
    return _run("-m", "mcjax.cli", *args, timeout=timeout)


TINY = {"name": "tiny", "planners": ["proposed", "dmpc"], "episodes": 2, "seed": 4,
        "base": {"scenario": {"steps": 5}}}


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny") / "out"
    run_study(from_data(TINY), d, executor="serial", quiet=True, traces=True)
    return d


def test_an_exception_inside_an_episode_is_that_episodes_failure(tmp_path, monkeypatch):
    import mcjax.episode as episode

    real = episode.run_episode

    def flaky(cfg, planner, traffic, *a, **kw):
        if planner == "dmpc" and traffic.sv_a[0, 1] == bad_first_acc:
            raise FloatingPointError("solver blew up")
        return real(cfg, planner, traffic, *a, **kw)

    cfg = Config().replace(**{"scenario.steps": 5, "run.seed": 4})
    bad_first_acc = traffic_batch(cfg, [1], ["zero"]).sv_a[0, 0, 1]  # episode 1's traffic
    monkeypatch.setattr(episode, "run_episode", flaky)
    df = run_study(from_data(TINY), tmp_path / "o", executor="serial", quiet=True)
    bad = df[df["failed"]]
    assert list(zip(bad["planner"], bad["episode"], strict=True)) == [("dmpc", 1)]
    assert bad["error"].iloc[0].startswith("FloatingPointError: solver blew up")
    assert len(df) == 4 and df.loc[~df["failed"], "success"].notna().all()
    t = table3(df).set_index("planner")
    assert t.loc["dmpc", "failed_runs"] == 1 and t.loc["proposed", "failed_runs"] == 0


def test_mcjax_traffic_summarises_the_traffic_phase():
    r = _mcjax("traffic", "--episodes", "64", "--set", "scenario.steps=6")
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert out.startswith("traffic: 64 episodes x 6 steps, 2 SVs, seed 0")
    b = traffic_batch(Config().replace(**{"scenario.steps": 6}), np.arange(64))
    v_end = b.sv_v[:, -1, 1]
    assert f"SV1: final speed {v_end.mean():6.2f} ± {v_end.std():.2f} m/s" in out
    for pol in ("estimated", "zero", "worst_case"):
        assert f"occupancy {pol:>10}" in out


def test_bench_step_smoke():
    r = _mcjax("bench", "step", "--episodes", "1", "--planner", "dmpc", "--json", "--set",
               "scenario.steps=3")
    assert r.returncode == 0, r.stderr
    fig = json.loads(r.stdout.strip().splitlines()[-1])
    assert fig["dmpc"]["steps"] == 3 and fig["dmpc"]["total_ms"]["median"] > 0
    # compiled and interpreted side by side, on the same steps
    assert fig["dmpc (interpreted)"]["steps"] == 3
    assert fig["dmpc"]["interpreted_vs_compiled"] > 0
    assert "interpreted/compiled" in r.stdout


def test_bench_sweep_smoke():
    r = _mcjax("bench", "sweep", "--episodes", "1", "--steps", "3", "--no-dask", "--json")
    assert r.returncode == 0, r.stderr
    fig = json.loads(r.stdout.strip().splitlines()[-1])
    assert fig["process_1"]["episodes"] == 3 and fig["speedup_2_workers"] > 0


def _svg_text(path: Path) -> str:
    text = path.read_text()
    assert text.lstrip().startswith("<?xml") and "<svg" in text
    return text


def test_summary_figure_has_a_panel_per_gap_and_the_success_rates(tiny_run, tmp_path):
    from mcjax.plots import summary_figure

    df = mcjax.load(tiny_run)
    summary_figure(df, tmp_path / "s.svg")
    text = _svg_text(tmp_path / "s.svg")
    for label in ("min d(EV, SV0) [m]", "min d(EV, SV1) [m]", "max |a| [m/s²]"):
        assert label in text
    for p in ("proposed", "dmpc"):
        rate = df.loc[df["planner"] == p, "success"].mean()
        assert f"{p}: {100 * rate:.0f}%" in text
    assert "(4 episodes)" in text


def test_episode_plot_panels(tiny_run, tmp_path):
    r = _run("analysis/episodes.py", tiny_run, "--episode", "1", "--planner", "dmpc", "--out",
             tmp_path / "e.svg")
    assert r.returncode == 0, r.stderr
    text = _svg_text(tmp_path / "e.svg")
    for label in ("v [m/s]", "a [m/s²]", "y [m]", "δ [rad]", "dmpc, episode 1"):
        assert label in text
    r = _run("analysis/episodes.py", tiny_run, "--episode", "7")
    assert r.returncode != 0 and "no trace of episode 7" in r.stderr


def test_analysis_tables_print_a_row_per_planner(tiny_run):
    df = mcjax.load(tiny_run)
    for script in ("analysis/table3.py", "analysis/table4.py"):
        r = _run(script, tiny_run)
        assert r.returncode == 0, r.stderr
        rows = [ln for ln in r.stdout.splitlines() if ln.startswith("| 0 |")]
        assert [ln.split("|")[2].strip() for ln in rows] == ["dmpc", "proposed"]
    r = _run("analysis/table3.py", tiny_run, "--format", "csv")
    t = pd.read_csv(pd.io.common.StringIO(r.stdout))
    assert list(t["episodes"]) == [2, 2]
    assert list(t["success_rate"]) == [df[df["planner"] == p]["success"].mean()
                                       for p in ("dmpc", "proposed")]


def test_convergence_figure(tmp_path):
    sw = from_data({"name": "conv", "planners": ["proposed"], "episodes": 2, "seed": 0,
                    "base": {"scenario": {"steps": 4}, "estimation": {"initial": "sampled"}},
                    "grid": {"estimation.initial_size": [4, 64]}})
    run_study(sw, tmp_path / "o", executor="serial", quiet=True)
    r = _run("analysis/convergence.py", tmp_path / "o", "--out", tmp_path / "c.svg")
    assert r.returncode == 0, r.stderr
    text = _svg_text(tmp_path / "c.svg")
    for label in ("min d(EV, SV0) [m]", "min d(EV, SV1) [m]", "max |a| [m/s²]",
                  "|I_0| (initial information-set size)"):
        assert label in text
    r = _run("analysis/convergence.py", tmp_path / "o")
    assert r.returncode == 0 and (tmp_path / "o" / "convergence.png").is_file()
    assert (tmp_path / "o" / "convergence.pdf").is_file()


def test_reproduction_page_from_three_tiny_runs(tmp_path):
    dirs = {}
    for v in ("code", "reference", "paper"):
        sw = from_data({"name": "t3", "planners": ["proposed", "dmpc", "rmpc"], "episodes": 2,
                        "seed": 0, "base": {"variant": v, "scenario": {"steps": 5}}})
        run_study(sw, tmp_path / v, executor="serial", quiet=True)
        dirs[v] = tmp_path / v
    page = tmp_path / "r.md"
    r = _run("analysis/reproduction.py", "--code", dirs["code"], "--reference",
             dirs["reference"], "--paper", dirs["paper"], "--out", page)
    assert r.returncode == 0, r.stderr
    text = page.read_text()
    assert text.startswith("# Reproduction of Table III")
    rows = [ln for ln in text.splitlines() if ln.startswith("| ") and " mcjax `" in ln]
    assert len(rows) == 9  # 3 planners x 3 variants
    assert sum(ln.startswith(f"| {p} | paper |") for p in ("proposed", "dmpc", "rmpc")
               for ln in text.splitlines()) == 3
    assert "## RMPC's gaps under every definition" in text and "## DMPC's failures" in text
    r = _run("analysis/reproduction.py", "--code", dirs["paper"], "--reference",
             dirs["reference"], "--paper", dirs["paper"], "--out", tmp_path / "x.md")
    assert r.returncode != 0 and "ran variant 'paper'" in r.stderr
    assert not (tmp_path / "x.md").exists()


def test_studies_page_from_tiny_runs(tmp_path):
    """analysis/studies.py on a tiny proposed + ia-bmpc run (used for all three inputs):
    a comparison row per planner and scenario with counts read from the data, the figures
    drawn, and an unfinished run refused without writing the page."""
    sw = from_data({"name": "s", "planners": ["proposed", "ia-bmpc"], "episodes": 2,
                    "seed": 0, "base": {"scenario": {"steps": 5}}})
    d = tmp_path / "o"
    df = run_study(sw, d, executor="serial", quiet=True, traces=True)
    page = tmp_path / "docs" / "s.md"
    r = _run("analysis/studies.py", "--section5b", d, "--default", d, "--dense", d, "--out", page)
    assert r.returncode == 0, r.stderr
    text = page.read_text()
    assert text.startswith("# Studies: IA-BMPC")
    for planner in ("proposed", "ia-bmpc"):
        g = df[df["planner"] == planner]
        rows = [ln for ln in text.splitlines() if ln.startswith(f"| {planner} | ")]
        assert len(rows) == 2  # Section V-B and the default scenario
        cells = rows[0].split(" | ")
        assert f"{int(g['nmpc_failures'].sum())} / {int(g['steps'].sum())}" in cells
        assert cells[1].startswith(f"{100 * g['success'].mean():.1f}%")
    figs = sorted(p.name for p in (page.parent / "figures").glob("*.png"))
    assert len(figs) == 6 and all(f"(figures/{f})" in text for f in figs)
    assert all((page.parent / "figures" / f).read_bytes()[:4] == b"\x89PNG" for f in figs)
    m = json.loads((d / "manifest.json").read_text())
    m["status"] = "interrupted"
    (d / "manifest.json").write_text(json.dumps(m))
    r = _run("analysis/studies.py", "--section5b", d, "--default", d, "--dense", d, "--out",
             tmp_path / "x.md")
    assert r.returncode != 0 and "not complete" in r.stderr
    assert not (tmp_path / "x.md").exists()


@pytest.fixture
def page(monkeypatch):
    """analysis/rare_events.py as a module (its own helpers on the path)."""
    monkeypatch.syspath_prepend(str(ROOT / "analysis"))
    return load_analysis("rare_events")


def test_rare_events_page_bounds_an_event_by_a_trusted_interval(page):
    """The page's sentence on a trusted estimate: the smallest power of ten strictly above
    its upper end (7.4e-5 -> 1e-4; 1e-4 itself -> 1e-3); none for a warned estimate."""
    m = {"wall_s": 1500.0, "workers": 2}
    for hi, bound in ((7.4e-5, "1e-04"), (1e-4, "1e-03"), (0.0123, "1e-01"), (9.99e-7, "1e-06")):
        r = {"estimate": {"p": hi / 2, "lo": hi / 4, "hi": hi, "warnings": []},
             "ce_warnings": [], "episodes": 25_000}
        line = page.bound_line(r, m, "out")
        assert line.startswith(f"- `out`: the 95 % interval's upper end, {hi:.3g}, is below "
                               f"{bound}: the event is rarer than {bound} per episode")
        assert "25,000 closed-loop episodes (25.0 min on 2 workers)" in line
    r["estimate"]["warnings"] = ["ESS of the failure weights: 2.0 < 25"]
    assert page.bound_line(r, m, "out") is None
    r["estimate"]["warnings"], r["ce_warnings"] = [], ["did not reach the threshold"]
    assert page.bound_line(r, m, "out") is None
    r["ce_warnings"], r["estimate"]["hi"] = [], math.inf
    assert page.bound_line(r, m, "out") is None


def test_rare_events_page_says_whether_two_estimates_of_an_event_agree(page):
    """Two estimates of one event agree iff their 95 % intervals overlap; a warned one is
    named as untrusted."""

    def est(lo, hi, method, warnings=()):
        return ({"estimate": {"p": (lo + hi) / 2, "lo": lo, "hi": hi,
                              "warnings": list(warnings)}, "ce_warnings": []},
                {"estimate": {"options": {"method": method}}})

    a, b = est(4e-5, 1.2e-4, "subset"), est(1e-6, 3e-5, "subset-is", ["ESS 2.8 < 25"])
    line = page.agreement_line("min_d_sv0 < 0.3", "s", [a, b])
    assert line == ("\n`min_d_sv0 < 0.3` (s): the 2 methods do NOT agree within their "
                    "intervals; the diagnostics of `subset-is` say not to trust it.\n")
    c = est(2e-5, 5e-5, "ice")
    assert "the 2 methods agree within their intervals.\n" in page.agreement_line("e", "s",
                                                                                [a, c])
    assert "do NOT agree" in page.agreement_line("e", "s", [a, c, b])


def test_rare_events_page_from_tiny_runs(tmp_path):
    """analysis/rare_events.py on a tiny plain run and two tiny estimates: the page's
    sections come out with the numbers of those outputs (the plain count recounted here),
    and an unfinished estimate is refused without writing the page."""
    sw = tmp_path / "s.toml"
    sw.write_text('name = "s"\nplanners = ["dmpc"]\nepisodes = 30\nseed = 0\n'
                  '[base]\n"scenario.steps" = 12\n[estimate]\nevent = "min_d_sv0 < 4.0"\n'
                  'per_level = 50\nbatch = 50\nbudget = 200\nrel_error = 0.5\n')
    plain, est, sus = tmp_path / "plain", tmp_path / "est", tmp_path / "sus"
    # the subset estimate's event is common enough in 12 steps to have failures to dissect
    for cmd, d, more in (("run", plain, ()), ("estimate", est, ("--method", "design")),
                         ("estimate", sus, ("--method", "subset", "--event",
                                            "min_d_sv0 < 4.345"))):
        r = _mcjax(cmd, sw, "--out", d, "--executor", "serial", "--quiet", *more)
        assert r.returncode == 0, r.stderr[-2000:]
    page = tmp_path / "rare.md"
    args = ["analysis/rare_events.py", "--plain", plain, "--collision", est, sus, "--rare",
            est, sus, "--repeats", "2", "--brute", "200000", "--traffic-budget", "20000",
            "--traffic-per-level", "500", "--out", page]
    r = _run(*args, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    text = page.read_text()
    assert text.startswith("# Rare events: validation")
    for head in ("## 1 Known answers", "## 2 Traffic only, against brute force",
                 "## 3 Planners in the loop"):
        assert head in text
    df = mcjax.load(plain)
    k = int((df["failure_cause"] == "collision_sv").sum())
    assert f"Plain Monte Carlo (`{plain}`), {len(df):,} episodes: {k} collisions" in text
    for method in ("ice", "ce", "subset-is", "subset", "axes:union"):
        assert text.count(f"| `{method}` | 1e-") == 3
    # the anatomy of the subset estimate's failures, from its replayed rows
    assert text.count("**What the failures of") == 1 and f"`{sus}`" in text
    # the CE-optimal shifts' gains: one row per block size, from the plain run's collisions
    head = ("| steps per block | shift dimensions | gain over plain MC (each half) |\n"
            "|---|---|---|\n")
    table = text[text.index(head) + len(head):].split("\n\n")[0].splitlines()
    assert [re.match(r"\| (\d+) \| \d+ \| ", r).group(1) for r in table] == \
        ["1", "2", "3", "5", "10", "17"]
    for d, method in ((est, "design"), (sus, "subset")):
        ms = json.loads((d / "manifest.json").read_text())["estimate"]["results"][0]
        e = ms["estimate"]
        event = json.loads((d / "manifest.json").read_text())["estimate"]["options"]["event"]
        row = f"| `{d}` | `{event}` | `{method}` | {ms['episodes']:,} "
        assert text.count(row) == 2  # the collision table and the rare one
        assert f"{e['p']:.3g} [{e['lo']:.3g}, {e['hi']:.3g}]" in text
        # the page bounds the event only by a trusted estimate (these tiny ones warn)
        assert (f"- `{d}`: the 95 % interval's upper end" in text) == \
            (not e["warnings"] and not ms["ce_warnings"])
    m = json.loads((est / "manifest.json").read_text())
    m["status"] = "interrupted"
    (est / "manifest.json").write_text(json.dumps(m))
    r = _run(*args[:-1], tmp_path / "x.md", timeout=900)
    assert r.returncode != 0 and "not complete" in r.stderr
    assert not (tmp_path / "x.md").exists()
