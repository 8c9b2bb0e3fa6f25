"""Fixtures of the collect tests: a private Zenoh namespace, so parallel test runs never cross-talk."""

from __future__ import annotations

import os
import uuid

import pytest


@pytest.fixture
def private_bus(tmp_path, monkeypatch):
    """Point ``BusConfig.from_env()`` at a config with a unique Zenoh ``namespace`` (loopback only)."""
    ns = f"collect-test-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    f = tmp_path / "zenoh.json5"
    body = f'mode: "peer", namespace: "{ns}", listen: {{ endpoints: ["tcp/127.0.0.1:0"] }}, '
    body += 'scouting: { multicast: { enabled: true, interface: "lo" } }'
    f.write_text("{ " + body + " }")
    monkeypatch.setenv("DFMP_ZENOH_CONFIG", str(f))
    return ns
