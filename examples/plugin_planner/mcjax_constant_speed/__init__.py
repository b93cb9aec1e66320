"""An mcjax planner from outside mcjax: change to lane 2 at a constant reference speed,
keeping mcjax's NMPC clear of the SVs' estimated occupancies (no decision layer). mcjax
finds it through the ``mcjax.planners`` entry point of this package's pyproject.toml.

Its one parameter, the reference speed, is a table of the config named after the planner:
``[constant-speed] v_ref_mps = 25.0`` in a sweep's base, ``--set
constant-speed.v_ref_mps=25`` or a grid over ``"constant-speed.v_ref_mps"``."""

from mcjax.planners import Observation, PlannerSpec, StepPlan, planner_params
from mcjax.planners.nmpc import make_nmpc
from mcjax.plugins import Param


class ConstantSpeedLaneChange:
    def __init__(self, cfg, n_svs):
        self.nmpc = make_nmpc(cfg, n_svs)  # the shared NMPC: built once per worker
        self.y_ref = cfg.scenario.lane_center_m(1)
        self.v_ref = planner_params(cfg, "constant-speed")["v_ref_mps"]

    def reset(self):
        self.nmpc.reset()

    def plan(self, obs: Observation) -> StepPlan:
        boxes = obs.occupancy[:, 1:self.nmpc.np_ + 1]  # steps 1..Np of the horizon
        res = self.nmpc.solve(obs.ev, self.y_ref, self.v_ref, boxes)
        return StepPlan(res.u0, res.x_pred, res, decision_s=0.0,  # no decision layer
                        info={"v_ref": self.v_ref, "y_ref": self.y_ref})


SPEC = PlannerSpec(name="constant-speed", build=ConstantSpeedLaneChange,
                   occupancy="estimated",
                   params={"v_ref_mps": Param(30.0, "the constant reference speed [m/s]",
                                              min=0.0)},
                   description="lane 2 at a constant reference speed on mcjax's NMPC "
                               "(example)")
