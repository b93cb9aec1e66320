"""Test fixtures: JAX in float64 (set at this entry point, as the CLI and the library's
traffic entry points do; importing mcjax sets nothing), and the NLPs' functions interpreted
(compiling each of the suite's many problems would dominate a fresh machine's run;
tests/test_codegen.py compiles on purpose)."""

import os

os.environ.setdefault("MCJAX_CODEGEN", "0")

from mcjax.traffic._jax import setup  # noqa: E402

setup()
