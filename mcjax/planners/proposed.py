"""proposed / dmpc / rmpc: Algorithm 1 + the NMPC against occupancy boxes, one planner
composed with the spec's small rule differences (§6).

P, D and R differ only in the acceleration set behind the occupancies (``estimated``,
``zero``, ``worst_case``, computed on the traffic side and named in their
:class:`mcjax.planners.PlannerSpec`) and two rules: the VT2 reference when the gap between
SVs is too small (0 for P, the "unavailable" sentinel for D and R) and whether negative QP
speeds are clamped to 0 (P only).
"""

from __future__ import annotations

import time

from mcjax.config import Config
from mcjax.planners.base import Observation, StepPlan
from mcjax.planners.decision import DecisionLayer, DecisionRules
from mcjax.planners.nmpc import make_nmpc

__all__ = ["OccupancyPlanner", "RULES"]

# docs/design.md §2.6: (gap-check failure speed: "zero" or the unavailable sentinel,
# clamp negatives)
RULES = {"proposed": ("zero", True), "dmpc": ("sentinel", False), "rmpc": ("sentinel", False)}


class OccupancyPlanner:
    """Algorithm 1 + NMPC against occupancy boxes (proposed, DMPC, RMPC)."""

    def __init__(self, cfg: Config, name: str, n_svs: int):
        self.cfg, self.name = cfg, name
        self.decision = DecisionLayer(cfg)
        self.nmpc = make_nmpc(cfg, n_svs)
        gap, clamp = RULES[name]
        self.rules = DecisionRules(
            gap_fail_speed=0.0 if gap == "zero" else cfg.decision.unavailable_speed_mps,
            clamp_negative=clamp)

    def reset(self) -> None:
        self.nmpc.reset()

    def plan(self, obs: Observation) -> StepPlan:
        """obs.occupancy: f[S, N+1, 2] this step's occupancy boxes of the planner's policy."""
        t0 = time.perf_counter()
        d = self.decision.decide(obs.ev, obs.sv_x, obs.occupancy, self.rules)
        t_dec = time.perf_counter() - t0
        res = self.nmpc.solve(obs.ev, d.y_ref, d.v_ref, obs.occupancy[:, 1:self.nmpc.np_ + 1])
        info = {
            "maneuver": d.maneuver, "v_ref": d.v_ref, "y_ref": d.y_ref,
            "ref_vt1": d.ref[0], "ref_vt2": d.ref[1], "J_vt1": d.cost[0], "J_vt2": d.cost[1],
            "mu_vt1": d.mu[0], "mu_vt2": d.mu[1], "vt2_gap_case": d.gap_case,
            "qp_infeasible": d.qp_infeasible, "qp_status_vt1": d.qp_status[0],
            "qp_status_vt2": d.qp_status[1],
        }
        return StepPlan(res.u0, res.x_pred, res, t_dec, info)
