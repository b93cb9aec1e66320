"""Occupancy policies: the acceleration set each planner's occupancies assume (paper §V).

A policy is a value, :class:`OccupancyPolicy`: its name (what ``PlannerSpec.occupancy`` and
a study's task name, data in the config), a pure function from the estimated bounds Û_k
to the set [lo, hi] the reachability of Eq. 8 uses, and the reachability method it runs
with. The traffic phase knows no particular policy: it maps every requested policy object
through :func:`mcjax.traffic.reachability.occupancy`, so adding one is one entry in
:data:`BUILTIN` (nothing else to edit in lockstep).

- ``estimated``: Û_k = [min I_k, max I_k] (Eq. 7), the proposed planner;
- ``zero``: {0}, DMPC: constant velocity on the fine grid whatever
  ``reachability.method`` (docs/design.md §2.6);
- ``worst_case``: [-w, w], w = ``reachability.worst_case_acc_mps2``, RMPC.

This module imports no JAX (``mcjax.planners.base`` takes the names from it in workers that
never import JAX); the bound functions run inside the traced traffic phase and import
``jax.numpy`` there.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ["OccupancyPolicy", "BUILTIN", "POLICIES", "get_policy", "resolve_policies"]


@dataclass(frozen=True)
class OccupancyPolicy:
    """A planner's occupancy policy (static, hashable: a jit static argument).

    ``acc_set(acc_bounds, params) -> (lo, hi)``: acc_bounds f[K, S, 2] the estimated bounds
    Û_k of every step and SV, ``params`` the phase's numbers
    (:class:`mcjax.traffic.phase.ScenarioParams`); lo, hi f[K, S]. ``method``: the
    reachability method it always uses, or None for ``reachability.method``.
    """

    name: str
    acc_set: Callable[[Any, Any], tuple[Any, Any]]
    method: str | None = None
    description: str = ""

    def reach_method(self, configured: str) -> str:
        """The reachability method of this policy under ``reachability.method = configured``."""
        return self.method or configured


def _estimated(acc_bounds, params):
    return acc_bounds[..., 0], acc_bounds[..., 1]


def _zero(acc_bounds, params):
    import jax.numpy as jnp

    z = jnp.zeros(acc_bounds.shape[:-1])
    return z, z


def _worst_case(acc_bounds, params):
    import jax.numpy as jnp

    w = params.worst_case
    shape = acc_bounds.shape[:-1]
    return jnp.full(shape, -w), jnp.full(shape, w)


# The one list of policies: the names, their order (a study's tasks follow it) and the
# functions. mcjax.planners.base.OCCUPANCY_POLICIES and mcjax.traffic.phase.POLICIES are
# its names.
BUILTIN: tuple[OccupancyPolicy, ...] = (
    OccupancyPolicy("estimated", _estimated,
                    description="Û_k = [min I_k, max I_k] (Eq. 7): the proposed planner"),
    OccupancyPolicy("zero", _zero, method="exact",
                    description="{0}: DMPC, constant velocity on the fine grid "
                                "(docs/design.md §2.6)"),
    OccupancyPolicy("worst_case", _worst_case,
                    description="[-w, w], w = reachability.worst_case_acc_mps2: RMPC"),
)
POLICIES: tuple[str, ...] = tuple(p.name for p in BUILTIN)
_BY_NAME = {p.name: p for p in BUILTIN}
assert len(_BY_NAME) == len(BUILTIN), "two occupancy policies of one name"


def get_policy(policy: str | OccupancyPolicy) -> OccupancyPolicy:
    """The policy object of a name (an object is returned as it is)."""
    if isinstance(policy, OccupancyPolicy):
        return policy
    try:
        return _BY_NAME[policy]
    except (KeyError, TypeError):
        raise ValueError(f"policy {policy!r}: unknown (known: {list(POLICIES)})") from None


def resolve_policies(policies: Sequence[str | OccupancyPolicy]) -> tuple[OccupancyPolicy, ...]:
    """Names (or objects) -> policy objects, once, outside traced code, each once (the
    occupancies are keyed by name)."""
    out: dict[str, OccupancyPolicy] = {}
    for p in policies:
        obj = get_policy(p)
        out.setdefault(obj.name, obj)
    return tuple(out.values())
