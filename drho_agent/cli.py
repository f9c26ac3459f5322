"""``drho-agent``: one robot's planner process, and the planner's offline benchmarks.

Each subcommand lives in its own module under ``drho_agent.commands`` with a
``register(subparsers)`` that adds its parser and sets ``func(args) -> int`` (the exit status).
Heavy imports happen inside ``func`` so ``--help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMAND_MODULES = [
    "drho_agent.commands.run",
    "drho_agent.commands.bench_perception",
    "drho_agent.commands.bench_planner",
    "drho_agent.commands.bench_crowd",
    "drho_agent.commands.replay",
    "drho_agent.commands.router",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="drho-agent",
        description="drho's agent: one robot's decentralized planner, and its benchmarks.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
