"""Plugins defined beside a sweep file, as a user writes them: an SV model, a metric and a
planner, each with its own parameter table (tests/test_plugins.py copies this file next to
its sweep files and names it in their ``modules``)."""

import numpy as np

from mcjax.metrics import register_metric
from mcjax.planners import PlannerSpec, StepPlan, planner_params, register_planner
from mcjax.plugins import Param
from mcjax.traffic.models import SVModel, model_params, register_sv_model


def _cruise_params(cfg, dist):
    import jax.numpy as jnp

    return jnp.asarray(model_params(cfg, "cruise")["a"])


def _cruise_accel(p, ctx):
    import jax.numpy as jnp

    return jnp.full(ctx.x.shape, p)  # every SV at the same constant acceleration


register_sv_model(SVModel("cruise", params=_cruise_params, accel=_cruise_accel,
                          table={"a": Param(0.0, "constant acceleration [m/s^2]")}))


def final_speed_scaled(log, cfg):
    from mcjax.metrics import metric_params

    return float(metric_params(cfg, "final_speed_scaled")["scale"] * log.ev[-1, 3])


register_metric("final_speed_scaled", final_speed_scaled, params={"scale": 1.0})


class SlowMerge:
    """No solver: steers nowhere, keeps its speed; reports no solver statistics."""

    def __init__(self, cfg, n_svs):
        self.margin = planner_params(cfg, "slow_merge")["margin"]
        self.np_ = cfg.nmpc.horizon

    def reset(self):
        pass

    def plan(self, obs):
        x_pred = np.tile(np.asarray(obs.ev, float)[:, None], (1, self.np_ + 1))
        return StepPlan(np.zeros(2), x_pred, None, info={"margin": self.margin})


register_planner(PlannerSpec(name="slow_merge", build=SlowMerge, occupancy="estimated",
                             params={"margin": Param(1.0, "kept to the SVs [m]", min=0.0)}))


class Broken:
    def __init__(self, cfg, n_svs):
        raise RuntimeError("this constructor always fails")


register_planner(PlannerSpec(name="broken", build=Broken))
