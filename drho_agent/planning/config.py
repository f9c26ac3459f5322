"""Planner configuration for one robot: its model's figures plus an optional TOML override file.

The override file holds top-level keys named like the fields of ``PlannerConfig``; an unknown key
or a value of the wrong type is rejected with the file, the key and what was expected.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path


class ConfigError(ValueError):
    """A planner configuration file that cannot be used."""


def _check_type(path: str, key: str, value, default):
    """Coerce ``value`` to the type of ``default`` (int -> float allowed) or raise ConfigError."""
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, str):
        ok = isinstance(value, str)
    else:
        ok = True  # None defaults or structured values: trust the planner's own validation
    if not ok:
        raise ConfigError(f"{path}: {key}: expected {type(default).__name__}, got "
                          f"{type(value).__name__} {value!r}")
    return value


def load_overrides(path: str | None) -> dict:
    if path is None:
        return {}
    p = Path(path)
    try:
        with p.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def planner_config_for(robot, overrides_path: str | None = None):
    """A ``PlannerConfig`` for ``robot`` (a ``drho_world.scenario.RobotSpec``): its model's
    figures, its own goal tolerance (a scenario may set one per robot), then the overrides."""
    from drho_agent.planning.planner import PlannerConfig

    base = PlannerConfig.from_model(robot.model, goal_tol_m=robot.goal_tol_m)
    overrides = load_overrides(overrides_path)
    known = {f.name: f for f in dataclasses.fields(PlannerConfig)}
    changes = {}
    for key, value in overrides.items():
        if key not in known:
            raise ConfigError(f"{overrides_path}: {key}: unknown planner parameter; expected one "
                              f"of {', '.join(sorted(known))}")
        changes[key] = _check_type(overrides_path, key, value, getattr(base, key))
    try:
        return dataclasses.replace(base, **changes)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{overrides_path}: {exc}") from None
