"""What the fleet benches (``bench``, ``bench-cost``) share: the run directory, the JSON, and
their flags' argument types."""

from __future__ import annotations

import argparse
import json
import math
import shutil
import tempfile
from pathlib import Path

EXIT_USAGE = 2  # a flag or path that cannot be used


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


def finish(
    table: str,
    doc: dict,
    status: int,
    *,
    done: int,
    planned: int,
    interrupted: bool,
    json_path: str | None,
    out_dir: Path,
    temp: bool,
    all_ok: bool,
    err,
) -> int:
    """How every fleet bench ends: print ``table``, say an interruption (status 130), write
    ``doc`` to ``json_path``, keep or remove the run directory; returns the exit status.
    ``err(msg)`` reports to stderr under the command's name."""
    print(table, flush=True)
    if interrupted:
        status = 130
        err(f"interrupted after {done} of {planned} runs")
    if json_path:
        try:
            write_json(json_path, doc)
        except OSError as exc:
            err(f"--json: {exc}")
            status = status or EXIT_USAGE
    if keep_or_remove(out_dir, temp, all_ok):
        err(f"recordings and logs in {out_dir}/")
    return status
