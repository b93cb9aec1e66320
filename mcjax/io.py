"""Outputs of a study: a Hive-partitioned parquet dataset of episode rows, optional traces,
and a manifest with full provenance. Every file is written to a temp file and renamed.

Layout of ``DIR``::

    manifest.json                      resolved sweep, versions, git commit, host, counts
    episodes/planner=NAME/part-*.parquet   one row per (point, planner, episode)
    episodes.csv                       with --format csv
    steps/planner=NAME/point=P/episode=I.parquet   with --traces

Resume: completed (point, planner, episode) keys are read back from the parts; when a run
completes, each planner's parts are compacted into one file sorted by (point, episode), so
an interrupted-then-resumed run ends with the same dataset as an uninterrupted one.
"""

from __future__ import annotations

import json
import os
import platform
import socket
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import pandas as pd

__all__ = ["OutputDir", "OutputError", "load", "provenance", "atomic_write"]

KEY = ["point", "planner", "episode"]
COMPACT_PART = "part-0000000000.parquet"  # sorts first: its rows win over duplicates


class OutputError(RuntimeError):
    """A problem with the output directory (exists, unwritable, not a study)."""


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


_UMASK = _umask()


def atomic_write(path: Path, write) -> None:
    """Call ``write(tmp_path)`` then rename onto ``path``; nothing partial is left behind."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp creates 0600; give the usual permissions
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _git_commit() -> str | None:
    try:
        here = Path(__file__).resolve().parent
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                             text=True, timeout=5)
        return out.stdout.strip() or None if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def provenance() -> dict[str, Any]:
    """Versions and host facts (no JAX import here: workers never need it)."""
    import importlib.metadata as md

    def ver(pkg):
        try:
            return md.version(pkg)
        except md.PackageNotFoundError:
            return None

    return {
        "mcjax": ver("mcjax"), "git_commit": _git_commit(), "python": platform.python_version(),
        "jax": ver("jax"), "casadi": ver("casadi"), "numpy": ver("numpy"),
        "pandas": ver("pandas"), "pyarrow": ver("pyarrow"), "host": socket.gethostname(),
        "platform": platform.platform(),
    }


class OutputDir:
    """The output directory of one study run."""

    def __init__(self, root: str | Path, resume: bool = False, overwrite: bool = False):
        self.root = Path(root)
        self.episodes_dir = self.root / "episodes"
        self.steps_dir = self.root / "steps"
        if self.root.exists() and any(self.root.iterdir()):
            if not (resume or overwrite):
                raise OutputError(f"--out {str(self.root)!r}: exists and is not empty "
                                  "(use --resume to continue it or --overwrite to replace it)")
            if resume and not (self.root / "manifest.json").is_file():
                raise OutputError(f"--out {str(self.root)!r}: no manifest.json, not a study "
                                  "to resume")
            if overwrite and not resume:
                self._clear()
            for stale in self.root.rglob(".*.tmp"):  # a write interrupted by a kill
                stale.unlink()
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            probe = self.root / ".write-probe"
            probe.write_text("")
            probe.unlink()
        except OSError as e:
            raise OutputError(f"--out {str(self.root)!r}: not writable ({e.strerror})") from None
        self._part = int(time.time() * 1e3) % 10**10

    def _clear(self) -> None:
        import shutil

        for p in self.root.iterdir():
            if p.is_dir():
                shutil.rmtree(p)
            else:
                p.unlink()

    # ------------------------------------------------------------------ manifest
    def read_manifest(self) -> dict[str, Any] | None:
        p = self.root / "manifest.json"
        return json.loads(p.read_text()) if p.is_file() else None

    def write_manifest(self, manifest: dict[str, Any]) -> None:
        text = json.dumps(manifest, indent=2, default=str)
        atomic_write(self.root / "manifest.json", lambda t: Path(t).write_text(text))

    # ------------------------------------------------------------------ episodes
    def done_keys(self) -> set[tuple[int, str, int]]:
        df = self.read_episodes()
        if df.empty:
            return set()
        return set(zip(df["point"].astype(int), df["planner"].astype(str),
                       df["episode"].astype(int), strict=True))

    def write_rows(self, rows: list[dict[str, Any]], metadata: dict[str, str]) -> None:
        """Append episode rows as new part files (one per planner), atomically."""
        if not rows:
            return
        df = pd.DataFrame(rows)
        for planner, part in df.groupby("planner", sort=True):
            self._part += 1
            d = self.episodes_dir / f"planner={planner}"
            path = d / f"part-{self._part:010d}.parquet"
            self._write_parquet(part.drop(columns=["planner"]), path, metadata)

    def _write_parquet(self, df: pd.DataFrame, path: Path, metadata: dict[str, str]) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.Table.from_pandas(df, preserve_index=False)
        meta = dict(table.schema.metadata or {})
        meta.update({k.encode(): v.encode() for k, v in metadata.items()})
        table = table.replace_schema_metadata(meta)
        atomic_write(path, lambda t: pq.write_table(table, t))

    def read_episodes(self) -> pd.DataFrame:
        return _read_parts(self.episodes_dir)

    def compact(self, metadata: dict[str, str]) -> pd.DataFrame:
        """One sorted file per planner (the reader has dropped duplicate keys already)."""
        df = self.read_episodes()
        if df.empty:
            return df
        df = df.sort_values(KEY, kind="stable").reset_index(drop=True)
        for planner, part in df.groupby("planner", sort=True):
            d = self.episodes_dir / f"planner={planner}"
            target = d / COMPACT_PART
            # the compacted file replaces any earlier one atomically *before* the parts it
            # contains are removed: a kill in between leaves duplicates, which readers drop,
            # never a loss
            self._write_parquet(part.drop(columns=["planner"]).reset_index(drop=True), target,
                                metadata)
            for p in d.glob("part-*.parquet"):
                if p != target:
                    p.unlink()
        return load(self.root)

    def write_csv(self, df: pd.DataFrame) -> None:
        atomic_write(self.root / "episodes.csv", lambda t: df.to_csv(t, index=False))

    def write_trace(self, planner: str, point: int, episode: int, trace: pd.DataFrame) -> None:
        d = self.steps_dir / f"planner={planner}" / f"point={point}"
        path = d / f"episode={episode}.parquet"
        atomic_write(path, lambda t: trace.to_parquet(t, index=False))


def _read_parts(episodes_dir: Path) -> pd.DataFrame:
    """All part files of the Hive-partitioned dataset, with the ``planner`` column back."""
    frames = []
    for p in sorted(episodes_dir.glob("planner=*/part-*.parquet")):
        df = pd.read_parquet(p)
        df["planner"] = p.parent.name.split("=", 1)[1]
        frames.append(df)
    if not frames:
        return pd.DataFrame()
    return pd.concat(frames, ignore_index=True).drop_duplicates(KEY, keep="first")


def load(root: str | Path) -> pd.DataFrame:
    """A study's episode rows as one DataFrame (``mcjax.load``), sorted by point, planner,
    episode, with those three columns first."""
    root = Path(root)
    if not (root / "episodes").is_dir():
        raise OutputError(f"{str(root)!r}: no episodes/ dataset (not an mcjax output directory)")
    out = _read_parts(root / "episodes")
    if out.empty:
        return out
    cols = KEY + [c for c in out.columns if c not in KEY]
    return out[cols].sort_values(KEY, kind="stable").reset_index(drop=True)


def load_traces(root: str | Path, planner: str, point: int = 0) -> dict[int, pd.DataFrame]:
    """Per-step traces of one planner and sweep point (written with ``--traces``)."""
    d = Path(root) / "steps" / f"planner={planner}" / f"point={point}"
    out = {}
    for p in sorted(d.glob("episode=*.parquet")):
        out[int(p.stem.split("=", 1)[1])] = pd.read_parquet(p)
    return out
