"""The `dfmp` command as a user runs it (real subprocesses)."""

import json
import re
import subprocess
import sys

from dfmp import __version__
from dfmp.bus import spawn_process, stop_process
from dfmp.bus.selftest import publisher_main

DFMP = [sys.executable, "-m", "dfmp"]


def run(*args, timeout=120):
    return subprocess.run([*DFMP, *args], capture_output=True, text=True, timeout=timeout)


def test_version():
    p = run("--version")
    assert p.returncode == 0 and p.stdout.strip() == f"dfmp {__version__}"


def test_help_lists_every_group_and_imports_no_torch():
    code = (
        "import sys; from dfmp.cli import build_app; import typer.main as tm; "
        "tm.get_command(build_app()); "
        "bad=[m for m in ('torch','mujoco','pinocchio','zenoh','cv2') if m in sys.modules]; print(bad)"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "[]", f"`dfmp --help` imports {p.stdout.strip()}"
    h = run("--help")
    assert h.returncode == 0
    for cmd in ("doctor", "nodes", "echo"):
        assert cmd in h.stdout


def test_unknown_command_is_a_clear_error():
    p = run("fly")
    assert p.returncode != 0 and "No such command" in (p.stderr + p.stdout)


def test_echo_and_nodes_against_a_live_publisher():
    from dfmp.bus import process as bproc

    ready = bproc.event()
    pub = spawn_process(publisher_main, "clitest", 50.0, False, 2, ready)
    try:
        assert ready.wait(30)
        p = run("echo", "dfmp/clitest/state", "-n", "3", "--duration", "20")
        assert p.returncode == 0, p.stderr
        lines = [ln for ln in p.stdout.splitlines() if "JointState" in ln]
        assert len(lines) >= 3 and lines[0].count(",") >= 5 and "grip=[0.0]" in lines[0]
        assert "malformed" in p.stderr  # the garbage in between was counted, not printed
        h = run("echo", "dfmp/clitest/state", "--hz", "--duration", "2.5")
        assert h.returncode == 0 and " Hz" in h.stdout
        # the figures agree with each other (the achieved rate itself depends on the machine: `make bench`)
        m = re.search(r"([0-9.]+) Hz  \(min ([0-9.]+) ms, max ([0-9.]+) ms, std [0-9.]+ ms over (\d+) msgs\)  malformed=(\d+)",
                      h.stdout.splitlines()[-1])
        assert m, h.stdout
        rate, lo_ms, hi_ms, msgs, bad = (float(x) for x in m.groups())
        assert lo_ms - 0.01 <= 1e3 / rate <= hi_ms + 0.01 and msgs >= 2 and bad >= 1, h.stdout
        n = run("nodes", "--json")
        assert {"robot_id": "clitest", "kind": "tool", "name": "selftest-pub"} in json.loads(n.stdout)
    finally:
        assert stop_process(pub, timeout_s=20.0) == 0  # it left on SIGTERM (SIGKILL gives -9)


def test_doctor_is_green_here():
    p = run("doctor", timeout=180)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "all required checks passed" in p.stdout
    assert "Zenoh loopback self-test" in p.stdout and "EGL offscreen render" in p.stdout


def test_packages_live_under_one_namespace(tmp_path):
    """Only ``dfmp`` is installed: the sub-packages are ``dfmp.train`` etc., ``import train`` finds nothing."""
    for name in ("train", "sim", "robots", "collect", "deploy", "bench"):
        p = subprocess.run([sys.executable, "-c", f"import {name}"], capture_output=True, text=True, cwd=tmp_path)
        assert p.returncode != 0 and "No module named" in p.stderr, name
    p = subprocess.run([sys.executable, "-c", "import dfmp.train, dfmp.sim, dfmp.robots, dfmp.collect, dfmp.deploy, dfmp.bench"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 0, p.stderr


def test_errors_are_one_unwrapped_line_at_any_terminal_width(tmp_path):
    """A long path in an error survives copy-paste: no rich panel, no hard wrap, whatever COLUMNS says."""
    missing = tmp_path / ("a-rather-long-folder-name-" * 4) / "dataset.zarr"
    env = {"PATH": "/usr/bin:/bin", "COLUMNS": "40", "HOME": str(tmp_path)}
    for args in (["train", "--dataset", str(missing), "--out", str(tmp_path / "r")],  # the command's own error
                 ["nodes", "--bogus-option-with-a-long-name-" + "x" * 60]):  # a usage error from the parser
        p = subprocess.run([*DFMP, *args], capture_output=True, text=True, timeout=120, env=env)
        assert p.returncode == 2, p.stderr
        errors = [ln for ln in p.stderr.splitlines() if ln.startswith("error: ")]
        assert len(errors) == 1 and "Traceback" not in p.stderr, p.stderr
        assert (str(missing) if args[0] == "train" else args[1]) in errors[0], p.stderr


def _walk(cmd, path=()):
    yield path, cmd
    for name, sub in getattr(cmd, "commands", {}).items():  # groups (the root is a Typer group, not click.Group)
        yield from _walk(sub, (*path, name))


def test_help_texts_survive_rich_markup():
    """``--help`` renders option help as Rich markup, where ``[s]`` means strike-through and any other
    bracketed word is a tag: a unit written ``[s]`` or ``[control steps]`` would vanish from the page."""
    import typer.main as tm
    from rich.text import Text

    from dfmp.cli import build_app

    lost = []
    for path, cmd in _walk(tm.get_command(build_app())):
        for p in cmd.params:
            text = getattr(p, "help", None) or ""
            if Text.from_markup(text).plain != text.replace("\\[", "["):
                lost.append(f"dfmp {' '.join(path)} {p.opts[0] if p.opts else p.name}: {text!r}")
    assert sum(len(c.params) for _, c in _walk(tm.get_command(build_app()))) > 100  # it walked the commands
    assert not lost, "help text eaten by Rich markup (write \\[s]):\n" + "\n".join(lost)
