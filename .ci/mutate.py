"""`make mutate`: mutation testing of mcjax's core modules with mutmut.

For each module: its mutants are generated (mutmut's own operators), a seeded random sample
of them (``--sample``, all with 0) is run against the fast tests that cover that module,
and the kill rate is printed per module with the surviving mutants' names
(``.venv/bin/mutmut show NAME`` prints one). Full runs of every mutant against the whole
suite take many hours on two cores; the sample bounds the time and its size is printed
beside each rate.
"""

import argparse
import random
import re
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# module -> the in-process tests that exercise it (subprocess tests would not see mutants)
MODULES = {
    "mcjax/stats.py": ["tests/test_stats.py"],
    "mcjax/metrics.py": ["tests/test_metrics.py"],
    "mcjax/episode.py": ["tests/test_episode.py", "tests/test_metrics.py"],
    "mcjax/io.py": ["tests/test_study.py", "tests/test_stats.py"],
    "mcjax/study.py": ["tests/test_study.py"],
}


SETUP_CFG = ROOT / "setup.cfg"  # mutmut's configuration, written per module, then removed


def _config(module: str, tests: list[str]) -> str:
    lines = ["[mutmut]", "source_paths =", "    mcjax", "only_mutate =", f"    {module}",
             "also_copy =", "    sweeps/", "    analysis/", "    tests/",
             "pytest_add_cli_args_test_selection ="]
    lines += [f"    {t}" for t in tests]
    lines += ["process_isolation = spawn", ""]
    return "\n".join(lines)


def _results() -> dict[str, str]:
    out = subprocess.run([str(ROOT / ".venv/bin/mutmut"), "results", "--all", "true"],
                         cwd=ROOT, capture_output=True, text=True)
    res = {}
    for line in out.stdout.splitlines():
        m = re.match(r"\s*(\S+): (\S+)", line)
        if m:
            res[m.group(1)] = m.group(2)
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sample", type=int, default=60, help="mutants per module (0: all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("modules", nargs="*", default=list(MODULES))
    a = ap.parse_args()
    if SETUP_CFG.exists():
        print(f"{SETUP_CFG}: exists; mutmut's configuration would replace it", file=sys.stderr)
        return 2
    rows = []
    try:
        for module in a.modules:
            shutil.rmtree(ROOT / "mutants", ignore_errors=True)
            SETUP_CFG.write_text(_config(module, MODULES[module]))
            mutmut = str(ROOT / ".venv/bin/mutmut")
            # generate (and collect the tests' coverage) without running any mutant
            subprocess.run([mutmut, "run", "no-such-mutant"], cwd=ROOT, capture_output=True)
            names = sorted(_results())
            if not names:
                print(f"{module}: no mutants generated", file=sys.stderr)
                continue
            rng = random.Random(a.seed)
            pick = names if a.sample <= 0 or a.sample >= len(names) else sorted(
                rng.sample(names, a.sample))
            subprocess.run([mutmut, "run", *pick], cwd=ROOT, capture_output=True)
            res = _results()
            done = {n: res.get(n, "?") for n in pick}
            killed = sum(v in ("killed", "timeout") for v in done.values())
            survived = sorted(n for n, v in done.items() if v == "survived")
            untested = sum(v.startswith("no") for v in done.values())  # "no tests"
            rows.append((module, len(names), len(pick), killed, survived, untested))
            counts = ", ".join(f"{k} {v}" for k, v in sorted(Counter(done.values()).items()))
            print(f"{module}: {counts}")
            print(f"{module}: {killed}/{len(pick)} killed (timeouts included), "
                  f"{len(survived)} survived, {untested} in code no selected test runs, of a "
                  f"sample of {len(names)} mutants; survived: {', '.join(survived)}", flush=True)
    finally:
        SETUP_CFG.unlink(missing_ok=True)
    print("\n| module | mutants | sampled | killed | survived | not run by the tests | "
          "kill rate (of those run) |\n|---|---|---|---|---|---|---|")
    for module, total, n, killed, survived, untested in rows:
        ran = killed + len(survived)
        rate = f"{100 * killed / ran:.0f} %" if ran else "-"
        print(f"| {module} | {total} | {n} | {killed} | {len(survived)} | {untested} | {rate} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
