"""The scripts in examples/ run as a user would run them (at tiny sizes), so they cannot drift from the code."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


def run_example(name: str, *args: str, timeout: float = 300) -> str:
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "HOME": os.environ.get("HOME", "/tmp"),
           "PYTHONPATH": str(ROOT), "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl", "OMP_NUM_THREADS": "1"}
    p = subprocess.run([sys.executable, str(EXAMPLES / name), *args], env=env, cwd=ROOT, capture_output=True,
                       text=True, timeout=timeout)
    assert p.returncode == 0, p.stderr
    return p.stdout


def test_every_example_is_tested():
    tested = set(re.findall(r'run_example\("([^"]+)"', Path(__file__).read_text()))
    assert {p.name for p in EXAMPLES.glob("*.py")} == tested


def test_01_read_episode(tmp_path):
    out = run_example("01_read_episode.py", "--out", str(tmp_path))
    assert "kept 1 episode(s)" in out and "robot ur5, task pick_place" in out
    assert re.search(r"camera front: (\d+) frames of 64x64", out)
    steps = int(re.search(r"dataset: 1 episode\(s\), (\d+) steps at 30.0 Hz", out).group(1))
    assert f"action: ({steps}, 7) float32" in out and f"images_front: ({steps}, 64, 64, 3) uint8" in out


@pytest.mark.slow
def test_02_train_from_python(tmp_path):
    out = run_example("02_train_from_python.py", "--steps", "5", "--samples", "4", "--out", str(tmp_path))
    assert "trained 5 steps" in out and "4 chunks of shape (16, 2); modes: {'up':" in out
    assert (tmp_path / "run" / "config.json").is_file()


def test_03_custom_leader():
    out = run_example("03_custom_leader.py", "--seconds", "2")
    assert "phases: ramping -> following" in out
    err = float(re.search(r"max ([0-9.]+) rad", out).group(1))
    assert err < 0.3  # the follower tracks the 0.3 rad swing (it lags by the interpolator's limits)


def test_04_custom_robot():
    out = run_example("04_custom_robot.py", "--episodes", "1")
    assert "xarm7: 7 joints, action dim 8" in out
    assert "expert episode 0: success True" in out and "kinematic dry run" in out
