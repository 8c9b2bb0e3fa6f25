"""The training dataset: a replay buffer, its episode split, windows and normalized batches.

A batch is ``(obs, action)`` with
    ``obs["state"]``         (B, T_o, D_o) float32 normalized,
    ``obs["images/<cam>"]``  (B, T_o, H, W, 3) uint8 (augmented inside the encoder, on the device),
    ``action``               (B, T_p, D_a) float32 normalized.
Arrays are read (and their zarr chunks decompressed) once, when the dataset is built, and stay in
memory as stored; a batch is one vectorized gather, so images (uint8, converted to float on the
training device) do not become the bottleneck.

State: the store's ``data/state`` is robot proprioception (joints ``data/robot_q`` [rad], then the
grippers) followed by the sim task's object state (``data/object_state``) where the store has one.
Object state exists only in simulation, so a camera run conditions on proprioception alone unless
asked for it (``privileged=True``); a run without cameras needs the object state to see the task
and always takes the whole ``data/state``. :func:`state_columns` does the split and checks it.

``aux_object=True`` adds ``obs["aux/object_state"]`` (B, T_o, D_obj) float32, the normalized object state,
to every batch: a training-only target for the image encoder's auxiliary head (the policy is not
conditioned on it; see :mod:`dfmp.train.networks.obs_encoder`).

``tcp=True`` adds ``obs["ee_xyz"]`` (B, T_o, 3·n_arms) float32, each arm's TCP position [m] normalized: the xyz
columns of the store's ``data/ee_pose`` (what the robot recorded: its node's forward kinematics of the joints). A
policy conditioned on it sees where its hands are as an input, instead of learning the forward kinematics of the
joint angles; at inference the deploy layer computes the same positions from the observed joints
(:class:`dfmp.deploy.runner.PolicyRunner`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dfmp.train.data.normalizer import MinMaxNormalizer
from dfmp.train.data.replay import DatasetError, ReplayBuffer, load_replay
from dfmp.train.data.sampler import SequenceSampler


def _data_keys(path: str | Path) -> set[str]:
    import zarr

    try:
        return set(zarr.open_group(str(path), mode="r")["data"].array_keys())
    except Exception:  # load_replay reports a missing or malformed store with its own message
        return set()


def split_episodes(n_episodes: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Shuffle episode indices with ``seed`` and hold out ``val_fraction`` of them (at least one
    when there are two or more episodes and val_fraction > 0). Returns (train, val) sorted."""
    if not 0.0 <= val_fraction < 1.0:
        raise DatasetError(f"val_fraction must be in [0, 1), got {val_fraction}")
    order = np.random.default_rng(seed).permutation(n_episodes)
    n_val = 0 if val_fraction == 0 or n_episodes < 2 else max(1, int(round(n_episodes * val_fraction)))
    return np.sort(order[n_val:]), np.sort(order[:n_val])


PROPRIO = ("robot_q", "gripper")
"""Names of the proprioceptive state features, in ``data/state`` column order."""
PRIVILEGED = "object_state"
"""Name of the sim-only object-state feature (the last columns of ``data/state``)."""
AUX_KEY = "aux/object_state"
"""Batch key of the auxiliary object-state target (``ObsEncoder.AUX_KEY``)."""
EE_KEY = "ee_xyz"
"""Batch key (and normalizer name) of the TCP-position input (``ObsEncoder.EE_KEY``)."""
EE_POSE = "ee_pose"
"""The store's end-effector poses, (N, 7·n_arms): per arm xyz [m] + wxyz."""


def tcp_positions(ee_pose: np.ndarray) -> np.ndarray:
    """(N, 7·n_arms) poses (per arm xyz [m] + wxyz) -> (N, 3·n_arms) positions: each arm's xyz, arms in order."""
    ee = np.asarray(ee_pose)
    if ee.ndim != 2 or ee.shape[1] == 0 or ee.shape[1] % 7:
        raise DatasetError(f"data/{EE_POSE} must be (N, 7 x arms), per arm xyz + wxyz, got {ee.shape}")
    return ee.reshape(len(ee), -1, 7)[:, :, :3].reshape(len(ee), -1).astype(np.float32)


def state_columns(buffer: ReplayBuffer, privileged: bool) -> tuple[int, tuple[str, ...]]:
    """How many leading columns of ``data/state`` to train on, and their feature names.

    ``privileged=False``: proprioception only (``data/state`` less its trailing ``data/object_state``
    columns); ``True``: all of it. Checks that ``data/state`` really starts with ``data/robot_q`` and
    ends with ``data/object_state``, so a store of another layout is refused rather than cut wrongly.
    """
    state = buffer.require("state")
    d = state.shape[1]
    n_obj = buffer.data[PRIVILEGED].shape[1] if PRIVILEGED in buffer.data else 0
    if "robot_q" in buffer.data:
        q = buffer.data["robot_q"]
        if q.shape[1] + n_obj > d or not np.array_equal(state[:, : q.shape[1]], q):
            raise DatasetError(f"data/state {state.shape} does not start with data/robot_q {q.shape}: cannot tell "
                               f"proprioception from object state")
    if n_obj and not np.array_equal(state[:, d - n_obj :], buffer.data[PRIVILEGED]):
        raise DatasetError(f"data/state {state.shape} does not end with data/{PRIVILEGED} "
                           f"{buffer.data[PRIVILEGED].shape}: cannot tell proprioception from object state")
    if privileged or n_obj == 0:
        return d, (*PROPRIO, PRIVILEGED) if n_obj else PROPRIO
    return d - n_obj, PROPRIO


@dataclass(frozen=True)
class Split:
    """Windows of one episode split over shared arrays."""

    sampler: SequenceSampler
    state: np.ndarray
    action: np.ndarray
    images: dict[str, np.ndarray]
    T_o: int
    aux: np.ndarray | None = None
    ee: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.sampler)

    def batch(self, idx: np.ndarray, device: torch.device | str = "cpu") -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Sample indices (B,) -> (obs dict, action (B, T_p, D_a)) tensors on ``device``."""
        win = self.sampler.windows(idx)
        obs_win = win[:, : self.T_o]
        obs = {"state": torch.from_numpy(self.state[obs_win]).to(device)}
        for cam, arr in self.images.items():
            obs[f"images/{cam}"] = torch.from_numpy(arr[obs_win]).to(device)
        if self.aux is not None:
            obs[AUX_KEY] = torch.from_numpy(self.aux[obs_win]).to(device)
        if self.ee is not None:
            obs[EE_KEY] = torch.from_numpy(self.ee[obs_win]).to(device)
        return obs, torch.from_numpy(self.action[win]).to(device)

    def random_batch(self, batch_size: int, generator: torch.Generator, device: torch.device | str = "cpu"):
        """A uniformly drawn batch; indices come from ``generator`` (so resuming reproduces them)."""
        idx = torch.randint(0, len(self), (batch_size,), generator=generator).numpy()
        return self.batch(idx, device)

    def action_chunks(self, limit: int | None = None, seed: int = 0) -> np.ndarray:
        """Normalized action windows (N, T_p, D_a) of this split (a seeded subset if ``limit``)."""
        idx = np.arange(len(self))
        if limit is not None and len(idx) > limit:
            idx = np.sort(np.random.default_rng(seed).choice(idx, limit, replace=False))
        return self.action[self.sampler.windows(idx)]


class SequenceDataset:
    """A zarr replay buffer prepared for training: normalizers fitted on all steps, split by episode.

    Args:
        path: zarr store in the replay layout (``data/state``, ``data/action``, optional ``data/images_<cam>``).
        T_o, T_p, T_a: window sizes.
        cameras: cameras to read (their ``images_<cam>`` must exist).
        val_fraction: share of episodes held out for validation.
        seed: the split's seed.
        normalizers: reuse saved stats (resume) instead of fitting them.
        privileged: also condition a camera run on the sim's object state (see the module doc); runs
            without cameras always do.
        aux_object: give batches the normalized object state as an auxiliary training target (module doc).
        tcp: give batches each arm's normalized TCP position from ``data/ee_pose`` as an input (module doc).
    """

    def __init__(
        self,
        path: str | Path,
        T_o: int,
        T_p: int,
        T_a: int,
        cameras: tuple[str, ...] = (),
        val_fraction: float = 0.1,
        seed: int = 0,
        normalizers: dict[str, MinMaxNormalizer] | None = None,
        privileged: bool = False,
        aux_object: bool = False,
        tcp: bool = False,
    ) -> None:
        self.path = Path(path)
        keys = _data_keys(path)
        with_keys = [k for k in ("robot_q", PRIVILEGED, *((EE_POSE,) if tcp else ())) if k in keys]
        self.buffer: ReplayBuffer = load_replay(path, ("action", "state", *with_keys, *(f"images_{c}" for c in cameras)))
        self.privileged = bool(privileged or not cameras)
        n_state, self.state_features = state_columns(self.buffer, self.privileged)
        action = self.buffer.require("action").astype(np.float32)
        state = self.buffer.require("state")[:, :n_state].astype(np.float32)
        if action.ndim != 2 or state.ndim != 2:
            raise DatasetError(f"data/action and data/state must be (N, D), got {action.shape} and {state.shape}")
        self.normalizers = dict(normalizers or {
            "action": MinMaxNormalizer.fit(action),
            "state": MinMaxNormalizer.fit(state),
        })
        aux = None
        if aux_object:
            if PRIVILEGED not in self.buffer.data:
                raise DatasetError(f"an auxiliary object-state target needs data/{PRIVILEGED} (a sim dataset); "
                                   f"{str(path)!r} has none")
            obj = self.buffer.data[PRIVILEGED].astype(np.float32)
            if PRIVILEGED not in self.normalizers:
                self.normalizers[PRIVILEGED] = MinMaxNormalizer.fit(obj)
            aux = self.normalizers[PRIVILEGED].normalize(obj).astype(np.float32)
        self.aux_dim = 0 if aux is None else aux.shape[1]
        ee = None
        if tcp:
            if EE_POSE not in self.buffer.data:
                raise DatasetError(f"a TCP-position input (--tcp) needs data/{EE_POSE} (the end-effector poses a "
                                   f"recording keeps); {str(path)!r} has none")
            xyz = tcp_positions(self.buffer.data[EE_POSE])
            if not np.isfinite(xyz).all():
                raise DatasetError(f"data/{EE_POSE} in {str(path)!r} holds NaN or Inf")
            if EE_KEY not in self.normalizers:
                self.normalizers[EE_KEY] = MinMaxNormalizer.fit(xyz)
            ee = self.normalizers[EE_KEY].normalize(xyz).astype(np.float32)
        self.ee_dim = 0 if ee is None else ee.shape[1]
        """Width of the TCP-position input (3 per arm), 0 without ``tcp``."""
        images = {c: self.buffer.require(f"images_{c}") for c in cameras}
        for cam, arr in images.items():
            if arr.dtype != np.uint8 or arr.ndim != 4 or arr.shape[-1] != 3:
                raise DatasetError(f"data/images_{cam} must be (N, H, W, 3) uint8, got {arr.shape} {arr.dtype}")
        self.image_size = next(iter(images.values())).shape[1:3] if images else (96, 96)
        self.cameras = tuple(cameras)
        norm_state = self.normalizers["state"].normalize(state)
        norm_action = self.normalizers["action"].normalize(action)
        train_eps, val_eps = split_episodes(self.buffer.n_episodes, val_fraction, seed)
        ends = self.buffer.episode_ends

        def split(eps: np.ndarray) -> Split:
            return Split(SequenceSampler(ends, eps, T_o, T_p, T_a), norm_state, norm_action, images, T_o, aux, ee)

        self.train, self.val = split(train_eps), split(val_eps)
        if len(self.train) == 0:
            raise DatasetError(f"no training windows of T_p={T_p} steps in {str(path)!r} (episodes too short?)")
        self.obs_dim, self.action_dim = state.shape[1], action.shape[1]
        self.attrs = dict(self.buffer.attrs)
