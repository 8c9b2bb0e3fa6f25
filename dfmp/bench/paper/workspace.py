"""The cache of a paper run: datasets, trained checkpoints and evaluations under ``cfg.cache``.

Layout (``<cache>`` = ``runs/paper/<profile>``)::

    <cache>/data/<task>/                       dfmp collect --fast output (episodes/, dataset.zarr)
    <cache>/runs/<task>/<label>-<hash>/train/  the trainer's run folder (resumed slice by slice)
    <cache>/runs/<task>/<label>-<hash>/step_000200/   config.json + model.safetensors at that step
    <cache>/runs/.../step_000200/eval-*.json   an evaluation of that checkpoint (seed, trials, ticks)
    <cache>/studies/<name>.json                 other cached results (systems figures, reconstruction)

``<hash>`` covers everything that changes the weights or the saved sampling settings (task, policy,
tokenizer, vocabulary, preset, steps, batch, seed, demonstrations, DFMP config keys), so a changed profile never reuses a stale run.
A run is trained in slices (``TrainConfig.until`` + ``resume``) and snapshotted at each
evaluated step, which is how "the last 3 checkpoints" exist.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import platform
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dfmp.bench.paper.config import PaperConfig
from dfmp.bench.paper.errors import PaperBenchError

EVAL_SEED_OFFSET = 1000
"""Evaluation master seed = cfg.seed + this (episode seeds are drawn from it, far from collection seeds 0..N)."""


@dataclass(frozen=True)
class Checkpoint:
    """A snapshot of a run at ``step``: a folder ``InferencePolicy.load`` accepts. ``sampling``: the sampling settings
    its run was asked for (e.g. DFMP's temperature), applied at every evaluation under any given there: they are not
    part of the run's digest, so a change of them re-evaluates but never retrains."""

    step: int
    path: Path
    sampling: tuple[tuple[str, Any], ...] = ()

    def sampling_with(self, sampling: dict[str, Any] | None) -> dict[str, Any] | None:
        """The settings an evaluation runs with: the run's own, then ``sampling`` over them (None: as saved)."""
        return {**dict(self.sampling), **(sampling or {})} or None


@dataclass(frozen=True)
class TrainedRun:
    """A trained policy: label (``dfmp``, ``dfmp-kdtree16``), checkpoints by step, training wall time per slice [s]."""

    task: str
    policy: str
    label: str
    path: Path
    checkpoints: tuple[Checkpoint, ...]
    slice_wall_s: tuple[float, ...]

    @property
    def final(self) -> Checkpoint:
        return self.checkpoints[-1]


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` torch CPU threads (batch-1 inference: 1 is fastest on a shared CPU)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@functools.lru_cache(maxsize=1)
def hardware() -> str:
    """``host, CPU model, N cores (load a/b/c), torch x.y, T threads`` — what produced a figure."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = "/".join(f"{x:.1f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "?"
    import torch

    gpu = f", GPU {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else ", no GPU"
    return f"{platform.node()}: {model}, {os.cpu_count()} cores (load {load} at start){gpu}, torch {torch.__version__}"


LEGACY_SAMPLING: dict[str, Any] = {"min_p": 0.0, "decode_smooth": 0.0}
"""Sampling settings at the value that every evaluation cached before the setting existed ran with: left out of a
cached evaluation's name (:func:`run_tag`), so those evaluations stay valid and a row asking for that value reads them."""


def run_tag(sampling: dict[str, Any] | None, latency_steps: int = 0, switch: str | None = None,
            blend_steps: int = 0) -> str:
    """The part of a cached evaluation's file name that names how it ran: ``-k<v>`` per sampling setting (sorted;
    none for a :data:`LEGACY_SAMPLING` value), ``-lat<L>`` for a latency, ``-<switch>`` for a chunk switching,
    ``-blend<B>`` for a switch blend; empty for the checkpoint as saved."""
    tag = "".join(f"-{k}{v}" for k, v in sorted((sampling or {}).items())
                  if not (k in LEGACY_SAMPLING and v == LEGACY_SAMPLING[k]))
    return (tag + (f"-lat{latency_steps}" if latency_steps else "") + (f"-{switch}" if switch else "")
            + (f"-blend{blend_steps}" if blend_steps else ""))


def run_digest(spec: dict[str, Any]) -> str:
    """8 hex digits naming a run's folder: a hash of what its weights depend on (the spec less ``sampling``)."""
    trained = {k: v for k, v in spec.items() if k != "sampling"}
    return hashlib.sha1(json.dumps(trained, sort_keys=True).encode()).hexdigest()[:8]


def _write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


class Workspace:
    """Cached datasets, runs and evaluations of one profile (module docstring).

    Args:
        cfg: the profile.
        figures_dir: where studies write their PNGs.
        log: one-line progress messages (default: stderr).
    """

    def __init__(self, cfg: PaperConfig, figures_dir: Path, log: Callable[[str], None] | None = None) -> None:
        self.cfg = cfg
        self.root = cfg.cache
        self.figures_dir = Path(figures_dir)
        self.log = log or (lambda msg: print(f"[paper] {msg}", file=sys.stderr, flush=True))
        self.hardware = hardware()
        self.root.mkdir(parents=True, exist_ok=True)

    # ---- generic cache ----------------------------------------------------------------------
    def cached(self, name: str, compute: Callable[[], Any]) -> Any:
        """``compute()`` once; its JSON is kept in ``<cache>/studies/<name>.json``."""
        path = self.root / "studies" / f"{name}.json"
        if path.exists():
            return json.loads(path.read_text())
        value = compute()
        _write_json(path, value)
        return value

    # ---- data -------------------------------------------------------------------------------
    def dataset(self, task: str, cameras: tuple[str, ...] = (), image_size: tuple[int, int] | None = None) -> Path:
        """The zarr dataset of ``cfg.episodes`` scripted ``task`` demonstrations (collected once), state only or
        with ``cameras`` rendered at ``image_size`` (H, W) [px] (its own folder ``<task>-<cams>-<H>x<W>``)."""
        import zarr

        from dfmp.collect.session import CollectConfig, run_collect

        if cameras and image_size is None:
            raise PaperBenchError("a camera dataset needs its image size")
        name = task if not cameras else f"{task}-{'-'.join(cameras)}-{image_size[0]}x{image_size[1]}"
        out = self.root / "data" / name
        store = out / "dataset.zarr"
        have = int(zarr.open(str(store), mode="r")["meta/episode_ends"].shape[0]) if (store / "meta").exists() else 0
        if have >= self.cfg.episodes:
            return store
        what = f"cameras {', '.join(cameras)} at {image_size[0]}x{image_size[1]}" if cameras else "state only"
        self.log(f"collecting {self.cfg.episodes - have} scripted {task} episodes (lock-step, {what}) -> {out}")
        cc = CollectConfig(robot=self.cfg.robot, task=task, episodes=self.cfg.episodes - have, out=out, fast=True,
                           cameras=tuple(cameras), **({"image_hw": tuple(image_size)} if cameras else {}),
                           seed=self.cfg.seed + have, resume=have > 0)
        # in a process of its own: with a camera collect's EGL contexts left in this process, the training that
        # followed died in a segfault (libc, 100 camera episodes, the quick profile)
        import multiprocessing

        p = multiprocessing.get_context("spawn").Process(target=run_collect, args=(cc,), kwargs={"progress": False})
        p.start()
        p.join()
        if p.exitcode != 0:
            raise PaperBenchError(f"collecting the {task} dataset into {out} failed (exit code {p.exitcode})")
        return store

    # ---- training ---------------------------------------------------------------------------
    def _spec(self, task: str, policy: str, tokenizer: str | None, vocab: int | None, preset: str | None,
              steps: int | None, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
        """What a run is: its training inputs, policy config keys split into ``overrides`` (training) and
        ``sampling`` (inference only, the policy's ``SAMPLING_KEYS``; present only when there are any)."""
        from dfmp.train.policies import POLICIES

        c = self.cfg
        keys = {**self.policy_overrides(policy, tokenizer), **(overrides or {})}
        inference = POLICIES.get(policy).SAMPLING_KEYS
        spec = {"task": task, "policy": policy, "tokenizer": tokenizer, "vocab": vocab, "preset": preset or c.preset,
                "steps": int(steps or c.steps), "batch_size": c.batch_size, "seed": c.seed, "episodes": c.episodes,
                "robot": c.robot, "overrides": {k: v for k, v in keys.items() if k not in inference}}
        sampling = {k: v for k, v in keys.items() if k in inference}
        return {**spec, "sampling": sampling} if sampling else spec

    def policy_overrides(self, policy: str, tokenizer: str | None) -> dict[str, Any]:
        """Policy config keys of a run: ``cfg.dfmp`` for DFMP (without ``label_sigma`` where ``tokenizer``
        has no ordinal bins), none for the baselines."""
        if policy != "dfmp":
            return {}
        from dfmp.train.tokenizers.base import TOKENIZERS

        keys = dict(self.cfg.dfmp)
        if not TOKENIZERS.get(tokenizer or "bin").ordinal:
            keys.pop("label_sigma", None)
        return keys

    def train(self, task: str, policy: str, tokenizer: str | None = None, vocab: int | None = None,
              preset: str | None = None, steps: int | None = None, overrides: dict[str, Any] | None = None,
              name: str | None = None) -> TrainedRun:
        """``policy`` trained on ``task`` with snapshots at ``cfg.checkpoint_steps()`` (trained once).

        ``tokenizer`` / ``vocab`` apply to DFMP (None: bin at ``cfg.vocab``). ``preset`` / ``steps``: another
        preset than ``cfg.preset`` (a camera preset trains on a dataset with its cameras), trained ``steps``
        with one snapshot at the end (None: the profile's steps and checkpoints). ``overrides``: more policy
        config keys (over :meth:`policy_overrides`), e.g. DFMP's ``source``; ``name`` labels such a run.
        """
        if policy == "dfmp":
            tokenizer, vocab = tokenizer or "bin", int(vocab or self.cfg.vocab)
        elif tokenizer is not None or vocab is not None:
            raise PaperBenchError(f"tokenizer/vocab apply to dfmp only, not to {policy!r}")
        if steps is None and self.cfg.steps_of(policy) != self.cfg.steps:
            steps = self.cfg.steps_of(policy)  # a baseline trained for DFMP's wall time (cfg.baseline_steps)
        spec = self._spec(task, policy, tokenizer, vocab, preset, steps, overrides)
        digest = run_digest(spec)
        label = policy if tokenizer in (None, "bin") and vocab in (None, self.cfg.vocab) else f"{policy}-{tokenizer}{vocab}"
        label += f"-{preset}" if preset not in (None, self.cfg.preset) else ""
        label = name or label
        home = self.root / "runs" / task / f"{label}-{digest}"
        timing_file = home / "timing.json"
        timing: dict[str, float] = json.loads(timing_file.read_text()) if timing_file.exists() else {}
        checkpoints = []
        sampling = tuple(sorted(spec.get("sampling", {}).items()))
        snapshots = self.cfg.checkpoint_steps() if steps is None else [int(steps)]
        for step in snapshots:
            snap = home / f"step_{step:06d}"
            if not (snap / "model.safetensors").exists():
                timing[str(step)] = self._train_slice(spec, home, step, label)
                _write_json(timing_file, timing)
                snap.mkdir(parents=True, exist_ok=True)
                for f in ("config.json", "model.safetensors"):
                    shutil.copy2(home / "train" / f, snap / f)
            checkpoints.append(Checkpoint(step, snap, sampling))
        _write_json(home / "spec.json", spec)
        walls = tuple(float(timing.get(str(s), float("nan"))) for s in snapshots)
        return TrainedRun(task, policy, label, home, tuple(checkpoints), walls)

    def _train_slice(self, spec: dict[str, Any], home: Path, until: int, label: str) -> float:
        from dfmp.train.presets import get_preset
        from dfmp.train.trainer import TrainConfig, train

        c = self.cfg
        run_dir = home / "train"
        resume = (run_dir / "config.json").exists()
        if resume and json.loads((run_dir / "config.json").read_text()).get("step", 0) >= until:
            return 0.0  # trained past this step already (a snapshot was lost): reuse the newest weights
        p = get_preset(spec["preset"])
        dataset = self.dataset(spec["task"], p.cameras, p.image_size if p.cameras else None)
        self.log(f"training {label} on {spec['task']} to step {until}/{spec['steps']} ({spec['preset']}, {c.device})")
        t0 = time.perf_counter()
        with torch_threads(c.threads):
            train(TrainConfig(
                dataset=str(dataset), out=str(run_dir), policy=spec["policy"], preset=spec["preset"],
                tokenizer=spec["tokenizer"], vocab=spec["vocab"], steps=spec["steps"], until=until, batch_size=c.batch_size,
                device=c.device, seed=c.seed, val_fraction=0.0, val_every=10**9, checkpoint_every=10**9,
                log_every=max(1, min(50, spec["steps"] // 10)), resume=resume, progress=False,
                # a resumed slice keeps the saved sampling keys (evaluation applies the run's own, Checkpoint.sampling):
                # asking for others would make the resume refuse a run whose training they do not change
                policy_overrides=spec["overrides"] if resume else {**spec["overrides"], **spec.get("sampling", {})},
            ))
        return time.perf_counter() - t0

    # ---- evaluation -------------------------------------------------------------------------
    def evaluate(self, ckpt: Checkpoint, task: str, trials: int | None = None,
                 sampling: dict[str, Any] | None = None, latency_steps: int = 0, switch: str | None = None,
                 blend_steps: int = 0) -> dict[str, Any]:
        """Lock-step success of ``ckpt`` on ``task`` over ``trials`` episodes (``dfmp.deploy.eval``), cached.

        Returns ``EvalResult.to_json()`` plus ``successes`` (int) and ``per_episode`` success flags.
        Every checkpoint is evaluated on the same episode seeds (paired comparison). ``sampling``: DFMP
        sampling settings applied to the loaded checkpoint over its run's own (``InferencePolicy.set_sampling``,
        :meth:`Checkpoint.sampling_with`; None: the run's own).
        ``latency_steps`` / ``switch`` / ``blend_steps``: simulated inference delay [ticks], chunk switching (None: auto)
        and the switch blend [ticks] (:class:`~dfmp.deploy.scheduler.SchedulerConfig`).
        """
        n = int(trials or self.cfg.trials)
        seed = self.cfg.seed + EVAL_SEED_OFFSET
        sampling = ckpt.sampling_with(sampling)
        tag = run_tag(sampling, latency_steps, switch, blend_steps)
        path = ckpt.path / f"eval-{task}-n{n}-s{seed}-t{self.cfg.eval_max_steps or 'task'}{tag}.json"
        if path.exists():
            return json.loads(path.read_text())
        from dfmp.deploy.eval import EvalConfig, evaluate
        from dfmp.train.inference import InferencePolicy

        self.log(f"evaluating {ckpt.path.parent.name}@{ckpt.step} on {task}: {n} episodes{tag.replace('-', ' ')}")
        policy = InferencePolicy.load(ckpt.path, device=self.cfg.device)
        if sampling:
            policy.set_sampling(dict(sampling))
        with torch_threads(1):
            res = evaluate(policy, EvalConfig(task=task, robot=self.cfg.robot, episodes=n, seed=seed,
                                              max_steps=self.cfg.eval_max_steps, latency_steps=int(latency_steps),
                                              switch=switch, blend_steps=int(blend_steps)))
        out = {**res.to_json(), "successes": sum(e.success for e in res.per_episode),
               "per_episode": [bool(e.success) for e in res.per_episode], "seed": seed, "step": ckpt.step}
        _write_json(path, out)
        return out
