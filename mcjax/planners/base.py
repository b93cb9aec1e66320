"""The planner interface: what a planner is given each step and what it returns.

A planner is built once per worker from the config (``spec.build(cfg, n_svs)``; CasADi
solvers are built there), reset at the start of each episode and asked for one
:class:`StepPlan` per step. The episode loop never branches on which planner it runs.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from mcjax.config import Config
from mcjax.traffic.policies import POLICIES

__all__ = ["Observation", "StepPlan", "SolverStats", "Planner", "PlannerSpec",
           "OCCUPANCY_POLICIES"]

# the occupancies the traffic side can compute for a planner: the names of the one list,
# mcjax.traffic.policies.BUILTIN (a module without JAX)
OCCUPANCY_POLICIES = POLICIES
# a planner's name is a path component of the dataset (episodes/planner=NAME/): no '/',
# no '..', not hidden
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
NAME_MAX = 64


@dataclass(frozen=True)
class Observation:
    """What a planner sees at step k (S SVs, N = scenario.horizon)."""

    k: int
    ev: np.ndarray  # f[5] EV state [x, y, phi, v, a]
    sv_x: np.ndarray  # f[S] SV positions [m]
    sv_v: np.ndarray  # f[S] SV speeds [m/s]
    sv_y: np.ndarray  # f[S] SV lateral positions [m]
    # f[S, N+1, 2] longitudinal occupancy boxes [lo, hi] of the planner's policy (row 0:
    # now), None if the planner asked for none
    occupancy: np.ndarray | None = None
    acc_bounds: np.ndarray | None = None  # f[S, 2] estimated bounds [min I_k, max I_k]


class SolverStats(Protocol):
    """What the episode loop reads of a planner's solver (an
    :class:`mcjax.planners.nmpc.NMPCResult` is one)."""

    success: bool  # the solver converged (or the plan is otherwise valid)
    status: str  # the solver's return status
    iterations: int
    fallback: bool  # the applied input is a fallback, not the solver's
    wall_s: float  # wall time of the solve [s]


@dataclass
class StepPlan:
    """A planner's answer for one step. ``nmpc`` is optional: a planner without a solver
    returns None, and the step is recorded as solved in 0 iterations, no fallback."""

    u0: np.ndarray  # f[2] the input applied now (steering, jerk)
    x_pred: np.ndarray  # f[5, Np+1] predicted states, column 0 = now
    nmpc: SolverStats | None = None  # solver outcome, timing, fallback
    decision_s: float = 0.0  # wall time of the decision layer [s]
    info: dict = field(default_factory=dict)  # flat per-step trace columns


class Planner(Protocol):
    def reset(self) -> None:
        """Forget the previous episode (warm starts, memories)."""

    def plan(self, obs: Observation) -> StepPlan:
        """One step's plan."""


@dataclass(frozen=True, kw_only=True)
class PlannerSpec:
    """A registered planner: its name (a safe path component, :data:`NAME_PATTERN`), how to
    build it (once per worker), which occupancy the traffic side must compute for it (one
    of :data:`OCCUPANCY_POLICIES`, or None)."""

    name: str
    build: Callable[[Config, int], Planner]
    occupancy: str | None = None
    description: str = ""
    # the planner's parameter table, name -> default or mcjax.plugins.Param: set in the
    # config as the top-level table named after the planner (``[slow_merge] margin = 2``,
    # ``--set slow_merge.margin=2``, sweepable), validated when the sweep loads, read by
    # :func:`mcjax.planners.planner_params`
    params: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if (not isinstance(self.name, str) or len(self.name) > NAME_MAX
                or not NAME_PATTERN.fullmatch(self.name)):
            raise ValueError(f"planner name {self.name!r}: must be 1..{NAME_MAX} characters "
                             "A-Z a-z 0-9 _ . -, starting with a letter or digit (it names "
                             "the planner's folder in the dataset)")
        if self.occupancy is not None and self.occupancy not in OCCUPANCY_POLICIES:
            raise ValueError(f"planner {self.name!r}: occupancy = {self.occupancy!r} unknown "
                             f"(known: {', '.join(OCCUPANCY_POLICIES)})")
