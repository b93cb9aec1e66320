"""Criticality measures of commonroad-crime and the collision verdict of
commonroad-drivability-checker as an mcjax metric (docs/design.md §4.9)::

    metrics = ["mcjax.commonroad.crime:criticality"]

The episode is converted as ``mcjax export`` converts it (:mod:`mcjax.commonroad.scenario`),
with the EV added as a dynamic obstacle of mcjax's box; the measures are evaluated at every
step k = 0..K (or every ``criticality.every``-th). Columns, minima over the steps:

- ``cr_hw_min_ev_sv{s}``, ``cr_ttc_min_ev_sv{s}``, ``cr_thw_min_ev_sv{s}``: the EV following
  SV s (CriMe's headway HW, time-to-collision TTC, time headway THW with the EV as ego);
- ``cr_hw_min_sv{s}_ev``, ``cr_ttc_min_sv{s}_ev``, ``cr_thw_min_sv{s}_ev``: SV s following the
  EV (SV s as ego), the cut-in side of a forced merge;
- ``cr_ttb_min``: the EV's time-to-brake (TTB, the time-to-react family) over every SV;
- ``cr_unassessed``: the number of evaluations CriMe could not make (left out of the minima);
- ``cr_collision``: the drivability checker's verdict (the EV's box, rotated by its yaw, against
  every SV's box, at each step), ``cr_collision_step`` its first step (-1: none).

CriMe's definitions, which are not mcjax's gaps: a measure is computed only while the two
vehicles occupy a common lanelet (a lanelet, its predecessor or its successor; the EV
straddling the lane border occupies both lanes) and only for the vehicle ahead of the ego,
else it is +inf. HW is the distance along the lane from the ego's front to the other's rear
(on this straight road the bumper gap x_other - x_ego - l); TTC is CriMe's constant
acceleration time to collision, rounded to 0.01 s; THW is the time until the ego's recorded
trajectory passes the other's rear position, in whole steps (rounded up to a multiple of
``scenario.dt_s``). Distances along the lane are measured in a curvilinear frame along the
lane-2 centre line (CriMe's own default follows the ego's initial lanelet, which ends at the
lane end).
"""

from __future__ import annotations

import contextlib
import logging
import math

import numpy as np

from mcjax.config import Config
from mcjax.plugins import Param

__all__ = ["criticality", "crime_measures", "crime_series", "collision_verdict"]

MEASURES = ("hw", "ttc", "thw")


@contextlib.contextmanager
def _quiet():
    """CriMe logs each evaluation at INFO and each pair it cannot assess at WARNING, some on
    the root logger: those records are dropped while the measures run, nothing else."""

    def drop(record):
        return record.levelno >= logging.ERROR or not (
            record.name == "root" or record.name.startswith("commonroad"))

    root = logging.getLogger()
    crime = logging.getLogger("commonroad_crime")
    level = crime.level
    root.addFilter(drop)
    crime.setLevel(logging.ERROR)
    try:
        yield
    finally:
        root.removeFilter(drop)
        crime.setLevel(level)


def _reference_clcs(states, cfg: Config):
    """A curvilinear frame along the lane-2 centre line over the whole road (and 20 m
    beyond each end), 1 m vertices."""
    from commonroad_clcs.pycrccosy import CurvilinearCoordinateSystem

    from mcjax.commonroad.scenario import road_extent

    lo, hi = road_extent(states, cfg)
    y2 = cfg.scenario.lane_center_m(1)
    xs = np.arange(lo - 20.0, hi + 20.0 + 1e-9, 1.0)
    return CurvilinearCoordinateSystem([np.array([x, y2]) for x in xs])


def crime_series(states, cfg: Config, every: int = 1) -> dict[str, np.ndarray]:
    """CriMe's measures at the steps 0, every, 2 every, ... <= K of one episode's
    :class:`mcjax.commonroad.scenario.EpisodeStates`: name -> f[steps] (``hw_ev_sv{s}``,
    ``ttc_sv{s}_ev``, ..., ``ttb``; NaN where CriMe cannot make the evaluation), and
    ``k`` i[steps], the steps."""
    with _quiet():
        return _series(states, cfg, every)


def crime_measures(states, cfg: Config, every: int = 1) -> dict[str, float]:
    """The CriMe columns of the module docstring: the minima of :func:`crime_series` over
    the steps (NaN where no step could be assessed), and ``cr_unassessed``."""
    series = crime_series(states, cfg, every)
    out: dict[str, float] = {}
    unassessed = 0
    for name, v in series.items():
        if name == "k":
            continue
        unassessed += int(np.isnan(v).sum())
        kind, _, pair = name.partition("_")
        col = f"cr_{kind}_min" + (f"_{pair}" if pair else "")
        vals = v[~np.isnan(v)]
        out[col] = float(vals.min()) if vals.size else math.nan
    out["cr_unassessed"] = unassessed
    return out


def _series(states, cfg: Config, every: int) -> dict[str, np.ndarray]:
    from commonroad_crime.data_structure.configuration import CriMeConfiguration
    from commonroad_crime.measure import HW, THW, TTB, TTC

    from mcjax.commonroad.scenario import EV_ID, SV_ID0, Provenance, episode_scenario

    prov = Provenance("", "", int(cfg.run.seed), 0, "", 0)
    scn, _ = episode_scenario(states, cfg, prov, with_ev=True)
    scn.assign_obstacles_to_lanelets()
    clcs = _reference_clcs(states, cfg)
    steps = np.arange(0, states.steps + 1, max(1, int(every)))

    def series(measure, other):
        """The measure at each step; an evaluation CriMe cannot make (it raises, or returns
        None) is NaN."""
        vals = []
        for k in steps:
            k = int(k)
            try:
                v = measure.compute(k, verbose=False) if other is None else measure.compute(
                    other, k, verbose=False)
            except (TypeError, ValueError, ArithmeticError):
                # e.g. TTC with the other's centre outside the ego's lanelet (CriMe finds no
                # lane orientation there) while their boxes share a lanelet
                v = None
            vals.append(math.nan if v is None else float(v))
        return np.array(vals, float)

    def measures_for(ego_id):
        conf = CriMeConfiguration()
        conf.update(ego_id=ego_id, sce=scn)
        objs = {"hw": HW(conf), "ttc": TTC(conf), "thw": THW(conf)}
        if ego_id == EV_ID:
            objs["ttb"] = TTB(conf)
        conf.update(CLCS=clcs)  # after the measures were built: each sets CriMe's default
        return objs

    out: dict[str, np.ndarray] = {"k": steps}
    ev = measures_for(EV_ID)
    for s in range(states.n_svs):
        sid = SV_ID0 + s
        for m in MEASURES:
            out[f"{m}_ev_sv{s}"] = series(ev[m], sid)
        sv = measures_for(sid)
        for m in MEASURES:
            out[f"{m}_sv{s}_ev"] = series(sv[m], EV_ID)
    out["ttb"] = series(ev["ttb"], None)
    return out


def collision_verdict(states, cfg: Config) -> tuple[bool, int]:
    """commonroad-drivability-checker's verdict on the EV's trajectory (mcjax's box rotated
    by the EV's yaw) against every SV (their boxes), step by step: (collided, first step or
    -1)."""
    from commonroad_dc.collision.collision_detection.pycrcc_collision_dispatch import (
        create_collision_checker,
        create_collision_object,
    )

    from mcjax.commonroad.scenario import Provenance, episode_scenario, ev_obstacle

    prov = Provenance("", "", int(cfg.run.seed), 0, "", 0)
    scn, _ = episode_scenario(states, cfg, prov)
    cc = create_collision_checker(scn)
    ev = ev_obstacle(states, cfg)
    for k in range(states.steps + 1):
        occ = ev.occupancy_at_time(k)
        if cc.time_slice(k).collide(create_collision_object(occ.shape)):
            return True, k
    return False, -1


def criticality(log, cfg: Config) -> dict:
    """The metric (``metrics = ["mcjax.commonroad.crime:criticality"]``): CriMe's measures
    and the drivability checker's collision verdict of one episode, as columns."""
    from mcjax.commonroad import require
    from mcjax.commonroad.scenario import EpisodeStates
    from mcjax.metrics import metric_params
    from mcjax.plugins import table_defaults

    require("metric criticality", ("commonroad", "commonroad_dc", "commonroad_crime"))
    # the declared defaults also when called directly, not through a sweep's metrics
    params = {**table_defaults(criticality.params), **metric_params(cfg, "criticality")}
    states = EpisodeStates.from_log(log)
    out = crime_measures(states, cfg, every=int(params["every"]))
    hit, k = collision_verdict(states, cfg)
    out["cr_collision"] = bool(hit)
    out["cr_collision_step"] = int(k)
    return out


criticality.params = {
    "every": Param(1, "evaluate the measures at every n-th step (1: every step)", int, min=1),
}
