"""Training benchmarks: chunk inference latency at batch 1 (CPU) for every policy at the paper's
network size and the small CPU size, fp32 and bf16 weights, and training step time per policy.

Shapes: D_o = 14, D_a = 7 (a 6-DoF arm + gripper), T_o = 2, T_p = 16; DFMP with 10 Euler steps and
V = 256, once with the bin tokenizer (K = T_p · D_a = 112 tokens on the U-Net's axis) and once with
the KD-tree tokenizer (K = T_p = 16); diffusion 100 DDPM steps, flow 10 Euler steps, IMLE one pass.
Weights are random: latency does not depend on their values. Each of fp32 / bf16 weights is timed
eagerly and, for DFMP and diffusion, after ``torch.compile`` (``InferencePolicy.load(compile=True)``).
The speed-up rows divide 100-step DDPM in eager fp32 (Diffusion Policy's default) by DFMP in the
given variant, and, like for like, DDPM by DFMP with the same optimizations, all in the same run.
Vision: one DFMP training step (batch 64, the 7-value UR5 proprioception, front + wrist cameras) per
camera preset, ``vision_paper`` (ResNet-18 GN at 96×96) and ``vision_cpu`` (small CNN at 64×64), and
their ratio, measured in the same run; and batch-1 chunk inference of each. Bimanual: one training step at
cup_stack's 16-D actions for DFMP (through its input table, and with the embeddings through the first convolution
as before) and flow, and the table's speed-up.
Run: ``python -m dfmp.bench train`` (``DFMP_BENCH_QUICK=1`` fewer repeats, ``DFMP_BENCH_THREADS=N``).
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from dfmp.bench._util import quick, row

OBS_DIM, ACTION_DIM = 14, 7
SIZES = {"paper": "paper", "small": "cpu_small"}
VARIANTS = {  # label: (policy, config overrides, sampler steps)
    "dfmp/bin": ("dfmp", {"tokenizer": "bin"}, 10),
    "dfmp/kdtree": ("dfmp", {"tokenizer": "kdtree"}, 10),
    "diffusion": ("diffusion", {}, 100),
    "flow": ("flow", {}, 10),
    "imle": ("imle", {}, 1),
}


def _policy(name: str, preset_name: str, overrides: dict | None = None, obs_dim: int = OBS_DIM,
            action_dim: int = ACTION_DIM, vocab: int | None = 256):
    """``name`` on ``preset_name`` (its vocabulary replaced by ``vocab`` unless None), seeded, its tokenizer fitted on
    2048 clipped Gaussian chunks; returns (policy, shapes)."""
    import torch

    from dfmp.train.policies import make_policy
    from dfmp.train.policies.base import PolicyShapes
    from dfmp.train.presets import get_preset
    from dfmp.train.trainer import preset_policy_config

    preset = get_preset(preset_name)
    shapes = PolicyShapes(obs_dim, action_dim, preset.T_o, preset.T_p, preset.T_a)
    torch.manual_seed(0)
    policy = make_policy(name, shapes, preset_policy_config(name, preset.with_overrides(vocab=vocab), overrides))
    rng = np.random.default_rng(0)
    policy.fit(np.clip(rng.normal(0, 0.4, (2048, shapes.T_p, action_dim)), -1, 1).astype(np.float32))
    return policy, shapes


def _median_s(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


COMPILED = ("dfmp/bin", "dfmp/kdtree", "diffusion")
"""Variants also timed after ``torch.compile`` (the baseline too, for a like-for-like ratio)."""


def _train_step(policy, obs: dict, action):
    """One step of the trainer's optimizer (fused AdamW) for ``policy`` (put in train mode) on a fixed batch, as a
    zero-argument callable to time."""
    from dfmp.train.trainer import make_optimizer

    policy.train()
    opt = make_optimizer(policy.parameters(), 1e-4, 0.0, next(policy.parameters()).device)

    def step() -> None:
        loss = policy.compute_loss(obs, action)
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


def bench_latency() -> list[dict]:
    import torch

    from dfmp.train.inference import prepare_for_inference

    rows = []
    for size, preset in SIZES.items():
        lat: dict[tuple[str, str], float] = {}
        for dtype in ("fp32", "bf16"):
            for compiled in (False, True):
                for label, (name, overrides, steps) in VARIANTS.items():
                    if compiled and label not in COMPILED:
                        continue
                    policy, shapes = _policy(name, preset, overrides)
                    policy = policy.eval()
                    prepare_for_inference(policy, torch.device("cpu"), dtype, compiled)  # what InferencePolicy.load does
                    obs = {"state": torch.zeros(1, shapes.T_o, OBS_DIM)}
                    gen = torch.Generator().manual_seed(0)
                    slow = name == "diffusion"
                    repeats = (2 if slow else 5) if quick() else (5 if slow else 20)
                    with torch.inference_mode():
                        if compiled:
                            policy.predict_normalized(obs, generator=gen)  # compiles (tens of seconds, once)
                        lat[label, dtype + compiled * "+compile"] = t = _median_s(
                            lambda p=policy, o=obs, g=gen: p.predict_normalized(o, generator=g), repeats)
                    target = ""
                    if name == "dfmp":
                        target = "<= 100 ms" if size == "paper" else "<= 25 ms"
                    rows.append(row("train", f"chunk latency {label} ({steps} steps) {size} {dtype}"
                                    f"{' compiled' if compiled else ''} B=1", t * 1e3, "ms", target))
        for variant in ("fp32", "bf16", "fp32+compile", "bf16+compile"):
            for label in ("dfmp/bin", "dfmp/kdtree"):
                rows.append(row("train", f"speed-up {label} {variant} vs 100-step DDPM fp32, {size}",
                                lat["diffusion", "fp32"] / lat[label, variant], "x",
                                ">= 25x" if size == "paper" else ""))
            for label in ("dfmp/bin", "dfmp/kdtree"):  # both sides with the same optimizations
                rows.append(row("train", f"speed-up {label} vs 100-step DDPM, both {variant}, {size}",
                                lat["diffusion", variant] / lat[label, variant], "x"))
    return rows


def bench_train_step() -> list[dict]:
    import torch

    rows = []
    for size, preset in SIZES.items():
        batch = 64
        for label, (name, overrides, _) in VARIANTS.items():
            if size == "paper" and name == "imle":
                continue  # 20 generator passes per sample: tens of seconds per step at paper size here
            policy, shapes = _policy(name, preset, overrides)
            obs = {"state": torch.randn(batch, shapes.T_o, OBS_DIM)}
            step = _train_step(policy, obs, torch.rand(batch, shapes.T_p, ACTION_DIM) * 2 - 1)

            repeats = 1 if quick() or size == "paper" else 3
            rows.append(row("train", f"train step {label} {size} fp32 B={batch}", _median_s(step, repeats) * 1e3, "ms"))
    return rows


BIMANUAL_OBS_DIM, BIMANUAL_ACTION_DIM = 30, 16
"""cup_stack on two Pandas: 14 joints, 2 grippers, two cup poses (xyz + wxyz) in; per arm TCP xyz, wxyz, gripper out."""
BIMANUAL_CONFIG = {"obs_encoder": {"state_hidden": [256, 256]}}
"""The MLP state encoder of the cup_stack runs (BENCHMARKS section 10)."""


def bench_bimanual_train_step() -> list[dict]:
    """One training step (batch 64, ``cpu_small``, V 64) at cup_stack's 16-D actions: DFMP through its input table
    (the default), DFMP with the embeddings through the first convolution (what the table replaces: 16 x 128 = 2048
    input channels), and flow; the same run, so the ratio compares like with like."""
    import contextlib
    from unittest import mock

    import torch

    from dfmp.train.policies.dfmp.policy import DFMPPolicy

    batch, repeats = 64, 3 if quick() else 10

    dfmp = {"loss": "ce", "label_sigma": 1.0}  # the cup_stack runs' DFMP loss
    embeddings_first = mock.patch.object(DFMPPolicy, "input_table", lambda self: None)  # the path before the table
    ms = {}
    for label, name, extra, ctx in (("dfmp", "dfmp", dfmp, contextlib.nullcontext()),
                                    ("dfmp, embeddings through the first convolution", "dfmp", dfmp, embeddings_first),
                                    ("flow", "flow", {}, contextlib.nullcontext())):
        policy, shapes = _policy(name, "cpu_small", {**BIMANUAL_CONFIG, **extra}, BIMANUAL_OBS_DIM,
                                 BIMANUAL_ACTION_DIM, vocab=None)  # the preset's V 64
        torch.manual_seed(1)
        obs = {"state": torch.randn(batch, shapes.T_o, BIMANUAL_OBS_DIM)}
        action = torch.rand(batch, shapes.T_p, BIMANUAL_ACTION_DIM) * 2 - 1
        with ctx:
            ms[label] = _median_s(_train_step(policy, obs, action), repeats) * 1e3
    rows = [row("train", f"train step {label} 16-D small B={batch}", v, "ms") for label, v in ms.items()]
    rows.append(row("train", "train step speed-up dfmp input table vs embeddings, 16-D",
                    ms["dfmp, embeddings through the first convolution"] / ms["dfmp"], "x"))
    return rows


VISION_PRESETS = ("vision_paper", "vision_cpu")
PROPRIO_DIM = 7
"""UR5 proprioception: 6 joints + gripper (what a camera run conditions on besides the images)."""


def _vision_policy(preset_name: str):
    import torch

    from dfmp.train.policies import make_policy
    from dfmp.train.policies.base import PolicyShapes
    from dfmp.train.presets import get_preset
    from dfmp.train.trainer import preset_policy_config

    preset = get_preset(preset_name)
    shapes = PolicyShapes(PROPRIO_DIM, ACTION_DIM, preset.T_o, preset.T_p, preset.T_a, preset.cameras, preset.image_size)
    torch.manual_seed(0)
    policy = make_policy("dfmp", shapes, preset_policy_config("dfmp", preset))
    rng = np.random.default_rng(0)
    policy.fit(np.clip(rng.normal(0, 0.4, (2048, shapes.T_p, ACTION_DIM)), -1, 1).astype(np.float32))
    return policy, shapes


def _vision_obs(shapes, batch: int) -> dict:
    import torch

    gen = torch.Generator().manual_seed(0)
    obs = {"state": torch.rand(batch, shapes.T_o, shapes.obs_dim, generator=gen) * 2 - 1}
    for cam in shapes.cameras:
        obs[f"images/{cam}"] = torch.randint(0, 256, (batch, shapes.T_o, *shapes.image_size, 3), generator=gen,
                                             dtype=torch.uint8)
    return obs


def _vision_demo_latency(policy, one: dict) -> list[dict]:
    """Chunk latency of ``policy`` (eval mode) at ``make demo-vision``'s sampling settings against the 16-chunk
    consensus over 10 steps it used before, both compiled fp32 on this thread count, B=1."""
    import torch

    from dfmp.deploy.demo import DemoConfig, sampling, vision_config
    from dfmp.train.inference import prepare_for_inference

    prepare_for_inference(policy, torch.device("cpu"), "fp32", True)
    demo = sampling(vision_config())
    label = f"{demo['samples']} chunks / {demo['consensus']} averaged, {demo['flow_steps']} steps"
    out, ms = [], {}
    before = sampling(DemoConfig(samples=16, consensus=8, flow_steps=10))  # the state demo's until 2026-12-23
    for key, settings in (("demo", demo), ("16/8, 10 steps", before)):
        policy.config.update(settings)
        gen = torch.Generator().manual_seed(0)
        with torch.inference_mode():
            policy.predict_normalized(one, generator=gen)  # compiles this batch size (seconds, once)
            ms[key] = _median_s(lambda p=policy, o=one, g=gen: p.predict_normalized(o, generator=g), 3 if quick() else 10) * 1e3
        name = label if key == "demo" else key
        out.append(row("train", f"vision chunk latency vision_cpu, {name}, compiled B=1", ms[key], "ms",
                       "<= 50 ms" if key == "demo" else ""))
    out.append(row("train", "vision demo sampling speed-up vs 16/8 over 10 steps", ms["16/8, 10 steps"] / ms["demo"], "x"))
    return out


def bench_vision() -> list[dict]:
    import torch

    rows, step_ms = [], {}
    batch = 64
    for name in VISION_PRESETS:
        policy, shapes = _vision_policy(name)
        step = _train_step(policy, _vision_obs(shapes, batch), torch.rand(batch, shapes.T_p, ACTION_DIM) * 2 - 1)

        size = "x".join(map(str, shapes.image_size))
        cams = "+".join(shapes.cameras)
        step_ms[name] = _median_s(step, 1 if quick() else 3) * 1e3
        rows.append(row("train", f"vision train step {name} ({policy.config['obs_encoder']['backbone']}, {cams} "
                        f"{size}) fp32 B={batch}", step_ms[name], "ms"))
        policy.eval()
        one = _vision_obs(shapes, 1)
        gen = torch.Generator().manual_seed(0)
        with torch.inference_mode():
            t = _median_s(lambda p=policy, o=one, g=gen: p.predict_normalized(o, generator=g), 3 if quick() else 10)
        rows.append(row("train", f"vision chunk latency {name} fp32 B=1", t * 1e3, "ms",
                        "<= 50 ms" if name == "vision_cpu" else ""))
        if name == "vision_cpu":  # what `make demo-vision` deploys: its consensus sampling, compiled as deploy runs it
            rows += _vision_demo_latency(policy, one)
    rows.append(row("train", "vision train step speed-up vision_cpu vs vision_paper",
                    step_ms["vision_paper"] / step_ms["vision_cpu"], "x", ">= 20x"))
    return rows


def run() -> list[dict]:
    import os

    import torch

    if os.environ.get("DFMP_BENCH_THREADS"):
        torch.set_num_threads(int(os.environ["DFMP_BENCH_THREADS"]))
    rows = [row("train", "torch threads", torch.get_num_threads(), "threads")]
    return rows + bench_latency() + bench_train_step() + bench_bimanual_train_step() + bench_vision()
