"""Test fixtures: JAX in float64 (set at this entry point, as the CLI and the library's
traffic entry points do; importing mcjax sets nothing), and the NLPs' functions interpreted
(compiling each of the suite's many problems would dominate a fresh machine's run;
tests/test_codegen.py compiles on purpose)."""

import os

os.environ.setdefault("MCJAX_CODEGEN", "0")

from mcjax.traffic._jax import setup  # noqa: E402

setup()


def load_analysis(name: str):
    """analysis/NAME.py as a module (the scripts are not a package)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "analysis" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
