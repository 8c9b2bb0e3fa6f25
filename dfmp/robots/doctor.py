"""``dfmp doctor`` checks contributed by ``robots``: are the robot descriptions installed?"""

from __future__ import annotations

from pathlib import Path


def _share_dir() -> Path | None:
    from importlib.metadata import PackageNotFoundError, distribution

    try:
        dist = distribution("example-robot-data")
    except PackageNotFoundError:
        return None
    for f in dist.files or ():
        s = str(f)
        if s.endswith("ur_description/urdf/ur5_robot.urdf"):
            return Path(str(dist.locate_file(f))).parents[2]
    return None


def checks() -> list:
    from dfmp.doctor import Check

    root = _share_dir()
    out = []
    for robot, rel in (("ur5", "ur_description/urdf/ur5_robot.urdf"), ("panda", "panda_description/urdf/panda.urdf")):
        path = root / rel if root else None
        ok = bool(path and path.is_file())
        out.append(Check(f"robot description: {robot}", ok, str(path) if ok else "URDF not found", "pip install example-robot-data"))
    return out
