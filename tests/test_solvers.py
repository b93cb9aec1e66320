"""IPOPT and fatrop solve the same NMPC (Eq. 11): same closed loops on recorded steps."""

import numpy as np
import pytest

from mcjax.config import Config
from mcjax.episode import run_episode
from mcjax.traffic.phase import episode_slice, traffic_batch


@pytest.mark.parametrize("planner", ["proposed", "rmpc"])
def test_ipopt_and_fatrop_give_the_same_closed_loop(planner):
    base = Config().replace(**{"scenario.steps": 24})
    traffic = episode_slice(traffic_batch(base, [3]), 0)
    runs = {}
    for solver in ("ipopt", "fatrop"):
        cfg = base.replace(**{"nmpc.solver": solver})
        runs[solver] = run_episode(cfg, planner, traffic, trace=True)
    a, b = runs["ipopt"].trace, runs["fatrop"].trace
    cols = ["ev_x", "ev_y", "ev_phi", "ev_v", "ev_a"]
    # the claim beside NMPCConfig.solver: the same trajectories to 1e-4 (measured 2.1e-5 m
    # for rmpc over these 24 steps)
    assert np.max(np.abs(a[cols].to_numpy() - b[cols].to_numpy())) < 1e-4
    assert runs["ipopt"].metrics["nmpc_failures"] == runs["fatrop"].metrics["nmpc_failures"] == 0
    assert list(a["maneuver"].dropna()) == list(b["maneuver"].dropna())
