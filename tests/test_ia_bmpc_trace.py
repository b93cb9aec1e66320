"""analysis/ia_bmpc_trace.py's merge-ahead question (docs/design.md §3.6)."""

import sys
from pathlib import Path

import numpy as np
import pytest

import mcjax.planners.nmpc as nmpc_mod
from mcjax.config import Config
from mcjax.dynamics import ev_step
from mcjax.planners import Observation
from mcjax.planners.branch import BranchPlanner

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "analysis"))
from ia_bmpc_trace import ahead_args, solve_ahead  # noqa: E402


@pytest.fixture(scope="module")
def first_step():
    """The V-B scenario's first IA-BMPC step, with the solver arguments it used (on the
    whole tree's NLP, as the analysis solves it)."""
    cfg = Config().replace(**{"scenario.sv_x0_m": [815.0, 772.5], "branch.merge_modes": False})
    pl = BranchPlanner(cfg, 2)
    seen = {}
    orig = nmpc_mod.call_solver

    def call(solver, args):
        seen.setdefault("args", {k: np.array(v, float) if k != "x0" else np.array(v)
                                 for k, v in args.items()})
        return orig(solver, args)

    x = np.array(cfg.scenario.ev_init, float)
    sv_x, sv_v = np.array([815.0, 772.5]), np.array([30.0, 30.0])
    nmpc_mod.call_solver = call
    try:
        pl.plan(Observation(0, x, sv_x, sv_v, np.full(2, 6.0), None))
    finally:
        nmpc_mod.call_solver = orig
    return cfg, pl, seen["args"], pl.last


def test_ahead_args_bound_only_the_sv0_branches_last_x(first_step):
    cfg, pl, args, sol = first_step
    nm, n = pl.nmpc, pl.nmpc.np_
    prob = (0.0, sol.boxes, None, None, None, None, None, None)
    a = ahead_args(nm, args, prob)
    x0 = float(args["p"][0])
    changed = np.flatnonzero(a["lbx"] != args["lbx"])
    want = sorted(nm.layout[("x", b)][n - 1][0] for b in range(3))
    assert changed.tolist() == want
    for b in range(3):  # by hand: the box front at step Np plus d_min, relative to x_0
        i = nm.layout[("x", b)][n - 1][0]
        assert a["lbx"][i] == pytest.approx(sol.boxes[b, -1, 1] + cfg.nmpc.d_min_m - x0)
    dp = np.flatnonzero(a["p"] != args["p"])
    order_at = 6 + 2 * 6 + 2 * 6 * n
    assert set(dp) <= set(range(order_at, order_at + 3))
    np.testing.assert_array_equal(a["p"][order_at:order_at + 3], 1.0)
    for k in ("ubx", "lbg", "ubg"):
        np.testing.assert_array_equal(a[k], args[k])


def test_an_ahead_plan_ends_past_every_sv0_box_by_the_plants_rk4(first_step):
    """Solved at the V-B start (7.5 m ahead at equal speeds): each SV-0 branch's inputs,
    rolled out by the plant's RK4 from x_0, end at least d_min past its box's front."""
    cfg, pl, args, sol = first_step
    nm, n = pl.nmpc, pl.nmpc.np_
    prob = (0.0, sol.boxes, None, None, None, None, None, None)
    a = ahead_args(nm, args, prob)
    res, st, _ = nmpc_mod.call_solver(nm.solver, a)
    assert st["success"]
    w = np.asarray(res["x"]).ravel()
    x0 = args["p"][:5]
    for b in range(3):
        u = w[nm.layout[("u", b)]].T
        x = x0.copy()
        for k in range(n):
            x = ev_step(x, u[:, k], cfg.scenario.dt_s, cfg.vehicle.lf_m, cfg.vehicle.lr_m)
        assert x[0] >= sol.boxes[b, -1, 1] + cfg.nmpc.d_min_m - 1e-5
    status, cost = solve_ahead(nm, a, prob)
    assert status in ("ok", "ok*") and cost == pytest.approx(float(res["f"]), rel=1e-6)
