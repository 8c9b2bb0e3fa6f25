"""Camera localisation probe: can the CPU camera encoder learn *where the object is* from one camera?

A camera policy has to read the block's position off its images before anything else. This bench
isolates that: ``N`` reset scenes of ``pick_place`` on the sim UR5 (block uniform on the table, arm
at home), rendered at the ``vision_cpu`` size from each camera; the ``vision_cpu`` encoder (small CNN +
spatial softmax, random crop) plus a linear head is trained (the trainer's AdamW) to regress the block's table xy, and the
held-out error [cm] is reported after a few steps and at the end, beside the error of guessing the mean.
A camera whose error stays at the mean for hundreds of steps will not train a camera policy on a CPU
(the old front view, 1.35 m away with the block ~2 px, did not start learning before ~300 steps).
"""

from __future__ import annotations

import os
import time

import numpy as np

from dfmp.bench._util import quick, row

B = "camera"
CAMERAS = ("front", "wrist", "side")
N_TRAIN, N_TEST = 600, 200


def probe(camera: str, steps: int, size: tuple[int, int], every: int = 100, seed: int = 0) -> dict:
    """Train the probe on one camera; returns ``{"mean_cm", "err_cm": [(step, cm), ...], "s_per_step"}``."""
    import torch
    import torch._dynamo  # noqa: F401  (AdamW imports it, and triton under it, lazily: after an EGL context exists that segfaults)

    from dfmp.sim.tasks import make_task
    from dfmp.train.networks.obs_encoder import make_camera_encoder
    from dfmp.train.presets import get_preset
    from dfmp.train.trainer import make_optimizer

    p = get_preset("vision_cpu")
    n = N_TRAIN + N_TEST
    task = make_task("pick_place", robot="ur5", cameras=(camera,), image_size=size)
    images = np.zeros((n, *size, 3), np.uint8)
    xy = np.zeros((n, 2), np.float32)
    for i in range(n):
        images[i] = task.reset(10_000 + i)[f"images/{camera}"]
        xy[i] = task.block_pose()[:2]
    task.close()
    mu, sd = xy[:N_TRAIN].mean(0), xy[:N_TRAIN].std(0)
    target = torch.from_numpy((xy - mu) / sd)
    x = torch.from_numpy(images)
    torch.manual_seed(seed)
    enc = make_camera_encoder(size, {"backbone": p.backbone, "cnn_width": p.cnn_width, "crop_ratio": p.crop_ratio})
    head = torch.nn.Linear(enc.out_dim, 2)
    opt = make_optimizer([*enc.parameters(), *head.parameters()], p.lr, p.weight_decay, torch.device("cpu"))
    gen = torch.Generator().manual_seed(seed)
    err: list[tuple[int, float]] = []
    t0 = time.perf_counter()
    for step in range(1, steps + 1):
        idx = torch.randint(0, N_TRAIN, (p.batch_size,), generator=gen)
        enc.train()
        loss = ((head(enc(x[idx])) - target[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % every == 0 or step == steps:
            enc.eval()
            with torch.no_grad():
                pred = head(enc(x[N_TRAIN:])).numpy() * sd + mu
            err.append((step, float(np.linalg.norm(pred - xy[N_TRAIN:], axis=1).mean() * 100)))
    s_per_step = (time.perf_counter() - t0) / steps
    mean_cm = float(np.linalg.norm(xy[N_TRAIN:] - mu, axis=1).mean() * 100)
    return {"mean_cm": mean_cm, "err_cm": err, "s_per_step": s_per_step}


def run() -> list[dict]:
    import torch

    from dfmp.train.presets import get_preset

    torch.set_num_threads(1)
    os.environ.setdefault("MUJOCO_GL", "egl")
    size = get_preset("vision_cpu").image_size
    steps = 200 if quick() else 600
    rows: list[dict] = []
    for cam in CAMERAS:
        r = probe(cam, steps, size)
        early = next(e for s, e in r["err_cm"] if s >= 200)
        rows.append(row(B, f"{cam} {size[0]}x{size[1]}: block xy error after 200 steps (mean guess "
                           f"{r['mean_cm']:.1f} cm)", early, "cm"))
        if steps > 200:
            rows.append(row(B, f"{cam} {size[0]}x{size[1]}: block xy error after {steps} steps", r["err_cm"][-1][1], "cm"))
    rows.append(row(B, "probe training step (batch 64, 1 thread)", r["s_per_step"] * 1e3, "ms"))
    return rows
