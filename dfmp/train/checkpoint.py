"""Checkpoints: safetensors weights plus a JSON config; loading never unpickles code.

A run folder holds
    ``config.json``              policy name and config, tokenizer config, shapes (T_o/T_p/T_a, D_o, D_a,
                                 cameras), the named observation ``features`` (:class:`ObservationFeature`),
                                 normalizer stats, robot, action space, architecture version,
                                 training settings and the step reached;
    ``model.safetensors``        the EMA weights used for inference;
    ``train_state.safetensors``  raw weights, AdamW moments, RNG states (for ``--resume``), with the
                                 step and optimizer hyper-parameters as JSON metadata.
Every file is written to a temporary name and renamed, so a crash keeps the previous checkpoint.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from dfmp.train.errors import TrainError

ARCHITECTURE_VERSION = 1
CONFIG_FILE = "config.json"
MODEL_FILE = "model.safetensors"
TRAIN_STATE_FILE = "train_state.safetensors"


class CheckpointError(TrainError):
    """A checkpoint is missing, malformed, of another architecture version, or does not fit."""


def _atomic(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def _contiguous(tensors: dict[str, Tensor]) -> dict[str, Tensor]:
    return {k: v.detach().contiguous().cpu().clone() for k, v in tensors.items()}


def save_weights(path: Path, tensors: dict[str, Tensor], metadata: dict | None = None) -> None:
    """Write ``tensors`` to a safetensors file (``metadata`` stored as one JSON string)."""
    from safetensors.torch import save_file

    meta = {"json": json.dumps(metadata)} if metadata is not None else None
    _atomic(Path(path), lambda tmp: save_file(_contiguous(tensors), str(tmp), metadata=meta))


def load_weights(path: Path) -> tuple[dict[str, Tensor], dict]:
    """Read a safetensors file -> (tensors, JSON metadata or {})."""
    from safetensors import safe_open

    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint file {str(path)!r} does not exist")
    try:
        with safe_open(str(path), framework="pt") as f:
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 - safe_open has no __iter__
            meta = f.metadata() or {}
        return tensors, json.loads(meta["json"]) if "json" in meta else {}
    except Exception as exc:  # safetensors raises its own SafetensorError (and OSError) for a cut or garbled file
        size = path.stat().st_size
        raise CheckpointError(f"checkpoint file {str(path)!r} ({size} bytes) is truncated or not a safetensors file "
                              f"({exc}); train the run again or copy the file anew") from None


def save_config(run_dir: Path, config: dict) -> None:
    """Write ``config.json`` (standard JSON only: a NaN or Inf anywhere raises CheckpointError)."""
    try:
        text = json.dumps({"architecture_version": ARCHITECTURE_VERSION, **config}, indent=2, sort_keys=True,
                          allow_nan=False)
    except ValueError as exc:
        raise CheckpointError(f"config of {str(run_dir)!r} holds a non-finite number ({exc}); not written") from None
    _atomic(Path(run_dir) / CONFIG_FILE, lambda tmp: tmp.write_text(text + "\n"))


def load_config(run_dir: str | Path) -> dict:
    """Read and check ``config.json`` of a run folder."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.exists():
        raise CheckpointError(f"{str(run_dir)!r} is not a run folder: no {CONFIG_FILE}")
    try:
        config = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{str(path)!r} is not valid JSON: {exc}") from exc
    version = config.get("architecture_version")
    if version != ARCHITECTURE_VERSION:
        raise CheckpointError(
            f"{str(path)!r} has architecture_version {version!r}; this dfmp reads {ARCHITECTURE_VERSION}"
        )
    if not isinstance(config, dict):
        raise CheckpointError(f"{str(path)!r} is not a JSON object")
    for key in ("policy", "policy_config", "shapes", "normalizer"):
        if key not in config:
            raise CheckpointError(f"{str(path)!r} lacks {key!r}")
    return config


def check_trained(run_dir: str | Path, config: dict) -> None:
    """Raise CheckpointError when the run's weights are untrained (step 0: the checkpoint a fresh run writes
    before its first step, or one whose training was cut before any checkpoint)."""
    step = config.get("step")
    if step == 0:
        raise CheckpointError(f"{str(run_dir)!r} holds untrained step-0 weights; train it first "
                              f"(dfmp train --dataset {config.get('dataset', 'D')} --out {run_dir} --resume)")


def optimizer_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict[str, Tensor], dict]:
    """Flatten an optimizer's state: tensors ``optim.<param index>.<name>`` and JSON (groups, scalars)."""
    state = optimizer.state_dict()
    tensors, scalars = {}, {}
    for idx, slots in state["state"].items():
        for name, value in slots.items():
            if isinstance(value, Tensor):
                tensors[f"optim.{idx}.{name}"] = value
            else:
                scalars[f"{idx}.{name}"] = value
    return tensors, {"param_groups": state["param_groups"], "scalars": scalars}


def load_optimizer(optimizer: torch.optim.Optimizer, tensors: dict[str, Tensor], meta: dict) -> None:
    """Inverse of :func:`optimizer_tensors`."""
    slots: dict[int, dict] = {}
    for key, value in tensors.items():
        if key.startswith("optim."):
            _, idx, name = key.split(".", 2)
            slots.setdefault(int(idx), {})[name] = value
    for key, value in meta["scalars"].items():
        idx, name = key.split(".", 1)
        slots.setdefault(int(idx), {})[name] = value
    optimizer.load_state_dict({"state": slots, "param_groups": meta["param_groups"]})


# --------------------------------------------------------------------------- observation features


@dataclass(frozen=True)
class ObservationFeature:
    """One named input of a policy: where it comes from and its shape.

    Attributes:
        name: ``state/<arm>`` (proprioception of one arm), ``state/objects`` (the sim task's object
            state) or ``images/<camera>``.
        source: ``proprioception``, ``object_state`` or ``camera``.
        shape: (n,) for a state part; (H, W, 3) for a camera [px].
        index: positions of a state part in the policy's state vector (D_o,).
        privileged: only a simulator can publish it (object state): a real robot cannot provide it.
    """

    name: str
    source: str
    shape: tuple[int, ...]
    index: tuple[int, ...] = ()
    privileged: bool = False

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "source": self.source, "shape": list(self.shape), "index": list(self.index),
                "privileged": self.privileged}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> ObservationFeature:
        try:
            return cls(str(d["name"]), str(d["source"]), tuple(int(x) for x in d["shape"]),
                       tuple(int(x) for x in d.get("index", ())), bool(d.get("privileged", False)))
        except (KeyError, TypeError, ValueError) as e:
            raise CheckpointError(f"malformed observation feature {d!r:.120}: {e}") from None

    def describe(self) -> str:
        """``images/front (96x96 camera)``, ``state/objects (3 values, privileged: sim only)``, ..."""
        if self.source == "camera":
            return f"{self.name} ({self.shape[0]}x{self.shape[1]} camera)"
        what = "joints + gripper" if self.source == "proprioception" else "object state"
        return f"{self.name} ({self.shape[0]} values of {what}{', privileged: sim only' if self.privileged else ''})"


def derive_features(shapes: dict[str, Any], joints_per_arm: Sequence[int]) -> tuple[ObservationFeature, ...]:
    """The features of a policy whose state is ``[q (all arms' joints), grippers (one per arm), objects]``
    (what ``dfmp collect`` records) and whose images are ``shapes["cameras"]`` at ``shapes["image_size"]``.

    ``joints_per_arm``: (n_arms,) joint counts in arm order. Raises CheckpointError when the state is
    shorter than the robot's joints and grippers.
    """
    obs_dim, n_arms = int(shapes["obs_dim"]), len(joints_per_arm)
    n_robot = sum(int(n) for n in joints_per_arm) + n_arms
    if obs_dim < n_robot:
        raise CheckpointError(f"a state of {obs_dim} values is shorter than the robot's {n_robot} joints and grippers")
    out, j = [], 0
    for a, n in enumerate(joints_per_arm):
        idx = (*range(j, j + int(n)), n_robot - n_arms + a)
        out.append(ObservationFeature(f"state/arm{a}" if n_arms > 1 else "state/arm", "proprioception", (int(n) + 1,), idx))
        j += int(n)
    if obs_dim > n_robot:
        out.append(ObservationFeature("state/objects", "object_state", (obs_dim - n_robot,), tuple(range(n_robot, obs_dim)),
                                      privileged=True))
    h, w = (int(x) for x in shapes.get("image_size", (96, 96)))
    out += [ObservationFeature(f"images/{c}", "camera", (h, w, 3)) for c in shapes.get("cameras", ())]
    return tuple(out)


def features_json(features: Sequence[ObservationFeature]) -> list[dict[str, Any]]:
    return [f.to_json() for f in features]


def observation_features(config: dict, joints_per_arm: Sequence[int] | None = None) -> tuple[ObservationFeature, ...]:
    """The checkpoint's named observation features: the saved ``features``; for a checkpoint written before
    they were saved, derived from its shapes and ``joints_per_arm`` (the robot's; required then)."""
    if "features" in config:
        return tuple(ObservationFeature.from_json(d) for d in config["features"])
    if joints_per_arm is None:
        raise CheckpointError("the checkpoint names no observation features; pass the robot's joints_per_arm to derive them")
    return derive_features(config["shapes"], joints_per_arm)
