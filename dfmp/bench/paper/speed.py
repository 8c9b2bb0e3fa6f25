"""Study 5, the paper's Fig. 9: chunk inference latency of the four policies, as ratios to DFMP.

Each policy is built at ``cfg.speed_preset``'s network size (``paper`` = U-Net [256, 512, 1024],
kernel 5, step embedding 256) with random weights — latency does not depend on their values —
for the ``pick_place`` shapes (D_o = 14 state values, D_a = 7, T_o = 2, T_p = 16), and timed at
batch 1 on one CPU thread (median of ``cfg.speed_repeats`` after a warm-up): DFMP 10 Euler steps
(bin tokens, V = ``cfg.vocab``), Flow 10 Euler steps, Diffusion 100 DDPM steps (and 10 DDIM steps,
the usual fast setting, as an extra row), IMLE one pass. The CUDA figures are added when a GPU
is present. One more DFMP row times the path ``dfmp eval`` / ``dfmp deploy`` take by default
(:func:`~dfmp.train.inference.prepare_for_inference` with dtype ``auto`` and compile on: ``torch.compile`` and,
on a CPU with native bf16 GEMMs, bf16 weights), with its action error against fp32 eager on the same noise.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np

from dfmp.bench.paper.config import PaperConfig
from dfmp.bench.paper.result import Figure, Provenance, StudyResult, Table, figure_path
from dfmp.bench.paper.study import study
from dfmp.bench.paper.workspace import Workspace, torch_threads

OBS_DIM, ACTION_DIM = 14, 7
SAMPLER = {"dfmp": "10 CTMC Euler steps", "flow": "10 Euler steps", "diffusion": "100 DDPM steps", "imle": "1 pass"}
VARIANTS: tuple[tuple[str, str, dict], ...] = (
    ("dfmp", "dfmp", {}),
    ("flow", "flow", {}),
    ("diffusion", "diffusion", {}),
    ("diffusion (DDIM 10)", "diffusion", {"steps": 10, "scheduler": "ddim"}),
    ("imle", "imle", {}),
)


def _build(policy: str, cfg: PaperConfig) -> tuple[Any, Any]:
    import torch

    from dfmp.train.policies import make_policy
    from dfmp.train.policies.base import PolicyShapes
    from dfmp.train.presets import get_preset
    from dfmp.train.trainer import preset_policy_config

    preset = get_preset(cfg.speed_preset).with_overrides(vocab=cfg.vocab)
    shapes = PolicyShapes(OBS_DIM, ACTION_DIM, preset.T_o, preset.T_p, preset.T_a)
    torch.manual_seed(cfg.seed)
    p = make_policy(policy, shapes, preset_policy_config(policy, preset))
    rng = np.random.default_rng(cfg.seed)
    p.fit(np.clip(rng.normal(0, 0.4, (1024, shapes.T_p, ACTION_DIM)), -1, 1).astype(np.float32))
    return p.eval(), shapes


def latency_s(policy: Any, shapes: Any, device: str, repeats: int, **kw: Any) -> float:
    """Median wall time [s] of one batch-1 chunk prediction (after one warm-up call)."""
    import torch

    policy = policy.to(device)
    obs = {"state": torch.zeros(1, shapes.T_o, OBS_DIM, device=device)}
    gen = torch.Generator(device=device).manual_seed(0)

    def once() -> None:
        policy.predict_normalized(obs, generator=gen, **kw)
        if device == "cuda":
            torch.cuda.synchronize()

    with torch.inference_mode():
        once()
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            once()
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


DEFAULT_PATH = "dfmp (eval/deploy default path)"
ERROR_SEEDS = 8
"""Noise seeds on which the default path's chunks are compared with fp32 eager."""


def default_path(cfg: PaperConfig, device: str) -> dict[str, Any]:
    """Latency [ms] of DFMP on the inference path ``dfmp eval`` / ``deploy`` use by default, the dtype and compile it
    resolved to, and its chunks' error against fp32 eager on :data:`ERROR_SEEDS` noise seeds (same observation):
    the share of identical tokens and the mean / max |Δa| in normalized action units ([-1, 1] per dimension)."""
    import torch

    from dfmp.train.inference import prepare_for_inference

    ref, shapes = _build("dfmp", cfg)
    fast, _ = _build("dfmp", cfg)
    ref, fast = ref.to(device), fast.to(device)
    dtype, compiled = prepare_for_inference(fast, torch.device(device), "auto", None)
    obs = {"state": torch.zeros(1, shapes.T_o, OBS_DIM, device=device)}
    same, diffs = [], []
    with torch.inference_mode():
        for seed in range(ERROR_SEEDS):
            chunks = []
            for p in (ref, fast):
                gen = torch.Generator(device=device).manual_seed(seed)
                chunks.append(p.predict_normalized(obs, generator=gen))
            tok = [ref.tokenizer.encode(c.float()) for c in chunks]
            same.append(float((tok[0] == tok[1]).float().mean()))
            diffs.append((chunks[0].float() - chunks[1].float()).abs())
    d = torch.cat([x.flatten() for x in diffs])
    return {"ms": 1e3 * latency_s(fast, shapes, device, cfg.speed_repeats), "dtype": dtype, "compiled": compiled,
            "same_tokens": float(np.mean(same)), "mean_abs_err": float(d.mean()), "max_abs_err": float(d.max())}


def measure(cfg: PaperConfig, ws: Workspace) -> dict[str, dict[str, float]]:
    """``{device: {variant: latency_ms}}`` for cpu (1 thread) and cuda when available (cached)."""
    import torch

    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])

    def compute() -> dict:
        out: dict[str, dict[str, float]] = {d: {} for d in devices}
        with torch_threads(1):
            for label, name, kw in VARIANTS:
                ws.log(f"speed: {label} at the {cfg.speed_preset} network size")
                policy, shapes = _build(name, cfg)
                for d in devices:
                    out[d][label] = 1e3 * latency_s(policy, shapes, d, cfg.speed_repeats, **kw)
            ws.log(f"speed: dfmp on the eval/deploy default path at the {cfg.speed_preset} network size (compiles first)")
            for d in devices:
                out.setdefault("default_path", {})[d] = default_path(cfg, d)
                out[d][DEFAULT_PATH] = out["default_path"][d]["ms"]
        return out

    return ws.cached(f"speed-{cfg.speed_preset}-V{cfg.vocab}-r{cfg.speed_repeats}-{'-'.join(devices)}-default", compute)


def plot(lat: dict[str, dict[str, float]], path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(lat), figsize=(5.2 * len(lat), 3.4), dpi=120, squeeze=False)
    for ax, (dev, by) in zip(axes[0], lat.items(), strict=True):
        names = list(by)
        ax.barh(names, [by[n] for n in names], color=["tab:green" if n == "dfmp" else "tab:gray" for n in names])
        ax.set_xscale("log")
        ax.set_xlabel(f"chunk latency [ms], batch 1, {dev}")
        for i, n in enumerate(names):
            ax.text(by[n], i, f" {by[n]:.1f} ms ({by[n] / by['dfmp']:.2g}x)", va="center", fontsize=7)
        ax.invert_yaxis()
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


@study("speed", section=5, priority=0, title="Speed (paper Fig. 9)",
       claim="DFMP infers an action chunk much faster than Diffusion Policy (10 steps instead of 100) at the same backbone.")
def run(cfg: PaperConfig, ws: Workspace) -> StudyResult:
    from dfmp.train.presets import get_preset

    t0 = time.perf_counter()
    lat = measure(cfg, ws)
    fast = lat.pop("default_path", {})
    preset = get_preset(cfg.speed_preset)
    png = figure_path(ws.figures_dir, "speed.png")
    plot(lat, png, f"U-Net {list(preset.down_dims)}, T_p={preset.T_p}, D_a={ACTION_DIM}, batch 1")
    rows = []
    for label, name, _ in (*VARIANTS, *(((DEFAULT_PATH, "dfmp", {}),) if fast else ())):
        sampler = "10 DDIM steps" if "DDIM" in label else SAMPLER[name]
        cells = [label, sampler]
        for by in lat.values():
            cells += [f"{by[label]:.1f}", f"{by[label] / by['dfmp']:.2f}x"]
        rows.append(cells)
    columns = ["policy", "sampler", *[c for d in lat for c in (f"{d} ms", f"{d} / DFMP")]]
    cpu = lat["cpu"]
    findings = [f"CPU, batch 1: Diffusion (100 DDPM steps) takes {cpu['diffusion'] / cpu['dfmp']:.1f}x DFMP's time "
                f"({cpu['diffusion']:.0f} vs {cpu['dfmp']:.0f} ms); Flow, with the same 10 steps, "
                f"{cpu['flow'] / cpu['dfmp']:.2f}x; IMLE (one pass) {cpu['imle'] / cpu['dfmp']:.2f}x."]
    if "cpu" in fast:
        f = fast["cpu"]
        findings.append(f"CPU, the path dfmp eval / deploy take by default ({f['dtype']}, "
                        f"{'compiled' if f['compiled'] else 'eager'}): {f['ms']:.0f} ms per chunk, "
                        f"{cpu['diffusion'] / f['ms']:.1f}x faster than Diffusion's 100 DDPM steps on fp32 eager; against fp32 "
                        f"eager on the same noise {100 * f['same_tokens']:.1f} % of the tokens are identical, action error "
                        f"mean {f['mean_abs_err']:.1e} / max {f['max_abs_err']:.1e} (normalized units, range 2).")
    if "cuda" in lat:
        g = lat["cuda"]
        findings.append(f"CUDA: Diffusion/DFMP {g['diffusion'] / g['dfmp']:.1f}x, Flow/DFMP {g['flow'] / g['dfmp']:.2f}x.")
    notes = (f"DFMP's U-Net (bin tokenizer, `step` token layout) runs over the same T_p = {preset.T_p} positions as a "
             f"continuous policy's, with D_a·E = {ACTION_DIM}·128 input channels (an embedding per token) and "
             f"D_a·V = {ACTION_DIM}·{cfg.vocab} output logits per position where Flow has D_a = {ACTION_DIM} channels in "
             f"and out; one DFMP pass cost {cpu['dfmp'] / cpu['flow']:.2f}x a Flow pass here, so the saving against "
             "Diffusion comes from the step count alone.",
             "CPU latency is for one torch thread on a machine shared with other jobs (see hardware); only the ratios "
             "are meant to carry over.")
    return StudyResult(
        name="speed",
        tables=(Table(f"Chunk inference latency, median of {cfg.speed_repeats}, random weights, network preset "
                      f"{cfg.speed_preset!r} (U-Net {list(preset.down_dims)})", tuple(columns), tuple(rows)),),
        figures=(Figure(str(png), "Chunk latency per policy (log scale), ratio to DFMP in brackets."),),
        findings=tuple(findings), notes=notes,
        provenance=Provenance(cfg.command(), f"torch seed {cfg.seed} (weights), generator seed 0 (noise)",
                              f"{cfg.speed_repeats} timed chunks per policy after one warm-up", ws.hardware,
                              time.perf_counter() - t0),
        data={"latency_ms": lat, "default_path": fast},
    )
