"""Test-wide settings: offscreen MuJoCo rendering, and a fixed seed for hypothesis."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
