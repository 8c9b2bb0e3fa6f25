"""Test-wide settings: offscreen MuJoCo rendering, and a fixed seed for hypothesis."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

try:  # torch's dynamo imports triton, which segfaults when loaded after MuJoCo created an EGL context
    import torch._dynamo  # noqa: F401
except ImportError:
    pass
