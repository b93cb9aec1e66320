"""The hand-overs between the parts of a study (docs/design.md §4.5), one frozen type each,
passed unchanged from the traffic phase to the executors to the episode loop and back:

- :class:`EpisodeTraffic`: one episode's traffic (the traffic phase's output; a batch has a
  leading episode axis E);
- :class:`Task`: one (sweep point, planner, episode) to run, with that episode's traffic and
  everything a worker needs to rebuild its config without any registry;
- :class:`TaskResult`: what came back: the episode's row (and trace), or why there is none.

This module imports neither JAX nor a solver: pool workers import it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, NamedTuple

__all__ = ["EpisodeTraffic", "Task", "TaskResult", "TaskKey", "WorkerSetup"]


class EpisodeTraffic(NamedTuple):
    """One episode's traffic (K = scenario.steps, S = SVs, N = scenario.horizon); arrays
    are numpy (or JAX inside the traffic phase, where batches add a leading axis E).

    A NamedTuple, so that JAX treats it as a pytree (vmap, tree_map) and it is immutable."""

    ev_init: Any  # f[5] the EV's initial state
    init_draws: Any  # i[] candidates drawn for the initial states (1: the first was possible)
    init_ok: Any  # b[] a physically possible initial state was found
    sv_x: Any  # f[K+1, S] SV positions at steps 0..K [m]
    sv_v: Any  # f[K+1, S] SV speeds [m/s]
    sv_a: Any  # f[K, S] applied accelerations (row k: from k to k+1) [m/s^2]
    acc_bounds: Any  # f[K, S, 2] estimated bounds [min I_k, max I_k] [m/s^2]
    occupancy: Mapping[str, Any]  # policy -> f[K, S, N+1, 2] longitudinal boxes [lo, hi]
    # policy -> b[K, S, N+1] empty exact reachable set (not sent to workers)
    occupancy_empty: Mapping[str, Any] = MappingProxyType({})
    needs_full: Any = False  # b[] the O(N^2) reachability sweep was required


TaskKey = tuple[int, str, int]  # (point, planner, episode)


@dataclass(frozen=True, kw_only=True)
class Task:
    """One episode of one planner at one sweep point."""

    point: int
    planner: str
    episode: int
    cfg_key: str  # the point's config hash (workers cache configs and planners by it)
    cfg: Mapping[str, Any]  # the point's resolved config as plain data
    traffic: EpisodeTraffic  # with only the occupancy policy this planner reads
    trace: bool = False  # also return the per-step trace
    metrics: tuple[str, ...] | None = None  # registry names to compute (None: every one)
    user_metrics: tuple[str, ...] = ()  # module:function specs to import in the worker
    modules: tuple[str, ...] = ()  # the sweep's modules, imported in the worker
    import_paths: tuple[str, ...] = ()  # folders appended to sys.path in the worker
    # these metrics also on every prefix of the episode (states 0..k+1 for k = 0..K-1):
    # the running score of splitting along time (docs/design.md §6.7); None: none
    running: tuple[str, ...] | None = None
    # fault injection for the tests: the worker dies / a solver call never returns
    die: bool = False
    hang_s: float = 0.0

    @property
    def key(self) -> TaskKey:
        return (self.point, self.planner, self.episode)


@dataclass(frozen=True, kw_only=True)
class TaskResult:
    """A task's outcome. Exactly one of: ``row`` (the episode ran, maybe failed: its row
    says so), ``infra`` (it got no result through no fault of its planner: a worker died, a
    cluster lost it; ``--resume`` computes it), ``fatal`` (the run must stop: a plugin's
    constructor raised, a module cannot be imported, a metric broke the row contract)."""

    point: int
    planner: str
    episode: int
    row: dict[str, Any] | None = None
    trace: Any = None  # pandas.DataFrame of the per-step trace, with --traces
    running: Any = None  # with Task.running: K dicts, the metrics of each prefix
    worker: str = ""  # the fingerprint of the code and versions that computed it
    infra: str | None = None
    fatal: str | None = None

    @property
    def key(self) -> TaskKey:
        return (self.point, self.planner, self.episode)

    @classmethod
    def of(cls, task: Task, **kw: Any) -> TaskResult:
        return cls(point=task.point, planner=task.planner, episode=task.episode, **kw)


@dataclass(frozen=True, kw_only=True)
class WorkerSetup:
    """What every worker process does once, before its first task: import the sweep's
    modules and user metrics, and build the planners of the first sweep point."""

    # (config key, resolved config data, planner, SVs) of the planners built up front
    planners: tuple[tuple[str, Mapping[str, Any], str, int], ...] = ()
    modules: tuple[str, ...] = ()
    import_paths: tuple[str, ...] = ()
    user_metrics: tuple[str, ...] = ()
