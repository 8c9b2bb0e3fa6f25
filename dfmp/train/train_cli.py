"""``dfmp train``: train DFMP or a baseline on a zarr dataset into a run folder.

Examples::

    dfmp train --dataset data/pick_place.zarr --policy dfmp --tokenizer bin --vocab 256 --out runs/pp
    dfmp train --dataset data/pick_place.zarr --policy diffusion --preset cpu_small --steps 2000 --out runs/dp
    dfmp train --dataset data/pick_place.zarr --out runs/pp --resume --steps 200000
    dfmp train --dataset data/cs/dataset.zarr --policy flow --minutes 30 --out runs/cs-flow
    torchrun --nproc_per_node 2 -m dfmp.train.train_cli --dataset D --policy flow --out runs/ddp

Heavy libraries (torch, zarr) are imported inside the command body.
"""

from __future__ import annotations

from pathlib import Path

import typer

from dfmp.errors import DfmpError
from dfmp.train.presets import PRESETS

TOKENIZER_NAMES = ("bin", "quantile", "kdtree", "dct", "vqvae", "perdimvq", "chunkvq", "chunkperdimvq")
"""The registered DFMP tokenizers, for ``--help`` without importing torch (a test keeps it equal to the registry)."""


def train_command(
    dataset: Path = typer.Option(..., "--dataset", "-d", help="zarr replay store (data/<key>, meta/episode_ends)."),
    out: Path = typer.Option(..., "--out", "-o", help="Run folder for checkpoints, metrics.jsonl and loss.png."),
    policy: str = typer.Option(None, "--policy", "-p", help="dfmp | diffusion | flow | imle (default dfmp; with --resume, the run's)."),
    tokenizer: str = typer.Option(None, "--tokenizer", help=f"DFMP tokenizer ({', '.join(TOKENIZER_NAMES)}); "
                                  "default from the preset."),
    vocab: int = typer.Option(None, "--vocab", "-V", help="DFMP vocabulary size; default from the preset."),
    preset: str = typer.Option(None, "--preset", help=f"{' | '.join(PRESETS)} (default cpu_small; with --resume, the run's)."),
    steps: int = typer.Option(None, "--steps", "-n", help="Total optimizer steps (with --resume: the new total)."),
    minutes: float = typer.Option(None, "--minutes", help="Train for this wall-clock budget \\[min] instead of --steps: "
                                  "the measured step rate plans the total, re-planned as it goes, so the cosine "
                                  "schedule ends at the budget (the plan is logged in metrics.jsonl)."),
    batch_size: int = typer.Option(None, "--batch-size", "-b", help="Batch size per process."),
    lr: float = typer.Option(None, "--lr", help="Peak AdamW learning rate."),
    obs_noise: float = typer.Option(None, "--obs-noise", help="Std of Gaussian noise on the normalized state "
                                    "([-1, 1] units) in training batches; default from the preset."),
    device: str = typer.Option(None, "--device", help="cpu | cuda | cuda:1 (default: cuda if available)."),
    camera: list[str] = typer.Option(None, "--camera", help="Camera to condition on (repeatable)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the split, initialisation, batches and noise."),
    val_fraction: float = typer.Option(0.1, "--val-fraction", help="Share of episodes held out."),
    checkpoint_every: int = typer.Option(None, "--checkpoint-every", help="Steps between checkpoints."),
    set_: list[str] = typer.Option(None, "--set", help='Extra policy config, KEY=JSON (e.g. --set loss=\'"ce"\').'),
    privileged: bool = typer.Option(False, "--privileged", help="Camera runs: also condition on the sim's object "
                                    "state (no real robot has it); default cameras + proprioception only."),
    tcp: bool = typer.Option(False, "--tcp", help="Also condition on each arm's TCP position (the dataset's "
                             "data/ee_pose; at deploy computed from the observed joints): end-effector targets become "
                             "a near-linear function of the input. With --resume, the run's choice."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its last checkpoint."),
    until: int = typer.Option(None, "--until", help="Stop at this step (checkpointed); continue later with --resume."),
    threads: int = typer.Option(None, "--threads", help="torch CPU threads (default: torch's choice)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bar."),
) -> None:
    """Train a policy on a dataset; writes model.safetensors + config.json (+ train state) to --out."""
    from dfmp.log import make_console

    console = make_console(stderr=True)
    try:
        from dfmp.cli import parse_settings

        overrides = parse_settings(set_)
        import torch

        from dfmp.train.trainer import TrainConfig, train

        cfg = TrainConfig(
            dataset=str(dataset), out=str(out), policy=policy, preset=preset, tokenizer=tokenizer, vocab=vocab,
            steps=steps, batch_size=batch_size, lr=lr, obs_noise=obs_noise, device=device, seed=seed, val_fraction=val_fraction,
            resume=resume, checkpoint_every=checkpoint_every, cameras=tuple(camera) if camera else None,
            policy_overrides=overrides, progress=progress, until=until, privileged=privileged, minutes=minutes,
            tcp=tcp,
        )
        if threads is not None and threads < 1:
            raise DfmpError(f"--threads must be >= 1, got {threads}")
        if threads:
            torch.set_num_threads(threads)
        result = train(cfg)
    except (DfmpError, OSError) as exc:  # OSError: the run folder could not be written (disk full, read-only)
        from dfmp.cli import fail

        raise fail(exc) from None
    if result.interrupted:
        console.print(f"[yellow]interrupted[/yellow] at step {result.step}: checkpoint saved in {result.run_dir}; "
                      f"continue with: dfmp train --dataset {dataset} --out {out} --resume")
        raise typer.Exit(130)
    val = result.val or {}
    console.print(
        f"[green]done[/green] step {result.step} loss {result.loss:.4f}"
        + (f" val_loss {val['val_loss']:.4f} val_action_mse {val['val_action_mse']:.4f}" if val else "")
        + f" in {result.seconds:.1f} s"
        + (f" ({minutes:g} min budget: {result.planned_steps} steps planned)" if result.planned_steps else "")
        + f" -> {result.run_dir}"
    )


def register_train(app: typer.Typer) -> None:
    """Add ``dfmp train`` to ``app``."""
    app.command("train", help=train_command.__doc__ + "\n\nExample: dfmp train --dataset data/pp.zarr "
                "--policy dfmp --tokenizer bin --vocab 256 --out runs/pp")(train_command)


def main() -> None:
    """``python -m dfmp.train.train_cli`` (what ``torchrun ... -m dfmp.train.train_cli`` runs)."""
    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    app.command()(train_command)
    app()


if __name__ == "__main__":
    main()
