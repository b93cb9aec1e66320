"""Rare-event estimation in the standard Gaussian space of an episode's random inputs.

z ~ N(0, I_d) are an episode's inputs (the traffic's uniforms are u = Phi(z)); an
``evaluate(z f[n, d]) -> scores f[n] or f[n, K]`` callback (a plain Python callable, never
traced) scores n episodes, failure of mode k being ``score_k >= threshold_k``.

- :mod:`~mcjax.rare.proposal`: defensive Gaussian mean-shift mixtures (weights <= 1/alpha),
  shift bases (identity, time blocks per SV), JSON round trip;
- :mod:`~mcjax.rare.ce`: multilevel (and improved) cross-entropy adaptation, one run per mode;
- :mod:`~mcjax.rare.estimate`: the fresh-batch estimate, its interval and diagnostics, the
  sequential stop, common random numbers;
- :mod:`~mcjax.rare.subset`: subset simulation, the weight-free cross-check;
- :mod:`~mcjax.rare.pareto`: the Pareto k-hat of a weight tail.

Importing this package sets no JAX flag: float64 is entered per call (``jax.enable_x64``).
"""

from mcjax.rare.ce import CEConfig, CELevel, CEResult, cross_entropy, cross_entropy_repeats
from mcjax.rare.estimate import (
    CRNResult,
    Estimate,
    Limits,
    common_random_numbers,
    estimate,
    estimate_repeats,
    run_until,
    summarise,
)
from mcjax.rare.pareto import pareto_khat
from mcjax.rare.proposal import (
    Basis,
    MixtureProposal,
    identity_basis,
    time_block_basis,
)
from mcjax.rare.subset import SubsetConfig, SubsetLevel, SubsetResult, subset_simulation

__all__ = [
    "Basis", "MixtureProposal", "identity_basis", "time_block_basis",
    "CEConfig", "CELevel", "CEResult", "cross_entropy", "cross_entropy_repeats",
    "Limits", "Estimate", "summarise", "estimate", "estimate_repeats", "run_until",
    "CRNResult", "common_random_numbers", "pareto_khat",
    "SubsetConfig", "SubsetLevel", "SubsetResult", "subset_simulation",
]
