"""The Monte-Carlo engine: determinism across executors, resume after SIGKILL, dead workers,
bad inputs."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import mcjax
from mcjax.executors import ProcessExecutor
from mcjax.io import load
from mcjax.study import run_study
from mcjax.sweep import from_data

TIMING = [c for c in ("decision_ms_mean", "decision_ms_max", "nmpc_ms_mean", "nmpc_ms_max",
                      "step_ms_mean", "step_ms_max", "decision_ms_std", "nmpc_ms_std",
                      "step_ms_std")]

SMALL = {
    "name": "small", "planners": ["proposed", "dmpc"], "episodes": 3, "seed": 3,
    "base": {"scenario": {"steps": 10}},
    "grid": {"decision.d_min_m": [0.5, 1.0]},
}


def _metrics(df: pd.DataFrame) -> pd.DataFrame:
    df = df.drop(columns=[c for c in TIMING if c in df]).sort_values(["point", "planner",
                                                                       "episode"])
    return df.reset_index(drop=True)


def test_same_rows_for_serial_one_and_two_workers(tmp_path):
    sw = from_data(SMALL)
    a = run_study(sw, tmp_path / "serial", executor="serial", quiet=True)
    b = run_study(sw, tmp_path / "p1", executor="process", workers=1, quiet=True)
    c = run_study(sw, tmp_path / "p2", executor="process", workers=2, quiet=True)
    assert len(a) == 2 * 2 * 3 and not a["failed"].any()
    pd.testing.assert_frame_equal(_metrics(a), _metrics(b))
    pd.testing.assert_frame_equal(_metrics(a), _metrics(c))
    pd.testing.assert_frame_equal(_metrics(load(tmp_path / "p2")), _metrics(c))
    assert "decision.d_min_m" in a.columns and set(a["decision.d_min_m"]) == {0.5, 1.0}


@pytest.mark.slow
def test_same_rows_on_dask(tmp_path):
    pytest.importorskip("distributed")
    sw = from_data(SMALL)
    a = run_study(sw, tmp_path / "serial", executor="serial", quiet=True)
    d = run_study(sw, tmp_path / "dask", executor="dask", dask_local=2, quiet=True)
    pd.testing.assert_frame_equal(_metrics(a), _metrics(d))
    # several episodes per Dask task: the same rows
    e = run_study(sw, tmp_path / "dask3", executor="dask", dask_local=2, quiet=True,
                  dask_batch=5)
    pd.testing.assert_frame_equal(_metrics(a), _metrics(e))


def test_common_random_numbers_across_planners_and_points(tmp_path):
    """Every planner at every sweep point sees the same SV traffic in episode e: the one
    traffic_batch gives for that episode index alone (the swept d_min does not shape it)."""
    from mcjax.config import Config
    from mcjax.traffic.phase import traffic_batch

    sw = from_data(SMALL)
    run_study(sw, tmp_path / "o", executor="serial", quiet=True, traces=True)
    tr = mcjax.load_traces(tmp_path / "o")
    cols = ["sv0_x", "sv0_v", "sv1_x", "sv1_v", "sv0_a", "sv1_a"]
    cfg = Config().replace(**{"scenario.steps": 10, "run.seed": 3})
    seen = 0
    for e in range(3):
        ref = traffic_batch(cfg, [e], ["zero"])
        want = np.column_stack([ref.sv_x[0, :, 0], ref.sv_v[0, :, 0], ref.sv_x[0, :, 1],
                                ref.sv_v[0, :, 1]])
        for (pt, planner), g in tr[tr["episode"] == e].groupby(["point", "planner"]):
            got = g.sort_values("k")[cols].to_numpy()
            np.testing.assert_array_equal(got[:, :4], want, err_msg=f"{pt} {planner} {e}")
            np.testing.assert_array_equal(got[:-1, 4:], ref.sv_a[0])
            seen += 1
    assert seen == 3 * 2 * 2  # episodes x points x planners
    # and the episodes differ from each other (the test would pass on constant traffic)
    a = tr[(tr["episode"] == 0) & (tr["point"] == 0) & (tr["planner"] == "dmpc")]
    b = tr[(tr["episode"] == 1) & (tr["point"] == 0) & (tr["planner"] == "dmpc")]
    assert not np.array_equal(a["sv1_a"].to_numpy()[:-1], b["sv1_a"].to_numpy()[:-1])


def _write_sweep(tmp_path: Path, episodes: int) -> Path:
    p = tmp_path / "sweep.toml"
    p.write_text(f'name = "kill"\nplanners = ["proposed", "dmpc"]\nepisodes = {episodes}\n'
                 'seed = 5\n[base]\nscenario.steps = 8\n')
    return p


def _mcjax(*args, **kw):
    return subprocess.run([sys.executable, "-m", "mcjax.cli", *args], capture_output=True,
                          text=True, **kw)


def test_resume_after_sigkill_equals_uninterrupted_run(tmp_path):
    sweep = _write_sweep(tmp_path, 80)  # 160 tasks; the first part file holds 50 rows
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "mcjax.cli", "run", str(sweep), "--out",
                             str(out), "--executor", "serial", "--quiet"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while time.time() < deadline:  # wait until some but not all rows are on disk
        if list(out.glob("episodes/planner=*/part-*.parquet")):
            break
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = load(out)
    assert 0 < len(partial) < 160
    r = _mcjax("run", str(sweep), "--out", str(out), "--executor", "serial", "--quiet")
    assert r.returncode != 0 and "--resume" in r.stderr  # no silent clobbering
    r = _mcjax("run", str(sweep), "--out", str(out), "--resume", "--executor", "serial",
               "--quiet")
    assert r.returncode == 0, r.stderr
    full = _mcjax("run", str(sweep), "--out", str(tmp_path / "full"), "--executor", "serial",
                  "--quiet")
    assert full.returncode == 0, full.stderr
    a, b = _metrics(load(out)), _metrics(load(tmp_path / "full"))
    assert len(a) == 160 and not a.duplicated(["point", "planner", "episode"]).any()
    pd.testing.assert_frame_equal(a, b)
    assert not list(out.rglob("*.tmp"))


def test_dead_worker_is_retried_once_then_an_infrastructure_failure(tmp_path):
    from mcjax.config import Config, config_hash, to_dict
    from mcjax.traffic.phase import episode_slice, traffic_batch

    cfg = Config().replace(**{"scenario.steps": 5})
    from mcjax.contracts import Task

    tr = episode_slice(traffic_batch(cfg, [0], ["zero"]), 0)
    tasks = [Task(planner="dmpc", cfg_key=config_hash(cfg), cfg=to_dict(cfg), traffic=tr,
                  point=0, episode=i, die=(i == 2)) for i in range(4)]
    got = []
    ex = ProcessExecutor(2)
    try:
        ex.run(tasks, got.append)
    finally:
        ex.close()
    rows = {r.episode: r.row for r in got if r.row is not None}
    lost = [r for r in got if r.infra is not None]
    assert sorted(rows) == [0, 1, 3] and not any(r["failed"] for r in rows.values())
    # the episode that kills its worker gets no row (not the planner's failure), a reason
    assert len(lost) == 1 and lost[0].episode == 2 and "died" in lost[0].infra


@pytest.mark.parametrize("content,needle", [
    ("planners = [\n", "malformed TOML"),
    ('planners = ["proposed"]\nepisodes = 2\n[base]\ndecision.nope = 1\n', "decision.nope"),
    ('planners = ["teleport"]\n', "teleport"),
    ('planners = ["proposed"]\nepisodes = 0\n', "episodes"),
    ('planners = ["proposed"]\nepisodes = -3\n', "episodes"),
    ('planners = ["proposed"]\n[base]\nscenario.dt_s = 0\n', "scenario.dt_s"),
    ('planners = ["proposed"]\n[base]\nscenario.horizon = 0\n', "scenario.horizon"),
    ('planners = ["proposed"]\n[base]\ndecision.d_min_m = "wide"\n', "decision.d_min_m"),
    ('planners = ["proposed"]\n[grid]\n"decision.bogus" = [1, 2]\n', "decision.bogus"),
])
def test_bad_sweeps_fail_early_with_one_line_and_no_output(tmp_path, content, needle):
    p = tmp_path / "s.toml"
    p.write_text(content)
    out = tmp_path / "out"
    r = _mcjax("run", str(p), "--out", str(out))
    assert r.returncode == 2
    assert needle in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_bad_distribution_and_output_dirs(tmp_path):
    d = tmp_path / "cdf.csv"
    d.write_text("xi,cdf\n-1,0.1\n0,nan\n1,0.9\n")
    p = tmp_path / "s.toml"
    p.write_text(f'planners = ["proposed"]\nepisodes = 1\n[base]\ndistribution.path = "{d}"\n'
                 "scenario.steps = 3\n")
    r = _mcjax("run", str(p), "--out", str(tmp_path / "o1"))
    assert r.returncode == 2 and "cdf[1]" in r.stderr
    d.write_text("xi,cdf\n-1,0.5\n0,0.4\n1,0.9\n")
    r = _mcjax("run", str(p), "--out", str(tmp_path / "o1"))
    assert r.returncode == 2 and "non-decreasing" in r.stderr
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    good = _write_sweep(tmp_path, 1)
    if os.geteuid() != 0:  # root can write anywhere
        r = _mcjax("run", str(good), "--out", str(ro / "x"))
        assert r.returncode == 2 and "not writable" in r.stderr
    r = _mcjax("episode", "--replay", str(tmp_path / "missing.csv"))
    assert r.returncode == 2 and "not found" in r.stderr


def test_csv_format_and_manifest(tmp_path):
    sweep = _write_sweep(tmp_path, 2)
    r = _mcjax("run", str(sweep), "--out", str(tmp_path / "o"), "--format", "csv",
               "--executor", "serial", "--quiet", "--traces")
    assert r.returncode == 0, r.stderr
    csv = pd.read_csv(tmp_path / "o" / "episodes.csv")
    assert len(csv) == 4
    import json

    m = json.loads((tmp_path / "o" / "manifest.json").read_text())
    assert m["status"] == "complete" and m["master_seed"] == 5 and m["counts"]["rows"] == 4
    assert {"jax", "casadi", "numpy", "python", "host", "git_commit"} <= set(m)
    import pyarrow.parquet as pq

    part = next((tmp_path / "o" / "episodes").rglob("*.parquet"))
    assert b"mcjax.provenance" in pq.read_schema(part).metadata
    # traces: one dataset, one file per planner, the key in every row
    files = sorted((tmp_path / "o" / "steps").rglob("*.parquet"))
    assert [f.parent.name for f in files] == ["planner=dmpc", "planner=proposed"]
    tr = mcjax.load_traces(tmp_path / "o")
    assert len(tr) == 4 * (8 + 1) and not tr.duplicated(["point", "planner", "episode", "k"]).any()
    assert np.isfinite(tr["ev_x"]).all()
    one = mcjax.load_traces(tmp_path / "o", planner="dmpc", episodes=[1])
    assert set(one["planner"]) == {"dmpc"} and set(one["episode"]) == {1} and len(one) == 9
    raw = pd.read_parquet(tmp_path / "o" / "steps")  # readable by pandas in one call
    assert {"point", "episode", "k", "planner"} <= set(raw.columns) and len(raw) == len(tr)
    rep = _mcjax("report", str(tmp_path / "o"), "--table", "4")
    assert rep.returncode == 0 and "dmpc" in rep.stdout
    rep = _mcjax("report", str(tmp_path / "o"), "--compare", "proposed", "dmpc")
    assert rep.returncode == 0 and "proposed - dmpc" in rep.stdout


def test_a_kill_inside_compaction_loses_and_duplicates_nothing(tmp_path):
    from mcjax.io import COMPACT_PART, OutputDir, _write_parquet

    out = OutputDir(tmp_path / "o")
    out.check()
    out.open()
    rows = [{"point": 0, "planner": "dmpc", "episode": e, "failed": False, "x": float(e)}
            for e in range(4)]
    out.write_rows(rows[:2], {})
    out.write_rows(rows[2:], {})
    # the state right after the compacted file landed and before the old parts were removed
    d = out.episodes_dir / "planner=dmpc"
    parts = sorted(d.glob("part-*.parquet"))
    all_rows = pd.concat([pd.read_parquet(p) for p in parts], ignore_index=True)
    _write_parquet(all_rows, d / COMPACT_PART, {})  # as mcjax writes it: with its checksum
    df = load(tmp_path / "o")
    assert list(df["episode"]) == [0, 1, 2, 3]
    df = out.compact({})
    assert list(df["episode"]) == [0, 1, 2, 3]
    assert [p.name for p in d.glob("part-*.parquet")] == [COMPACT_PART]


def test_trace_parts_of_differing_schemas_merge_into_one_file(tmp_path):
    """Many flushes (one per row) write many trace parts; a column that is all-null in one
    part (an IA-BMPC step column only later filled) and typed in another is unified."""
    import pyarrow.parquet as pq

    sw = from_data({**SMALL, "grid": {}, "planners": ["dmpc"], "episodes": 3})
    run_study(sw, tmp_path / "o", executor="serial", quiet=True, traces=True, flush_rows=1)
    files = sorted((tmp_path / "o" / "steps").rglob("*.parquet"))
    assert len(files) == 1  # merged from 3 parts
    tr = mcjax.load_traces(tmp_path / "o")
    assert sorted(set(tr["episode"])) == [0, 1, 2] and len(tr) == 3 * 11
    assert not tr.duplicated(["point", "planner", "episode", "k"]).any()
    # and directly: a null column in the first part, bool in the second
    from mcjax.io import _merge_trace_parts, _write_parquet

    d = tmp_path / "m" / "planner=x"
    d.mkdir(parents=True)
    _write_parquet(pd.DataFrame({"point": [0], "episode": [0], "k": [0], "flag": [None]}),
                   d / "part-0000000001.parquet", {})
    _write_parquet(pd.DataFrame({"point": [0], "episode": [1], "k": [0], "flag": [True],
                                 "extra": [1.5]}), d / "part-0000000002.parquet", {})
    _merge_trace_parts(d, {"m": "v"})
    (only,) = list(d.glob("*.parquet"))
    t = pq.read_table(only)
    assert t.num_rows == 2 and str(t.schema.field("flag").type) == "bool"
    assert t.column("extra").to_pylist() == [None, 1.5]
    assert t.schema.metadata[b"m"] == b"v"


def test_the_manifest_records_what_a_resume_and_a_reader_need(tmp_path, monkeypatch):
    """In process (where mutation testing sees it): the manifest names each point's config
    and its hash, the executor, the counts and the input files by content hash; a run that
    fails after writing rows keeps all of that and says "interrupted"."""
    import hashlib
    import json
    from importlib import resources

    from mcjax.config import config_hash
    from mcjax.distribution import BUILTIN_FILE
    from mcjax.io import OutputDir, OutputError, file_sha256

    shipped = resources.files("mcjax").joinpath("data", BUILTIN_FILE).read_bytes()
    user = tmp_path / "dist.csv"
    user.write_bytes(shipped)
    sw = from_data({**SMALL, "episodes": 1, "base": {**SMALL["base"],
                                                     "distribution": {"path": str(user)}}})
    d = tmp_path / "o"
    run_study(sw, d, executor="serial", quiet=True)
    m = json.loads((d / "manifest.json").read_text())
    assert m["executor"] == "serial" and m["counts"]["total"] == 2 * 2 * 1
    assert m["counts"]["rows"] == 4 and m["counts"]["done_before"] == 0
    for p, pt in zip(sw.points(), m["points"], strict=True):
        assert pt["config_hash"] == config_hash(p.config)
    assert m["inputs"][f"distribution {user}"] == hashlib.sha256(shipped).hexdigest()
    assert file_sha256(user) == hashlib.sha256(shipped).hexdigest()

    def broken(self, metadata, expected=None):
        raise OSError("disk full")

    monkeypatch.setattr(OutputDir, "compact", broken)
    with pytest.raises(OutputError, match="disk full"):  # one line, what to do
        run_study(sw, tmp_path / "x", executor="serial", quiet=True)
    m2 = json.loads((tmp_path / "x" / "manifest.json").read_text())
    assert m2["status"] == "interrupted" and "disk full" in m2["error"]
    assert m2["sweep"] == m["sweep"] and m2["points"] == m["points"]


def test_readers_return_exactly_the_rows_asked_for(tmp_path):
    """mcjax.load: the key and metric columns only (no pandas index column); load_traces
    filters by point as well as planner and episode, and ignores files that are not its
    parts (a user's note in steps/)."""
    sw = from_data({**SMALL, "episodes": 1})
    d = tmp_path / "o"
    run_study(sw, d, executor="serial", quiet=True, traces=True)
    df = load(d)
    assert "index" not in df.columns and list(df.columns[:3]) == ["point", "planner", "episode"]
    assert list(df.index) == list(range(len(df)))
    (d / "steps" / "planner=dmpc" / "README.txt").write_text("my notes")
    tr = mcjax.load_traces(d, points=[1])
    assert set(tr["point"]) == {1} and set(tr["planner"]) == {"proposed", "dmpc"}
    both = mcjax.load_traces(d)
    assert len(tr) == len(both) / 2 and set(both["point"]) == {0, 1}
