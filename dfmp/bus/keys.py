"""Key expressions, in one place. Every robot has its own namespace ``dfmp/<robot_id>/...``.

:data:`TABLE` lists every key with what it carries and who publishes it; ``docs/wire.md`` is rendered
from it and from the message layouts (``python -m dfmp.wire``).
"""

from __future__ import annotations

import re

from dfmp.errors import ConfigError

ROOT = "dfmp"
_ID = re.compile(r"^[A-Za-z0-9_\-]+$")
EPISODE_VERBS = ("start", "keep", "discard", "stop")

# (key expression, what it carries, who publishes / serves it). A message name is a dfmp.messages class.
TABLE: tuple[tuple[str, str, str], ...] = (
    ("dfmp/<rid>/state", "JointState", "robot node, every driver cycle"),
    ("dfmp/<rid>/ee_pose", "EndEffectorPose", "robot node (pin FK), every k-th cycle"),
    ("dfmp/<rid>/objects", "JointState", "sim robot node: task object state (names, values), stamped like the state"),
    ("dfmp/<rid>/command", "JointCommand", "the lease holder: teleop bridge, deploy controller or replay"),
    ("dfmp/<rid>/command/applied", "JointCommand", "robot node: the command its safety layer passed (clamped target, the command's stamp and source)"),
    ("dfmp/<rid>/command/rejected", "EpisodeEvent", "robot node: kind REJECTED, info \"<source>: <reason>\""),
    ("dfmp/<rid>/leader", "JointCommand", "leader node (source leader:<name>): the leader's joint readings"),
    ("dfmp/<rid>/camera/<name>", "CameraFrame", "camera node, or the sim robot node"),
    ("dfmp/<rid>/display/state", "JointState", "robot node: a copy of the state at about 30 Hz for viewers (best effort, never waits)"),
    ("dfmp/<rid>/display/camera/<name>", "CameraFrame", "camera node, or the sim robot node: a copy of the frames at about 10 Hz for viewers (best effort, never waits)"),
    ("dfmp/<rid>/policy/chunk", "ActionChunk", "policy node"),
    ("dfmp/<rid>/policy/status", "queryable", "policy node: JSON status, names a promised stream that does not arrive"),
    ("dfmp/<rid>/controller/status", "queryable", "controller node: JSON status"),
    ("dfmp/<rid>/episode/events", "EpisodeEvent", "recorder; the sim robot node (START on reset, SUCCESS from the task monitor)"),
    ("dfmp/<rid>/sim/{reset,status}", "queryable", "sim robot node: reset the task with {\"seed\": s}; JSON task status"),
    ("dfmp/<rid>/collect/{teleop,leader}", "queryable", "live collect's teleop bridge and leader node (private control)"),
    ("dfmp/<rid>/episode/{start,keep,discard,stop}", "queryable", "recorder"),
    ("dfmp/<rid>/estop", "queryable", "robot node"),
    ("dfmp/<rid>/lease", "queryable", "robot node"),
    ("dfmp/<rid>/lease/holder/<id>", "liveliness token", "the command lease holder"),
    ("dfmp/<rid>/node/<kind>/<name>", "liveliness token", "every node"),
)


def check_id(value: str, what: str = "robot id") -> str:
    """Validate one key chunk (robot id, node name, camera name): letters, digits, ``_`` and ``-``."""
    if not isinstance(value, str) or not _ID.match(value):
        raise ConfigError(f"invalid {what} {value!r}: use letters, digits, '_' or '-' (no '/', '*', '$', '@')")
    return value


def ns(robot_id: str) -> str:
    return f"{ROOT}/{check_id(robot_id)}"


DISPLAY_STATE_HZ = 30.0
"""Rate of the state's display copy [Hz]: what a viewer draws, so a 500 Hz state never reaches it."""
DISPLAY_CAMERA_HZ = 10.0
"""Rate of each camera's display copy [Hz]."""
DISPLAY_GAP = 0.9
"""A message goes out as a display copy once its stamp is this share of the copy's period after the last copy's:
a copy is not lost to jitter of the source's stamps (30 Hz frames -> every 3rd at 10 Hz; 500 Hz states -> every
15th, 33 Hz, at 30 Hz)."""


def display(key: str) -> str:
    """The display-rate copy of a stream: ``dfmp/<rid>/<sub>`` -> ``dfmp/<rid>/display/<sub>``."""
    root, rid, sub = key.split("/", 2)
    if root != ROOT or not sub or sub.startswith("display/"):
        raise ConfigError(f"no display copy for key {key!r}: expected dfmp/<robot id>/<stream>")
    return f"{root}/{check_id(rid)}/display/{sub}"


def state(robot_id: str) -> str:
    return f"{ns(robot_id)}/state"


def ee_pose(robot_id: str) -> str:
    return f"{ns(robot_id)}/ee_pose"


def objects(robot_id: str) -> str:
    """Task object state of a sim robot (JointState: names, positions), published with its robot state."""
    return f"{ns(robot_id)}/objects"


def command(robot_id: str) -> str:
    return f"{ns(robot_id)}/command"


def command_applied(robot_id: str) -> str:
    """JointCommand: what the robot's safety layer passed of each fresh command (clamped target,
    the command's stamp and source), published by the robot node; what the recorder stores."""
    return f"{ns(robot_id)}/command/applied"


def command_rejected(robot_id: str) -> str:
    """EpisodeEvent (kind REJECTED, info "<source>: <reason>"): a command the safety layer refused."""
    return f"{ns(robot_id)}/command/rejected"


def leader(robot_id: str) -> str:
    return f"{ns(robot_id)}/leader"


def camera(robot_id: str, name: str) -> str:
    return f"{ns(robot_id)}/camera/{check_id(name, 'camera name')}"


def cameras(robot_id: str) -> str:
    """Wildcard over every camera of a robot."""
    return f"{ns(robot_id)}/camera/*"


def chunk(robot_id: str) -> str:
    return f"{ns(robot_id)}/policy/chunk"


def episode_events(robot_id: str) -> str:
    return f"{ns(robot_id)}/episode/events"


def episode(robot_id: str, verb: str) -> str:
    if verb not in EPISODE_VERBS:
        raise ConfigError(f"unknown episode verb {verb!r}; allowed: {EPISODE_VERBS}")
    return f"{ns(robot_id)}/episode/{verb}"


def policy_status(robot_id: str) -> str:
    """The policy node's status queryable (JSON: streams, waiting_for, chunks)."""
    return f"{ns(robot_id)}/policy/status"


def controller_status(robot_id: str) -> str:
    """The deploy controller's status queryable (JSON reply)."""
    return f"{ns(robot_id)}/controller/status"


def estop(robot_id: str) -> str:
    return f"{ns(robot_id)}/estop"


def node(robot_id: str, kind: str, name: str) -> str:
    return f"{ns(robot_id)}/node/{check_id(kind, 'node kind')}/{check_id(name, 'node name')}"


ALL_NODES = f"{ROOT}/*/node/**"


def nodes_of(robot_id: str, kind: str = "*") -> str:
    """Liveliness wildcard for the nodes of one robot (and one kind, if given)."""
    k = kind if kind == "*" else check_id(kind, "node kind")
    return f"{ns(robot_id)}/node/{k}/*"


def parse_node(key: str) -> tuple[str, str, str] | None:
    """``dfmp/<rid>/node/<kind>/<name>`` → (robot_id, kind, name), or None if not a node key."""
    parts = str(key).split("/")
    if len(parts) == 5 and parts[0] == ROOT and parts[2] == "node":
        return parts[1], parts[3], parts[4]
    return None
