"""Live episodes in sim: the real process graph (sim node, policy node, controller) in real time, episode after
episode (``dfmp deploy --sim --episodes N``), for the live success rate beside ``dfmp eval``'s lock-step one.

Each episode resets the sim node to the next of ``dfmp eval``'s seeds (``EvalConfig.episode_seeds``), so
both run the same scenes; the reset's START event makes the policy drop its observation window and the
controller its plan. An episode succeeds when the sim node's SUCCESS event arrives (the task held achieved
for its settle time, as a lock-step rollout ends); else it ends when the episode's *sim* time reaches the
task's ``max_steps / control_hz`` and is judged by the task's ``success()`` then, like lock-step.

The sim node keeps real time only while the machine has the CPU for physics, rendering, policy and
controller together; when it falls behind it skips physics ticks (counted), and each episode reports the
share that ran (``realtime``), so a slowed run is told apart from a weaker policy.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from dfmp.bus import Node, keys
from dfmp.deploy.errors import DeployError
from dfmp.deploy.eval import wilson_interval
from dfmp.messages import EpisodeEvent, EpisodeEventKind

SLOW_SIM = 0.95
"""A live run whose sim kept less than this share of real time is reported as slowed (``dfmp deploy`` warns)."""


@dataclass(frozen=True)
class LiveEpisode:
    """One live episode: seed, success, the mode the task saw, its sim time [s] and wall time [s] (from the
    reset request), and ``realtime``: the share of its wall-clock physics ticks the sim node ran (1.0 = real
    time; below, the process fell behind and skipped ticks, so the world moved slower than the policy's clock)."""

    seed: int
    success: bool
    mode: str | None
    sim_s: float
    wall_s: float
    realtime: float


@dataclass(frozen=True)
class LiveResult:
    """The live episodes and their success rate with a Wilson 95 % interval."""

    episodes: tuple[LiveEpisode, ...]

    @property
    def successes(self) -> int:
        return sum(e.success for e in self.episodes)

    @property
    def success_rate(self) -> float:
        return self.successes / len(self.episodes) if self.episodes else 0.0

    @property
    def realtime_factor(self) -> float | None:
        """Mean of the episodes' ``realtime`` (None without episodes): below :data:`SLOW_SIM` the machine did not run the
        graph in real time and the live figure measures the machine as much as the policy."""
        return sum(e.realtime for e in self.episodes) / len(self.episodes) if self.episodes else None

    def to_json(self) -> dict[str, Any]:
        n = len(self.episodes)
        return {"live_success_rate": self.success_rate, "episodes": n, "successes": self.successes,
                "sim_realtime_factor": self.realtime_factor,
                "ci95": list(wilson_interval(self.successes, n)) if n else None,
                "per_episode": [e.__dict__ for e in self.episodes]}


def _ask(node: Node, key: str, payload: bytes = b"", timeout_s: float = 15.0) -> dict:
    """The sim node's JSON reply; a failure ends the live episodes with one :class:`DeployError` line."""
    return node.ask(key, payload, timeout_s, error=DeployError, who="the sim node")


def run_live_episodes(node: Node, robot_id: str, seeds: list[int], max_sim_s: float,
                      alive: Callable[[], dict[str, bool]], progress: Callable[[int, LiveEpisode], None] | None = None,
                      poll_s: float = 0.1) -> LiveResult:
    """Run one live episode per seed through the launched graph (see the module docstring).

    Raises :class:`DeployError` naming the process when one of the deployment's processes died.
    """
    from dfmp.sim.node import sim_key

    settled: set[int] = set()
    lock = threading.Lock()

    def on_event(ev: EpisodeEvent) -> None:
        if ev.kind is EpisodeEventKind.SUCCESS and ev.info.startswith("seed="):
            with lock:
                settled.add(int(ev.info[5:]))

    node.subscribe(keys.episode_events(robot_id), EpisodeEvent, on_event)
    out: list[LiveEpisode] = []
    for i, seed in enumerate(seeds):
        _ask(node, sim_key(robot_id, "reset"), json.dumps({"seed": int(seed)}).encode())
        t0 = time.monotonic()
        while True:
            dead = [k for k, v in alive().items() if not v]
            if dead:
                raise DeployError(f"the {', '.join(dead)} process died during live episode {i} (seed {seed})")
            st = _ask(node, sim_key(robot_id, "status"))
            with lock:
                done = seed in settled
            if st.get("seed") == seed and (done or st.get("settled") or st["episode_s"] >= max_sim_s):
                success = bool(done or st.get("settled") or st.get("success"))
                break
            node.wait(poll_s)
            if node.stopping:
                raise DeployError(f"stopped during live episode {i} (seed {seed})")
        ep = LiveEpisode(int(seed), success, st.get("mode"), float(st["episode_s"]), time.monotonic() - t0,
                         float(st["episode_realtime"]))
        out.append(ep)
        if progress is not None:
            progress(i, ep)
    return LiveResult(tuple(out))
