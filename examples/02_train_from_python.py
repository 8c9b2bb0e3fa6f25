"""Train a DFMP from Python on the toy bimodal dataset, load it, and sample chunks from the first state.

    python examples/02_train_from_python.py [--steps 300] [--out DIR]

Half of the toy episodes arc up, half arc down (:mod:`dfmp.train.data.synthetic`); a policy that keeps
both modes draws both from the same first observation. ``dfmp train --dataset ... --policy dfmp`` does
the same from the shell.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch

from dfmp.train.data.synthetic import mode_shares, write_bimodal
from dfmp.train.inference import InferencePolicy
from dfmp.train.trainer import TrainConfig, train


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300, help="optimizer steps (300 take about a minute on a CPU)")
    ap.add_argument("--samples", type=int, default=32, help="chunks drawn from the first observation")
    ap.add_argument("--out", type=Path, default=None, help="output folder (default: a temporary one)")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="dfmp-example-"))

    dataset = write_bimodal(out / "bimodal.zarr")
    result = train(TrainConfig(dataset=str(dataset), out=str(out / "run"), policy="dfmp", preset="tiny",
                               steps=args.steps, device="cpu", progress=False, val_fraction=0.0))
    print(f"trained {result.step} steps in {result.seconds:.1f} s, last loss {result.loss:.3f} -> {result.run_dir}")

    policy = InferencePolicy.load(result.run_dir, device="cpu")
    T_o = policy.shapes.T_o
    first = {"state": np.zeros((T_o, 2), np.float32)}  # every episode starts at the origin
    generator = torch.Generator().manual_seed(0)
    chunks = np.stack([policy.predict(first, generator) for _ in range(args.samples)])  # (S, T_p, 2)
    print(f"{args.samples} chunks of shape {chunks.shape[1:]}; modes: {mode_shares(chunks)}")


if __name__ == "__main__":
    main()
