"""Record one scripted sim episode, then read it back: the MCAP episode file and the zarr dataset.

    python examples/01_read_episode.py [--out DIR]

The same as ``dfmp collect --robot ur5 --sim --task pick_place --leader scripted --episodes 1 --fast``,
from Python; then :func:`dfmp.collect.episode.read_episode` opens the episode and
:func:`dfmp.train.data.replay.load_replay` the dataset the trainer reads.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from dfmp.collect.episode import read_episode
from dfmp.collect.session import CollectConfig, run_collect
from dfmp.train.data.replay import load_replay


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="output folder (default: a temporary one)")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="dfmp-example-"))

    report = run_collect(CollectConfig(robot="ur5", task="pick_place", episodes=1, out=out, fast=True,
                                       cameras=("front",), image_hw=(64, 64)), progress=False)
    print(f"kept {report.kept} episode(s) in {report.episodes_dir}")

    episode = read_episode(sorted(report.episodes_dir.glob("*.mcap"))[0])
    meta = episode.metadata
    print(f"episode {meta.episode}: robot {meta.robot}, task {meta.task}, joints {', '.join(meta.joint_names)}")
    for stream, messages in episode.streams.items():
        print(f"  {stream.name.lower():>8}: {len(messages)} messages")
    for camera, frames in episode.cameras.items():
        print(f"  camera {camera}: {len(frames)} frames of {frames[0].width}x{frames[0].height}")

    data = load_replay(report.dataset)
    print(f"dataset: {data.n_episodes} episode(s), {data.n_steps} steps at {data.attrs['control_hz']} Hz")
    for key, value in sorted(data.data.items()):
        print(f"  {key}: {tuple(value.shape)} {value.dtype}")


if __name__ == "__main__":
    main()
