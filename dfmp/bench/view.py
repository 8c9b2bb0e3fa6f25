"""The live view's cost beside a live collect with 3 cameras.

Runs ``dfmp view`` (its own process) with a Foxglove WebSocket client subscribed to every topic, and a
live sim ``dfmp collect`` (UR5, pick_place, cameras front/side/wrist at 96x96, one 20 s episode; 8 s in
quick mode) on a private Zenoh namespace, after the same collect without the view. Reports the view process's CPU time over the collect as % of one
core (from /proc, from the first message the client receives to the end of the collect), the messages the client received, and the frames the collect lost and its recorder
dropped (from its own status lines).
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from dfmp.bench._util import quick, row

CAMERAS = "front,side,wrist"


def _cpu_s(pid: int) -> float:
    """User + system CPU time of a process so far [s] (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def _client(port: int, stop: threading.Event, counts: dict, first: list, pid: int) -> None:
    import websockets

    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
        subscribed: set[int] = set()
        known: set[int] = set()
        last = 0.0
        while not stop.is_set():
            if time.monotonic() - last > 1.0 and known - subscribed:  # (re)subscribe what is not flowing yet
                new = sorted(known - subscribed)
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": c, "channelId": c} for c in new]}))
                last = time.monotonic()
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(msg, str):
                m = json.loads(msg)
                if m.get("op") == "advertise":
                    known.update(ch["id"] for ch in m["channels"])
                    last = 0.0
            elif msg[0] == 0x01:
                if not first:  # streaming starts: measure from here
                    first.append((time.perf_counter(), _cpu_s(pid)))
                sid = int.from_bytes(msg[1:5], "little")
                subscribed.add(sid)
                counts[sid] = counts.get(sid, 0) + 1


def _collect(env: dict, out: Path, seconds: int) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dfmp", "collect", "--robot", "ur5", "--sim", "--episodes", "1",
                           "--max-seconds", str(seconds), "--keep-failures", "--cameras", CAMERAS, "--out", str(out)],
                          env=env, capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=600)


def _last(pattern: str, text: str) -> int:
    found = re.findall(pattern, text)
    return int(found[-1]) if found else -1


def run() -> list[dict]:
    seconds = 8 if quick() else 20
    with tempfile.TemporaryDirectory(prefix="dfmp-bench-view-") as tmp:
        tmp = Path(tmp)
        cfg = tmp / "zenoh.json5"
        ns = f"bench-view-{os.getpid()}"
        cfg.write_text('{ mode: "peer", namespace: "' + ns + '", listen: { endpoints: ["tcp/127.0.0.1:0"] }, '
                       'scouting: { multicast: { enabled: true, interface: "lo" } } }')
        env = {**os.environ, "DFMP_ZENOH_CONFIG": str(cfg)}
        base = _collect(env, tmp / "base", seconds)  # the same collect without the view, for comparison
        view = subprocess.Popen([sys.executable, "-m", "dfmp", "view", "--robot", "ur5", "--port", "0", "--status-hz", "0"],
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            port = None
            for _ in range(50):
                m = re.search(r"ws://127\.0\.0\.1:(\d+)", view.stdout.readline())
                if m:
                    port = int(m.group(1))
                    break
            if port is None:
                raise RuntimeError("dfmp view did not report its port")
            threading.Thread(target=lambda: [_ for _ in iter(view.stdout.readline, "")], daemon=True).start()  # keep the pipe drained
            stop, counts, first = threading.Event(), {}, []
            client = threading.Thread(target=lambda: asyncio.run(_client(port, stop, counts, first, view.pid)), daemon=True)
            client.start()
            out = _collect(env, tmp / "c", seconds)
            if not first:
                raise RuntimeError(f"the view forwarded nothing; collect said: {(out.stdout + out.stderr)[-500:]}")
            cpu, wall = _cpu_s(view.pid) - first[0][1], time.perf_counter() - first[0][0]
            stop.set()
            client.join(5)
        finally:
            view.terminate()
            view.wait(20)
    text, btext = out.stdout + out.stderr, base.stdout + base.stderr
    return [
        row("view", f"view process CPU beside a live collect, 3 cams, {seconds} s episode", 100 * cpu / wall, "% of one core", "<= 5 %"),
        row("view", "messages received by the Foxglove client", sum(counts.values()), "msgs"),
        row("view", "collect with the view: camera frames lost", _last(r"frames lost (\d+)", text), "frames", "0"),
        row("view", "collect with the view: recorder drops", _last(r"recorder drops (\d+)", text), "msgs", "0"),
        row("view", "collect without the view: camera frames lost", _last(r"frames lost (\d+)", btext), "frames"),
        row("view", "collect without the view: recorder drops", _last(r"recorder drops (\d+)", btext), "msgs"),
        row("view", "collect exit code", out.returncode, "", "0"),
    ]
