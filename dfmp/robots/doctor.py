"""``dfmp doctor`` checks contributed by ``robots``: is every registered robot's URDF installed?"""

from __future__ import annotations


def checks() -> list:
    """One row per registered robot (built-in and plugin): its arms' URDFs are on disk."""
    from dfmp.doctor import Check
    from dfmp.errors import DfmpError
    from dfmp.robots.description import urdf_path
    from dfmp.robots.spec import ROBOTS, get_robot_spec

    out = []
    for robot in ROBOTS:
        try:
            arms = get_robot_spec(robot).arms
            for arm in arms:
                urdf_path(arm)  # raises when the file is missing
            out.append(Check(f"robot {robot}", True, ", ".join(sorted({a.description.urdf for a in arms}))))
        except DfmpError as e:
            out.append(Check(f"robot {robot}", False, str(e), "pip install example-robot-data"))
    return out
