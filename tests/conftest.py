"""Shared fixtures: free loopback ports, unique namespaces, processes killed at teardown.

Integration tests start real processes (``python -m drho_world ...``) and real Zenoh sessions on
loopback: peer mode, multicast scouting off, explicit ``tcp/127.0.0.1:<port>`` endpoints and a
unique namespace each, so tests can run side by side.
"""

from __future__ import annotations

import uuid

import pytest

from tests.helpers import Procs, free_port, zenoh_test_session


@pytest.fixture
def port() -> int:
    return free_port()


@pytest.fixture
def ns() -> str:
    return "t" + uuid.uuid4().hex[:12]


@pytest.fixture
def procs(tmp_path):
    p = Procs(tmp_path)
    yield p
    p.kill_all()


@pytest.fixture
def zsession_factory():
    opened = []

    def make(connect_port: int | None = None, listen_port: int | None = None):
        s = zenoh_test_session(connect_port, listen_port)
        opened.append(s)
        return s

    yield make
    for s in opened:
        try:
            s.close()
        except Exception:
            pass
