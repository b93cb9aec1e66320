"""mcjax from Python: run a small sweep, read its rows and its provenance, run it again
with a parameter changed. ``python examples/api.py OUT_DIR`` (tests/test_plugins.py runs it).
"""

import sys

import mcjax


def main(out: str) -> None:
    sweep = {"name": "api-example", "planners": ["dmpc"], "episodes": 2,
             "grid": {"scenario.sv_x0_m": [[800.0, 770.0], [805.0, 770.0]]}}
    df = mcjax.run(sweep, out, overwrite=True, workers=2)  # a DataFrame, a row per episode
    print(df[["point", "planner", "episode", "scenario.sv_x0_m", "success", "min_d_sv0"]])
    print("rows:", len(mcjax.load(out)))  # the same rows, read back and verified
    print("status:", mcjax.manifest(out)["status"])


# the process pool's workers start by importing this file: in a script, run under this guard
if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "results/api")
