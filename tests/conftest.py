"""Test fixtures: JAX in float64 (set at this entry point, as the CLI and the library's
traffic entry points do; importing mcjax sets nothing)."""

from mcjax.traffic._jax import setup

setup()
