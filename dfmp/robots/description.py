"""Where each arm's URDF lives (example-robot-data, on disk) and how to load it with pin.

Each :class:`~dfmp.robots.spec.ArmSpec` carries its :class:`~dfmp.robots.spec.ArmDescription` (written
in the robot's module under :mod:`dfmp.robots.models`): the URDF inside example-robot-data, the
tool-centre-point (TCP) frame and, where the URDF has none, the frame it hangs from and its offset,
plus the URDF bodies replaced by our own parallel-jaw gripper.

The pin model returned by :func:`load_pin_model` holds exactly the arm's joints (others, such as the
Panda's finger joints, are locked) and has the TCP frame ``ArmSpec.ee_frame``.
"""

from __future__ import annotations

import importlib.metadata
import re
from functools import cache
from pathlib import Path

import numpy as np

from dfmp.robots.errors import RobotError
from dfmp.robots.spec import ArmSpec


@cache
def robots_dir() -> Path:
    """example-robot-data's ``robots/`` folder (installed by pip, read from disk, never downloaded)."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        raise RobotError("example-robot-data is not installed (pip install example-robot-data)") from None
    root = Path(str(dist.locate_file("cmeel.prefix/share/example-robot-data/robots")))
    if not root.is_dir():
        raise RobotError(f"example-robot-data robots folder not found at {root}")
    return root


def urdf_path(arm: ArmSpec) -> Path:
    """Absolute path of the arm's URDF."""
    p = robots_dir() / arm.description.urdf
    if not p.is_file():
        raise RobotError(f"URDF for {arm.name!r} missing: {p}")
    return p


def urdf_for_mujoco(arm: ArmSpec) -> str:
    """The arm's URDF text made loadable by MuJoCo.

    Visual (DAE) elements are dropped (MuJoCo cannot load DAE; the STL collision meshes are drawn
    instead), ``package://`` paths become absolute, and a ``<mujoco><compiler>`` block keeps static
    frames (``fusestatic="false"``) so tool frames survive.
    """
    txt = urdf_path(arm).read_text()
    txt = re.sub(r"<visual\b.*?</visual>", "", txt, flags=re.S)
    txt = txt.replace("package://example-robot-data/robots/", str(robots_dir()) + "/")
    block = '<mujoco><compiler strippath="false" fusestatic="false" discardvisual="false"/></mujoco>'
    txt, n = re.subn(r"(<robot\b[^>]*>)", r"\1" + block, txt, count=1)
    if n != 1:
        raise RobotError(f"URDF for {arm.name!r} has no <robot> element")
    return txt


def load_pin_model(arm: ArmSpec):  # -> pinocchio.Model
    """pin model of one arm (base frame = arm base), with only ``arm.joint_names`` free and the TCP frame.

    Joints not in the spec are locked at 0. Returns a ``pinocchio.Model`` with ``nq == arm.n_joints``
    in spec order and a frame named ``arm.ee_frame``.
    """
    import pinocchio as pin

    desc = arm.description
    full = pin.buildModelFromUrdf(str(urdf_path(arm)))
    missing = [j for j in arm.joint_names if not full.existJointName(j)]
    if missing:
        raise RobotError(f"joints {missing} not in {desc.urdf}; it has {list(full.names)[1:]}")
    lock = [full.getJointId(n) for n in list(full.names)[1:] if n not in arm.joint_names]
    model = pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full
    order = [model.getJointId(j) for j in arm.joint_names]
    if order != sorted(order):
        raise RobotError(f"{arm.name}: spec joint order {arm.joint_names} differs from the URDF's tree order")
    if desc.tcp_parent is not None and not model.existFrame(arm.ee_frame):
        parent_id = model.getFrameId(desc.tcp_parent)
        if parent_id >= model.nframes:
            raise RobotError(f"{arm.name}: TCP parent frame {desc.tcp_parent!r} not in the URDF")
        parent = model.frames[parent_id]
        offset = pin.SE3(np.eye(3), np.array(desc.tcp_offset_m, dtype=float))
        model.addFrame(pin.Frame(arm.ee_frame, parent.parentJoint, parent_id, parent.placement * offset, pin.FrameType.OP_FRAME))
    if not model.existFrame(arm.ee_frame):
        raise RobotError(f"{arm.name}: end-effector frame {arm.ee_frame!r} not in the model")
    return model
