"""Leaders: devices (or scripts) whose joint positions a follower robot copies.

Importing this package registers ``gello`` and ``scripted``; the registry finds the others (``keyboard``,
``spacemouse``, ``gamepad``: end-effector devices through mink IK, ``ee.py``) on first read. None of them
imports its hardware library or the simulator until it connects.
"""

from dfmp.collect.leaders.base import LEADERS, Leader, LeaderReading, make_leader, register_leader
from dfmp.collect.leaders.gello import GelloLeader
from dfmp.collect.leaders.scripted import ScriptedLeader

__all__ = ["LEADERS", "GelloLeader", "Leader", "LeaderReading", "ScriptedLeader", "make_leader", "register_leader"]
