"""A toy dataset in the replay layout, to try training without collecting (a documented feature:
``examples/02_train_from_python.py`` trains on it; the train tests use it too).

    from dfmp.train.data.synthetic import write_bimodal, mode_shares
    path = write_bimodal("data/bimodal.zarr")        # then: dfmp train --dataset data/bimodal.zarr ...

``bimodal``: 2-D point trajectories that all start at the origin and move right along x; half the
episodes arc up (y > 0) and half arc down (y < 0). From the first observation both modes are
equally right, so a policy that collapses to the mean (y ≈ 0) is visibly wrong. state = position
p_t (2,), action = next position p_{t+1} (2,).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dfmp.train.data.replay import ReplayBuffer, write_replay

BIMODAL_AMPLITUDE = 0.5
"""Peak |y| of a bimodal trajectory (robot units)."""


def bimodal_buffer(
    episodes: int = 40, length: int = 32, noise: float = 0.005, seed: int = 0, image_size: tuple[int, int] | None = None
) -> ReplayBuffer:
    """Build the bimodal buffer in memory. Modes alternate (+1, -1, …) so the split is balanced.

    ``image_size`` (H, W) adds ``images_front``: a dot drawn at the position (cheap, no renderer).
    """
    rng = np.random.default_rng(seed)
    pos_list, act_list = [], []
    for e in range(episodes):
        mode = 1.0 if e % 2 == 0 else -1.0
        s = np.linspace(0.0, 1.0, length + 1)
        path = np.stack([s, mode * BIMODAL_AMPLITUDE * np.sin(np.pi * s)], axis=1)
        path[1:] += rng.normal(0.0, noise, size=path[1:].shape)
        pos_list.append(path[:-1])
        act_list.append(path[1:])
    pos = np.concatenate(pos_list).astype(np.float32)
    act = np.concatenate(act_list).astype(np.float32)
    n = len(pos)
    data = {
        "state": pos,
        "action": act,
        "robot_q": pos.copy(),
        "ee_pose": np.concatenate([pos, np.zeros((n, 1)), np.tile([1.0, 0, 0, 0], (n, 1))], axis=1).astype(np.float32),
        "timestamp_ns": (np.arange(n, dtype=np.int64) * (1_000_000_000 // 30)),
    }
    if image_size is not None:
        h, w = image_size
        img = np.zeros((n, h, w, 3), dtype=np.uint8)
        rows = np.clip(((0.5 - pos[:, 1] / (2 * BIMODAL_AMPLITUDE + 0.2)) * (h - 1)).astype(int), 0, h - 1)
        cols = np.clip((pos[:, 0] * (w - 1)).astype(int), 0, w - 1)
        for dy in range(-2, 3):
            for dx in range(-2, 3):
                img[np.arange(n), np.clip(rows + dy, 0, h - 1), np.clip(cols + dx, 0, w - 1)] = 255
        data["images_front"] = img
    ends = np.arange(1, episodes + 1, dtype=np.int64) * length
    attrs = {
        "robot": "point2d",
        "task": "bimodal",
        "action_space": "joint",
        "control_hz": 30,
        "obs_keys": ["state"] + (["images_front"] if image_size else []),
    }
    return ReplayBuffer(data, ends, attrs)


def write_bimodal(path: str | Path, **kw) -> Path:
    """Write :func:`bimodal_buffer` (same keywords) as a zarr format-2 store at ``path``."""
    return write_replay(path, bimodal_buffer(**kw))


def mode_shares(actions: np.ndarray, length: int = 32, threshold: float = 0.3) -> dict[str, float]:
    """Classify sampled chunks (S, T_p, 2) from the first observation by their mean y.

    Returns the shares of ``up`` (mean y > threshold·A_mean), ``down`` and ``between``, where
    A_mean is the mean |y| a true mode has over the first chunk of an episode of ``length`` steps
    (so ``between`` are mode-averaging samples).
    """
    t_p = actions.shape[1]
    s = np.arange(1, t_p + 1) / float(length)
    ref = float(np.mean(BIMODAL_AMPLITUDE * np.sin(np.pi * np.clip(s, 0, 1))))
    mean_y = actions[:, :, 1].mean(axis=1)
    up = float(np.mean(mean_y > threshold * ref))
    down = float(np.mean(mean_y < -threshold * ref))
    return {"up": up, "down": down, "between": 1.0 - up - down}
