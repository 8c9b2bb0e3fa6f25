"""Study 7, Table 1's camera row: DFMP on ``pick_place`` from cameras and proprioception only (no object
state), beside the same DFMP trained on the state (which includes the simulator's object poses, which a real
arm does not have).

The camera run is ``cfg.vision_preset`` (``quick``: ``vision_cpu``, the network, cameras, image size and steps of
``make demo-vision``; ``full``: ``vision_paper``, ResNet-18 GroupNorm) trained on ``cfg.episodes`` scripted
demonstrations collected with the preset's cameras; the state run is the success study's DFMP (its final
checkpoint, one cache). Both are evaluated lock-step on the same ``cfg.vision_trials`` episode seeds, with one
chunk per inference (the success table's setting, the one draw every baseline makes) and with the demos'
sampling (cameras: :func:`dfmp.deploy.demo.vision_config`, 8 chunks averaging 4 over 6 Euler steps; state:
:class:`dfmp.deploy.demo.DemoConfig`, one chunk over 10 since 2026-12-23, 16 averaging 8 before).
"""

from __future__ import annotations

import time

from dfmp.bench.paper.config import PaperConfig
from dfmp.bench.paper.result import Provenance, StudyResult, Table, pct
from dfmp.bench.paper.study import study
from dfmp.bench.paper.workspace import EVAL_SEED_OFFSET, Workspace

TASK = "pick_place"


def _cell(ev: dict) -> tuple[str, str]:
    lo, hi = ev["ci95"]
    return pct(ev["successes"], ev["episodes"]), f"{100 * lo:.0f}–{100 * hi:.0f} %"


@study("vision", section=7, priority=6, title="Success from cameras (paper Table 1, camera row)",
       claim="DFMP is a visuomotor policy: it succeeds from camera images and proprioception, with no object state.")
def run(cfg: PaperConfig, ws: Workspace) -> StudyResult:
    from dfmp.deploy.demo import DemoConfig, sampling, vision_config
    from dfmp.train.presets import get_preset

    t0 = time.perf_counter()
    vp = get_preset(cfg.vision_preset)
    vision = ws.train(TASK, "dfmp", preset=cfg.vision_preset, steps=cfg.vision_steps or vp.steps)
    state = ws.train(TASK, "dfmp")
    cams = f"{'+'.join(vp.cameras)} {vp.image_size[0]}×{vp.image_size[1]}"
    runs = ((f"cameras {cams} + proprioception ({cfg.vision_preset})", vision, sampling(vision_config())),
            (f"state incl. object poses ({cfg.preset})", state, sampling(DemoConfig())))
    n = cfg.vision_trials
    rows, data = [], {}
    for label, trained, demo_sampling in runs:
        ck = trained.final
        one = ws.evaluate(ck, TASK, n)
        demo = ws.evaluate(ck, TASK, n, sampling=demo_sampling)
        knobs = f"{demo_sampling['samples']}/{demo_sampling['consensus']}, {demo_sampling['flow_steps']} steps"
        rows.append((label, str(ck.step), *_cell(one), *_cell(demo), knobs, f"{sum(trained.slice_wall_s):.0f}",
                     f"{one['inference_ms_p50']:.1f} / {demo['inference_ms_p50']:.1f}"))
        data[trained.label] = {"step": ck.step, "one_chunk": one["successes"], "demo": demo["successes"], "trials": n,
                               "demo_sampling": demo_sampling, "train_s": sum(trained.slice_wall_s),
                               "inference_ms_p50": [one["inference_ms_p50"], demo["inference_ms_p50"]]}
    cam, st = data[vision.label], data[state.label]
    findings = (f"from cameras DFMP succeeds in {pct(cam['demo'], n)} of {TASK} with the demo's sampling and "
                f"{pct(cam['one_chunk'], n)} with one chunk per inference ({cfg.vision_preset}, {cam['step']} steps, "
                f"{cam['train_s']:.0f} s of training); the state policy, which reads the object poses, "
                f"{pct(st['demo'], n)} and {pct(st['one_chunk'], n)} on the same episodes ({cfg.preset}, the success "
                f"table's run: {st['step']} steps, {st['train_s']:.0f} s) — unequal budgets, so this row says that "
                "cameras suffice, not which observation is better.",)
    return StudyResult(
        name="vision",
        tables=(Table(f"{TASK}, lock-step, the same {n} episodes for every cell (Wilson 95 % interval); one chunk per "
                      "inference as in the success table, and the demo's sampling (chunks drawn / averaged, Euler steps)",
                      ("observation", "step", "one chunk", "95 % CI", "demo sampling", "95 % CI", "demo's chunks",
                       "train s", "inference ms (one / demo)"), tuple(rows)),),
        findings=findings,
        notes=("The camera run never sees the object state (`privileged` off): its observation is the front and wrist "
               "renders (JPEG round trip, as recorded) and the joint state. `make demo-vision` trains the same "
               "camera run and also deploys it live; its figures are in the README.",),
        provenance=Provenance(cfg.command() + " --only vision", f"collection seeds {cfg.seed}..{cfg.seed + cfg.episodes - 1}, "
                              f"training seed {cfg.seed}, evaluation master seed {cfg.seed + EVAL_SEED_OFFSET}",
                              f"{cfg.episodes} demonstrations with cameras; {n} evaluation episodes per cell",
                              ws.hardware, time.perf_counter() - t0),
        data=data,
    )
