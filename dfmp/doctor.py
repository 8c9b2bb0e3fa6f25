"""``dfmp doctor`` checks: each is a function returning :class:`Check` rows.

The spine's own checks live here; other packages add theirs through the ``dfmp.doctor``
entry-point group (a function ``() -> list[Check]``), so the spine never imports them.
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, entry_points, version

DOCTOR_GROUP = "dfmp.doctor"


@dataclass(frozen=True)
class Check:
    """One line of the doctor's report.

    Attributes:
        name: what was checked.
        ok: passed.
        detail: what was found (a version, a timing).
        fix: how to fix it when it failed.
        required: a failed required check makes ``dfmp doctor`` exit non-zero.
    """

    name: str
    ok: bool
    detail: str = ""
    fix: str = ""
    required: bool = True


# distribution name, import name, required
LIBRARIES: tuple[tuple[str, str, bool], ...] = (
    ("numpy", "numpy", True),
    ("torch", "torch", True),
    ("torchvision", "torchvision", True),
    ("eclipse-zenoh", "zenoh", True),
    ("mujoco", "mujoco", True),
    ("mink", "mink", True),
    ("pin", "pinocchio", True),
    ("ruckig", "ruckig", True),
    ("opencv-python-headless", "cv2", True),
    ("mcap", "mcap", True),
    ("zarr", "zarr", True),
    ("foxglove-sdk", "foxglove", True),
    ("safetensors", "safetensors", True),
    ("diffusers", "diffusers", True),
    ("example-robot-data", None, True),
    ("dynamixel-sdk", "dynamixel_sdk", False),
    ("ur-rtde", "rtde_control", False),
    ("panda-python", "panda_py", False),
)


def check_python() -> list[Check]:
    ok = sys.version_info >= (3, 11)
    return [Check("python", ok, sys.version.split()[0], "install Python >= 3.11")]


def check_libraries() -> list[Check]:
    out = []
    for dist, mod, required in LIBRARIES:
        try:
            ver = version(dist)
        except PackageNotFoundError:
            extra = {"dynamixel-sdk": "gello", "ur-rtde": "ur5", "panda-python": "franka"}.get(dist)
            fix = f"pip install -e '.[{extra}]'" if extra else "make setup"
            out.append(Check(dist, False, "not installed", fix, required))
            continue
        if mod is not None:
            try:
                importlib.import_module(mod)
            except Exception as e:  # installed but broken (e.g. torchvision vs torch mismatch)
                out.append(Check(dist, False, f"{ver}, import fails: {e}".splitlines()[0][:120], "make clean setup", required))
                continue
        out.append(Check(dist, True, ver, required=required))
    return out


def check_torch_device() -> list[Check]:
    try:
        import torch
    except Exception as e:
        return [Check("torch device", False, str(e), "make setup")]
    if torch.cuda.is_available():
        return [Check("torch device", True, f"cuda: {torch.cuda.get_device_name(0)}", required=False)]
    return [Check("torch device", True, f"cpu ({torch.get_num_threads()} threads; no CUDA — training runs on the CPU)", required=False)]


_EGL_SNIPPET = r"""
import mujoco, numpy as np
m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><light pos="0 0 2"/><geom type="sphere" size=".1" rgba="1 0 0 1"/><camera name="c" pos="0 -1 0" xyaxes="1 0 0 0 0 1"/></worldbody></mujoco>')
d = mujoco.MjData(m); mujoco.mj_forward(m, d)
r = mujoco.Renderer(m, 64, 64); r.update_scene(d, camera="c"); img = r.render(); r.close()
print(int(img[..., 0].max()))
"""


def check_egl() -> list[Check]:
    env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl")
    t0 = time.perf_counter()
    try:
        p = subprocess.run([sys.executable, "-c", _EGL_SNIPPET], env=env, capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        return [Check("EGL offscreen render", False, "timed out", "apt-get install libegl1 libgl1-mesa-dri")]
    dt = time.perf_counter() - t0
    if p.returncode == 0 and p.stdout.strip().isdigit() and int(p.stdout.strip()) > 100:
        return [Check("EGL offscreen render", True, f"MuJoCo rendered 64x64 ({dt:.1f} s incl. start-up)")]
    err = (p.stderr.strip().splitlines() or ["no image"])[-1][:120]
    return [Check("EGL offscreen render", False, err, "apt-get install libegl1 libgl1-mesa-dri libglvnd0; export MUJOCO_GL=egl")]


def _selftest_publisher(n: int) -> None:
    """Child process of the Zenoh self-test: publishes joint states until stopped."""
    import numpy as np

    from dfmp.bus import Node, keys
    from dfmp.messages import JointState

    with Node("doctor-pub", kind="tool", robot_id="doctor") as node:
        pub = node.publisher(keys.state("doctor"))
        i = 0
        while not node.stopping and i < n:
            pub.put(JointState(time.time_ns(), ("j",), np.zeros(1), np.zeros(1), np.zeros(1)))
            i += 1
            time.sleep(0.01)


def check_zenoh() -> list[Check]:
    from dfmp.bus import Node, keys, spawn_process, stop_process
    from dfmp.messages import JointState

    got: list[JointState] = []
    t0 = time.perf_counter()
    proc = spawn_process(_selftest_publisher, 1000)
    try:
        with Node("doctor-sub", kind="tool", robot_id="doctor", handle_signals=False) as node:
            node.subscribe(keys.state("doctor"), JointState, got.append)
            deadline = time.monotonic() + 15
            while len(got) < 5 and time.monotonic() < deadline:
                time.sleep(0.01)
    finally:
        stop_process(proc)
    dt = time.perf_counter() - t0
    if len(got) >= 5:
        return [Check("Zenoh loopback self-test", True, f"2 processes, {len(got)} joint states received ({dt:.1f} s)")]
    return [
        Check(
            "Zenoh loopback self-test",
            False,
            f"received {len(got)} messages in {dt:.1f} s",
            "the local bus folder (/tmp/dfmp-<uid> or $DFMP_RUNTIME_DIR) may be unusable: "
            "check it is a directory owned by you, or set DFMP_ZENOH_LISTEN/DFMP_ZENOH_CONNECT to tcp/127.0.0.1:7447",
        )
    ]


CORE_CHECKS = (check_python, check_libraries, check_torch_device, check_egl, check_zenoh)


def run_checks() -> list[Check]:
    """Every check: the spine's, then each ``dfmp.doctor`` entry point's."""
    rows: list[Check] = []
    for fn in CORE_CHECKS:
        rows.extend(fn())
    for ep in sorted(entry_points(group=DOCTOR_GROUP), key=lambda e: e.name):
        try:
            rows.extend(ep.load()())
        except Exception as e:
            rows.append(Check(f"{ep.name} checks", False, f"crashed: {e}", "report a bug"))
    return rows
