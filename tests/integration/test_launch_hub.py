"""The launcher's hub port: the world binds it before any other session opens, and a port taken
in between is replaced (picked, not held: a session on port 0 may be handed the same one)."""

from __future__ import annotations

import io
import socket

import pytest

from drho_world.launcher import Launcher, LaunchError, LaunchOptions, accepts_tcp

pytestmark = pytest.mark.integration


def test_launch_with_its_port_in_use_says_so_and_exits(procs, tmp_path, ns):
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        proc = procs.start(
            "launch",
            "empty-swap-2",
            "--quiet",
            "--namespace",
            ns,
            "--port",
            str(port),
            "--record",
            str(tmp_path / "run.mcap"),
        )
        rc = proc.wait(60)
    out, err = procs.output(proc)
    assert rc == 3, f"{out}\n{err}"
    assert f"port {port} (--port) is already in use" in err


def test_hub_picks_another_port_when_the_world_finds_its_own_taken(tmp_path, ns):
    with socket.socket() as held:
        # Bound, not listening: the probe before the start sees nothing, the world's bind fails,
        # as when a session took the port between the pick and the world's bind.
        held.bind(("127.0.0.1", 0))
        taken = held.getsockname()[1]
        said = io.StringIO()
        launcher = Launcher(
            LaunchOptions(
                scenario="empty-swap-2",
                namespace=ns,
                record=str(tmp_path / "run.mcap"),
                start_timeout_s=30.0,
            ),
            out=said,
        )
        launcher.port = taken
        try:
            world = launcher._start_hub(2)
            assert launcher.port != taken
            assert world.proc.poll() is None and accepts_tcp(launcher.port)
            assert [c.name for c in launcher.children] == ["world"]
        finally:
            launcher.stop_all()
    assert f"port {taken} was taken before the world bound it" in said.getvalue()


def test_hub_gives_up_on_a_world_that_fails_for_another_reason(tmp_path, ns):
    said = io.StringIO()
    launcher = Launcher(
        LaunchOptions(
            scenario=str(tmp_path / "missing.toml"), namespace=ns, record=str(tmp_path / "run.mcap")
        ),
        out=said,
    )
    with pytest.raises(LaunchError, match="exited with status .* before listening"):
        launcher._start_hub(1)
    assert launcher.children == [] and "instead" not in said.getvalue()
