"""``drho-world scenarios``: the built-in scenarios and what each one is."""

from __future__ import annotations

import argparse


def register(sub) -> None:
    p = sub.add_parser(
        "scenarios", help="list the built-in scenarios",
        description="List the built-in scenarios (names usable with `run` and `launch`) with "
                    "their descriptions.")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from drho_world.scenario import list_scenarios

    items = list_scenarios()
    width = max((len(name) for name, _ in items), default=0)
    for name, description in items:
        print(f"{name:<{width}}  {description}".rstrip())
    return 0
