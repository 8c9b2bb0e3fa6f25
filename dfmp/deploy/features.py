"""What a checkpoint observes against what the deployment graph will publish, checked before anything starts.

    features = checkpoint_features(config, spec)                       # named, from the checkpoint
    graph = GraphStreams.of(spec, sim_task="avoid", cameras=(...))      # what the launched nodes publish
    check_features(features, graph)                                     # DeployError: one sentence per miss

A checkpoint's features are ``state/arm`` (joints + gripper of each arm), ``state/objects`` (the sim
task's object state: privileged, only the sim node publishes it) and ``images/<camera>`` (H, W, 3).
The sim node renders any camera of the scene at the checkpoint's size; a real robot's cameras are the
``--camera NAME=SOURCE`` camera nodes (the same option as ``dfmp collect``), resized to the
checkpoint's size by the policy node as export resized them for training.
"""

from __future__ import annotations

from dataclasses import dataclass

from dfmp.deploy.errors import DeployError
from dfmp.robots.spec import RobotSpec
from dfmp.train.checkpoint import ObservationFeature, observation_features


def checkpoint_features(config: dict, spec: RobotSpec) -> tuple[ObservationFeature, ...]:
    """The checkpoint's features; an older checkpoint without them gets them derived from its shapes and
    ``spec``'s arms (state = [q, grippers, objects]) instead of arithmetic at every use."""
    return observation_features(config, tuple(a.n_joints for a in spec.arms))


@dataclass(frozen=True)
class GraphStreams:
    """What the launched graph publishes: the robot's arms, the sim task's object-state size (None on a
    real robot), and the cameras (sim: every scene camera; real: the ``--camera`` names)."""

    robot: str
    arm_sizes: tuple[int, ...]
    sim_task: str | None
    object_size: int | None
    cameras: tuple[str, ...]

    @classmethod
    def of(cls, spec: RobotSpec, sim_task: str | None, cameras: tuple[str, ...] = ()) -> GraphStreams:
        """``cameras``: the real robot's camera-node names (ignored in sim, where the scene's cameras render)."""
        if sim_task is None:
            return cls(spec.name, tuple(a.n_joints + 1 for a in spec.arms), None, None, tuple(cameras))
        from dfmp.sim.scene import CAMERAS
        from dfmp.sim.tasks import make_task

        t = make_task(sim_task, robot=spec.name)
        try:
            n_obj = t.obs_dim - spec.n_joints - spec.n_arms
        finally:
            t.close()
        return cls(spec.name, tuple(a.n_joints + 1 for a in spec.arms), sim_task, n_obj, tuple(CAMERAS))


def missing_feature(f: ObservationFeature, g: GraphStreams) -> str | None:
    """One sentence naming ``f`` and how to provide it, or None when the graph publishes it."""
    if f.source == "proprioception":
        if f.shape[0] in g.arm_sizes:
            return None
        return (f"the checkpoint observes {f.describe()}, but the {g.robot} publishes {list(g.arm_sizes)} values per arm; "
                f"deploy it on the robot it was trained for")
    if f.source == "object_state":
        if g.sim_task is None:
            return (f"the checkpoint observes {f.describe()}, which a real robot cannot publish; deploy it in sim "
                    f"(--sim --task <its task>), or train from cameras and proprioception only (without --privileged)")
        if g.object_size != f.shape[0]:
            return (f"the checkpoint observes {f.describe()}, but the sim task {g.sim_task!r} publishes {g.object_size} "
                    f"object-state values; pass the --task it was trained on")
        return None
    if f.source == "camera":
        cam = f.name.split("/", 1)[1]
        if cam in g.cameras:
            return None
        if g.sim_task is not None:
            return (f"the checkpoint observes {f.describe()}, but the sim scene has no camera {cam!r} "
                    f"(it has {', '.join(g.cameras)})")
        return (f"the checkpoint observes {f.describe()}, but nothing publishes camera {cam!r}: pass "
                f"--camera {cam}=<V4L2 index or video file> (as for dfmp collect)")
    return f"the checkpoint observes {f.name} from an unknown source {f.source!r}"


def check_features(features: tuple[ObservationFeature, ...], graph: GraphStreams) -> None:
    """Raise :class:`DeployError` naming every feature the graph will not publish (one sentence each)."""
    misses = [m for m in (missing_feature(f, graph) for f in features) if m is not None]
    arms = sum(f.source == "proprioception" for f in features)
    if arms != len(graph.arm_sizes):
        misses.append(f"the checkpoint observes {arms} arm(s), the {graph.robot} has {len(graph.arm_sizes)}")
    if misses:
        raise DeployError("; ".join(misses))


def stream_key_of(feature: ObservationFeature) -> str:
    """The stream a feature arrives on, by its short name: ``state``, ``objects`` or ``camera/<name>``."""
    if feature.source == "proprioception":
        return "state"
    if feature.source == "object_state":
        return "objects"
    return "camera/" + feature.name.split("/", 1)[1]
