"""The live view's cost beside a live collect with 3 cameras.

Runs ``dfmp view`` (its own process, default settings: state 30 Hz, cameras 10 Hz) with a Foxglove
WebSocket client subscribed to every topic, and a live sim ``dfmp collect`` (UR5, pick_place, cameras
front/side/wrist at 96x96, one 20 s episode; 8 s in quick mode) on a private Zenoh namespace, after the
same collect without the view. Reports the view process's CPU time over the collect as % of one core
(from /proc, from the first message the client receives to the end of the collect), split by its
threads (Zenoh's receive threads, its other runtime threads, the Python callback threads, foxglove's
WebSocket server), the messages the client received, and the frames the collect lost and its recorder
dropped (from its own status lines). The machine's load moves every figure: compare runs made back to back.
"""

from __future__ import annotations

import asyncio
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


# thread name (Linux comm) -> part of the view: Zenoh's runtime, the Python callbacks (zenoh-python runs
# each subscriber's callback on its own Python thread), foxglove's WebSocket server (tokio)
_PARTS = {"rx": "zenoh receive", "tx": "zenoh runtime", "acc": "zenoh runtime", "net": "zenoh runtime", "app": "zenoh runtime",
          "python": "python (callbacks, main)", "tokio": "websocket server"}


def _cpu_by_part(pid: int) -> dict[str, float]:
    """CPU time so far [s] of each part of a process, from its threads' names (Linux /proc/<pid>/task)."""
    out: dict[str, float] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            text = (task / "stat").read_text()
        except OSError:  # the thread ended
            continue
        name = text[text.index("(") + 1 : text.rindex(")")]
        fields = text.rsplit(")", 1)[1].split()
        part = next((v for k, v in _PARTS.items() if name.startswith(k)), "other")
        out[part] = out.get(part, 0.0) + (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return out


def _client(port: int, stop: threading.Event, counts: dict, first: list, pid: int, spans: dict) -> None:
    """Watch every topic of the view on ``port`` (as Foxglove would) until ``stop``, counting messages per
    topic and the arrival times of each topic's first and last message (``spans``, perf_counter [s]); the first
    message stamps the start of the measurement into ``first``."""
    from dfmp.collect.view_client import watch

    def on_message(topic: str, _t: int, _payload: bytes) -> None:
        if not first:  # streaming starts: measure from here
            first.append((time.perf_counter(), _cpu_s(pid), _cpu_by_part(pid)))
        counts[topic] = counts.get(topic, 0) + 1
        now = time.perf_counter()
        spans[topic] = (spans.get(topic, (now, now))[0], now)

    asyncio.run(watch(port, on_message, None, deadline_s=3600, stop=stop))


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
            stop, counts, first, spans = threading.Event(), {}, [], {}
            client = threading.Thread(target=_client, args=(port, stop, counts, first, view.pid, spans), daemon=True)
            client.start()
            out = _collect(env, tmp / "c", seconds)
            if not first:
                raise RuntimeError(f"the view forwarded nothing; collect said: {(out.stdout + out.stderr)[-500:]}")
            cpu, wall = _cpu_s(view.pid) - first[0][1], time.perf_counter() - first[0][0]
            parts = {k: v - first[0][2].get(k, 0.0) for k, v in _cpu_by_part(view.pid).items()}
            stop.set()
            client.join(5)
        finally:
            view.terminate()
            view.wait(20)
    text, btext = out.stdout + out.stderr, base.stdout + base.stderr
    from dfmp.collect.view import ViewConfig

    view_cfg = ViewConfig()  # what a client should see at the view's defaults (--state-hz, --camera-hz) [Hz]
    rate_targets = {"/state": f"~{view_cfg.state_hz:g}", "/command": f"~{view_cfg.state_hz:g}",
                    **{f"/camera/{c}": f"~{view_cfg.camera_hz:g}" for c in CAMERAS.split(",")}}
    return [
        row("view", f"view process CPU beside a live collect, 3 cams, {seconds} s episode", 100 * cpu / wall, "% of one core", "<= 5 %"),
        *(row("view", f"  of which {part}", 100 * v / wall, "% of one core") for part, v in sorted(parts.items())),
        row("view", "messages received by the Foxglove client", sum(counts.values()), "msgs"),
        *(row("view", f"  {topic} at the client (first to last message)", (n - 1) / (spans[topic][1] - spans[topic][0]), "Hz",
              rate_targets[topic]) for topic, n in sorted(counts.items()) if topic in rate_targets and n > 1),
        row("view", "collect with the view: camera frames lost", _last(r"frames lost (\d+)", text), "frames", "0"),
        row("view", "collect with the view: recorder drops", _last(r"recorder drops (\d+)", text), "msgs", "0"),
        row("view", "collect without the view: camera frames lost", _last(r"frames lost (\d+)", btext), "frames"),
        row("view", "collect without the view: recorder drops", _last(r"recorder drops (\d+)", btext), "msgs"),
        row("view", "collect exit code", out.returncode, "", "0"),
    ]
