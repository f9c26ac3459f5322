"""A fleet bench's JSON as the markdown table of ``docs/benchmarks.md``.

``python -m drho_world.bench.report BENCH.json`` prints it; ``--docs FILE`` writes it into FILE
in place of the table after the ``bench-table`` marker line.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

MARKER = "<!-- bench-table:"
END = "<!-- end bench-table -->"

COLUMNS = (
    "scenario",
    "runs",
    "success",
    "collisions",
    "min clearance m",
    "makespan s",
    "lower bound s",
    "ratio",
    "stalled",
)


class ReportError(ValueError):
    """A bench JSON or docs file that cannot be used."""


def _num(x, digits: int) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{digits}f}" if isinstance(x, float) else str(x)


def markdown(doc: dict, source: str = "bench JSON") -> str:
    """The table of a ``drho-world bench --json`` document, headed by its machine and commit."""
    try:
        summary = doc["summary"]
        rows = [
            (
                s["scenario"],
                str(s["runs"]),
                f"{s['success']}/{s['runs']}",
                _num(s["collisions"], 0),
                _num(s["min_clearance_m"], 3),
                _num(s["makespan_s"], 1),
                _num(s["lower_bound_s"], 1),
                _num(s["makespan_ratio"], 2),
                _num(s["stalled"], 0),
            )
            for s in summary
        ]
    except (KeyError, TypeError) as exc:
        raise ReportError(f"{source}: not a drho-world bench JSON (missing {exc})") from None
    head = (
        f"Machine: {doc.get('machine') or 'not recorded'}. "
        f"Commit: {doc.get('commit') or 'not recorded'}. "
        f"{len(doc.get('runs', []))} runs in lockstep."
    )
    lines = [
        head,
        "",
        "| " + " | ".join(COLUMNS) + " |",
        "|" + "|".join("---" for _ in COLUMNS) + "|",
    ]
    for r in rows:
        name = f"**{r[0]}**" if r[0] == "all" else r[0]
        lines.append("| " + " | ".join((name, *r[1:])) + " |")
    return "\n".join(lines)


def replace_table(text: str, table: str, source: str = "docs") -> str:
    """``text`` with the block between the marker line and the end marker set to ``table``."""
    lines = text.splitlines()
    start = next((i for i, line in enumerate(lines) if line.startswith(MARKER)), None)
    if start is None:
        raise ReportError(f"{source}: no line starting with {MARKER!r}")
    end = next((i for i in range(start + 1, len(lines)) if lines[i].strip() == END), None)
    tail = lines[end + 1 :] if end is not None else lines[start + 1 :]
    return "\n".join(lines[: start + 1] + ["", table, "", END] + tail) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m drho_world.bench.report",
        description="A drho-world bench JSON as a markdown table.",
    )
    ap.add_argument("json", metavar="BENCH.json", help="output of drho-world bench --json")
    ap.add_argument(
        "--docs", metavar="FILE", help="write the table into FILE after its bench-table marker"
    )
    args = ap.parse_args(argv)
    try:
        doc = json.loads(Path(args.json).read_text())
        table = markdown(doc, args.json)
        if args.docs:
            path = Path(args.docs)
            path.write_text(replace_table(path.read_text(), table, args.docs))
        else:
            print(table)
    except (OSError, json.JSONDecodeError, ReportError) as exc:
        print(f"report: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
