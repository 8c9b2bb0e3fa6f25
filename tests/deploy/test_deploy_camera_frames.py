"""Train/eval image parity: for the same sim state, the frames a camera policy is given at lock-step evaluation
are the frames its dataset holds (both through the camera's JPEG), camera by camera, in RGB order, at the same
tick as the state."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]  # the fixture collects and trains: minutes on a loaded 2-core machine

CAMS, HW = ("front", "wrist"), (32, 32)


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """One scripted pick_place episode recorded lock-step with front + wrist cameras, and a 1-step camera run on it."""
    import torch

    from dfmp.collect.session import CollectConfig, run_collect
    from dfmp.train.trainer import TrainConfig, train

    root = tmp_path_factory.mktemp("frames")
    run_collect(CollectConfig(robot="ur5", task="pick_place", episodes=1, out=root / "data", fast=True, cameras=CAMS,
                              image_hw=HW, max_seconds=0.6, keep_failures=True), progress=False)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        res = train(TrainConfig(dataset=str(root / "data" / "dataset.zarr"), out=str(root / "run"), policy="dfmp",
                                preset="tiny", steps=1, batch_size=4, cameras=CAMS, device="cpu", progress=False,
                                val_fraction=0.0))
    finally:
        torch.set_num_threads(threads)
    return root / "data" / "dataset.zarr", res.run_dir


def _windows_seen_at_eval(run_dir, data: dict[str, np.ndarray], jpeg_quality: int = 90,
                          ticks: int | None = None) -> list[tuple[int, dict]]:
    """Drive the evaluation's actor (deploy runner + controller, as ``dfmp eval`` builds them) tick by tick
    with the sim put into the dataset's recorded state of that tick; returns (tick, window) the policy got."""
    from dfmp.deploy.controller import Controller, ControllerConfig
    from dfmp.deploy.eval import PolicyActor, policy_task
    from dfmp.deploy.runner import PolicyRunner
    from dfmp.robots.spec import get_robot_spec
    from dfmp.train.inference import InferencePolicy

    policy = InferencePolicy.load(run_dir, device="cpu")
    seen: list[tuple[int, dict]] = []
    predict = policy.predict

    def spy(window, *a, **kw):
        seen.append((tick, {k: np.array(v) for k, v in window.items()}))
        return predict(window, *a, **kw)

    policy.predict = spy
    spec = get_robot_spec("ur5")
    task = policy_task("pick_place", spec, policy.shapes)
    actor = PolicyActor(PolicyRunner(policy, 33_333_333), Controller(spec, ControllerConfig(chunk_timeout_s=3600.0)), spec,
                        jpeg_quality=jpeg_quality)
    try:
        task.reset(0)  # the episode's seed: collect's first episode uses --seed 0
        block = task.world.model.jnt_qposadr[task.world.model.joint("block_free").id]
        actor.reset(0)
        for tick in range(ticks or len(data["robot_q"])):
            task.world.reset(data["robot_q"][tick], data["state"][tick, spec.n_joints : spec.n_joints + 1])
            task.world.data.qpos[block : block + 7] = data["object_state"][tick]
            mujoco.mj_forward(task.world.model, task.world.data)
            actor.act(task.observation(), tick / 30.0)
    finally:
        task.close()
    return seen


def test_eval_frames_equal_the_dataset_frames_for_the_same_sim_state(collected):
    from dfmp.train.data.replay import load_replay

    dataset, run_dir = collected
    buf = load_replay(dataset)
    data = {k: buf.data[k] for k in ("robot_q", "state", "object_state", *(f"images_{c}" for c in CAMS))}
    seen = _windows_seen_at_eval(run_dir, data)
    assert [t for t, _ in seen] == list(range(0, len(data["robot_q"]), 8))  # one inference every T_a = 8 ticks
    n, moving = len(data["robot_q"]), 0
    for tick, window in seen:
        rows = np.array([max(tick - 1, 0), tick])  # T_o = 2: the previous tick and this one (the first repeated)
        np.testing.assert_allclose(window["state"][:, :6], data["robot_q"][rows], atol=1e-5)
        for cam in CAMS:
            got, want = window[f"images/{cam}"].astype(float), data[f"images_{cam}"][rows].astype(float)
            assert got.shape == want.shape == (2, *HW, 3)
            err = np.abs(got - want).mean()
            # tick 0 is the reset state itself; later ones are rebuilt from the float32 recording (fingers from
            # the gripper reading), a few grey levels off at most while the arm moves
            limit = 0.1 if tick == 0 else 3.0
            assert err < limit, f"tick {tick} {cam}: mean |eval - dataset| = {err:.2f} grey levels"
            # the check tells the mistakes it guards against apart from that error
            other = data[f"images_{CAMS[1 - CAMS.index(cam)]}"][rows].astype(float)
            assert np.abs(got - other).mean() > 5 * limit, f"{cam} vs the other camera"
            assert np.abs(got - want[..., ::-1]).mean() > 5 * limit, f"{cam}: RGB vs BGR"
            for shift in (-1, 1):  # a frame one tick early or late matches worse than the frame of this tick
                if tick >= 2 and tick + shift < n:
                    off = np.abs(got - data[f"images_{cam}"][rows + shift]).mean()
                    if off > 1.0:
                        moving += 1
                        assert err < 0.7 * off, f"tick {tick} {cam}: the frame {shift:+d} tick fits as well ({off:.2f} vs {err:.2f})"
    assert moving >= 2, "the views hardly changed between ticks: the timing check did not check anything"


def test_raw_renders_at_eval_are_a_view_the_dataset_never_held(collected):
    """Without the camera's JPEG round trip (``jpeg_quality=0``) the frames differ from the dataset's by the
    JPEG error: what lock-step evaluation fed camera policies before it went through the camera path."""
    from dfmp.train.data.replay import load_replay

    dataset, run_dir = collected
    buf = load_replay(dataset)
    data = {k: buf.data[k] for k in ("robot_q", "state", "object_state", *(f"images_{c}" for c in CAMS))}
    tick, window = _windows_seen_at_eval(run_dir, data, jpeg_quality=0, ticks=1)[0]
    err = np.abs(window["images/front"].astype(float) - data["images_front"][[0, 0]]).mean()
    assert err > 1.0
