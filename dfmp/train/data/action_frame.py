"""Relative end-effector actions: each arm's xyz target as an offset from its TCP at the latest observation.

An end-effector action (:attr:`dfmp.messages.ActionSpace.EE`) holds, per arm, xyz [m], a quaternion wxyz and the
gripper (:data:`dfmp.messages.EE_DIM_PER_ARM` = 8 columns). In the relative frame the xyz columns of every row of a
chunk become ``a[t, xyz_i] - p_i``, with ``p_i`` (m) arm i's TCP position at the chunk's latest observation (row
``T_o - 1``); orientation and gripper stay absolute. A chunk then says "move by this much" rather than "go there":
near a precise move (a cup lowered into another) its values sit near zero wherever on the table the move happens,
so a data-adaptive tokenizer (``quantile``) spends its bins there instead of on the whole workspace.

The anchor is what the policy is conditioned on with ``--tcp`` (``obs["ee_xyz"]``, the store's ``data/ee_pose``
in training and the forward kinematics of the observed joints at deploy), so a relative run needs ``--tcp``.

Imports numpy, :mod:`dfmp.messages` and :mod:`dfmp.train.errors` only.
"""

from __future__ import annotations

import numpy as np

from dfmp.messages import EE_DIM_PER_ARM
from dfmp.train.errors import TrainError

ABSOLUTE = "absolute"
RELATIVE = "tcp_relative"
FRAMES = (ABSOLUTE, RELATIVE)
"""What a run's ``config.json`` may say as ``action_frame`` (runs that predate it are absolute)."""


class ActionFrameError(TrainError):
    """An action / TCP layout that a relative frame cannot be built on."""


def xyz_columns(action_dim: int, ee_dim: int) -> np.ndarray:
    """Indices of the xyz columns of an end-effector action (D_a,) = 8 per arm, given the TCP input's width
    ``ee_dim`` = 3 per arm: ``[0, 1, 2, 8, 9, 10, ...]``. Raises :class:`ActionFrameError` for another layout."""
    n_arms = ee_dim // 3
    if ee_dim <= 0 or ee_dim % 3 or action_dim != EE_DIM_PER_ARM * n_arms:
        raise ActionFrameError(f"a relative action frame needs end-effector actions ({EE_DIM_PER_ARM} per arm: xyz, "
                               f"wxyz, gripper) and the arms' TCP positions (3 per arm): got an action of width "
                               f"{action_dim} and TCP positions of width {ee_dim}")
    return (np.arange(n_arms)[:, None] * EE_DIM_PER_ARM + np.arange(3)).reshape(-1)


def anchor_rows(tcp_xyz: np.ndarray, action_dim: int) -> np.ndarray:
    """TCP positions (..., 3·n_arms) [m] -> (..., D_a) rows that hold them in the xyz columns and 0 elsewhere,
    so that ``relative = absolute - anchor_rows(p)`` (broadcast over a chunk's rows)."""
    p = np.asarray(tcp_xyz, dtype=np.float32)
    out = np.zeros((*p.shape[:-1], action_dim), dtype=np.float32)
    out[..., xyz_columns(action_dim, p.shape[-1])] = p
    return out


def to_relative(actions: np.ndarray, tcp_xyz: np.ndarray) -> np.ndarray:
    """Absolute chunk(s) (..., T, D_a) and the anchor TCP positions (..., 3·n_arms) [m] -> relative chunk(s)."""
    return (np.asarray(actions, dtype=np.float32) - anchor_rows(tcp_xyz, np.shape(actions)[-1])[..., None, :])


def to_absolute(actions: np.ndarray, tcp_xyz: np.ndarray) -> np.ndarray:
    """Relative chunk(s) (..., T, D_a) and the anchor TCP positions (..., 3·n_arms) [m] -> absolute chunk(s)."""
    return (np.asarray(actions, dtype=np.float32) + anchor_rows(tcp_xyz, np.shape(actions)[-1])[..., None, :])


def check_frame(frame: str) -> str:
    if frame not in FRAMES:
        raise ActionFrameError(f"unknown action frame {frame!r}; known: {', '.join(FRAMES)}")
    return frame
