"""Named observation features: written at train time, round-trip through save/load, derived for older
checkpoints, and matched by deploy against what its graph publishes before anything starts."""

from __future__ import annotations

import json

import pytest

from dfmp.deploy.errors import DeployError
from dfmp.deploy.features import GraphStreams, check_features, checkpoint_features
from dfmp.deploy.nodes import StreamWatch, launch
from dfmp.robots.spec import get_robot_spec
from dfmp.train.checkpoint import ObservationFeature, derive_features, load_config, observation_features


def test_features_are_written_at_train_time_and_round_trip(camera_run):
    cfg = load_config(camera_run)
    feats = observation_features(cfg)
    assert [f.name for f in feats] == ["state/arm", "state/objects", "images/front"]
    arm, objects, front = feats
    assert arm.source == "proprioception" and arm.shape == (7,) and arm.index == (0, 1, 2, 3, 4, 5, 6) and not arm.privileged
    assert objects.source == "object_state" and objects.privileged and objects.shape == (cfg["shapes"]["obs_dim"] - 7,)
    assert front.source == "camera" and front.shape == (32, 32, 3)
    assert tuple(ObservationFeature.from_json(json.loads(json.dumps(f.to_json()))) for f in feats) == feats
    # an older checkpoint (no "features") gets the same features derived from its shapes and the robot's arms
    old = {k: v for k, v in cfg.items() if k != "features"}
    assert checkpoint_features(old, get_robot_spec("ur5")) == feats
    with pytest.raises(Exception, match="names no observation features"):
        observation_features(old)
    from dfmp.train.inference import InferencePolicy

    policy = InferencePolicy.load(camera_run, device="cpu")
    assert policy.features() == feats
    with pytest.raises(Exception, match="finite numbers: temperature=nan"):
        policy.set_sampling({"temperature": float("nan")})


def test_derived_features_of_a_two_arm_state():
    feats = derive_features({"obs_dim": 16, "cameras": [], "image_size": [96, 96]}, (7, 7))
    assert [(f.name, f.index) for f in feats] == [("state/arm0", (0, 1, 2, 3, 4, 5, 6, 14)),
                                                 ("state/arm1", (7, 8, 9, 10, 11, 12, 13, 15))]


def test_a_checkpoint_needing_what_nothing_publishes_is_refused_before_anything_starts(camera_run):
    spec = get_robot_spec("ur5")
    feats = checkpoint_features(load_config(camera_run), spec)
    check_features(feats, GraphStreams.of(spec, "pick_place"))  # the sim node renders front and publishes objects
    with pytest.raises(DeployError) as e:
        check_features(feats, GraphStreams.of(spec, None))  # a real ur5 with no camera node
    msg = str(e.value)
    assert "images/front (32x32 camera)" in msg and "camera 'front'" in msg
    assert "state/objects" in msg and "privileged: sim only" in msg
    # a real robot's camera node (--camera front=SOURCE, as for dfmp collect) provides images/front
    from dfmp.deploy.features import missing_feature

    front = next(f for f in feats if f.name == "images/front")
    assert missing_feature(front, GraphStreams.of(spec, None, ("front",))) is None
    assert "camera 'front'" in missing_feature(front, GraphStreams.of(spec, None, ("wrist",)))
    with pytest.raises(DeployError, match="--camera is for a real robot"):
        launch("refused", camera_run, robot="ur5", sim_task="pick_place", cameras=(("front", "0"),))
    with pytest.raises(DeployError, match="sim task 'avoid' publishes 3"):
        check_features(feats, GraphStreams.of(spec, "avoid"))
    # launch refuses it up front: no process is spawned (no --host is needed to get this far)
    with pytest.raises(DeployError, match=r"images/front .*nothing publishes camera 'front'"):
        launch("refused", camera_run, robot="ur5", sim_task=None, host=None)


def test_stream_watch_names_a_stream_that_never_came_or_stopped():
    s = 1_000_000_000
    w = StreamWatch(("state", "camera/front"), start_ns=0, timeout_s=3.0)
    w.seen("state", 1 * s)
    assert w.missing(2 * s) == []
    assert w.missing(int(3.5 * s)) == ["camera/front"]  # never arrived
    assert w.newly_missing(int(3.5 * s)) == (["camera/front"], [])
    w.seen("camera/front", 4 * s)
    assert w.newly_missing(4 * s) == ([], ["camera/front"])
    w.seen("state", 5 * s)
    assert w.missing(int(7.5 * s)) == ["camera/front"]  # stopped 3.5 s ago
    st = w.status(int(7.5 * s))
    assert st["waiting_for"] == ["camera/front"] and st["streams"]["camera/front"]["count"] == 1
