"""`dfmp collect` and `dfmp replay`.

    dfmp collect --robot ur5 --sim --task pick_place --leader scripted --episodes 100 --out data/pp --fast
    dfmp replay data/pp/episodes/episode_0003.mcap --robot ur5 --sim --video ep3.mp4

Output of collect: ``OUT/episodes/episode_NNNN.mcap`` and ``OUT/dataset.zarr`` (each kept episode
exported right after it is recorded, committed atomically). ``--resume`` continues numbering in
an existing OUT.
"""

from __future__ import annotations

from contextlib import ExitStack
from pathlib import Path

import typer

from dfmp.cli import fail
from dfmp.errors import DfmpError


def _parse_cameras(cameras: str) -> tuple[str, ...]:
    return () if cameras.strip().lower() in ("", "none") else tuple(c.strip() for c in cameras.split(",") if c.strip())


def _parse_hw(size: str) -> tuple[int, int]:
    try:
        h, w = (int(x) for x in size.lower().split("x"))
    except ValueError:
        raise DfmpError(f"--image-size must look like 96x96 (HxW), got {size!r}") from None
    return h, w


def _remove_if_nothing_recorded(out: Path, fresh: bool) -> None:
    """A collect that failed before recording anything removes the ``out`` it created, so it blocks no retry."""
    import shutil

    if fresh and out.is_dir() and not any(out.rglob("*.mcap")):
        shutil.rmtree(out, ignore_errors=True)


def collect(
    robot: str = typer.Option("ur5", "--robot", help="Robot name: any registered robot, e.g. ur5 or panda."),
    sim: bool = typer.Option(False, "--sim", help="Use the MuJoCo sim robot and its task (else a real robot via --driver)."),
    task: str = typer.Option("pick_place", "--task", help="Sim task (pick_place, avoid; cup_stack on two arms)."),
    leader: str = typer.Option("scripted", "--leader", help="scripted (the sim task's expert), gello (--port), keyboard (keys typed here, also over ssh -t), spacemouse or gamepad."),
    episodes: int = typer.Option(5, "--episodes", min=1, help="Episodes to keep."),
    out: Path = typer.Option(Path("data/run"), "--out", help="Output directory (episodes/ and dataset.zarr)."),
    fast: bool = typer.Option(False, "--fast", help="Lock-step, as fast as the CPU allows (scripted leader only)."),
    cameras: str = typer.Option("front", "--cameras", help="Comma-separated sim cameras (front, side, wrist) or 'none'."),
    image_size: str = typer.Option("96x96", "--image-size", help="HxW of camera renders and exported images."),
    hz: float = typer.Option(30.0, "--hz", help="Control rate [Hz]."),
    seed: int = typer.Option(0, "--seed", help="Seed of episode 0 (episode i uses seed + i, plus one per failed or discarded take before it; with --resume, i goes on from the episodes already in OUT)."),
    resume: bool = typer.Option(False, "--resume", help="Add episodes to an existing OUT."),
    keep_failures: bool = typer.Option(False, "--keep-failures", help="Also keep episodes the task judged failed."),
    max_seconds: float = typer.Option(0.0, "--max-seconds", min=0.0, help="Episode time limit in seconds (0 = the task's / 60 s for a device leader)."),
    port: list[str] = typer.Option([], "--port", help="Serial port of the Gello leader (see `dfmp ports`), or the gamepad's joystick device "
                                   "(default /dev/input/js0); a robot of several arms takes ARM=PORT per arm: --port left=/dev/ttyUSB0 --port right=/dev/ttyUSB1."),
    emulate: bool = typer.Option(False, "--emulate", help="With --leader gello: emulate the Gello's servos on a pseudo-terminal, "
                                 "held at the robot's home pose (try the live pipeline without hardware; needs dynamixel-sdk)."),
    leader_hz: float = typer.Option(100.0, "--leader-hz", help="Leader read rate [Hz] (live)."),
    driver: str = typer.Option("", "--driver", help="Real-robot backend, see `dfmp robot drivers` (default: the robot's own)."),
    host: list[str] = typer.Option([], "--host", help="Robot controller address for the real driver, e.g. 192.168.1.10; a robot "
                                   "of several arms takes ARM=ADDRESS per arm: --host left=172.16.0.2 --host right=172.16.1.2."),
    camera: list[str] = typer.Option([], "--camera", help="Real camera NAME=SOURCE (V4L2 index, video file, realsense or realsense:SERIAL); repeat for more."),
    reset_s: float = typer.Option(0.5, "--reset-s", min=0.0, help="Pause between live episodes, in seconds (time to reset the scene)."),
    view: bool = typer.Option(False, "--view", help="Also serve the live view for Foxglove on ws://127.0.0.1:8765 (see `dfmp view`)."),
    view_port: int = typer.Option(8765, "--view-port", help="Port of the --view WebSocket server on 127.0.0.1 (0 = a free one, printed)."),
    action_space: str = typer.Option("joint", "--action-space", help="What the dataset's actions are: joint (the commanded joint targets) "
                                     "or ee (the TCP pose each target reaches, per arm: xyz, wxyz, gripper; the policy deploys through IK)."),
) -> None:
    """Record teleoperated episodes to MCAP and export them to a zarr dataset.

    Examples:
      [bold]dfmp collect --robot ur5 --sim --task pick_place --leader scripted --episodes 100 --out data/pp --fast[/bold]
      [bold]dfmp collect --robot ur5 --sim --leader scripted --episodes 5 --out data/pp5[/bold]
      [bold]dfmp collect --robot ur5 --sim --leader gello --port /dev/ttyUSB0 --episodes 20 --out data/gello[/bold]
      [bold]dfmp collect --robot ur5 --sim --leader gello --emulate --episodes 1 --max-seconds 5 --out data/try[/bold]
      [bold]dfmp collect --robot ur5 --sim --leader keyboard --episodes 5 --out data/kb[/bold]   (the key map is printed)
      [bold]dfmp collect --robot ur5 --sim --leader spacemouse --episodes 5 --out data/sm[/bold]
      [bold]dfmp collect --robot ur5 --host 192.168.1.10 --leader gello --port /dev/ttyUSB0 --camera front=0 --out data/real[/bold]
      [bold]dfmp collect --robot panda_bimanual --host left=172.16.0.2 --host right=172.16.1.2 --leader gello --port left=/dev/ttyUSB0 --port right=/dev/ttyUSB1 --out data/bi[/bold]

    Live: keys [bold]n[/bold] keep, [bold]d[/bold] discard and re-record, [bold]q[/bold] stop (or query dfmp/<robot>/episode/keep|discard|stop).
    """
    try:
        from dfmp.collect.leaders import LEADERS

        LEADERS.get(leader)  # an unknown --leader: the registry's error names the known ones
        cams = _parse_cameras(cameras)
        hw = _parse_hw(image_size)
        from dfmp.robots.cameras.node import parse_camera_option

        sources = [parse_camera_option(c) for c in camera]
        from contextlib import nullcontext

        from dfmp.collect.session import CollectConfig, run_collect

        if out.exists() and not out.is_dir():
            raise DfmpError(f"--out {out} is a file; collect writes a folder (episodes/ and dataset.zarr): choose another --out")
        fresh = not out.exists()
        from dfmp.robots.drivers.composite import host_option
        from dfmp.robots.spec import get_robot_spec

        hosts = host_option(host, get_robot_spec(robot))
        port_arg = ",".join(port)
        if emulate and (not LEADERS.get(leader).needs_port or port):
            raise DfmpError("--emulate emulates a serial leader's servos (--leader gello) in place of --port")
        emulator = nullcontext()
        if emulate:
            from dfmp.collect.leaders.dxl_emulator import emulated_gello

            emulator = emulated_gello(robot)
        with emulator:
            cfg = CollectConfig(
                robot=robot, task=task, leader=leader, episodes=episodes, out=out, fast=fast, cameras=cams,
                image_hw=hw, control_hz=hz, seed=seed, resume=resume, keep_failures=keep_failures,
                max_seconds=max_seconds, port=emulator.port if emulate else port_arg, leader_hz=leader_hz, reset_s=reset_s,
                sim=sim, driver=driver, driver_kwargs={"host": hosts} if hosts else {}, camera_sources=tuple(sources),
                action_space=action_space,
            )
            from dfmp.collect.view import background_view

            try:
                with background_view(robot if view and not fast else None, port=view_port) as bound:  # lock-step (--fast) has no bus to view
                    if bound is not None:
                        typer.echo(f"live view on ws://127.0.0.1:{bound}")
                    report = run_collect(cfg)
            except DfmpError:
                _remove_if_nothing_recorded(out, fresh)
                raise
    except DfmpError as e:
        raise fail(e) from None
    typer.secho(
        f"kept {report.kept} episodes ({report.failed} failed, {report.discarded} discarded) in {report.seconds:.1f} s "
        f"-> {report.episodes_dir} and {report.dataset}",
        fg="green",
    )


def replay(
    file: Path = typer.Argument(..., help="An episode .mcap file."),
    robot: str = typer.Option("", "--robot", help="Robot (default: the episode's)."),
    sim: bool = typer.Option(True, "--sim/--real", help="Replay in the MuJoCo sim (lock-step), or on a robot node in real time."),
    driver: str = typer.Option("", "--driver", help="--real backend, see `dfmp robot drivers` (default: the robot's own)."),
    host: str = typer.Option("", "--host", help="--real robot controller address."),
    video: Path = typer.Option(None, "--video", help="Write an MP4 of the replay from --camera."),
    camera: str = typer.Option("front", "--camera", help="Sim camera for --video (and for --view with --sim)."),
    view: bool = typer.Option(False, "--view", help="Show the replay live in Foxglove (see `dfmp view`): --sim paces the "
                              "lock-step replay at the recorded rate and shows the sim's state, the commands and --camera."),
    view_port: int = typer.Option(8765, "--view-port", help="Port of the --view WebSocket server on 127.0.0.1 (0 = a free one, printed)."),
) -> None:
    """Play an episode's recorded commands back through the robot's safety layer; report the max joint error.

    The sim replay resets the task to the episode's seed; a real replay first checks that the robot
    is within 0.8 rad of the episode's start on every joint.

    Examples: [bold]dfmp replay data/pp/episodes/episode_0003.mcap --robot ur5 --sim --video ep3.mp4[/bold]
              [bold]dfmp replay data/pp/episodes/episode_0003.mcap --view[/bold]   (Foxglove: ws://127.0.0.1:8765)
              [bold]dfmp replay data/real/episodes/episode_0000.mcap --real --host 192.168.1.10[/bold]
    """
    try:
        from dfmp.collect.episode import read_episode
        from dfmp.collect.lockstep import replay_episode
        from dfmp.sim.tasks import make_task

        ep = read_episode(file, cameras=False)
        m = ep.metadata
        rb = robot or m.robot
        if rb != m.robot:
            raise DfmpError(f"{file} was recorded on {m.robot!r}, not {rb!r}")
        seed = int(m.extra.get("seed", 0))
        if not sim:
            from dfmp.collect.replay_robot import replay_on_robot
            from dfmp.collect.view import background_view

            with background_view(rb if view else None, port=view_port) as bound:  # the robot node's bus, live
                if view:
                    typer.echo(f"live view on ws://127.0.0.1:{bound}")
                res = replay_on_robot(ep, driver or rb, {"host": host} if host else {})
            typer.echo(f"replayed {res.steps} commands of {file.name} on {driver or rb}: max joint error {res.max_joint_error_rad:.2e} rad (mean {res.mean_joint_error_rad:.2e})")
            return
        task = make_task(m.task, robot=rb, cameras=(camera,) if video or view else ())
        try:
            with ExitStack() as stack:
                observer = None
                if view:  # no bus in a lock-step replay: the view is fed in-process, at the recorded pace
                    from dfmp.collect.view import PacedFeed, served_view
                    from dfmp.robots.cameras import SimCamera

                    live, bound = stack.enter_context(served_view(f"dfmp replay {file.name}", port=view_port))
                    typer.echo(f"live view on ws://127.0.0.1:{bound}")
                    observer = PacedFeed(live, cameras=(SimCamera(camera, lambda: task.world.render(camera, (96, 128))),))
                res = replay_episode(ep, task, seed, video_camera=camera if video else None, observer=observer)
        finally:
            task.close()
        if video is not None and res.frames is not None:
            _write_video(video, res.frames, m.control_hz)
    except DfmpError as e:
        raise fail(e) from None
    typer.echo(f"replayed {res.steps} commands of {file.name} (seed {seed}): max joint error {res.max_joint_error_rad:.2e} rad (mean {res.mean_joint_error_rad:.2e}), success={res.success}")
    if video is not None:
        typer.echo(f"video: {video}")


def _write_video(path: Path, frames, fps: float) -> None:
    import cv2

    h, w = frames.shape[1:3]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not vw.isOpened():
        raise DfmpError(f"cannot write video {path}")
    for f in frames:
        vw.write(f[..., ::-1])
    vw.release()


def register(app: typer.Typer) -> None:
    """Add `collect` and `replay` to the root app."""
    app.command("collect")(collect)
    app.command("replay")(replay)
