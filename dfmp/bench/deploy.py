"""Deploy benchmarks: the live 30 Hz controller's jitter and overruns while the policy infers in its
own process (robot node, policy node and controller over Zenoh, as ``dfmp deploy --sim`` runs them),
observation → command latency, and chunk inference latency (batch 1, one CPU thread).

The live checkpoint is ``runs/demo/run`` on the sim ``pick_place`` scene when the demo has been run
(with the chunks per inference it was trained with: one since 2026-12-23, 16 before), else a tiny DFMP trained
here on synthetic reach episodes; the inference figures cover both. The live run lasts 600 s (the
issue's "0 overruns in 10 minutes"); ``DFMP_BENCH_QUICK=1`` shortens it to 15 s. A second live run drives
``panda_bimanual`` on ``cup_stack`` with 16-D chunks (120 s; 15 s quick): ``DFMP_BENCH_BIMANUAL_RUN=<run>``
names its checkpoint, else a tiny one is trained here on one scripted episode.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from dfmp.bench._util import quick, row

DEMO_RUN = Path("runs/demo/run")


def bench_live(run_dir: Path, seconds: float, task: str = "avoid", label: str = "tiny DFMP", robot: str = "ur5") -> list[dict]:
    from dfmp.bus import Node
    from dfmp.deploy.nodes import launch, status_key

    rid = "benchdeploy"
    dep = launch(rid, run_dir, robot=robot, sim_task=task, device="cpu")
    try:
        with Node("bench-deploy", kind="tool", robot_id=rid, handle_signals=False) as node:
            time.sleep(seconds)
            st = json.loads(node.get(status_key(rid), timeout_s=3.0)[0])
    finally:
        dep.stop()
    r = st["rate"]
    what = label.rstrip(",")
    return [
        row("deploy", f"controller 30 Hz jitter p50 ({label} inferring in its own process)", r["jitter_p50_ms"], "ms"),
        row("deploy", f"controller 30 Hz jitter p99 ({label} inferring in its own process)", r["jitter_p99_ms"], "ms", "≤ 1 ms"),
        row("deploy", f"controller overruns in {r['cycles'] / r['hz']:.0f} s ({r['cycles']} cycles, {what})", r["overruns"],
            "count", "0"),
        row("deploy", f"observation → first command of its chunk p50 ({what})", st["obs_to_command_ms_p50"] or float("nan"), "ms"),
        row("deploy", f"observation → first command of its chunk p99 ({what})", st["obs_to_command_ms_p99"] or float("nan"), "ms"),
        row("deploy", f"controller status at the end ({what})", 1.0 if st["status"] == "ok" else 0.0, "1 = ok"),
    ]


def bench_inference(run_dir: Path, label: str, n: int) -> list[dict]:
    import torch

    from dfmp.deploy.runner import ObservationBuffer, PolicyRunner
    from dfmp.train.inference import InferencePolicy

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        policy = InferencePolicy.load(run_dir, device="cpu")
        runner = PolicyRunner(policy, 33_333_333)
        buf = ObservationBuffer(int(policy.shapes.T_o), 33_333_333)
        buf.add_state(0, policy.neutral_state())
        w = buf.window()
        for _ in range(3):
            runner.infer(w)
        lat = [runner.infer(w).latency_s for _ in range(n)]
    finally:
        torch.set_num_threads(threads)
    return [
        row("deploy", f"chunk inference {label} p50 (batch 1, 1 thread)", float(np.percentile(lat, 50)) * 1e3, "ms"),
        row("deploy", f"chunk inference {label} p99", float(np.percentile(lat, 99)) * 1e3, "ms"),
    ]


def run() -> list[dict]:
    from dfmp.bench.reach_data import train_cup_stack_checkpoint, train_reach_checkpoint

    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="dfmp-bench-deploy-") as tmp:
        tiny = train_reach_checkpoint(tmp, steps=10)
        rows += bench_inference(tiny, "tiny DFMP (10 flow steps)", 20 if quick() else 100)
        seconds = 15.0 if quick() else 600.0
        if (DEMO_RUN / "config.json").exists():
            samples = json.loads((DEMO_RUN / "config.json").read_text())["policy_config"].get("samples", 1)
            rows += bench_inference(DEMO_RUN, f"demo DFMP cpu_small (10 flow steps, {samples} samples)", 20 if quick() else 100)
            rows += bench_live(DEMO_RUN, seconds, task="pick_place", label=f"demo DFMP, {samples} samples,")
        else:
            rows += bench_live(tiny, seconds)
        bimanual = Path(os.environ.get("DFMP_BENCH_BIMANUAL_RUN") or train_cup_stack_checkpoint(Path(tmp) / "bimanual"))
        rows += bench_live(bimanual, 15.0 if quick() else 120.0, task="cup_stack", robot="panda_bimanual",
                           label=f"16-D panda_bimanual chunks, {_size(bimanual)},")
    return rows


def _size(run_dir: Path) -> str:
    cfg = json.loads((run_dir / "config.json").read_text())
    return f"U-Net {cfg['policy_config']['unet']['down_dims']}, {cfg.get('action_space') or 'joint'} actions"
