"""An mcjax planner from outside mcjax: change to lane 2 at a constant reference speed,
keeping mcjax's NMPC clear of the SVs' estimated occupancies (no decision layer). mcjax
finds it through the ``mcjax.planners`` entry point of this package's pyproject.toml."""

from mcjax.planners import Observation, PlannerSpec, StepPlan
from mcjax.planners.nmpc import make_nmpc

V_REF_MPS = 30.0  # the constant reference speed


class ConstantSpeedLaneChange:
    def __init__(self, cfg, n_svs):
        self.nmpc = make_nmpc(cfg, n_svs)  # the shared NMPC: built once per worker
        self.y_ref = cfg.scenario.lane_center_m(1)

    def reset(self):
        self.nmpc.reset()

    def plan(self, obs: Observation) -> StepPlan:
        boxes = obs.occupancy[:, 1:self.nmpc.np_ + 1]  # steps 1..Np of the horizon
        res = self.nmpc.solve(obs.ev, self.y_ref, V_REF_MPS, boxes)
        return StepPlan(res.u0, res.x_pred, res, decision_s=0.0,  # no decision layer
                        info={"v_ref": V_REF_MPS, "y_ref": self.y_ref})


SPEC = PlannerSpec(name="constant-speed", build=ConstantSpeedLaneChange,
                   occupancy="estimated",
                   description="lane 2 at a constant 30 m/s on mcjax's NMPC (example)")
