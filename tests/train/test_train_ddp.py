"""DDP: ``torchrun`` with two CPU processes (gloo) trains one run whose ranks stay in sync."""

import json
import os
import subprocess
import sys

from dfmp.train.checkpoint import load_config
from dfmp.train.data.synthetic import write_bimodal


def _torchrun(tmp_path, *budget: str) -> tuple[subprocess.CompletedProcess, object]:
    """``dfmp.train.train_cli`` under torchrun, two CPU ranks (gloo), a tiny flow run with ``budget``
    (``--steps N`` or ``--minutes M``); returns the finished process and the run folder."""
    data = write_bimodal(tmp_path / "d.zarr", episodes=4, length=24)
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "dfmp.train.train_cli", "--dataset", str(data), "--out", str(out), "--policy", "flow",
           "--preset", "tiny", *budget, "--batch-size", "8", "--device", "cpu", "--threads", "1",
           "--no-progress"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env), out


def test_torchrun_two_cpu_processes_gloo(tmp_path):
    proc, out = _torchrun(tmp_path, "--steps", "4")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    rows = [json.loads(r) for r in (out / "metrics.jsonl").read_text().splitlines()]
    done = [r for r in rows if r.get("done")]
    assert len(done) == 1, rows          # only rank 0 writes the run folder
    assert done[0]["world_size"] == 2 and done[0]["ddp_in_sync"] is True
    assert load_config(out)["train"]["world_size"] == 2
    assert (out / "model.safetensors").exists()


def test_torchrun_refuses_a_minutes_budget_with_the_reason(tmp_path):
    """Each rank would plan its own total from its own step rate, so ``--minutes`` under torchrun is refused."""
    proc, out = _torchrun(tmp_path, "--minutes", "1")
    assert proc.returncode != 0, proc.stdout[-2000:]
    assert "under torchrun pass --steps" in proc.stdout + proc.stderr, proc.stderr[-4000:]
    assert not out.exists()  # a refused fresh run leaves no folder behind
