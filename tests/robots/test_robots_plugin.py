"""A robot in one place: a robot added from one temporary module (through the ``dfmp.robots``
entry-point group, the registry's plugin path) shows up in `dfmp robot drivers`, `dfmp doctor`
and `dfmp sim expert`, with nothing else edited."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

PLUGIN = '''
"""A copy of the UR5 under another name, as a third-party robot module would be written."""

from dfmp.robots.driver import register_driver
from dfmp.robots.drivers.ur5 import UR5Driver
from dfmp.robots.models.ur5 import GELLO, ur5_arm
from dfmp.robots.spec import RobotSpec, get_robot_spec, register_robot


@register_robot("ur5_copy", leaders={"gello": GELLO})
def ur5_copy() -> RobotSpec:
    return RobotSpec("ur5_copy", (ur5_arm(),))


@register_driver("ur5_copy")
class UR5CopyDriver(UR5Driver):
    """A UR5 copy via ur-rtde servoJ (plugin)."""

    def __init__(self, host: str = "192.168.1.10", spec=None, **kwargs):
        super().__init__(host, spec if spec is not None else get_robot_spec("ur5_copy"), **kwargs)
'''


@pytest.fixture(scope="module")
def plugin_env(tmp_path_factory) -> dict[str, str]:
    root = tmp_path_factory.mktemp("plugin")
    (root / "ur5_copy_plugin.py").write_text(PLUGIN)
    info = root / "ur5_copy_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: ur5-copy-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[dfmp.robots]\nur5_copy = ur5_copy_plugin\n")
    repo = Path(__file__).resolve().parents[2]
    return {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "HOME": os.environ.get("HOME", str(root)),
            "PYTHONPATH": os.pathsep.join([str(repo), str(root)]), "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl",
            "DFMP_CONFIG_DIR": str(root / "cfg")}


def _dfmp(env: dict[str, str], *args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dfmp", *args], env=env, capture_output=True, text=True, timeout=timeout)


def test_plugin_robot_is_in_the_registries(plugin_env):
    code = textwrap.dedent("""
        import json
        from dfmp.collect.leaders.gello_config import GelloConfig
        from dfmp.robots.driver import make_driver
        from dfmp.robots.spec import ROBOTS, get_robot_spec, robots_driven_by
        spec = get_robot_spec("ur5_copy")
        drv = make_driver("ur5_copy")
        print(json.dumps({"robots": list(ROBOTS), "n": spec.n_joints, "driver_spec": drv.spec.name,
                          "driven": robots_driven_by("ur5_copy"), "gello_ids": list(GelloConfig.load("ur5_copy").ids)}))
    """)
    p = subprocess.run([sys.executable, "-c", code], env=plugin_env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    got = json.loads(p.stdout)
    assert got == {"robots": ["panda", "panda_bimanual", "ur5", "ur5_bimanual", "ur5_copy"], "n": 6, "driver_spec": "ur5_copy",
                   "driven": ["ur5_copy"], "gello_ids": [1, 2, 3, 4, 5, 6]}


def test_plugin_robot_in_robot_drivers_and_doctor(plugin_env):
    p = _dfmp(plugin_env, "robot", "drivers")
    assert p.returncode == 0, p.stderr
    assert "ur5_copy: A UR5 copy via ur-rtde servoJ (plugin)." in p.stdout
    p = _dfmp(plugin_env, "doctor")
    line = [ln for ln in p.stdout.splitlines() if "robot ur5_copy" in ln]
    assert line and "✔" in line[0], p.stdout


def test_plugin_robot_runs_the_sim_expert_like_the_ur5(plugin_env):
    runs = {}
    for robot in ("ur5", "ur5_copy"):
        p = _dfmp(plugin_env, "sim", "expert", "--robot", robot, "--task", "pick_place", "--episodes", "2", "--json")
        assert p.returncode == 0, p.stderr
        runs[robot] = json.loads(p.stdout)
    assert runs["ur5_copy"] == runs["ur5"] and runs["ur5"]["episodes"] == 2


def test_a_broken_plugin_is_named_in_one_line(tmp_path, plugin_env):
    info = tmp_path / "broken-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: broken\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[dfmp.robots]\nbroken = no_such_module_here\n")
    env = dict(plugin_env, PYTHONPATH=os.pathsep.join([plugin_env["PYTHONPATH"], str(tmp_path)]))
    p = _dfmp(env, "sim", "expert", "--robot", "ur5", "--episodes", "1", "--json")
    assert p.returncode != 0
    assert "robot plugin 'broken' (no_such_module_here) failed to import" in p.stderr
    assert "Traceback" not in p.stderr
