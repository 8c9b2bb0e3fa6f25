"""Test-wide settings: offscreen MuJoCo rendering, and a fixed seed for hypothesis."""

import os
import sys

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

# torch's compiler stack (torch._dynamo -> triton, pulled in by torch.optim and torchvision) segfaults when it is
# first imported after MuJoCo created an EGL context in the same process. The product never mixes the two in
# that order (collect and train are separate processes); the test session does, so import it first.
import torch._dynamo  # noqa: E402, F401
import torchvision  # noqa: E402, F401


def pytest_collection_modifyitems(session, config, items):
    """Run the LeRobot interop tests last. Once the `lerobot` library (datasets, torchcodec, av) is imported into
    the test process, a Gello leader node spawned from it no longer hears the emulated Dynamixel bus on its
    pseudo-terminal (seen in tests/collect/test_collect_live.py; cause not found yet, the product never has both
    in one process). Running them last keeps every other test independent of that."""
    items.sort(key=lambda item: "test_collect_lerobot" in item.nodeid)


@pytest.fixture
def child_env() -> dict[str, str]:
    """Environment for a ``python -m dfmp ...`` child process: this checkout and the test's imports on
    PYTHONPATH, offscreen MuJoCo rendering."""
    return {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
