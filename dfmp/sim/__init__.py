"""MuJoCo scenes, tasks with success checks, scripted experts, offscreen rendering.

May import: the spine (`dfmp`) and `robots`. Never `train`, `collect` or `deploy`.
"""

import os as _os

# Offscreen rendering by default (a headless appliance has no display); set before mujoco is imported.
_os.environ.setdefault("MUJOCO_GL", "egl")
_os.environ.setdefault("PYOPENGL_PLATFORM", _os.environ["MUJOCO_GL"] if _os.environ["MUJOCO_GL"] in ("egl", "osmesa") else "egl")
