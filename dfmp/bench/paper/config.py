"""How big a paper run is: one frozen :class:`PaperConfig` per profile (``tiny``, ``quick``, ``full``).

``tiny`` checks the whole pipeline in about a minute of CPU time (its numbers mean nothing);
``rank`` sits between them so that a figure can rank policies: the same networks and steps as ``quick``,
but 50 evaluation episodes (and 50 rollouts) per reported figure with Wilson intervals, baselines trained for
DFMP's wall time, one checkpoint per run, cached and resumable (about 2 h on 2 cores; ``--only ablation`` is
its headline); ``quick`` fits in about an hour on 2 shared CPU cores (the demo's ``cpu_small`` U-Net [64, 128] at
batch 64, 2000 steps, 100 demonstrations, 10 trials per checkpoint, 20 rollouts, two worker processes; its camera row, study ``vision``, adds ~35 min: a camera
collect and 5000 ``vision_cpu`` steps); ``full`` follows the paper (its
network, 20k steps, 50 trials, 100 rollouts) and is sized for a GPU. Every field can be
replaced with :meth:`PaperConfig.replace` (the CLI's ``--device``, ``--root``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from dfmp.bench.paper.errors import PaperBenchError


def registered_policies() -> tuple[str, ...]:
    """Every registered policy (:data:`dfmp.train.policies.POLICIES`), DFMP first (ratios are taken to it)."""
    from dfmp.train.policies import POLICIES

    return ("dfmp", *(p for p in POLICIES if p != "dfmp"))


TASKS = ("pick_place", "avoid")


def dfmp_settings(samples: int = 1) -> tuple[tuple[str, float | int | str], ...]:
    """The demo's DFMP settings (:class:`dfmp.deploy.demo.DemoConfig`, one source of truth: loss ``ce``,
    ``label_sigma``, ``source``, ``temperature``, ``min_p``, ``decode_smooth``) with ``samples`` chunks per inference (1: no consensus
    averaging, the same single draw the baselines make, and the only setting under which modes can be counted)."""
    from dfmp.deploy.demo import DemoConfig

    d = DemoConfig()
    return (("loss", d.loss), ("label_sigma", d.label_sigma), ("source", d.source), ("temperature", d.temperature),
            ("min_p", d.min_p), ("decode_smooth", d.decode_smooth), ("samples", samples), ("consensus", samples))


@dataclass(frozen=True)
class PaperConfig:
    """Sizes of every study.

    Attributes:
        profile: ``tiny``, ``quick``, ``rank`` or ``full`` (names the cache folder and the command).
        root: cache root; datasets, runs and evaluations live under ``root / profile``.
        robot: the sim robot.
        preset: training preset (:data:`dfmp.train.presets.PRESETS`) of every trained policy.
        steps: optimizer steps per training run.
        batch_size: batch size (None: the preset's).
        checkpoints: evaluated checkpoints per run, evenly spaced up to ``steps`` (>= 1).
        episodes: scripted demonstrations collected per task.
        trials: evaluation episodes per checkpoint (success, convergence, tokenizer success).
        eval_max_steps: control ticks per evaluation episode (None: the task's limit).
        rollouts: rollouts from the one ``avoid`` state per policy (multimodality).
        vocab: DFMP's vocabulary size in the policy comparison (bin tokenizer).
        dfmp: DFMP config keys of every DFMP run (:func:`dfmp_settings`: the demo's loss, label smoothing and
            temperature, one chunk per inference like the baselines); ``label_sigma`` is dropped for a
            tokenizer without ordinal bins (KD-Tree, VQ).
        token_task: task of the tokenizer success ablation.
        token_success: tokenizers whose success is measured.
        token_vocabs: the two vocabulary sizes of the success ablation.
        recon_vocabs: vocabulary sizes of the reconstruction curve.
        recon_chunks: at most this many action chunks fit and score each tokenizer.
        vq_steps: Adam steps of the VQ tokenizers' fit.
        speed_preset: network of the speed study (``paper`` = the paper's U-Net [256, 512, 1024]).
        speed_repeats: timed inferences per policy (median reported).
        systems: ``python -m dfmp.bench`` modules of the systems table.
        systems_quick: run them with ``DFMP_BENCH_QUICK=1`` (fewer samples).
        seed: master seed of collection, training and evaluation.
        threads: torch CPU threads for training (evaluation and latency use 1).
        workers: processes that train and evaluate runs side by side (1 = in this process).
        device: torch device for training and for the policy in lock-step evaluation and rollouts.
        policies: the compared policies, DFMP first (default: every registered policy).
        tasks: the sim tasks of the success and multimodality studies.
        vision_preset: camera preset of the camera row (``vision_cpu``: a small CNN that trains on a CPU;
            ``vision_paper``: ResNet-18 GroupNorm, for a GPU), trained on ``pick_place`` from cameras and
            proprioception only.
        vision_steps: its training steps (None: the preset's).
        vision_trials: evaluation episodes of the camera row and of the state run beside it.
        baseline_steps: (policy, steps) pairs: a baseline trained for other than ``steps`` optimizer steps
            (``rank``: the steps that cost DFMP's training wall time, so that the ablation compares at equal time).
        ablation_trials: evaluation episodes per task and setting of the DFMP ablation (study ``ablation``).
    """

    profile: str
    root: Path = Path("runs/paper")
    robot: str = "ur5"
    preset: str = "cpu_small"
    steps: int = 2000
    batch_size: int | None = None
    checkpoints: int = 3
    episodes: int = 100
    trials: int = 50
    eval_max_steps: int | None = None
    rollouts: int = 100
    vocab: int = 64
    dfmp: tuple[tuple[str, float | int | str], ...] = field(default_factory=lambda: dfmp_settings())
    token_task: str = "pick_place"
    token_success: tuple[str, ...] = ("bin", "quantile", "kdtree")
    token_vocabs: tuple[int, int] = (16, 64)
    recon_vocabs: tuple[int, ...] = (16, 64, 256, 1024)
    recon_chunks: int = 20_000
    vq_steps: int = 400
    speed_preset: str = "paper"
    speed_repeats: int = 10
    systems: tuple[str, ...] = ("bus", "control", "collect", "deploy")
    systems_quick: bool = False
    seed: int = 0
    threads: int = 1
    workers: int = 1
    device: str = "cpu"
    policies: tuple[str, ...] = field(default_factory=registered_policies)
    tasks: tuple[str, ...] = field(default=TASKS)
    vision_preset: str = "vision_cpu"
    vision_steps: int | None = None
    vision_trials: int = 50
    baseline_steps: tuple[tuple[str, int], ...] = ()
    ablation_trials: int = 50

    def __post_init__(self) -> None:
        positive = {"steps": self.steps, "checkpoints": self.checkpoints, "episodes": self.episodes,
                    "trials": self.trials, "rollouts": self.rollouts, "vocab": self.vocab,
                    "recon_chunks": self.recon_chunks, "speed_repeats": self.speed_repeats, "threads": self.threads,
                    "workers": self.workers, "vision_trials": self.vision_trials,
                    "ablation_trials": self.ablation_trials, **{f"baseline_steps[{p}]": n for p, n in self.baseline_steps}}
        bad = {k: v for k, v in positive.items() if int(v) < 1}
        if bad:
            raise PaperBenchError(f"these PaperConfig fields must be >= 1: {bad}")
        if self.checkpoints > self.steps:
            raise PaperBenchError(f"checkpoints ({self.checkpoints}) cannot exceed steps ({self.steps})")
        if self.episodes < 2:
            raise PaperBenchError(f"episodes must be >= 2 (one may be held out), got {self.episodes}")
        if len(self.token_vocabs) != 2:
            raise PaperBenchError(f"token_vocabs must hold two vocabulary sizes, got {self.token_vocabs}")
        known = registered_policies()
        if sorted(set(self.policies) - set(known)) or self.policies[:1] != ("dfmp",):
            raise PaperBenchError(f"policies must start with 'dfmp' and come from {known}, got {self.policies}")
        if sorted(set(self.tasks) - set(TASKS)) or self.token_task not in TASKS:
            raise PaperBenchError(f"tasks must come from {TASKS}, got tasks={self.tasks}, token_task={self.token_task!r}")
        if self.vision_steps is not None and self.vision_steps < 1:
            raise PaperBenchError(f"vision_steps must be >= 1 or None, got {self.vision_steps}")
        if self.eval_max_steps is not None and self.eval_max_steps < 1:
            raise PaperBenchError(f"eval_max_steps must be >= 1 or None, got {self.eval_max_steps}")

    @property
    def cache(self) -> Path:
        """The folder of this profile's datasets, runs and evaluations."""
        return Path(self.root) / self.profile

    def checkpoint_steps(self) -> list[int]:
        """The evaluated training steps, evenly spaced, ending at ``steps``."""
        return sorted({max(1, round(self.steps * (i + 1) / self.checkpoints)) for i in range(self.checkpoints)})

    def steps_of(self, policy: str) -> int:
        """Optimizer steps of ``policy``'s runs: ``baseline_steps`` where it names the policy, else ``steps``."""
        return int(dict(self.baseline_steps).get(policy, self.steps))

    def command(self) -> str:
        """The command line that produces this profile."""
        flag = {"full": ""}.get(self.profile, f" --{self.profile}")
        return f"dfmp bench paper{flag}"

    def replace(self, **changes) -> PaperConfig:
        """A copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)


PROFILES: dict[str, PaperConfig] = {
    "tiny": PaperConfig(
        profile="tiny", preset="tiny", steps=2, batch_size=8, checkpoints=2, episodes=3, trials=1, eval_max_steps=8,
        rollouts=2, vocab=16, token_vocabs=(8, 16), recon_vocabs=(8, 16), recon_chunks=256, vq_steps=10,
        speed_preset="tiny", speed_repeats=1, systems=("control",), systems_quick=True, vision_steps=2, vision_trials=1,
        ablation_trials=1,
    ),
    "quick": PaperConfig(
        profile="quick", preset="cpu_small", steps=2000, checkpoints=3, episodes=100, trials=10, rollouts=20, vocab=64,
        token_vocabs=(16, 64), recon_vocabs=(16, 64, 256), recon_chunks=4000, vq_steps=100, speed_preset="paper",
        speed_repeats=3, systems_quick=True, workers=2,
    ),
    "rank": PaperConfig(
        profile="rank", preset="cpu_small", steps=2000, checkpoints=1, episodes=100, trials=50, rollouts=50, vocab=64,
        token_vocabs=(16, 64), recon_vocabs=(16, 64, 256), recon_chunks=4000, vq_steps=100, speed_preset="paper",
        speed_repeats=3, systems_quick=True, workers=2, ablation_trials=50,
        # DFMP's 2000 steps took 270 s on this CPU (quick profile); flow and diffusion 162 s, imle 2061 s: these
        # are the steps that cost them the same training wall time (the ablation table prints what they took)
        baseline_steps=(("flow", 3300), ("diffusion", 3300), ("imle", 260)),
    ),
    "full": PaperConfig(
        profile="full", preset="paper", steps=20_000, checkpoints=5, episodes=100, trials=50, rollouts=100,
        vocab=256, token_vocabs=(64, 256), device="cuda", vision_preset="vision_paper",
    ),
}


def get_profile(name: str) -> PaperConfig:
    """The profile called ``name``; an unknown name lists the known ones."""
    if name not in PROFILES:
        raise PaperBenchError(f"unknown paper-benchmark profile {name!r}; available: {', '.join(PROFILES)}")
    return PROFILES[name]
