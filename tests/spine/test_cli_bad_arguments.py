"""Every command, fed a table of bad arguments, answers with exit code 2 and one ``error:`` line that
names the problem (the expected words per row), never a traceback, and writes nothing in the way of a
retry. In-process (the real root group, ``OneLineErrors``) so the table stays fast; a few rows also
run as real subprocesses with an empty environment (no COLUMNS, no terminal)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from dfmp.cli import build_app

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def app():
    return build_app()


@pytest.fixture(scope="module")
def w(tmp_path_factory, app):
    """The fixture folder, built once: a dataset, a trained run, broken runs, episodes good and broken."""
    import torch

    from dfmp.train.data.synthetic import write_bimodal
    from dfmp.train.trainer import TrainConfig, train

    root = tmp_path_factory.mktemp("bad_args")
    data = write_bimodal(root / "d.zarr", episodes=6, length=32)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train(TrainConfig(dataset=str(data), out=str(root / "run"), preset="tiny", steps=4, until=2, device="cpu",
                          progress=False, val_fraction=0.0))
    finally:
        torch.set_num_threads(threads)
    weights = (root / "run" / "model.safetensors").read_bytes()
    config = json.loads((root / "run" / "config.json").read_text())
    for name, blob, step in (("empty_w", b"", 2), ("cut_w", weights[:300], 2), ("step0", weights, 0)):
        (root / name).mkdir()
        (root / name / "config.json").write_text(json.dumps({**config, "step": step}))
        (root / name / "model.safetensors").write_bytes(blob)
    r = CliRunner().invoke(app, ["collect", "--robot", "ur5", "--sim", "--leader", "scripted", "--episodes", "1",
                                 "--fast", "--cameras", "none", "--out", str(root / "col")])
    assert r.exit_code == 0, r.output
    episode = next((root / "col" / "episodes").glob("episode_*.mcap"))
    good = episode.read_bytes()
    (root / "eps").mkdir()
    (root / "eps" / "tiny.mcap").write_bytes(good[:40])  # under 60 bytes: not even a header and footer
    (root / "eps" / "zero.mcap").write_bytes(b"")
    (root / "eps" / "corrupt.mcap").write_bytes(_corrupt_first_chunk(good))
    (root / "episode.mcap").write_bytes(good)
    (root / "a_file").write_text("keep me")
    (root / "not_a_store").mkdir()
    (root / "not_a_store" / "notes.txt").write_text("keep me")
    (root / "no_episodes").mkdir()
    import zarr

    empty = zarr.open_group(str(root / "no_episodes.zarr"), mode="w", zarr_format=2)
    empty.create_group("data")
    empty.create_group("meta").create_array("episode_ends", shape=(0,), dtype="i8")
    (root / "empty_group.zarr").mkdir()
    (root / "empty_group.zarr" / ".zgroup").write_text('{"zarr_format": 2}')
    return root


def _corrupt_first_chunk(mcap: bytes) -> bytes:
    """The file with the compressed data of its first compressed Chunk record garbled (frame header included)."""
    import struct

    pos = 8  # magic
    while pos < len(mcap) - 9:
        opcode, length = mcap[pos], struct.unpack_from("<Q", mcap, pos + 1)[0]
        body = pos + 9
        if opcode == 0x06:  # Chunk: start, end, uncompressed size (3 x u64), crc (u32), compression (str), records
            k = body + 28
            n = struct.unpack_from("<I", mcap, k)[0]
            compression = mcap[k + 4 : k + 4 + n]
            data = k + 4 + n + 8
            if compression:
                out = bytearray(mcap)
                out[data : data + 64] = bytes(b ^ 0xFF for b in out[data : data + 64])
                return bytes(out)
        pos = body + length
    raise AssertionError("no compressed chunk in the episode")


# (args with {placeholders} under the fixture folder, words the error line must contain)
TABLE = [
    # train
    ("train -d {d.zarr} -o {new} --lr nan", "--lr must be a finite"),
    ("train -d {d.zarr} -o {new} --lr -1", "--lr must be a finite"),
    ("train -d {d.zarr} -o {new} --device tpu", "--device must be"),
    ("train -d {d.zarr} -o {new} --batch-size 0", "--batch-size must be"),
    ("train -d {d.zarr} -o {new} --batch-size 100000000", "<= 8192"),
    ("train -d {d.zarr} -o {new} --batch-size 1e8", "--batch-size"),
    ("train -d {d.zarr} -o {new} --checkpoint-every 0", "--checkpoint-every must be"),
    ("train -d {d.zarr} -o {new} --set temperature=abc", "temperature"),
    ("train -d {d.zarr} -o {new} --set temperature=NaN", "finite"),
    ("train -d {d.zarr} -o {new} --set temperature=nan", "finite"),
    ("train -d {d.zarr} -o {new} --set samples=1e9", "samples must be <= 1024"),
    ("train -d {d.zarr} -o {new} --vocab 100000000", "<= 65536"),
    ("train -d {d.zarr} -o {new} --vocab 1e8", "--vocab"),
    ("train -d {d.zarr} -o {new} --set vocab_size=100000000", "<= 65536"),
    ("train -d {d.zarr} -o {new} --steps 0", "--steps 0 trains nothing"),
    ("train -d {d.zarr} -o {new} --preset nope", "unknown preset"),
    ("train -d {d.zarr} -o {new} --val-fraction 1", "--val-fraction"),
    ("train -d {d.zarr} -o {new} --threads 0", "--threads must be"),
    ("train -d {d.zarr} -o {a_file}", "is a file"),
    ("train -d {d.zarr} -o {d.zarr}/runs/x", "inside the dataset"),
    ("train -d {d.zarr} -o {a_file}/run", "not writable"),
    ("train -d {nowhere.zarr} -o {new}", "nowhere.zarr"),
    ("train -d {d.zarr} -o {run} --resume --set temperature=0.5", "--set temperature=0.5"),
    ("train -d {d.zarr} -o {run} --resume --preset paper", "--preset 'paper'"),
    ("train -d {d.zarr} -o {run} --resume --steps 4 --lr 0.5", "--lr 0.5"),
    ("train -d {d.zarr} -o {run}", "already holds a run"),
    # eval
    ("eval -c {empty_w} -n 1", "truncated or not a safetensors file"),
    ("eval -c {cut_w} -n 1", "truncated or not a safetensors file"),
    ("eval -c {step0} -n 1", "untrained step-0"),
    ("eval -c {nowhere} -n 1", "not a run folder"),
    ("eval -c {run} -n 1 --device tpu", "--device must be"),
    ("eval -c {run} -n 1 --dtype fp8", "dtype must be"),
    ("eval -c {run} -n 1 --set temperature=NaN", "finite"),
    ("eval -c {run} -n 1 --set temperature=nan", "finite"),
    ("eval -c {run} -n 1 --set samples=1e9", "samples must be <= 1024"),
    ("eval -c {run} -n 1 --set loss=ce", "cannot be changed"),
    ("eval -c {run} -n 0", "-n"),
    ("eval -c {run} -n 1 --threads 0", "--threads must be"),
    # deploy: refused before any process starts
    ("deploy -c {cut_w} --sim --duration 1", "truncated or not a safetensors file"),
    ("deploy -c {step0} --sim --duration 1", "untrained step-0"),
    ("deploy -c {run} --sim --duration 1 --device tpu", "--device must be"),
    ("deploy -c {run} --sim --duration 1 --dtype fp8", "dtype must be"),
    ("deploy -c {run} --sim --duration 1 --hz 0", "--hz must be"),
    ("deploy -c {run} --sim --duration 1 --hz nan", "--hz must be"),
    ("deploy -c {run} --sim --duration 1 --chunk-timeout 0", "--chunk-timeout must be"),
    ("deploy -c {run} --sim --duration 1 --robot r2d2", "unknown robot"),
    ("deploy -c {run} --sim --duration 1 --task nope", "unknown task"),
    ("deploy -c {run} --sim --duration 1 --switch bogus", "--switch must be"),
    ("deploy -c {run} --sim --duration 1 --robot-id a/b", "invalid --robot-id"),
    # replay / export / info / recover
    ("replay {eps}/tiny.mcap", "cannot read episode"),
    ("replay {eps}/zero.mcap", "cannot read episode"),
    ("replay {eps}/corrupt.mcap", "cannot read episode"),
    ("replay {nowhere}.mcap", "cannot open episode"),
    ("dataset export {eps}/tiny.mcap --out {new}", "cannot read episode"),
    ("dataset export {eps}/corrupt.mcap --out {new}", "cannot read episode"),
    ("dataset export {nowhere} --out {new}", "does not exist"),
    ("dataset export {no_episodes} --out {new}", "no episode_*.mcap"),
    ("dataset export {episode.mcap} --out {a_file}", "is a file"),
    ("dataset export {episode.mcap} --out {not_a_store}", "not a dfmp dataset"),
    ("dataset export {episode.mcap} --out {a_file}/d.zarr", "not writable"),
    ("dataset export {episode.mcap} --out {new} --image-size axb", "--image-size must look like"),
    ("dataset export {episode.mcap} --out {new} --hz 0", "control_hz"),
    ("dataset info {nowhere}.zarr", "is not a zarr"),
    ("dataset info {empty_group.zarr}", "lacks data/"),
    ("dataset info {no_episodes.zarr} --plot {new}.png", "no episodes to plot"),
    ("train -d {no_episodes.zarr} -o {new}", "no data/action"),
    ("dataset info {col}/dataset.zarr --plot {new}.jpg", "writes a PNG"),
    ("dataset info {col}/dataset.zarr --plot {a_file}/x.png", "is a file, not a folder"),
    ("recover {episode.mcap} --out {a_file}", "never overwrites"),
    ("recover {eps}/zero.mcap --out {new}", "no MCAP header"),
    # echo, sim, collect, tokenizers
    ("echo", "Missing argument"),
    ("echo a//b", "not a key expression"),
    ("echo dfmp/x --connect bogus://x -n 1", "cannot open the bus"),
    ("nodes --connect bogus://x", "cannot open the bus"),
    ("demo --out {a_file}", "is a file"),
    ("demo --episodes 0 --out {new}", "episodes >= 2"),
    ("demo --robot ur5 --task cup_stack --out {new}", "task 'cup_stack' is 2-arm; robot 'ur5' has 1 arms"),
    ("demo --robot kuka --out {new}", "unknown robot 'kuka'"),
    ("demo --vision --robot panda_bimanual --task cup_stack --out {new}", "camera demo of pick_place"),
    ("sim view --out {new}.png --size 800x600", "framebuffer"),
    ("sim view --out {new}.gif", "--out must end in"),
    ("sim view --out {new}.png --size 12", "size must look like"),
    ("collect --sim --fast --episodes 1 --cameras front --image-size 700x700 --out {new}", "framebuffer"),
    ("collect --sim --fast --episodes 1 --image-size axb --out {new}", "--image-size must look like"),
    ("collect --sim --fast --episodes 1 --cameras none --out {a_file}", "is a file"),
    ("sim view --out {a_file}/x.png", "cannot write --out"),
    ("dataset export {episode.mcap} --out /proc/dfmp_x.zarr", "/proc/dfmp_x.zarr"),
    ("tokenizers compare -d {d.zarr} --vocab 0", "2..65536"),
    ("tokenizers compare -d {d.zarr} --vocab 1 --only bin", "2..65536"),
    ("tokenizers compare -d {d.zarr} --vocab 16,x", "integers"),
    ("tokenizers compare -d {d.zarr} --vocab 16 --only bin --plot {new}.jpg", "writes a PNG"),
    ("tokenizers compare -d {d.zarr} --vocab 16 --only bin --horizon 0", "--horizon must be"),
    ("tokenizers compare -d {nowhere}.zarr --vocab 16", "does not exist"),
]


def _args(row: str, w: Path, new: Path) -> list[str]:
    import re

    def sub(m: re.Match) -> str:
        name = m.group(1)
        return str(new) if name == "new" else str(w / name)

    return [re.sub(r"\{([^}]+)\}", sub, a) for a in row.split()]


def _snapshot(w: Path) -> dict[str, bytes]:
    # writer-lock files (``*.dfmp.lock``: holder pid and start time) are no input of a command
    return {str(p.relative_to(w)): p.read_bytes() for p in sorted(w.rglob("*"))
            if p.is_file() and not p.name.endswith(".dfmp.lock")}


@pytest.mark.parametrize("row, words", TABLE, ids=[r for r, _ in TABLE])
def test_bad_arguments_give_one_error_line_and_exit_2(app, w, tmp_path, row, words):
    new = tmp_path / "out"
    before = _snapshot(w) if "{run}" in row or "{a_file}" in row or "{not_a_store}" in row else None
    if row.startswith("echo") and row == "echo":
        args = ["echo", ""]  # the empty key: a row of its own, so split() does not drop it
        words = "not a key expression"
    else:
        args = _args(row, w, new)
    r = CliRunner().invoke(app, args)
    out = r.output
    assert r.exit_code == 2, f"exit {r.exit_code}: {out}\n{r.exception!r}"
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert "Traceback" not in out
    errors = [ln for ln in out.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, out
    assert words in errors[0], errors[0]
    assert not new.exists() or (new.is_dir() and not any(new.iterdir())), f"left {sorted(new.rglob('*'))}"
    if before is not None:
        assert _snapshot(w) == before, "a refused command changed its input"


@pytest.mark.parametrize("args", [
    ["train", "-d", "{d.zarr}", "-o", "{new}", "--lr", "nan"],
    ["eval", "-c", "{cut_w}", "-n", "1"],
    ["echo", ""],
])
def test_bad_arguments_in_a_real_process_with_no_terminal(w, tmp_path, args):
    env = {"PATH": "/usr/local/bin:/usr/bin:/bin", "HOME": os.environ.get("HOME", "/tmp"),
           "PYTHONPATH": str(ROOT), "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl"}
    argv = [_args(a, w, tmp_path / "out")[0] if a else "" for a in args]
    p = subprocess.run([sys.executable, "-m", "dfmp", *argv], capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr + p.stdout
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, p.stderr
