"""The inference fast path that ``dfmp eval`` / ``dfmp deploy`` use by default, against eager fp32, in one run.

Rows (batch 1, CPU, ``torch`` threads as set; random weights, which latency does not depend on):

* paper-size DFMP chunk (U-Net [256, 512, 1024], bin tokenizer, V = 256, 10 Euler steps, and
  :data:`FEW_STEPS`) on the default path (:func:`dfmp.train.inference.prepare_for_inference` with ``FAST_DTYPE`` / ``FAST_COMPILE``; the
  row names the dtype and compile it resolved to on this machine), in eager fp32, and 100-step DDPM on the
  same network in eager fp32 and on the default path; their ratios;
* the demo-size (``cpu_small``) chunk with the demo's sampling (1 sample) and its sampling until 2026-12-23 (16
  samples, consensus of 8),
  default path and eager fp32;
* the default path's error against eager fp32 with the same noise (same generator seed: the sampler's
  random draws do not depend on the network's output, so the two runs differ only where rounding flips a
  token): max / mean |logit difference| of one network call, fraction of sampled tokens that differ, and
  max / mean |action difference| in normalized units ([-1, 1] spans a joint's training range), over
  ``OBSERVATIONS`` random observations. With ``DFMP_BENCH_CHECKPOINT=<run folder>`` the same comparison
  runs on that trained checkpoint through ``InferencePolicy`` (its sampling settings), in robot units
  (radians for joint actions); ``DFMP_BENCH_DTYPE=int8`` (or ``bf16``) replaces the default path's dtype
  there, e.g. to see int8's error on a small trained network that ``auto`` keeps in fp32.

Timings alternate the variants call by call (median of each), so load from other jobs on a shared CPU
skews them alike. Run: ``python -m dfmp.bench inference`` (``DFMP_BENCH_QUICK=1`` fewer repeats,
``DFMP_BENCH_THREADS=N``).
"""

from __future__ import annotations

import os
import statistics
import time

import numpy as np

from dfmp.bench._util import quick, row
from dfmp.bench.train import OBS_DIM, _policy

OBSERVATIONS = 32
"""Observations the default path's error is measured over (8 with ``DFMP_BENCH_QUICK=1``)."""
OLD_DEMO_SAMPLING = {"samples": 16, "consensus": 8}
"""The demo's DFMP sampling until 2026-12-23 (chunks drawn per inference, and averaged); it now draws one
(``dfmp.deploy.demo.DemoConfig``, DFMP's own default)."""


def _interleaved_s(fns: dict[str, object], repeats: int) -> dict[str, float]:
    """Median wall time [s] of each zero-argument callable, called in turn ``repeats`` times (after one call each)."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    for f in fns.values():
        f()
    for _ in range(repeats):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def _prepared(name: str, preset: str, fast: bool, sampling: dict | None = None):
    """(policy, shapes, (dtype, compiled)) at ``preset`` size: on the default path when ``fast``, else eager fp32."""
    import torch

    from dfmp.train.inference import FAST_COMPILE, FAST_DTYPE, prepare_for_inference

    policy, shapes = _policy(name, preset, {"tokenizer": "bin"} if name == "dfmp" else None)
    policy = policy.eval()
    if sampling:
        policy.config.update(sampling)
    how = prepare_for_inference(policy, torch.device("cpu"), FAST_DTYPE if fast else "fp32", FAST_COMPILE if fast else False)
    return policy, shapes, how


def _caller(policy, shapes, batch: int = 1):
    import torch

    obs = {"state": torch.zeros(batch, shapes.T_o, OBS_DIM)}
    gen = torch.Generator().manual_seed(0)

    def once() -> None:
        with torch.inference_mode():
            policy.predict_normalized(obs, generator=gen)

    return once


def _label(how: tuple[str, bool]) -> str:
    return f"default path ({how[0]}{', compiled' if how[1] else ', eager'})"


FEW_STEPS = 4
"""The fewer-steps row of :func:`bench_paper`: Euler steps at which 100-step DDPM on the same path is 25x the calls."""


def bench_paper() -> list[dict]:
    fast, shapes, how = _prepared("dfmp", "paper", True)
    few, _, _ = _prepared("dfmp", "paper", True, {"flow_steps": FEW_STEPS})
    eager, _, _ = _prepared("dfmp", "paper", False)
    ddpm, dshapes, _ = _prepared("diffusion", "paper", False)
    ddpm_fast, _, _ = _prepared("diffusion", "paper", True)
    t = _interleaved_s({"fast": _caller(fast, shapes), "few": _caller(few, shapes), "eager": _caller(eager, shapes)},
                       3 if quick() else 10)
    d = _interleaved_s({"ddpm": _caller(ddpm, dshapes), "ddpm_fast": _caller(ddpm_fast, dshapes)}, 1 if quick() else 3)
    name = "paper DFMP chunk (bin, 10 steps) B=1"
    few_name = f"paper DFMP chunk (bin, {FEW_STEPS} steps) B=1, {_label(how)}"
    return [
        row("inference", f"{name}, {_label(how)}", t["fast"] * 1e3, "ms", "<= 100 ms"),
        row("inference", f"{name}, eager fp32", t["eager"] * 1e3, "ms"),
        row("inference", few_name, t["few"] * 1e3, "ms", "<= 100 ms"),
        row("inference", "paper DDPM-100 chunk, same network, eager fp32", d["ddpm"] * 1e3, "ms"),
        row("inference", f"paper DDPM-100 chunk, same network, {_label(how)}", d["ddpm_fast"] * 1e3, "ms"),
        row("inference", "paper DFMP default path speed-up vs DFMP eager fp32", t["eager"] / t["fast"], "x"),
        row("inference", "paper DFMP default path speed-up vs DDPM-100 eager fp32", d["ddpm"] / t["fast"], "x", ">= 25x"),
        row("inference", "paper DFMP vs DDPM-100, both on the default path", d["ddpm_fast"] / t["fast"], "x"),
        row("inference", f"paper DFMP {FEW_STEPS} steps vs DDPM-100, both on the default path",
            d["ddpm_fast"] / t["few"], "x", ">= 25x"),
    ]


def bench_demo_size() -> list[dict]:
    variants = {}
    for label, sampling in (("16 samples (consensus 8)", OLD_DEMO_SAMPLING), ("1 sample", {"samples": 1, "consensus": 0})):
        for fast in (True, False):
            policy, shapes, how = _prepared("dfmp", "cpu_small", fast, sampling)
            variants[f"cpu_small DFMP chunk, {label}, B=1, {_label(how) if fast else 'eager fp32'}"] = _caller(policy, shapes)
    t = _interleaved_s(variants, 5 if quick() else 20)
    return [row("inference", k, v * 1e3, "ms", "<= 50 ms" if "1 sample" in k and "default" in k else "")
            for k, v in t.items()]


def bench_error(preset: str = "paper") -> list[dict]:
    """The default path's error against eager fp32 at ``preset`` size, random weights, same noise (module docstring)."""
    import torch

    fast, shapes, how = _prepared("dfmp", preset, True)
    eager, _, _ = _prepared("dfmp", preset, False)
    gen = torch.Generator().manual_seed(1)
    logit_err, token_diff, action_err = [], [], []
    n = 8 if quick() else OBSERVATIONS
    with torch.inference_mode():
        for i in range(n):
            obs = {"state": torch.rand(1, shapes.T_o, OBS_DIM, generator=gen) * 2 - 1}
            cond = eager.obs_encoder(obs)
            x = torch.randint(0, eager.vocab_size, (1, eager.num_tokens), generator=gen)
            tt = torch.rand(1, generator=gen)
            logit_err.append((fast.posterior_logits(x, tt, fast.net.encode_cond(cond))
                              - eager.posterior_logits(x, tt, eager.net.encode_cond(cond))).abs().flatten())
            a = eager.sample_tokens(cond, generator=torch.Generator().manual_seed(i))
            b = fast.sample_tokens(cond, generator=torch.Generator().manual_seed(i))
            token_diff.append((a != b).float().mean().item())
            action_err.append((eager.tokenizer.decode(a) - fast.tokenizer.decode(b)).abs().flatten())
    act = torch.cat(action_err)
    name = f"{preset} DFMP {_label(how)} vs eager fp32, same noise, {n} obs"
    lg = torch.cat(logit_err)
    return [row("inference", f"{name}: max |logit difference|, one call", lg.max().item(), "logit"),
            row("inference", f"{name}: mean |logit difference|, one call", lg.mean().item(), "logit"),
            row("inference", f"{name}: tokens that differ", 100 * float(np.mean(token_diff)), "%"),
            row("inference", f"{name}: max |action error| (normalized)", act.max().item(), "[-1,1] units"),
            row("inference", f"{name}: mean |action error| (normalized)", act.mean().item(), "[-1,1] units")]


def bench_checkpoint_error(run_dir: str) -> list[dict]:
    """Eager fp32 vs the default path on a trained checkpoint, its own sampling settings, same noise: robot units."""
    import torch

    from dfmp.train.inference import FAST_COMPILE, FAST_DTYPE, InferencePolicy

    eager = InferencePolicy.load(run_dir, device="cpu", dtype="fp32", compile=False)
    dtype = os.environ.get("DFMP_BENCH_DTYPE", FAST_DTYPE)
    fast = InferencePolicy.load(run_dir, device="cpu", dtype=dtype, compile=FAST_COMPILE)
    fast.warm_up()
    s = eager.shapes
    lo, hi = (eager.normalizers["state"].min.numpy(), eager.normalizers["state"].max.numpy())
    rng = np.random.default_rng(0)
    errs, times = [], {"eager": [], "fast": []}
    n = 8 if quick() else OBSERVATIONS
    for i in range(n):
        window = {"state": rng.uniform(lo, hi, (s.T_o, len(lo))).astype(np.float32)}
        for cam in s.cameras:
            window[f"images/{cam}"] = rng.integers(0, 256, (s.T_o, *s.image_size, 3), dtype=np.uint8)
        out = {}
        for k, p in (("eager", eager), ("fast", fast)):
            t0 = time.perf_counter()
            out[k] = p.predict(window, torch.Generator().manual_seed(i))
            times[k].append(time.perf_counter() - t0)
        errs.append(np.abs(out["eager"] - out["fast"]))
    err = np.stack(errs)
    samples = eager.policy.config.get("samples", 1)
    name = (f"checkpoint ({samples} sample(s)/chunk) default path ({fast.dtype}{', compiled' if fast.compiled else ''}) "
            f"vs eager fp32, same noise, {n} obs")
    return [row("inference", f"{name}: max |action error|", err.max(), "robot units (rad)"),
            row("inference", f"{name}: mean |action error|", err.mean(), "robot units (rad)"),
            row("inference", f"{name}: chunks identical", 100 * float(np.mean([e.max() == 0 for e in errs])), "%"),
            row("inference", f"checkpoint chunk p50, default path ({fast.dtype})", 1e3 * statistics.median(times["fast"]), "ms"),
            row("inference", "checkpoint chunk p50, eager fp32", 1e3 * statistics.median(times["eager"]), "ms")]


def run() -> list[dict]:
    import torch

    if os.environ.get("DFMP_BENCH_THREADS"):
        torch.set_num_threads(int(os.environ["DFMP_BENCH_THREADS"]))
    rows = [row("inference", "torch threads", torch.get_num_threads(), "threads")]
    rows += bench_demo_size() + bench_paper() + bench_error("paper")
    if os.environ.get("DFMP_BENCH_CHECKPOINT"):
        rows += bench_checkpoint_error(os.environ["DFMP_BENCH_CHECKPOINT"])
    return rows
