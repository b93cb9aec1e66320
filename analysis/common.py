"""What the analysis scripts share: reading a finished mcjax output."""

import json
from pathlib import Path

import pandas as pd

import mcjax


def read_complete(d: str) -> tuple[pd.DataFrame, dict]:
    """The episode table and manifest of a finished run; exits with a one-line error for
    any other."""
    root = Path(d)
    manifest = json.loads((root / "manifest.json").read_text())
    if manifest.get("status") != "complete":
        raise SystemExit(f"{d}: the run is not complete (status {manifest.get('status')!r})")
    return mcjax.load(root), manifest
