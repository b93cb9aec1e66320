"""Table III (paper §V-A) of an mcjax output directory: `python analysis/table3.py DIR`."""

import argparse

import mcjax
from mcjax.stats import render, table3

ap = argparse.ArgumentParser(description=__doc__)
ap.add_argument("out_dir")
ap.add_argument("--format", default="markdown", choices=["markdown", "latex", "csv"])
a = ap.parse_args()
print(render(table3(mcjax.load(a.out_dir)), a.format, "3"))
