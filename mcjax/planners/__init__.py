"""Planners: a registry keyed by name, filled the same way for the built-in four and for
third-party packages (the ``mcjax.planners`` entry-point group, see :mod:`mcjax.plugins`).

- :mod:`mcjax.planners.base`: the interface (:class:`Observation`, :class:`StepPlan`,
  :class:`Planner`, :class:`PlannerSpec`);
- :mod:`mcjax.planners.decision`: Algorithm 1 and the reference-speed QP (Eq. 10);
- :mod:`mcjax.planners.nmpc`: the NMPC (Eq. 11) and the solve / retry / fallback cycle
  shared by every NMPC-based planner;
- :mod:`mcjax.planners.reference`: the authors' exact NLP layouts (``variant = "reference"``);
- :mod:`mcjax.planners.proposed`: proposed / dmpc / rmpc; :mod:`mcjax.planners.branch`:
  ia-bmpc.

Importing this package imports no solver: specs build their planners lazily.
"""

from __future__ import annotations

from mcjax.config import Config
from mcjax.planners.base import Observation, Planner, PlannerSpec, StepPlan

__all__ = ["Observation", "Planner", "PlannerSpec", "StepPlan", "register_planner",
           "get_spec", "build_planner", "planner_names", "planner_params", "PLANNERS"]

PLANNERS: dict[str, PlannerSpec] = {}


def register_planner(spec: PlannerSpec) -> PlannerSpec:
    """Add (or replace) a planner; sweeps and ``mcjax episode --planner`` may then name it.
    Its name becomes a folder of the dataset (``planner=NAME``): a name that is not a safe
    path component is refused (ValueError, by :class:`PlannerSpec` and here again, for a
    spec whose name was changed after it was made)."""
    if not isinstance(spec, PlannerSpec):
        raise TypeError(f"register_planner: expected a PlannerSpec, got {type(spec).__name__}")
    spec.__post_init__()
    PLANNERS[spec.name] = spec
    return spec


def _discover() -> None:
    from mcjax.plugins import load_entry_points

    load_entry_points("mcjax.planners")


def planner_names() -> list[str]:
    _discover()
    return list(PLANNERS)


def get_spec(name: str) -> PlannerSpec:
    if name not in PLANNERS:
        _discover()
    try:
        return PLANNERS[name]
    except KeyError:
        raise KeyError(f"planner = {name!r}: unknown (known: {', '.join(PLANNERS)})") from None


def planner_params(cfg: Config, name: str) -> dict:
    """A planner's parameters: its table in ``cfg`` over its declared defaults."""
    from mcjax.plugins import table_defaults

    return {**table_defaults(get_spec(name).params), **cfg.plugins.get(name, {})}


def build_planner(cfg: Config, name: str, n_svs: int) -> Planner:
    """A planner object for one worker (its CasADi solvers are built here, once)."""
    return get_spec(name).build(cfg, n_svs)


def _occupancy_planner(name: str):
    def build(cfg: Config, n_svs: int) -> Planner:
        from mcjax.planners.proposed import OccupancyPlanner

        return OccupancyPlanner(cfg, name, n_svs)

    return build


def _branch_planner(cfg: Config, n_svs: int) -> Planner:
    from mcjax.planners.branch import BranchPlanner

    return BranchPlanner(cfg, n_svs)


for _spec in (
    PlannerSpec(name="proposed", build=_occupancy_planner("proposed"), occupancy="estimated",
                description="online-estimated acceleration bounds (the paper's method)"),
    PlannerSpec(name="dmpc", build=_occupancy_planner("dmpc"), occupancy="zero",
                description="deterministic MPC: SVs keep their speed"),
    PlannerSpec(name="rmpc", build=_occupancy_planner("rmpc"), occupancy="worst_case",
                description="robust MPC: worst-case accelerations [-mu g, mu g]"),
    PlannerSpec(name="ia-bmpc", build=_branch_planner,
                description="interaction-aware branch MPC (docs/design.md §2.7)"),
):
    register_planner(_spec)
