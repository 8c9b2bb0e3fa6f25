"""The Zenoh bus: one config, key expressions, the node base, spawn-only process helpers.

May import: ``dfmp.messages``, ``dfmp.errors``, zenoh (lazily, when a session opens).
"""

from dfmp.bus import keys
from dfmp.bus.config import BusConfig
from dfmp.bus.node import Counters, Node, NodeConflict, Publisher, RpcError
from dfmp.bus.process import spawn_process, stop_process, stop_processes

__all__ = ["BusConfig", "Counters", "Node", "NodeConflict", "Publisher", "RpcError", "keys", "spawn_process", "stop_process", "stop_processes"]
