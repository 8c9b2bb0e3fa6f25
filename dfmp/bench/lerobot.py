"""LeRobot export speed and the zarr -> LeRobot -> zarr round trip.

Records real scripted ``pick_place`` episodes (UR5 sim, lock-step, cameras ``front`` and ``wrist`` at
96x96), repeats them to 100 episodes (10 in quick mode) so the export sees that many frames, then times
``export_lerobot`` (wall and CPU of this process, encoder threads included), imports the result back and
compares: state / action / stamps exact, images by PSNR over every frame. Also times the lerobot library's
own recorder (``LeRobotDataset.create / add_frame / save_episode / finalize``) on the recorded episodes,
per episode, for comparison. Needs ``make setup-lerobot``.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from dfmp.bench._util import quick, row

CAMERAS = ("front", "wrist")


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def _library_writer_s_per_episode(buf, root: Path) -> float:
    """Seconds per episode of lerobot's own recorder writing ``buf``'s episodes (streaming encoder)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from dfmp.collect.lerobot import features_for

    data = {k: v for k, v in buf.data.items() if k in ("state", "action") or k.startswith("images_")}
    ds = LeRobotDataset.create("bench/library", fps=30, features=features_for(data, buf.attrs), root=root,
                               robot_type="ur5", streaming_encoding=True)
    t0 = time.perf_counter()
    for s, e in zip(buf.episode_starts, buf.episode_ends, strict=True):
        for i in range(s, e):
            frame = {"observation.state": data["state"][i], "action": data["action"][i], "task": "pick_place"}
            frame.update({f"observation.images.{c}": data[f"images_{c}"][i] for c in CAMERAS})
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return (time.perf_counter() - t0) / buf.n_episodes


def run() -> list[dict]:
    from dfmp.collect.lerobot import _lerobot, export_lerobot, import_lerobot

    _lerobot()  # import lerobot (torch, torchvision, triton) before MuJoCo's EGL context: the other order segfaults in triton
    from dfmp.collect.session import CollectConfig, run_collect
    from dfmp.train.data.replay import ReplayBuffer, load_replay, write_replay

    recorded_eps, repeat = (2, 5) if quick() else (10, 10)
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="dfmp-bench-lerobot-") as tmp:
        tmp = Path(tmp)
        run_collect(CollectConfig(episodes=recorded_eps, out=tmp / "rec", cameras=CAMERAS, keep_failures=True), progress=False)
        rec = load_replay(tmp / "rec" / "dataset.zarr")
        lengths = np.diff(np.concatenate([[0], rec.episode_ends]))
        big = ReplayBuffer({k: np.concatenate([v] * repeat) for k, v in rec.data.items()},
                           np.cumsum(np.tile(lengths, repeat)), rec.attrs)
        write_replay(tmp / "big.zarr", big)
        n, n_steps, keys = big.n_episodes, big.n_steps, sorted(big.data)
        del big  # the export reads the store itself; keep one copy of 1 GiB of frames in memory at a time
        c0, t0 = time.process_time(), time.perf_counter()
        rep = export_lerobot(tmp / "big.zarr", tmp / "lerobot")
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        name = f"export {n} pick_place episodes, 2 cams 96x96"
        rows.append(row("lerobot", name, wall, "s", "<= 60 s on 2 cores" if n == 100 else ""))
        rows.append(row("lerobot", f"{name}: CPU", cpu, "s"))
        rows.append(row("lerobot", "export per episode", wall / n, "s"))
        rows.append(row("lerobot", "frames exported", rep.frames, "frames"))
        size = sum(p.stat().st_size for p in (tmp / "lerobot").rglob("*") if p.is_file())
        rows.append(row("lerobot", "dataset size", size / 2**20, "MiB"))
        c0, t0 = time.process_time(), time.perf_counter()
        import_lerobot(tmp / "lerobot", tmp / "back.zarr")
        rows.append(row("lerobot", f"import {n} episodes (decode + zarr)", time.perf_counter() - t0, "s"))
        rows.append(row("lerobot", f"import {n} episodes: CPU", time.process_time() - c0, "s"))
        exact = True
        for key in keys:  # one key at a time
            a, b = load_replay(tmp / "big.zarr", (key,)), load_replay(tmp / "back.zarr", (key,))
            exact = exact and np.array_equal(a.episode_ends, b.episode_ends) and a.n_steps == n_steps
            if not key.startswith("images_"):
                exact = exact and b.data[key].dtype == a.data[key].dtype and np.array_equal(b.data[key], a.data[key])
                continue
            rows.append(row("lerobot", f"round trip PSNR {key}", _psnr(b.data[key], a.data[key]), "dB", ">= 35 dB"))
            per_frame = [_psnr(b.data[key][i], a.data[key][i]) for i in range(0, n_steps, 7)]
            rows.append(row("lerobot", f"round trip PSNR {key}, worst frame", min(per_frame), "dB"))
        rows.append(row("lerobot", "round trip state/action/stamps exact", float(exact), "bool", "1"))
        rows.append(row("lerobot", "lerobot's own recorder (add_frame/save_episode) per episode",
                        _library_writer_s_per_episode(rec, tmp / "library"), "s"))
    return rows
