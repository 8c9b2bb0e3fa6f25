"""Where each arm's URDF lives (example-robot-data, on disk) and how to load it with pin.

Each arm name of :mod:`dfmp.robots.spec` has one :class:`ArmDescription`: the URDF inside
example-robot-data, the tool-centre-point (TCP) frame and, where the URDF has none, the frame it
hangs from and its offset, plus the URDF bodies replaced by our own parallel-jaw gripper.

The pin model returned by :func:`load_pin_model` holds exactly the arm's joints (others, such as the
Panda's finger joints, are locked) and has the TCP frame ``ArmSpec.ee_frame``.
"""

from __future__ import annotations

import importlib.metadata
import re
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from dfmp.robots.errors import RobotError
from dfmp.robots.spec import ArmSpec


@dataclass(frozen=True)
class ArmDescription:
    """How an arm's model is made from its URDF.

    Attributes:
        urdf: path of the URDF relative to example-robot-data's ``robots/`` folder.
        tcp_parent: frame/body the TCP hangs from when the URDF has no TCP frame, else None.
        tcp_offset_m: (3,) TCP position in ``tcp_parent`` [m] (ignored when tcp_parent is None).
        remove_bodies: URDF bodies removed from the MuJoCo model (replaced by our gripper).
        mount_body: body the gripper housing is attached to in MuJoCo (None: no housing geom).
    """

    urdf: str
    tcp_parent: str | None = None
    tcp_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    remove_bodies: tuple[str, ...] = ()
    mount_body: str | None = None


DESCRIPTIONS: dict[str, ArmDescription] = {
    # UR5 has no gripper in its URDF: a 2F-85-like gripper whose fingertip centre is 0.15 m past the flange.
    "ur5": ArmDescription(
        urdf="ur_description/urdf/ur5_robot.urdf", tcp_parent="tool0", tcp_offset_m=(0.0, 0.0, 0.15), mount_body="tool0"
    ),
    # Panda's URDF has the hand and its TCP; its mesh fingers are replaced by box fingers.
    "panda": ArmDescription(
        urdf="panda_description/urdf/panda.urdf", remove_bodies=("panda_leftfinger", "panda_rightfinger")
    ),
}


def description(arm_name: str) -> ArmDescription:
    """The :class:`ArmDescription` of an arm model name; unknown names list the known ones."""
    try:
        return DESCRIPTIONS[arm_name]
    except KeyError:
        raise RobotError(f"no description for arm {arm_name!r}; known: {', '.join(sorted(DESCRIPTIONS))}") from None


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


def urdf_path(arm_name: str) -> Path:
    """Absolute path of the arm's URDF."""
    p = robots_dir() / description(arm_name).urdf
    if not p.is_file():
        raise RobotError(f"URDF for {arm_name!r} missing: {p}")
    return p


def urdf_for_mujoco(arm_name: str) -> str:
    """The arm's URDF text made loadable by MuJoCo.

    Visual (DAE) elements are dropped (MuJoCo cannot load DAE; the STL collision meshes are drawn
    instead), ``package://`` paths become absolute, and a ``<mujoco><compiler>`` block keeps static
    frames (``fusestatic="false"``) so tool frames survive.
    """
    txt = urdf_path(arm_name).read_text()
    txt = re.sub(r"<visual\b.*?</visual>", "", txt, flags=re.S)
    txt = txt.replace("package://example-robot-data/robots/", str(robots_dir()) + "/")
    block = '<mujoco><compiler strippath="false" fusestatic="false" discardvisual="false"/></mujoco>'
    txt, n = re.subn(r"(<robot\b[^>]*>)", r"\1" + block, txt, count=1)
    if n != 1:
        raise RobotError(f"URDF for {arm_name!r} has no <robot> element")
    return txt


def load_pin_model(arm: ArmSpec):  # -> pinocchio.Model
    """pin model of one arm (base frame = arm base), with only ``arm.joint_names`` free and the TCP frame.

    Joints not in the spec are locked at 0. Returns a ``pinocchio.Model`` with ``nq == arm.n_joints``
    in spec order and a frame named ``arm.ee_frame``.
    """
    import pinocchio as pin

    desc = description(arm.name)
    full = pin.buildModelFromUrdf(str(urdf_path(arm.name)))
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
