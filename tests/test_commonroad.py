"""CommonRoad export (``mcjax export --format commonroad``) and the criticality metric
(``mcjax.commonroad.crime:criticality``): exported files read back with commonroad-io's own
reader against the run's trace, CriMe's TTC / THW / headway against their closed forms on a
hand-built two-vehicle episode, the drivability checker's collision verdict against mcjax's
collision metric (DMPC's recorded collision included), and the one-line errors.

Tests that need the extra skip in one line where it is not installed; `make test-commonroad`
runs them in the extra's own environment (`.venv-cr`, see the README).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mcjax.config import load_config

HAS_EXTRA = all(__import__("importlib").util.find_spec(m) is not None
                for m in ("commonroad", "commonroad_dc", "commonroad_crime"))
needs_extra = pytest.mark.skipif(not HAS_EXTRA, reason="the extra mcjax[commonroad] is not "
                                 "installed (make venv-commonroad; make test-commonroad)")
STEPS = 4
HINT = "pip install 'mcjax[commonroad]'"


def _mcjax(*args, pre: str = ""):
    """The command line in a fresh process; ``pre`` runs first (e.g. to hide a module)."""
    code = f"{pre}\nimport sys\nfrom mcjax.cli import main\nsys.argv[0] = 'mcjax'\nmain()"
    return subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True,
                          text=True, env={**os.environ, "MCJAX_CODEGEN": "0"})


def _run(d: Path, traces: bool) -> Path:
    from mcjax.study import run_study
    from mcjax.sweep import load_sweep

    sweep = d / "tiny.toml"
    sweep.write_text('name = "tiny"\nplanners = ["proposed", "dmpc"]\nepisodes = 2\nseed = 7\n'
                     f'[base]\nscenario.steps = {STEPS}\n'
                     'scenario.random.sv_v_mps = {dist = "uniform", lo = -3.0, hi = 3.0}\n')
    out = d / ("traced" if traces else "plain")
    run_study(load_sweep(sweep), out, executor="serial", quiet=True, traces=traces)
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The same finished run twice: with per-step traces and without (replayed)."""
    d = tmp_path_factory.mktemp("cr")
    return _run(d, True), _run(d, False)


def _nothing_left(parent: Path, name: str) -> None:
    assert not (parent / name).exists()
    assert [p.name for p in parent.iterdir() if p.name.startswith(f".{name}")] == []


# ----------------------------------------------------------------------------- export


@needs_extra
def test_exported_scenarios_read_back_equal_the_trace(runs, tmp_path):
    """Every state of every SV, the EV's initial state and every state of its solution,
    read with commonroad-io's readers, equal the run's trace columns to the written rounding;
    the lanes have the configured widths and lane 1 ends at the lane end."""
    from commonroad.common.file_reader import CommonRoadFileReader
    from commonroad.common.solution import CommonRoadSolutionReader

    import mcjax

    traced, _ = runs
    out = tmp_path / "cr"
    r = _mcjax("export", traced, "--format", "commonroad", "--out", out, "--quiet")
    assert r.returncode == 0, r.stderr
    assert "4 scenarios and solutions (states from trace)" in r.stdout
    index = json.loads((out / "export.json").read_text())
    assert len(index["episodes"]) == 4  # 2 planners x 2 episodes
    traces = mcjax.load_traces(traced)
    cfg = load_config(None, {"scenario.steps": STEPS})
    tol = 2e-6  # six decimals written
    for e in index["episodes"]:
        tr = traces[(traces.planner == e["planner"]) & (traces.episode == e["episode"])
                    ].sort_values("k")
        assert len(tr) == STEPS + 1
        scn, pps = CommonRoadFileReader(str(out / e["scenario"])).open()
        sol = CommonRoadSolutionReader.open(str(out / e["solution"]))
        # provenance in the scenario's header
        assert scn.author == "mcjax 0.1.0"
        assert f"planner {e['planner']}, episode {e['episode']}, seed 7" in scn.source
        assert scn.dt == 0.25
        for s in (0, 1):
            ob = scn.obstacle_by_id(100 + s)
            assert (ob.obstacle_shape.length, ob.obstacle_shape.width) == (4.3, 1.8)
            for k in range(STEPS + 1):
                st = ob.state_at_time(k)
                row = tr.iloc[k]
                a = row[f"sv{s}_a"] if k < STEPS else tr.iloc[STEPS - 1][f"sv{s}_a"]
                np.testing.assert_allclose(
                    [*st.position, st.orientation, st.velocity, st.acceleration],
                    [row[f"sv{s}_x"], row[f"sv{s}_y"], 0.0, row[f"sv{s}_v"], a], atol=tol)
        init = pps.planning_problem_dict[10].initial_state
        first = tr.iloc[0]
        np.testing.assert_allclose([*init.position, init.orientation, init.velocity,
                                    init.acceleration],
                                   first[["ev_x", "ev_y", "ev_phi", "ev_v", "ev_a"]].to_numpy(
                                       float), atol=tol)
        ev = sol.planning_problem_solutions[0]
        assert (ev.vehicle_model.name, ev.vehicle_type.name) == ("KS", "FORD_ESCORT")
        states = ev.trajectory.state_list
        assert [s.time_step for s in states] == list(range(STEPS + 1))
        for st, (_, row) in zip(states, tr.iterrows(), strict=True):
            delta = row["delta"] if row["k"] < STEPS else tr.iloc[STEPS - 1]["delta"]
            np.testing.assert_allclose([*st.position, st.orientation, st.velocity,
                                        st.steering_angle],
                                       [row["ev_x"], row["ev_y"], row["ev_phi"], row["ev_v"],
                                        delta], atol=tol)
        net = scn.lanelet_network
        lane1, lane2, after = (net.find_lanelet_by_id(i) for i in (1, 2, 3))
        assert lane1.successor == [] and lane2.successor == [3]
        assert lane1.adj_left == 2 and lane1.adj_left_same_direction
        np.testing.assert_allclose(lane1.right_vertices[:, 1], 0.0)
        np.testing.assert_allclose(lane1.left_vertices[:, 1], cfg.scenario.lane_width_m)
        np.testing.assert_allclose(lane2.left_vertices[:, 1], 2 * cfg.scenario.lane_width_m)
        assert lane1.center_vertices[-1, 0] == cfg.scenario.x_ter_m
        assert after.center_vertices[0, 0] == cfg.scenario.x_ter_m
        goal = pps.planning_problem_dict[10].goal
        assert goal.lanelets_of_goal_position == {0: [2]}


@needs_extra
def test_export_without_traces_replays_the_episodes_to_the_same_files(runs, tmp_path):
    """A run without --traces: the episodes are replayed from the recorded inputs (checked
    against the recorded rows) and give the same states as the traced run's."""
    from commonroad.common.file_reader import CommonRoadFileReader

    traced, plain = runs
    a, b = tmp_path / "a", tmp_path / "b"
    for run, out in ((traced, a), (plain, b)):
        r = _mcjax("export", run, "--format", "commonroad", "--out", out, "--planner",
                   "dmpc", "--episode", "1", "--quiet")
        assert r.returncode == 0, r.stderr
    assert "states from replay" in r.stdout
    sa, _ = CommonRoadFileReader(str(a / "p0_dmpc_e1.xml")).open()
    sb, _ = CommonRoadFileReader(str(b / "p0_dmpc_e1.xml")).open()
    for s in (100, 101):
        for k in range(STEPS + 1):
            x, y = sa.obstacle_by_id(s).state_at_time(k), sb.obstacle_by_id(s).state_at_time(k)
            assert np.array_equal(x.position, y.position) and x.velocity == y.velocity
    assert (a / "p0_dmpc_e1_solution.xml").read_bytes().split(b"?>", 2)[1].split(b">", 1)[1] \
        == (b / "p0_dmpc_e1_solution.xml").read_bytes().split(b"?>", 2)[1].split(b">", 1)[1]


def test_without_the_extra_export_fails_in_one_line_saying_how_to_install(runs, tmp_path):
    traced, _ = runs
    hide = "import sys\nfor m in ('commonroad', 'commonroad_dc', 'commonroad_crime'):\n" \
           "    sys.modules[m] = None"
    r = _mcjax("export", traced, "--format", "commonroad", "--out", tmp_path / "x",
               pre=hide)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and HINT in lines[0] and "commonroad-io" in lines[0], r.stderr
    _nothing_left(tmp_path, "x")


@pytest.mark.parametrize("args, says", [
    (["--episode", "2"], "--episode 2: the run"),
    (["--episode", "0,x"], "--episode 'x': must be a whole number"),
    (["--episode", "-1"], "--episode -1: must be >= 0"),
    (["--planner", "rmpc"], "--planner 'rmpc': not a planner of the run"),
    (["--point", "1"], "--point 1: not a point of the run"),
    (["--episode", "0,"], "an empty entry"),
])
def test_bad_selectors_fail_in_one_line_and_write_nothing(runs, tmp_path, args, says):
    traced, _ = runs
    r = _mcjax("export", traced, "--format", "commonroad", "--out", tmp_path / "x", *args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and says in lines[0], r.stderr
    _nothing_left(tmp_path, "x")


def test_an_existing_non_empty_out_folder_is_refused_and_left_as_it_is(runs, tmp_path):
    traced, _ = runs
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep")
    r = _mcjax("export", traced, "--format", "commonroad", "--out", out)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "exists and is not empty" in lines[0], r.stderr
    assert [p.name for p in out.iterdir()] == ["notes.txt"]
    assert (out / "notes.txt").read_text() == "keep"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    # not an mcjax run: one line too
    r = _mcjax("export", tmp_path, "--format", "commonroad", "--out", tmp_path / "y")
    assert r.returncode == 2 and "no manifest.json" in r.stderr
    _nothing_left(tmp_path, "y")


@needs_extra
def test_an_error_part_way_leaves_nothing(runs, tmp_path, monkeypatch):
    """The second episode's file fails to write: no out folder, no hidden folder left."""
    from mcjax.commonroad import export, scenario

    traced, _ = runs
    real, calls = scenario.write_episode, []

    def flaky(*a, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        return real(*a, **kw)

    monkeypatch.setattr(scenario, "write_episode", flaky)
    with pytest.raises(OSError):
        export.export_run(traced, tmp_path / "x")
    assert len(calls) == 2
    _nothing_left(tmp_path, "x")


@needs_extra
def test_an_empty_out_folder_is_filled(runs, tmp_path):
    from mcjax.commonroad.export import export_run

    traced, _ = runs
    out = tmp_path / "empty"
    out.mkdir()
    done, skipped = export_run(traced, out, planners=["proposed"], episodes=[0])
    assert (len(done), skipped) == (1, [])
    assert sorted(p.name for p in out.iterdir()) == ["export.json", "p0_proposed_e0.xml",
                                                     "p0_proposed_e0_solution.xml"]


# ----------------------------------------------------------------------------- criticality


def _two_vehicles(k_steps: int, ev_x0: float, ev_v: float, sv_x0: float, sv_v0: float,
                  ev_y: float = 6.0, ev_phi: float = 0.0, sv_a: float = 0.0, n_svs: int = 1):
    """A hand-built episode: the EV and one SV in lane 2 at constant speed (the SV with
    constant acceleration ``sv_a``), at T = 0.25 s; further SVs far behind."""
    from mcjax.metrics import EpisodeLog

    dt = 0.25
    t = dt * np.arange(k_steps + 1)
    ev = np.zeros((k_steps + 1, 5))
    ev[:, 0], ev[:, 1], ev[:, 2], ev[:, 3] = ev_x0 + ev_v * t, ev_y, ev_phi, ev_v
    sv_x = np.zeros((k_steps + 1, n_svs))
    sv_v = np.zeros_like(sv_x)
    sv_x[:, 0], sv_v[:, 0] = sv_x0 + sv_v0 * t + 0.5 * sv_a * t ** 2, sv_v0 + sv_a * t
    for s in range(1, n_svs):
        sv_x[:, s], sv_v[:, s] = ev_x0 - 200.0 * s + ev_v * t, ev_v
    cfg = load_config(None, {"scenario.steps": k_steps,
                             "scenario.sv_x0_m": [float(v) for v in sv_x[0]],
                             "scenario.sv_v0_mps": [float(v) for v in sv_v[0]]})
    log = EpisodeLog(dt, ev, sv_x, sv_v, np.full_like(sv_x, 6.0),
                     {"delta": np.zeros(k_steps)})
    return log, cfg


@needs_extra
def test_criticality_of_a_two_vehicle_episode_has_the_closed_form_ttc_thw_and_headway():
    """EV at 30 m/s 20 m (bumper to bumper) behind an SV at 25 m/s, both in lane 2, 8 steps.
    The gap closes at 5 m/s: g_k = 20 - 1.25 k, smallest at k = 8 (10 m); TTC = g / 5 s
    (smallest 2.0 s); THW, the time until the EV's front passes where the SV's rear is
    now, in whole steps: n_k = floor(g_k / (30 T)) + 1 while the trajectory lasts."""
    from mcjax.commonroad.crime import criticality

    k_steps, dt, l = 8, 0.25, 4.3
    log, cfg = _two_vehicles(k_steps, 800.0, 30.0, 800.0 + l + 20.0, 25.0)
    m = criticality(log, cfg)
    g = 20.0 - 5.0 * dt * np.arange(k_steps + 1)
    assert m["cr_hw_min_ev_sv0"] == pytest.approx(g.min(), abs=0.005)
    assert m["cr_ttc_min_ev_sv0"] == pytest.approx((g / 5.0).min(), abs=0.005)
    n = np.floor(g / (30.0 * dt)) + 1
    reachable = np.arange(k_steps + 1) + n <= k_steps
    assert m["cr_thw_min_ev_sv0"] == pytest.approx(dt * n[reachable].min(), abs=1e-9)
    # the textbook THW g / v, to within the step the recorded trajectory resolves
    assert abs(m["cr_thw_min_ev_sv0"] - (g[reachable] / 30.0).min()) < dt
    # the SV is ahead of the EV: nothing to measure with the SV as the follower
    assert m["cr_hw_min_sv0_ev"] == math.inf and m["cr_ttc_min_sv0_ev"] == math.inf
    assert (m["cr_collision"], m["cr_collision_step"]) == (False, -1)
    assert m["cr_unassessed"] == 0


@needs_extra
@pytest.mark.xfail(reason="commonroad-crime 0.4.5's TTC takes the other vehicle's speed and "
                   "acceleration as magnitudes (sqrt(a^2 + a_y^2) cos(theta)), so a braking "
                   "leader counts as accelerating away and its TTC is inf; the headway is right",
                   strict=True, raises=AssertionError)
def test_criticality_ttc_with_a_braking_leader_has_the_constant_acceleration_closed_form():
    """Both at 30 m/s, the SV 20 m ahead braking at 2 m/s^2: the constant-acceleration TTC
    at step k solves 0.5 |a| s^2 + dv_k s = g_k, with dv_k = |a| t_k the speed difference and
    g_k = 20 - t_k^2 the headway. CriMe's headway agrees; its TTC does not (the reason)."""
    from mcjax.commonroad.crime import criticality

    k_steps, dt, l = 8, 0.25, 4.3
    log, cfg = _two_vehicles(k_steps, 800.0, 30.0, 800.0 + l + 20.0, 30.0, sv_a=-2.0)
    m = criticality(log, cfg)
    t = dt * np.arange(k_steps + 1)
    g = 20.0 - 0.5 * 2.0 * t ** 2
    dv = 2.0 * t  # the SV is slower by |a| t
    # closed form of 0.5 |a| s^2 + dv s - g = 0 at each step, smallest over the steps
    ttc = (-dv + np.sqrt(dv ** 2 + 2 * 2.0 * g)) / 2.0
    assert m["cr_hw_min_ev_sv0"] == pytest.approx(g.min(), abs=0.005)
    assert m["cr_ttc_min_ev_sv0"] == pytest.approx(ttc.min(), abs=0.005)


@needs_extra
@pytest.mark.parametrize("ev_x0, ev_y, ev_phi, mcjax_hit", [
    (800.0 - 4.29, 6.0, 0.0, True),     # 1 cm overlap, same lane
    (800.0 - 4.31, 6.0, 0.0, False),    # 1 cm gap
    (800.0 - 3.0, 6.0 - 1.79, 0.0, True),   # beside, 1 cm lateral overlap
    (800.0 - 3.0, 6.0 - 1.81, 0.0, False),  # beside, 1 cm apart
])
def test_collision_verdict_agrees_with_mcjax_on_axis_aligned_boxes(ev_x0, ev_y, ev_phi,
                                                                   mcjax_hit):
    """With the EV's yaw 0 both checks test the same two boxes: they must agree, and on the
    first step (here step 0, both at the same speed)."""
    from mcjax.commonroad.crime import criticality
    from mcjax.metrics import compute_metrics

    log, cfg = _two_vehicles(3, ev_x0, 30.0, 800.0, 30.0, ev_y=ev_y, ev_phi=ev_phi)
    hit = compute_metrics(log, cfg, ("outcome",))["failure_cause"] == "collision_sv"
    assert hit == mcjax_hit
    m = criticality(log, cfg)
    assert (m["cr_collision"], m["cr_collision_step"]) == (mcjax_hit, 0 if mcjax_hit else -1)


@needs_extra
def test_collision_verdict_of_a_yawed_ev_agrees_with_mcjax_rotated_box():
    """A yawed EV whose axis-aligned box stays 5 mm clear of the SV's but whose rotated box
    reaches into it: the checker rotates the EV by its yaw, as mcjax does with
    metrics.rotated_ev_box = true (the default tests the axis-aligned box)."""
    from mcjax.commonroad.crime import collision_verdict
    from mcjax.commonroad.scenario import EpisodeStates
    from mcjax.metrics import compute_metrics

    phi = 0.02  # the rotated box's corner reaches l/2 sin(phi) + w/2 (cos(phi) - 1) further
    log, cfg = _two_vehicles(2, 800.0 - 3.0, 30.0, 800.0, 30.0, ev_y=6.0 - 1.805, ev_phi=phi)
    assert compute_metrics(log, cfg, ("outcome",))["failure_cause"] != "collision_sv"
    rot = cfg.replace(**{"metrics.rotated_ev_box": True})
    assert compute_metrics(log, rot, ("outcome",))["failure_cause"] == "collision_sv"
    assert collision_verdict(EpisodeStates.from_log(log), cfg) == (True, 0)


@pytest.fixture(scope="module")
def dmpc113():
    """DMPC's episode 113 of sweeps/dmpc_collisions.toml (seed 0, default scenario): it
    collides with SV 0 in mcjax (one of 3 collisions in a 300-episode run of the sweep)."""
    from mcjax.episode import run_episode
    from mcjax.sweep import load_sweep
    from mcjax.traffic.phase import episode_slice, traffic_batch

    root = Path(__file__).resolve().parents[1]
    cfg = load_sweep(root / "sweeps" / "dmpc_collisions.toml").points()[0].config
    res = run_episode(cfg, "dmpc", episode_slice(traffic_batch(cfg, [113]), 0), trace=True)
    return cfg, res


@needs_extra
def test_collision_verdict_agrees_with_mcjax_on_dmpc_recorded_collision(dmpc113):
    """The drivability checker finds DMPC's collision at the same first step as mcjax."""
    from mcjax.commonroad.crime import collision_verdict
    from mcjax.commonroad.scenario import EpisodeStates

    cfg, res = dmpc113
    assert res.metrics["failure_cause"] == "collision_sv"
    first = int(np.flatnonzero(res.log.geometry(cfg)["overlap"].any(axis=1))[0])
    assert collision_verdict(EpisodeStates.from_log(res.log), cfg) == (True, first)


@needs_extra
def test_headway_and_thw_agree_with_mcjax_bumper_gap_step_by_step(dmpc113):
    """SV 0 following DMPC's EV after its cut-in: at every step where CriMe's headway is
    finite it is mcjax's bumper gap (trace column gap_sv0) to CriMe's 0.01 m rounding, and
    THW is the whole number of steps after which SV 0's recorded position has covered the
    gap (the step before, it has not): THW x speed is the gap to within one step."""
    from mcjax.commonroad.crime import crime_series
    from mcjax.commonroad.scenario import EpisodeStates

    cfg, res = dmpc113
    tr, dt = res.trace, cfg.scenario.dt_s
    se = crime_series(EpisodeStates.from_trace(tr, cfg), cfg)
    hw, thw = se["hw_sv0_ev"], se["thw_sv0_ev"]
    gap, x = tr["gap_sv0"].to_numpy(), tr["sv0_x"].to_numpy()
    fin = np.isfinite(hw)
    assert fin.sum() >= 20  # the EV is ahead of SV 0 in lane 2 for most of the episode
    assert np.abs(hw[fin] - gap[fin]).max() <= 0.005 + 1e-9
    # where mcjax sees SV 0 behind the EV in its lane with a gap, CriMe has a headway
    behind = (tr["ev_x"].to_numpy() > x) & tr["lat_overlap_sv0"].to_numpy().astype(bool)
    assert fin[behind & (gap >= 0)].all()
    ks = np.flatnonzero(np.isfinite(thw))
    assert ks.size >= 10
    for k in ks:
        n = int(round(thw[k] / dt))
        assert x[k + n] - x[k] > gap[k] >= x[k + n - 1] - x[k] - 1e-9
        assert abs(thw[k] * tr["sv0_v"][k] - gap[k]) < 1.1 * tr["sv0_v"][k] * dt
