"""``drho-world scenarios``: the built-in scenarios and what each one is."""

from __future__ import annotations

import argparse
import sys


def register(sub) -> None:
    p = sub.add_parser(
        "scenarios",
        help="list the built-in scenarios, or check goals are reachable",
        description="List the built-in scenarios (names usable with `run` and `launch`) with "
        "their descriptions. With --check, report every robot whose goal the other "
        "robots, parked at theirs, would seal off (success would then depend on who "
        "arrives first); exit status 1 if there is one.",
    )
    p.add_argument(
        "--check",
        nargs="*",
        metavar="SCENARIO",
        default=None,
        help="check these scenarios (names or TOML files; none: every built-in, "
        "random ones at seeds 0-2) instead of listing",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from protocol.scenario import list_scenarios

    if args.check is not None:
        return _check(args.check)
    items = list_scenarios()
    width = max((len(name) for name, _ in items), default=0)
    for name, description in items:
        print(f"{name:<{width}}  {description}".rstrip())
    return 0


def _check(names: list[str]) -> int:
    from drho_world.bench.suites import SUITES
    from protocol.reachability import sealed_goals
    from protocol.scenario import (
        ScenarioError,
        is_random_scenario,
        list_scenarios,
        load_scenario,
    )

    if not names:  # the suites and every built-in file (generators as the suites size them)
        fixed = [n for n, _ in list_scenarios() if not n.endswith("-N")]
        names = list(SUITES["all"]) + [n for n in fixed if n not in SUITES["all"]]
    bad = 0
    for name in names:
        for seed in range(3) if is_random_scenario(name) else (None,):
            label = name if seed is None else f"{name} seed {seed}"
            try:
                sealed = sealed_goals(load_scenario(name, seed=seed))
            except ScenarioError as e:
                print(f"scenarios: {e}", file=sys.stderr)
                return 2
            for s in sealed:
                print(f"{label}: {s.describe()}")
            bad += len(sealed)
            if not sealed:
                print(f"{label}: every goal reachable")
    return 1 if bad else 0
