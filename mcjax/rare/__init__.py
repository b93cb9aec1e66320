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

Typical use (``evaluate`` runs the episodes of a z batch; ``B`` a time-block basis)::

    cfg = CEConfig()                                    # improved CE, 500 episodes a level
    ce = cross_entropy(k1, evaluate, B, threshold, cfg) # ce.proposal frozen, ce.history
    est = run_until(k2, ce.proposal, evaluate, threshold, rel_error=0.1, budget=50_000)
    episodes = ce.n_evaluated + est.n                   # est.warnings empty: trust est.lo/hi
    check = subset_simulation(k3, evaluate, B.d, threshold)   # weight-free cross-check

Keep the shift basis low-dimensional (m << 50): a full d = 255 shift from CE's elite samples
degenerates the weights (the CE history and the estimate warn).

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
