"""Table IV (per-step computation time) of an mcjax output directory:
`python analysis/table4.py DIR`."""

import argparse

import mcjax
from mcjax.stats import render, table4

ap = argparse.ArgumentParser(description=__doc__)
ap.add_argument("out_dir")
ap.add_argument("--format", default="markdown", choices=["markdown", "latex", "csv"])
a = ap.parse_args()
print(render(table4(mcjax.load(a.out_dir)), a.format, "4"))
