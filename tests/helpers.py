"""Helpers for tests: free ports, process lifetimes, loopback Zenoh sessions, polling."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Background:
    """Runs ``fn(stop)`` in a daemon thread (``stop``: a ``threading.Event`` to watch) until
    ``close()``: the fake worlds of the agent tests publish from one."""

    def __init__(self, fn) -> None:
        self.stop = threading.Event()
        self._thread = threading.Thread(target=fn, args=(self.stop,), daemon=True)
        self._thread.start()

    def close(self, timeout_s: float = 2.0) -> None:
        self.stop.set()
        self._thread.join(timeout_s)


class Procs:
    """Starts processes in their own process group and kills them all at teardown."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.items: list[tuple[subprocess.Popen, Path, Path]] = []

    def start(
        self,
        *args: str,
        module: str = "drho_world",
        name: str | None = None,
        env: dict | None = None,
    ) -> subprocess.Popen:
        tag = name or f"p{len(self.items)}"
        out, err = self.tmp / f"{tag}.out", self.tmp / f"{tag}.err"
        e = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
        proc = subprocess.Popen(
            [sys.executable, "-m", module, *args],
            stdout=out.open("w"),
            stderr=err.open("w"),
            stdin=subprocess.DEVNULL,
            cwd=self.tmp,
            env=e,
            start_new_session=True,
        )
        self.items.append((proc, out, err))
        return proc

    def output(self, proc: subprocess.Popen) -> tuple[str, str]:
        for p, out, err in self.items:
            if p is proc:
                return out.read_text(), err.read_text()
        raise KeyError(proc)

    def stop(self, proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 15.0) -> int:
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                pass
        try:
            return proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
            raise

    def kill_all(self) -> None:
        for proc, _, _ in self.items:
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait(5)


def zenoh_test_session(connect_port: int | None = None, listen_port: int | None = None):
    """A peer session on loopback only (multicast off, gossip on). It listens on a port picked
    here, never the one it connects to: a listener on port 0 may be handed the very port, just
    freed by ``free_port``, that the process under test is about to bind."""
    import zenoh

    if listen_port is None:
        listen_port = free_port()
        while listen_port == connect_port:
            listen_port = free_port()
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "true")
    listen = [f"tcp/127.0.0.1:{listen_port}"]
    cfg.insert_json5("listen/endpoints", json.dumps(listen))
    if connect_port:
        cfg.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{connect_port}"]))
    return zenoh.open(cfg)


def wait_for(pred, timeout: float = 20.0, interval: float = 0.05, what: str = "condition"):
    """Poll ``pred()`` until truthy; return its value or fail the test naming ``what``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(interval)
    pytest.fail(f"timed out after {timeout} s waiting for {what}")


def clearances_needed(robot):
    """A built-in scenario's start keeps 0.5 m from obstacles beyond the robot's radius (the
    paper's layouts), its final goal 0.2 m, a route waypoint in between, which threads a gap,
    0.3 m. Goals 0.2 m: 0.5 m forced two Fireflies parked side by side across a 3 m arm to
    +-0.7 m, sealing the way for a Neo bound beyond them (see drho_world.reachability)."""
    pts = [robot.start_xy] + [w.p for w in robot.waypoints]
    return [(p, 0.5 if i == 0 else 0.2 if i == len(pts) - 1 else 0.3) for i, p in enumerate(pts)]


def gate_toml(
    *,
    wall_y_m: float = 1.55,
    length_m: float = 8.0,
    parked: str = "firefly",
    late: str = "neo",
    start_y_m: float = 0.7,
    gate_x_m: float = 4.0,
    left_y_m: float = 0.7,
    right_goal=(4.0, -0.7),
    late_goal=(6.5, 0.0),
    duration_s: float = 20.0,
) -> str:
    """A scenario's TOML: a corridor between two walls along x (centred at +-``wall_y_m``,
    0.1 m thick), robots "left" and "right" (model ``parked``) from x 0.5 to goals across it
    (left at ``(gate_x_m, left_y_m)``), and "late" (model ``late``) from x 1.5 to ``late_goal``
    beyond them: the layout whose goals drho_world.reachability judges."""
    walls = "".join(
        f'[[obstacles]]\nkind = "wall"\nfrom = [0.0, {y}]\nto = [{length_m}, {y}]\n'
        for y in (wall_y_m, -wall_y_m)
    )
    robots = [
        ("left", parked, (0.5, start_y_m), (gate_x_m, left_y_m)),
        ("right", parked, (0.5, -start_y_m), right_goal),
        ("late", late, (1.5, 0.0), late_goal),
    ]
    return (
        f"duration_s = {duration_s}\n"
        + walls
        + "".join(
            f'[[robots]]\nname = "{n}"\nmodel = "{m}"\nstart = [{s[0]}, {s[1]}]\n'
            f"goal = [{g[0]}, {g[1]}]\n"
            for n, m, s, g in robots
        )
    )


def assert_png_drawn(png: Path) -> None:
    """``png`` is a PNG of some size with a figure on it, not a blank canvas (needs matplotlib)."""
    import numpy as np
    from matplotlib.image import imread

    data = Path(png).read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 5000, png
    img = imread(png)
    assert img.shape[0] > 100 and img.shape[1] > 100, png
    # Something other than the background was drawn: many distinct grey levels.
    grey = (img[::4, ::4, :3].mean(axis=2) * 255).astype(np.uint8)
    assert np.unique(grey).size > 20, png
