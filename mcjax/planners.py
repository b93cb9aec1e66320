"""Planner registry: proposed / dmpc / rmpc as one occupancy planner composed with an
input-set policy and the spec's small rule differences (§6); ia-bmpc is a branch planner.

P, D and R differ only in the acceleration set behind the occupancies (``estimated``,
``zero``, ``worst_case``, computed on the traffic side) and two rules: the VT2 reference when
the gap between SVs is too small (0 for P, the "unavailable" sentinel for D and R) and
whether negative QP speeds are clamped to 0 (P only).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from mcjax.config import Config
from mcjax.decision import DecisionLayer, DecisionRules

__all__ = ["PlannerSpec", "PLANNERS", "get_spec", "build_planner", "StepPlan"]


@dataclass(frozen=True)
class PlannerSpec:
    name: str
    kind: str  # "occupancy" | "branch"
    policy: str | None  # occupancy policy of the traffic side (None: not needed)
    gap_fail: str = "sentinel"  # "zero" | "sentinel"
    clamp_negative: bool = False
    description: str = ""


PLANNERS: dict[str, PlannerSpec] = {
    "proposed": PlannerSpec("proposed", "occupancy", "estimated", "zero", True,
                            "online-estimated acceleration bounds (the paper's method)"),
    "dmpc": PlannerSpec("dmpc", "occupancy", "zero", "sentinel", False,
                        "deterministic MPC: SVs keep their speed"),
    "rmpc": PlannerSpec("rmpc", "occupancy", "worst_case", "sentinel", False,
                        "robust MPC: worst-case accelerations [-mu g, mu g]"),
    "ia-bmpc": PlannerSpec("ia-bmpc", "branch", None,
                           description="interaction-aware branch MPC (spec §7)"),
}


def get_spec(name: str) -> PlannerSpec:
    try:
        return PLANNERS[name]
    except KeyError:
        raise KeyError(f"planner = {name!r}: unknown (known: {', '.join(PLANNERS)})") from None


@dataclass
class StepPlan:
    """What a planner returns for one closed-loop step."""

    u0: np.ndarray
    x_pred: np.ndarray
    nmpc: Any  # NMPCResult
    decision_s: float
    info: dict  # flat per-step trace columns


class OccupancyPlanner:
    """Algorithm 1 + NMPC against occupancy boxes (proposed, DMPC, RMPC)."""

    def __init__(self, cfg: Config, spec: PlannerSpec, n_svs: int):
        from mcjax.nmpc import make_nmpc

        self.cfg, self.spec = cfg, spec
        self.decision = DecisionLayer(cfg)
        self.nmpc = make_nmpc(cfg, n_svs)
        gap = 0.0 if spec.gap_fail == "zero" else cfg.decision.unavailable_speed_mps
        self.rules = DecisionRules(gap_fail_speed=gap, clamp_negative=spec.clamp_negative)

    def reset(self) -> None:
        self.nmpc.reset()

    def plan(self, x_ev: np.ndarray, sv_x: np.ndarray, sv_v: np.ndarray,
             occ: np.ndarray | None) -> StepPlan:
        """occ: f[S, N+1, 2] this step's occupancy boxes of the planner's policy."""
        t0 = time.perf_counter()
        d = self.decision.decide(x_ev, sv_x, occ, self.rules)
        t_dec = time.perf_counter() - t0
        res = self.nmpc.solve(x_ev, d.y_ref, d.v_ref, occ[:, 1:self.nmpc.np_ + 1])
        info = {
            "maneuver": d.maneuver, "v_ref": d.v_ref, "y_ref": d.y_ref,
            "ref_vt1": d.ref[0], "ref_vt2": d.ref[1], "J_vt1": d.cost[0], "J_vt2": d.cost[1],
            "mu_vt1": d.mu[0], "mu_vt2": d.mu[1], "vt2_gap_case": d.gap_case,
            "qp_infeasible": d.qp_infeasible, "qp_status_vt1": d.qp_status[0],
            "qp_status_vt2": d.qp_status[1],
        }
        return StepPlan(res.u0, res.x_pred, res, t_dec, info)


def build_planner(cfg: Config, name: str, n_svs: int):
    """A planner object for one worker (its CasADi solvers are built here, once)."""
    spec = get_spec(name)
    if spec.kind == "occupancy":
        return OccupancyPlanner(cfg, spec, n_svs)
    from mcjax.branch import BranchPlanner

    return BranchPlanner(cfg, spec, n_svs)
