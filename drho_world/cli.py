"""``drho-world``: the simulated world, its recorder and the tools around a run.

Each subcommand lives in its own module under ``drho_world.commands`` with a
``register(subparsers)`` that adds its parser and sets ``func(args) -> int`` (the exit status).
Heavy imports (pymunk, zenoh, mcap) happen inside ``func`` so ``--help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMAND_MODULES = [
    "drho_world.commands.launch",
    "drho_world.commands.run",
    "drho_world.commands.scenarios",
    "drho_world.commands.goal",
    "drho_world.commands.record",
    "drho_world.commands.recover",
    "drho_world.commands.inspect",
    "drho_world.commands.plot",
    "drho_world.commands.view",
    "drho_world.commands.export",
    "drho_world.commands.bench_world",
    "drho_world.commands.bench",
    "drho_world.commands.bench_cost",
]

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_CRASH = 0, 1, 2, 3


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="drho-world",
        description="drho's world: pymunk simulator, recorder, launcher and run inspection.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        # No subcommand: the main job, the default fleet (same as `drho-world launch`).
        args = parser.parse_args(["launch", *(argv or [])])
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
