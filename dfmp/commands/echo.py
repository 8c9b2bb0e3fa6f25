"""``dfmp echo KEY [--hz]``: print the typed messages on a key expression, or their rate."""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque

import numpy as np
import typer


def describe(msg: object, key: str) -> str:
    """One readable line for a message (arrays rounded, images summarised)."""
    from dfmp import messages as m

    if isinstance(msg, m.JointState):
        return f"{key} JointState t={msg.stamp_ns} q={np.round(msg.position, 4).tolist()} grip={np.round(msg.gripper, 3).tolist()}"
    if isinstance(msg, m.JointCommand):
        return f"{key} JointCommand t={msg.stamp_ns} q={np.round(msg.position, 4).tolist()} grip={np.round(msg.gripper, 3).tolist()} from={msg.source}"
    if isinstance(msg, m.CameraFrame):
        return f"{key} CameraFrame t={msg.stamp_ns} {msg.camera} {msg.width}x{msg.height} {msg.encoding} {len(msg.data)} B seq={msg.seq}"
    if isinstance(msg, m.ActionChunk):
        return f"{key} ActionChunk t={msg.stamp_ns} {msg.actions.shape[0]}x{msg.actions.shape[1]} {msg.action_space.name} dt={msg.dt_ns / 1e6:.1f} ms seq={msg.seq}"
    if isinstance(msg, m.EndEffectorPose):
        return f"{key} EndEffectorPose t={msg.stamp_ns} {dict(zip(msg.frames, np.round(msg.pose, 4).tolist(), strict=True))}"
    if isinstance(msg, m.EpisodeEvent):
        return f"{key} EpisodeEvent t={msg.stamp_ns} {msg.kind.name} episode={msg.episode} {msg.info}"
    return f"{key} {msg!r}"


def echo(
    key: str = typer.Argument(..., help="Key expression, e.g. dfmp/ur5/state or 'dfmp/ur5/**'."),
    hz: bool = typer.Option(False, "--hz", help="Print the message rate once a second instead of the messages."),
    count: int = typer.Option(0, "--count", "-n", min=0, help="Stop after N messages (0 = until Ctrl-C)."),
    duration: float = typer.Option(0.0, "--duration", min=0.0, help="Stop after this many seconds (0 = until Ctrl-C)."),
    connect: str = typer.Option("", "--connect", help="Zenoh endpoint(s) to connect to, comma-separated."),
) -> None:
    """Decode and print the dfmp messages published on KEY (like `ros2 topic echo` / `hz`).

    Malformed payloads are counted and reported, never printed as garbage.

    Examples: [bold]dfmp echo dfmp/ur5/state -n 5[/bold]   [bold]dfmp echo 'dfmp/ur5/camera/*' --hz[/bold]
    """
    import zenoh

    from dfmp.bus import BusConfig, Node
    from dfmp.cli import fail
    from dfmp.messages import MessageError, decode

    try:
        zenoh.KeyExpr(key)
    except zenoh.ZError:
        raise fail(f"{key!r} is not a key expression: chunks are separated by single '/', none empty, "
                   "no leading or trailing '/' (e.g. dfmp/ur5/state or 'dfmp/ur5/**')") from None

    lock = threading.Lock()
    stamps: deque[float] = deque(maxlen=10_000)
    state = {"n": 0, "bad": 0}
    done = threading.Event()

    def on_raw(k: str, payload: bytes) -> None:
        try:
            msg = decode(payload)
        except MessageError as e:
            with lock:
                state["bad"] += 1
            if not hz:
                typer.secho(f"{k} <malformed: {e}>", fg="red", err=True)
            return
        with lock:
            state["n"] += 1
            stamps.append(time.monotonic())
            n = state["n"]
        if not hz:
            typer.echo(describe(msg, k))
        if count and n >= count:
            done.set()

    cfg = BusConfig.from_env(connect=tuple(c for c in connect.split(",") if c) or None)
    t_end = time.monotonic() + duration if duration else float("inf")
    node = Node("echo-cli", kind="tool", robot_id="cli", config=cfg, liveliness=False)
    try:
        node.open()
    except zenoh.ZError as e:  # e.g. an endpoint of an unknown protocol
        raise fail(f"cannot open the bus: {str(e).split(' at /')[0]}; an endpoint looks like tcp/127.0.0.1:7447") from None
    with contextlib.closing(node):
        node.subscribe_raw(key, on_raw)
        last = time.monotonic()
        while not node.stopping and not done.is_set() and time.monotonic() < t_end:
            node.wait(0.05)
            if hz and time.monotonic() - last >= 1.0:
                last = time.monotonic()
                with lock:
                    window = [s for s in stamps if s > last - 2.0]
                    bad = state["bad"]
                if len(window) >= 2:
                    gaps = np.diff(window)
                    typer.echo(
                        f"{key}: {1.0 / gaps.mean():8.2f} Hz  (min {gaps.min() * 1e3:.2f} ms, max {gaps.max() * 1e3:.2f} ms, "
                        f"std {gaps.std() * 1e3:.2f} ms over {len(window)} msgs)  malformed={bad}"
                    )
                else:
                    typer.echo(f"{key}: no messages  malformed={bad}")
    if state["bad"]:
        typer.secho(f"{state['bad']} malformed payload(s) dropped", fg="yellow", err=True)
