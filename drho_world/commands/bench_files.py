"""What the fleet benches (``bench``, ``bench-cost``) do with files: the run directory, the JSON."""

from __future__ import annotations

import json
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
