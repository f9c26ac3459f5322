"""What the fleet benches (``bench``, ``bench-cost``) share: the run directory, the JSON, and
their flags' argument types."""

from __future__ import annotations

import argparse
import json
import math
import shutil
import tempfile
from pathlib import Path


def run_dir(out_dir: str | None, prefix: str) -> tuple[Path, bool]:
    """``(directory for the runs' recordings and logs, whether it is a temporary one)``; raises
    ``OSError`` when it cannot be made."""
    temp = out_dir is None
    path = Path(tempfile.mkdtemp(prefix=prefix) if temp else out_dir)
    path.mkdir(parents=True, exist_ok=True)
    return path, temp


def keep_or_remove(path: Path, temp: bool, all_ok: bool) -> bool:
    """Remove a temporary run directory when every run went well; True if it was kept."""
    if temp and all_ok:
        shutil.rmtree(path, ignore_errors=True)
        return False
    return True


def write_json(path: str, doc: dict) -> None:
    """``doc`` as indented JSON (numpy values as lists); raises ``OSError``."""
    Path(path).write_text(json.dumps(doc, indent=1, default=_jsonable) + "\n")


def _jsonable(x):
    """numpy scalars and arrays, for json.dumps."""
    if hasattr(x, "tolist"):
        return x.tolist()
    return str(x)


def sim_seconds(text: str) -> float:
    """argparse type: a number of sim seconds > 0."""
    try:
        s = float(text)
    except ValueError:
        s = math.nan
    if not (math.isfinite(s) and s > 0):
        raise argparse.ArgumentTypeError(f"expected a number of sim s > 0, got {text!r}")
    return s
