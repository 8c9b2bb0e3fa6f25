"""Fixtures of the collect tests: a private bus, so parallel test runs never cross-talk."""

from __future__ import annotations

import shutil
import tempfile

import pytest


@pytest.fixture
def private_bus(monkeypatch):
    """Point every session at its own local bus folder (the default unix-socket transport, no IP socket)."""
    folder = tempfile.mkdtemp(prefix="dfmp-test-")  # short (unix socket paths are limited) and mode 0700
    monkeypatch.setenv("DFMP_RUNTIME_DIR", folder)
    yield folder
    shutil.rmtree(folder, ignore_errors=True)
