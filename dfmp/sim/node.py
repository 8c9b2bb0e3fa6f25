"""The sim robot node: one MuJoCo task world on the bus, the same process for ``dfmp collect`` and ``dfmp deploy``.

    dfmp/<rid>/state            JointState       every driver cycle (500 Hz), from ``dfmp.robots.node.RobotNode``
    dfmp/<rid>/command          JointCommand in  (through the robot's safety layer and interpolator)
    dfmp/<rid>/objects          JointState       the task's object state (privileged: sim only), at ``objects_hz``
                                                 (0: with every state, same stamp)
    dfmp/<rid>/ee_pose          EndEffectorPose  at ``ee_pose_hz`` (0: off)
    dfmp/<rid>/camera/<name>    CameraFrame      every camera of ``cameras`` rendered at ``camera_hz`` (RateDivider)
    dfmp/<rid>/episode/events   EpisodeEvent     START on every reset (info ``seed=<s>``), SUCCESS once the
                                                 task's monitor has said it is achieved for ``success_settle_s``
                                                 of sim time (lock-step rollouts settle 10 ticks the same way)
    dfmp/<rid>/sim/reset        queryable        ``{"seed": s}`` -> reset the task, reply ``{"q": [...]}``
    dfmp/<rid>/sim/status       queryable        -> ``{"success", "settled", "mode", "seed", "episode_s", "cycles",
                                                 "ticks_skipped", "episode_realtime", "frames_skipped"}``

Pacing follows :class:`dfmp.rate.RateLoop`'s rule: one physics cycle per tick; when the process falls
more than a period behind, the missed ticks are skipped and counted, never run in a burst (the
simulation then runs a little slower than the wall clock instead of jumping). Cameras render on their
own thread from a snapshot of the physics state taken on the due cycle (a 96x96 render costs ~6 ms
here, three physics periods; MuJoCo releases the GIL while it renders), so rendering does not hold the
physics back; a frame still rendering when the next is due makes that one skipped and counted. Every stamp is wall
time (``time.time_ns``) so streams from different processes line up.

May import: the spine, ``dfmp.robots`` and ``dfmp.sim``.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from dfmp.bus import BusConfig, Node, keys
from dfmp.clock import NS_PER_S, WallClock
from dfmp.messages import CameraFrame, EndEffectorPose, EpisodeEvent, EpisodeEventKind, JointState
from dfmp.robots.safety import SafetyConfig
from dfmp.sim.errors import SimError

log = logging.getLogger("dfmp.sim.node")

RESET_TIMEOUT_S = 10.0


def sim_key(robot_id: str, verb: str) -> str:
    """The sim node's queryables: ``dfmp/<rid>/sim/<verb>`` (``reset``, ``status``)."""
    return f"{keys.ns(robot_id)}/sim/{keys.check_id(verb, 'verb')}"


@dataclass(frozen=True)
class SimNodeConfig:
    """What the sim robot node runs (picklable: it crosses the spawn boundary).

    Attributes:
        robot_id: bus namespace (``dfmp/<robot_id>/...``).
        robot: robot name (``ur5``, ``panda``).
        task: sim task name (``pick_place``, ``avoid``).
        seed: the scene's first reset seed.
        cameras: sim cameras to render (``front``, ``side``, ``wrist``).
        image_hw: (H, W) of every render [px].
        camera_hz: render and publish rate of every camera [Hz].
        objects_hz: object-state rate [Hz]; 0 publishes it with every state (same stamp).
        ee_pose_hz: end-effector pose rate [Hz]; 0: off.
        jpeg_quality: camera frames are JPEG at this quality (0: raw ``rgb8``).
        watchdog_timeout_s: the safety layer holds when no fresh command came for this long [s].
        feedforward_gap_s: the safety layer's stream-velocity feed-forward (``SafetyConfig``; 0 = off, as
            ``dfmp deploy`` runs it under a policy: ``dfmp.deploy.controller.FEEDFORWARD_GAP_S``).
        success_settle_s: sim time the task must stay achieved before SUCCESS goes out [s].
        success_hz: how often the task's success is checked [Hz] (lock-step checks once per 30 Hz tick;
            one check costs ~0.3 ms, too much for every 2 ms physics cycle).
        name: node name (liveliness ``dfmp/<rid>/node/robot/<name>``).
    """

    robot_id: str
    robot: str = "ur5"
    task: str = "pick_place"
    seed: int = 0
    cameras: tuple[str, ...] = ()
    image_hw: tuple[int, int] = (96, 96)
    camera_hz: float = 30.0
    objects_hz: float = 0.0
    ee_pose_hz: float = 0.0
    jpeg_quality: int = 90
    watchdog_timeout_s: float = 0.25
    feedforward_gap_s: float = SafetyConfig.feedforward_gap_s
    success_settle_s: float = 10 / 30
    success_hz: float = 30.0
    name: str = "sim"

    def __post_init__(self) -> None:
        for k in ("camera_hz", "objects_hz", "ee_pose_hz", "watchdog_timeout_s", "success_settle_s", "success_hz"):
            v = getattr(self, k)
            if not (isinstance(v, int | float) and np.isfinite(v) and v >= 0):
                raise SimError(f"{k} must be a finite number >= 0, got {v!r}")
        if self.success_hz <= 0:
            raise SimError(f"success_hz must be > 0, got {self.success_hz!r}")
        if self.cameras and self.camera_hz <= 0:
            raise SimError(f"cameras {list(self.cameras)} need camera_hz > 0")
        if len(self.image_hw) != 2 or min(self.image_hw) < 8:
            raise SimError(f"image_hw must be (H, W) with both >= 8 px, got {self.image_hw}")
        if not 0 <= int(self.jpeg_quality) <= 100:
            raise SimError(f"jpeg_quality must be in 0..100 (0 = raw rgb8), got {self.jpeg_quality!r}")


class SimNode:
    """The task world, its safe driver and what it publishes; :meth:`spin` runs it (see the module docstring).

    Resets are requested from the bus thread and applied between two physics cycles in the loop thread.
    """

    def __init__(self, config: SimNodeConfig, node: Node, clock: Any = None) -> None:
        """``clock``: what the driver, its safety layer and interpolator read (default the wall clock, which
        :meth:`spin` paces the physics to); a test that calls :meth:`cycle` itself passes a
        :class:`~dfmp.clock.SimClock` and advances it one driver period per cycle."""
        from dfmp.rate import RateDivider
        from dfmp.robots.driver import SafeDriver
        from dfmp.robots.drivers.sim import SimDriver
        from dfmp.robots.node import RobotNode
        from dfmp.sim.tasks import make_task
        from dfmp.sim.tasks.base import object_names

        c = self.config = config
        rid = c.robot_id
        self.task = make_task(c.task, robot=c.robot, cameras=c.cameras, image_size=c.image_hw)
        self.task.reset(c.seed)
        clock = clock or WallClock()
        self.driver = SafeDriver(SimDriver(self.task.world, spec=self.task.robot, clock=clock),
                                 SafetyConfig(watchdog_timeout_s=c.watchdog_timeout_s, feedforward_gap_s=c.feedforward_gap_s),
                                 clock=clock)
        self.node = node
        self.seed = c.seed
        self._names = object_names(self.task)
        self._zero = np.zeros(len(self._names))
        self._frames = tuple(a.ee_frame for a in self.task.robot.arms)
        from dfmp.robots.cameras import JpegEncoder, RawEncoder

        self._encoder = JpegEncoder(int(c.jpeg_quality)) if c.jpeg_quality > 0 else RawEncoder()
        self._seq = {cam: 0 for cam in c.cameras}
        self.frames_skipped = 0
        self._snap_stamp = 0
        self._render_due = threading.Event()
        self._render_idle = threading.Event()
        self._render_idle.set()
        self._render_stop = threading.Event()
        self._snapshot = None
        self._render_thread = None
        if c.cameras:
            import mujoco

            self._snapshot = mujoco.MjData(self.task.world.model)
            self._render_thread = threading.Thread(target=self._render_loop, name="sim-cameras", daemon=True)
        self._obj_pub = node.publisher(keys.objects(rid))
        self._ee_pub = node.publisher(keys.ee_pose(rid))
        # the render thread may wait on a slow subscriber (no frame lost); viewers get a copy that never waits
        self._cam_pubs = {cam: node.publisher(keys.camera(rid, cam), block=True, display_hz=keys.DISPLAY_CAMERA_HZ)
                          for cam in c.cameras}
        self._events = node.publisher(keys.episode_events(rid), reliable=True)
        rate = self.driver.rate_hz
        self._cam_tick = RateDivider(c.camera_hz if c.cameras else 0.0, rate)
        self._obj_tick = RateDivider(c.objects_hz, rate) if c.objects_hz > 0 else None
        self._ee_tick = RateDivider(c.ee_pose_hz, rate)
        self._lock = threading.Lock()
        self._pending: int | None = None
        self._done = threading.Event()
        self._succeeded = False
        self._held = 0  # consecutive success checks the task has been achieved
        self._success_tick = RateDivider(c.success_hz, rate)
        self._settle_checks = max(1, round(c.success_settle_s * c.success_hz))
        self._episode_cycle0 = 0
        self.ticks_skipped = 0  # physics ticks the pacing skipped (the process fell behind the wall clock)
        self._episode_skipped0 = 0
        self.adapter = RobotNode(self.driver, node, on_state=self._objects_with_state if self._obj_tick is None else None)
        node.queryable(sim_key(rid, "reset"), self._on_reset)
        node.queryable(sim_key(rid, "status"), self._on_status)
        if self._render_thread is not None:  # last: the thread reads the publishers and ticks set above
            self._render_thread.start()

    # ---------------------------------------------------------------- bus side

    def _on_reset(self, payload: bytes) -> bytes:
        req = json.loads(bytes(payload) or b"{}")
        seed = req.get("seed", 0)
        if not isinstance(seed, int) or isinstance(seed, bool):
            raise SimError(f"reset seed must be an integer, got {seed!r}")
        with self._lock:
            self._pending = seed
            self._done.clear()
        if not self._done.wait(RESET_TIMEOUT_S):
            raise SimError(f"the sim reset did not happen within {RESET_TIMEOUT_S:.0f} s")
        return json.dumps({"q": self.task.world.q().tolist(), "seed": seed}).encode()

    def _on_status(self, _payload: bytes) -> bytes:
        return json.dumps(self.status()).encode()

    def status(self) -> dict[str, Any]:
        """Success now and whether SUCCESS went out (``settled``), the mode, the seed, the episode's sim
        duration [s], the cycle count, the physics ticks skipped so far, and ``episode_realtime``: the share of
        the episode's wall-clock ticks that ran (1.0: the sim kept real time; 0.6: it ran at 60 % speed, so
        the policy and controller, on wall time, saw a slowed world)."""
        cycles = self.adapter.cycles
        ran, skipped = cycles - self._episode_cycle0, self.ticks_skipped - self._episode_skipped0
        return {"success": bool(self.task.success()), "settled": self._succeeded, "mode": self.task.mode(), "seed": self.seed,
                "frames_skipped": self.frames_skipped, "ticks_skipped": self.ticks_skipped,
                "episode_realtime": ran / (ran + skipped) if ran + skipped else 1.0,
                "episode_s": ran / self.driver.rate_hz, "cycles": cycles}

    # ---------------------------------------------------------------- loop side

    def _objects_with_state(self, st: JointState) -> None:
        self._obj_pub.put(JointState(st.stamp_ns, self._names, self.task.object_state(), self._zero, self._zero))

    def _apply_reset(self) -> None:
        with self._lock:
            seed, self._pending = self._pending, None
        if seed is None:
            return
        self.task.reset(seed)
        self.driver.connect()  # re-seat the interpolator and the safety layer on the reset pose
        self.seed, self._succeeded, self._held, self._episode_cycle0 = seed, False, 0, self.adapter.cycles
        self._episode_skipped0 = self.ticks_skipped
        self._events.put(EpisodeEvent(time.time_ns(), EpisodeEventKind.START, -1, f"seed={seed}"))
        self._done.set()

    def cycle(self) -> None:
        """One physics cycle and what falls due on it (objects, poses, frames, the success event)."""
        self._apply_reset()
        self.adapter.cycle()
        k = self.adapter.cycles
        t = time.time_ns()
        if self._obj_tick is not None and self._obj_tick.due(k):
            self._obj_pub.put(JointState(t, self._names, self.task.object_state(), self._zero, self._zero))
        if self._ee_tick.due(k):
            self._ee_pub.put(EndEffectorPose(t, self._frames, self.task.world.ee_pose()))
        if self._cam_tick.due(k):
            if self._render_idle.is_set():
                import mujoco

                mujoco.mj_copyData(self._snapshot, self.task.world.model, self.task.world.data)
                self._snap_stamp = t
                self._render_idle.clear()
                self._render_due.set()
            else:
                self.frames_skipped += 1
        if not self._succeeded and self._success_tick.due(k):
            self._held = self._held + 1 if self.task.success() else 0
        if not self._succeeded and self._held >= self._settle_checks:
            self._succeeded = True
            self._events.put(EpisodeEvent(time.time_ns(), EpisodeEventKind.SUCCESS, -1, f"seed={self.seed}"))

    def _render_loop(self) -> None:
        """Render thread: every camera from the newest snapshot, published with the snapshot's stamp.

        It owns its renderer (an EGL context is current on one thread only), made and freed here; the
        render itself is ``SimWorld.render``'s: ``update_scene(data, camera)``, ``render()``.
        """
        import mujoco

        h, w = self.config.image_hw
        model = self.task.world.model
        renderer = mujoco.Renderer(model, height=h, width=w)
        ids = {cam: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam) for cam in self._cam_pubs}
        try:
            while not self._render_stop.is_set():
                if not self._render_due.wait(0.1):
                    continue
                self._render_due.clear()
                for cam, pub in self._cam_pubs.items():
                    renderer.update_scene(self._snapshot, camera=ids[cam])
                    data = self._encoder(renderer.render())
                    pub.put(CameraFrame(self._snap_stamp, cam, w, h, self._encoder.encoding, data, self._seq[cam]))
                    self._seq[cam] += 1
                self._render_idle.set()
        finally:
            renderer.close()

    def spin(self) -> None:
        """Cycle at the driver's rate until the node stops (missed ticks skipped, see the module docstring)."""
        from dfmp.rate import RateLoop

        loop = RateLoop(self.driver.rate_hz, WallClock())
        while not self.node.stopping:
            self.ticks_skipped += loop.sleep().skipped
            self.cycle()
        s = loop.stats()
        log.info("%s: %d cycles, %d ticks skipped (%.1f s of sim time lost); %s", self.config.robot_id,
                 self.adapter.cycles, s.skipped, s.skipped * loop.period_ns / NS_PER_S, s)

    def close(self) -> None:
        if self._render_thread is not None:
            self._render_stop.set()
            self._render_thread.join(5.0)
        self.task.close()


def run_sim_node(config: SimNodeConfig, bus: BusConfig | None = None, ready: Any = None) -> None:
    """Process entry point: the sim robot node (see the module docstring) until SIGTERM; then hold and close."""
    with Node(config.name, kind="robot", robot_id=config.robot_id, config=bus, exclusive=True) as node:
        sim = SimNode(config, node)
        try:
            with sim.driver:
                if ready is not None:
                    ready.set()
                sim.spin()
        finally:
            sim.close()
