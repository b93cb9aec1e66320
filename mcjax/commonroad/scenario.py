"""One mcjax episode as a CommonRoad scenario and solution (docs/design.md §4.9).

The mapping (coordinates are mcjax's own: x along the road, y across it, lane 1 at
0 <= y <= w_lane, docs/design.md §1.1):

- **Road**: three straight lanelets with the configured width ``scenario.lane_width_m``:
  lane 1 (:data:`LANE1`, the ending lane) from the road's start to the lane end
  ``scenario.x_ter_m``, where it ends (no successor); lane 2 beside it (:data:`LANE2`,
  its left neighbour, same direction) up to the lane end, continued by :data:`LANE2_AFTER`
  past it. The road starts and ends two vehicle lengths beyond every vehicle of the episode
  (rounded out to 10 m), and runs at least 10 m past the lane end.
- **SVs**: dynamic obstacles ``SV_ID0 + s`` of type car, a ``vehicle.length_m`` x
  ``vehicle.width_m`` rectangle, with the recorded state at every step k = 0..K: centre
  position (x, y), orientation 0 (they drive along lane 2), speed and acceleration. mcjax's
  acceleration a_k is the one applied from k to k+1; the final state K repeats a_{K-1}.
- **Planning problem** :data:`PLANNING_PROBLEM_ID`: the EV's initial state (centre position,
  yaw, speed, acceleration; yaw rate and slip angle 0: steering is an input in mcjax's model,
  not a state) and the goal: lane 2 before the lane end (the rectangle of :data:`LANE2`),
  at any step 1..K.
- **Solution**: the EV's driven trajectory as a CommonRoad solution of the kinematic
  single-track model (KS: centre position, steering angle, speed, yaw per step; the steering
  angle at k is mcjax's front-wheel angle delta_k applied from k to k+1, the final state
  repeating delta_{K-1}), vehicle type 1 (Ford Escort, 4.298 m x 1.674 m, the CommonRoad
  type nearest to mcjax's 4.3 m length). mcjax's EV is a kinematic single-track model too
  but linearised in yaw and steering angle, with a 3.3 m wheelbase and jerk as input (docs/design.md
  §1.3), so a CommonRoad feasibility check with the Ford Escort's parameters does not
  reproduce the path exactly; the EV's acceleration state is not part of a KS state and is
  in the planning problem's initial state only.
- **Provenance**: the scenario's ``author`` (mcjax and its version), ``affiliation`` (the
  run's commit) and ``source`` (sweep, point, planner, episode, seed, config hash).
"""

from __future__ import annotations

import math
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mcjax.config import Config

__all__ = ["EpisodeStates", "Provenance", "road_extent", "episode_scenario", "ev_solution",
           "ev_obstacle", "write_episode", "read_episode", "state_mismatches", "LANE1",
           "LANE2", "LANE2_AFTER", "SV_ID0", "EV_ID", "PLANNING_PROBLEM_ID", "PRECISION"]

LANE1, LANE2, LANE2_AFTER = 1, 2, 3
SV_ID0 = 100  # SV s is obstacle 100 + s
EV_ID = 50  # the EV as an obstacle (criticality measures, collision checks; never exported)
PLANNING_PROBLEM_ID = 10
PRECISION = 6  # decimals written per number (positions to a micrometre)
VERTEX_SPACING_M = 2.0


@dataclass(frozen=True)
class EpisodeStates:
    """One episode's states, as they are exported. K = planner steps, S = SVs.

    ev f[K+1, 5] EV states [x, y, phi, v, a]; delta f[K] front-wheel angle applied from k to
    k+1; sv_x, sv_v, sv_y f[K+1, S]; sv_a f[K, S] SV acceleration applied from k to k+1."""

    dt: float
    ev: np.ndarray
    delta: np.ndarray
    sv_x: np.ndarray
    sv_v: np.ndarray
    sv_y: np.ndarray
    sv_a: np.ndarray

    @property
    def steps(self) -> int:
        return self.ev.shape[0] - 1

    @property
    def n_svs(self) -> int:
        return self.sv_x.shape[1]

    @classmethod
    def from_trace(cls, trace, cfg: Config) -> EpisodeStates:
        """From a per-step trace (``mcjax episode --trace-out``, a run's ``--traces``)."""
        from mcjax.metrics import EpisodeLog

        log = EpisodeLog.from_trace(trace, cfg)
        sv_a = np.stack([trace[f"sv{s}_a"].to_numpy(float)[:-1] for s in range(log.n_svs)],
                        axis=1)
        return cls.from_log(log, sv_a)

    @classmethod
    def from_log(cls, log, sv_a: np.ndarray | None = None) -> EpisodeStates:
        """From an :class:`mcjax.metrics.EpisodeLog`; without ``sv_a`` the SVs' accelerations
        are their speed differences over the step, (v_{k+1} - v_k) / T (their motion model,
        docs/design.md §1.4)."""
        if sv_a is None:
            sv_a = np.diff(np.asarray(log.sv_v, float), axis=0) / log.dt
        k = log.ev.shape[0] - 1
        delta = np.asarray(log.step.get("delta", np.zeros(k)), float)[:k]
        return cls(float(log.dt), np.asarray(log.ev, float), delta,
                   np.asarray(log.sv_x, float), np.asarray(log.sv_v, float),
                   np.asarray(log.sv_y, float), np.asarray(sv_a, float))


@dataclass(frozen=True)
class Provenance:
    """Where an exported episode comes from (written into the scenario's header)."""

    mcjax_version: str
    config_hash: str
    seed: int
    point: int
    planner: str
    episode: int
    sweep: str = ""
    commit: str = ""

    @property
    def author(self) -> str:
        return f"mcjax {self.mcjax_version}"

    @property
    def affiliation(self) -> str:
        return f"mcjax commit {self.commit or 'unknown'}"

    @property
    def source(self) -> str:
        return (f"mcjax run: sweep {self.sweep or '?'}, point {self.point}, planner "
                f"{self.planner}, episode {self.episode}, seed {self.seed}, config hash "
                f"{self.config_hash}")


def road_extent(states: EpisodeStates, cfg: Config) -> tuple[float, float]:
    """The road's start and end [m]: two vehicle lengths beyond every vehicle's centre of the
    episode, rounded out to 10 m, and at least 10 m past the lane end."""
    xs = np.concatenate([states.ev[:, 0], states.sv_x.ravel()])
    margin = 2 * cfg.vehicle.length_m
    lo = 10.0 * math.floor((float(np.min(xs)) - margin) / 10.0)
    hi = 10.0 * math.ceil((float(np.max(xs)) + margin) / 10.0)
    x_ter = cfg.scenario.x_ter_m
    lo = min(lo, 10.0 * math.floor((x_ter - 10.0) / 10.0))
    return lo, max(hi, x_ter + 10.0)


def _lanelet(lid: int, x0: float, x1: float, y_right: float, width: float, **kw):
    from commonroad.scenario.lanelet import Lanelet, LaneletType

    n = max(2, int(math.ceil((x1 - x0) / VERTEX_SPACING_M)) + 1)
    xs = np.linspace(x0, x1, n)

    def line(y):
        return np.column_stack([xs, np.full(n, y)])

    return Lanelet(line(y_right + width), line(y_right + width / 2), line(y_right), lid,
                   lanelet_type={LaneletType.HIGHWAY}, **kw)


def _road(states: EpisodeStates, cfg: Config):
    from commonroad.common.common_lanelet import LineMarking

    sc = cfg.scenario
    w, x_ter = sc.lane_width_m, sc.x_ter_m
    lo, hi = road_extent(states, cfg)
    solid, dashed = LineMarking.SOLID, LineMarking.DASHED
    lane1 = _lanelet(LANE1, lo, x_ter, 0.0, w, adjacent_left=LANE2,
                     adjacent_left_same_direction=True, line_marking_left_vertices=dashed,
                     line_marking_right_vertices=solid)
    lane2 = _lanelet(LANE2, lo, x_ter, w, w, adjacent_right=LANE1,
                     adjacent_right_same_direction=True, successor=[LANE2_AFTER],
                     line_marking_left_vertices=solid, line_marking_right_vertices=dashed)
    after = _lanelet(LANE2_AFTER, x_ter, hi, w, w, predecessor=[LANE2],
                     line_marking_left_vertices=solid, line_marking_right_vertices=solid)
    return [lane1, lane2, after]


def _sv_obstacle(states: EpisodeStates, cfg: Config, s: int):
    from commonroad.geometry.shape import Rectangle
    from commonroad.prediction.prediction import TrajectoryPrediction
    from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType
    from commonroad.scenario.state import CustomState, InitialState
    from commonroad.scenario.trajectory import Trajectory

    veh = cfg.vehicle
    k_steps = states.steps
    a = np.append(states.sv_a[:, s], states.sv_a[-1, s])  # the final state repeats a_{K-1}

    def pos(k):
        return np.array([states.sv_x[k, s], states.sv_y[k, s]])

    init = InitialState(position=pos(0), orientation=0.0, velocity=float(states.sv_v[0, s]),
                        acceleration=float(a[0]), yaw_rate=0.0, slip_angle=0.0, time_step=0)
    traj = [CustomState(position=pos(k), orientation=0.0, velocity=float(states.sv_v[k, s]),
                        acceleration=float(a[k]), time_step=k) for k in range(1, k_steps + 1)]
    shape = Rectangle(veh.length_m, veh.width_m)
    return DynamicObstacle(SV_ID0 + s, ObstacleType.CAR, shape, init,
                           TrajectoryPrediction(Trajectory(1, traj), shape))


def ev_obstacle(states: EpisodeStates, cfg: Config, obstacle_id: int = EV_ID):
    """The EV's driven trajectory as a dynamic obstacle with mcjax's box (for criticality
    measures and collision checks; an exported scenario has the EV as its planning problem
    instead)."""
    from commonroad.geometry.shape import Rectangle
    from commonroad.prediction.prediction import TrajectoryPrediction
    from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType
    from commonroad.scenario.state import CustomState
    from commonroad.scenario.trajectory import Trajectory

    veh = cfg.vehicle
    init = _ev_initial_state(states)
    traj = [CustomState(position=states.ev[k, :2].copy(), orientation=float(states.ev[k, 2]),
                        velocity=float(states.ev[k, 3]), acceleration=float(states.ev[k, 4]),
                        time_step=k) for k in range(1, states.steps + 1)]
    shape = Rectangle(veh.length_m, veh.width_m)
    return DynamicObstacle(obstacle_id, ObstacleType.CAR, shape, init,
                           TrajectoryPrediction(Trajectory(1, traj), shape))


def _ev_initial_state(states: EpisodeStates):
    from commonroad.scenario.state import InitialState

    x, y, phi, v, a = (float(c) for c in states.ev[0])
    return InitialState(position=np.array([x, y]), orientation=phi, velocity=v,
                        acceleration=a, yaw_rate=0.0, slip_angle=0.0, time_step=0)


def _planning_problem(states: EpisodeStates, cfg: Config):
    from commonroad.common.util import Interval
    from commonroad.geometry.shape import Rectangle
    from commonroad.planning.goal import GoalRegion
    from commonroad.planning.planning_problem import PlanningProblem, PlanningProblemSet
    from commonroad.scenario.state import CustomState

    sc = cfg.scenario
    lo, _ = road_extent(states, cfg)
    w = sc.lane_width_m
    lane2 = Rectangle(sc.x_ter_m - lo, w, center=np.array([(lo + sc.x_ter_m) / 2, 1.5 * w]))
    goal = GoalRegion([CustomState(time_step=Interval(1, states.steps), position=lane2)],
                      lanelets_of_goal_position={0: [LANE2]})
    pp = PlanningProblem(PLANNING_PROBLEM_ID, _ev_initial_state(states), goal)
    return PlanningProblemSet([pp])


def _scenario_id(prov: Provenance):
    from commonroad.scenario.scenario import ScenarioID

    # ZAM: CommonRoad's country code of artificial scenarios; T: obstacles follow
    # trajectories; ids are 1-based
    return ScenarioID(country_id="ZAM", map_name="ForcedMerge", map_id=1,
                      configuration_id=prov.point + 1, obstacle_behavior="T",
                      prediction_id=prov.episode + 1)


def episode_scenario(states: EpisodeStates, cfg: Config, prov: Provenance, *,
                     with_ev: bool = False):
    """The scenario and planning problem set of one episode (the module's mapping);
    ``with_ev`` adds the EV as obstacle :data:`EV_ID` (what criticality measures need)."""
    from commonroad.scenario.scenario import Location, Scenario, Tag

    scn = Scenario(states.dt, _scenario_id(prov), author=prov.author,
                   affiliation=prov.affiliation, source=prov.source, location=Location(),
                   tags={Tag.HIGHWAY, Tag.MULTI_LANE, Tag.MERGING_LANES, Tag.LANE_CHANGE,
                         Tag.SIMULATED, Tag.NO_ONCOMING_TRAFFIC})
    scn.add_objects(_road(states, cfg))
    for s in range(states.n_svs):
        scn.add_objects(_sv_obstacle(states, cfg, s))
    if with_ev:
        scn.add_objects(ev_obstacle(states, cfg))
    return scn, _planning_problem(states, cfg)


def ev_solution(states: EpisodeStates, scenario_id):
    """The EV's driven trajectory as a CommonRoad solution (KS model, vehicle type 1)."""
    from commonroad.common.solution import (
        CostFunction,
        PlanningProblemSolution,
        Solution,
        VehicleModel,
        VehicleType,
    )
    from commonroad.scenario.state import KSState
    from commonroad.scenario.trajectory import Trajectory

    delta = np.append(states.delta, states.delta[-1] if states.delta.size else 0.0)
    traj = [KSState(position=states.ev[k, :2].copy(), steering_angle=float(delta[k]),
                    velocity=float(states.ev[k, 3]), orientation=float(states.ev[k, 2]),
                    time_step=k) for k in range(states.steps + 1)]
    pps = PlanningProblemSolution(PLANNING_PROBLEM_ID, VehicleModel.KS, VehicleType.FORD_ESCORT,
                                  CostFunction.SM1, Trajectory(0, traj))
    return Solution(scenario_id, [pps])


def _atomic(path: Path, write) -> None:
    """``write(tmp)`` into a temporary file beside ``path``, then renamed to ``path``."""
    # a fresh name (the writers would announce replacing a file mkstemp created)
    tmp = str(path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_episode(folder: Path, stem: str, states: EpisodeStates, cfg: Config,
                  prov: Provenance) -> tuple[Path, Path]:
    """Write ``stem.xml`` (scenario and planning problem) and ``stem_solution.xml`` (the EV's
    trajectory) into ``folder``, each under a temporary name first; returns both paths."""
    from commonroad.common.file_writer import CommonRoadFileWriter, OverwriteExistingFile
    from commonroad.common.solution import CommonRoadSolutionWriter

    scn, pps = episode_scenario(states, cfg, prov)
    scen_path, sol_path = folder / f"{stem}.xml", folder / f"{stem}_solution.xml"
    writer = CommonRoadFileWriter(scn, pps, author=prov.author, affiliation=prov.affiliation,
                                  source=prov.source, tags=scn.tags, location=scn.location,
                                  decimal_precision=PRECISION)
    _atomic(scen_path, lambda t: writer.write_to_file(t, OverwriteExistingFile.SKIP))
    sol = CommonRoadSolutionWriter(ev_solution(states, scn.scenario_id))

    def write_sol(t):
        sol.write_to_file(output_path=str(Path(t).parent), filename=Path(t).name,
                          overwrite=True)

    _atomic(sol_path, write_sol)
    return scen_path, sol_path


def read_episode(scenario_path: Path, solution_path: Path | None = None):
    """An exported episode read back with commonroad-io's readers: (scenario, planning
    problem set, solution or None)."""
    from commonroad.common.file_reader import CommonRoadFileReader
    from commonroad.common.solution import CommonRoadSolutionReader

    scn, pps = CommonRoadFileReader(str(scenario_path)).open()
    sol = CommonRoadSolutionReader.open(str(solution_path)) if solution_path else None
    return scn, pps, sol


def state_mismatches(scn, pps, sol, states: EpisodeStates, cfg: Config,
                     atol: float = 1.5 * 10.0 ** -PRECISION) -> list[str]:
    """What of an exported episode, read back, differs from ``states`` by more than the
    written rounding: every SV state (position, orientation, speed, acceleration), its box,
    the EV's initial state and every state of its solution trajectory, the lanes."""
    out: list[str] = []

    def close(what, got, want):
        if not np.allclose(np.asarray(got, float), np.asarray(want, float), rtol=0,
                           atol=atol + 1e-12 * np.abs(np.asarray(want, float)).max()):
            out.append(f"{what}: {got!r} (expected {want!r})")

    k_steps = states.steps
    for s in range(states.n_svs):
        ob = scn.obstacle_by_id(SV_ID0 + s)
        if ob is None:
            out.append(f"SV {s}: missing")
            continue
        close(f"SV {s} box", [ob.obstacle_shape.length, ob.obstacle_shape.width],
              [cfg.vehicle.length_m, cfg.vehicle.width_m])
        a = np.append(states.sv_a[:, s], states.sv_a[-1, s])
        for k in range(k_steps + 1):
            st = ob.state_at_time(k)
            if st is None:
                out.append(f"SV {s} step {k}: no state")
                continue
            close(f"SV {s} step {k}", [*st.position, st.orientation, st.velocity,
                                       st.acceleration],
                  [states.sv_x[k, s], states.sv_y[k, s], 0.0, states.sv_v[k, s], a[k]])
        if ob.prediction.final_time_step != k_steps:
            out.append(f"SV {s}: last step {ob.prediction.final_time_step} (expected {k_steps})")
    pp = pps.planning_problem_dict.get(PLANNING_PROBLEM_ID)
    if pp is None:
        out.append("planning problem: missing")
    else:
        i = pp.initial_state
        close("EV initial state", [*i.position, i.orientation, i.velocity, i.acceleration],
              states.ev[0, :5])
    lane1 = scn.lanelet_network.find_lanelet_by_id(LANE1)
    close("lane 1 end", [lane1.center_vertices[-1, 0]], [cfg.scenario.x_ter_m])
    for lid, y in ((LANE1, 0.0), (LANE2, cfg.scenario.lane_width_m)):
        ll = scn.lanelet_network.find_lanelet_by_id(lid)
        close(f"lanelet {lid} bounds", [ll.right_vertices[0, 1], ll.left_vertices[0, 1]],
              [y, y + cfg.scenario.lane_width_m])
    if sol is not None:
        traj = sol.planning_problem_solutions[0].trajectory
        delta = np.append(states.delta, states.delta[-1] if states.delta.size else 0.0)
        if len(traj.state_list) != k_steps + 1:
            out.append(f"EV solution: {len(traj.state_list)} states (expected {k_steps + 1})")
        for st in traj.state_list[:k_steps + 1]:
            k = st.time_step
            close(f"EV step {k}", [*st.position, st.orientation, st.velocity,
                                   st.steering_angle],
                  [states.ev[k, 0], states.ev[k, 1], states.ev[k, 2], states.ev[k, 3],
                   delta[k]])
    return out
