"""Ctrl-C during ``dfmp train`` saves a checkpoint at the interrupt; ``--resume`` refuses changed settings;
non-finite or memory-sized settings and cut weight files are refused;
a failed fresh run leaves nothing that blocks its ``--out``; untrained weights are refused by eval."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest

from dfmp.train import checkpoint as ckpt
from dfmp.train.data.synthetic import write_bimodal
from dfmp.train.errors import TrainError
from dfmp.train.trainer import METRICS_FILE, TrainConfig, train

DFMP = [sys.executable, "-m", "dfmp"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_bimodal(tmp_path_factory.mktemp("interrupt") / "d.zarr", episodes=6, length=32)


@pytest.fixture(scope="module")
def short_run(dataset, tmp_path_factory):
    """A 2-step run (preset tiny) to resume from."""
    out = tmp_path_factory.mktemp("short") / "run"
    train(TrainConfig(dataset=str(dataset), out=str(out), preset="tiny", steps=4, until=2, device="cpu",
                      progress=False, val_fraction=0.0))
    return out


def _rows(run_dir):
    path = run_dir / METRICS_FILE
    return [json.loads(r) for r in path.read_text().splitlines() if r] if path.exists() else []


def test_sigint_saves_the_interrupted_step_and_resume_continues(dataset, tmp_path, child_env):
    out = tmp_path / "run"
    env = child_env
    # checkpoints every 1000 steps of 2000: any checkpoint at a step below 1000 was written by the interrupt
    cmd = [*DFMP, "train", "--dataset", str(dataset), "--out", str(out), "--preset", "tiny", "--steps", "2000",
           "--checkpoint-every", "1000", "--device", "cpu", "--threads", "1", "--no-progress", "--val-fraction", "0"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 300  # a guard against a hang, not a duration assert
        while not any(r.get("step", 0) >= 10 and "loss" in r for r in _rows(out)):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no training progress in metrics.jsonl"
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and "interrupted at step" in stderr, stderr
    step = ckpt.load_config(out)["step"]
    assert 10 <= step < 1000, step
    last = _rows(out)[-1]
    assert last == {"step": step, "interrupted": True}
    _, meta = ckpt.load_weights(out / ckpt.TRAIN_STATE_FILE)
    assert meta["step"] == step
    res = train(TrainConfig(dataset=str(dataset), out=str(out), resume=True, steps=2000, until=step + 2,
                            device="cpu", progress=False))
    assert res.step == step + 2 and not res.interrupted
    assert ckpt.load_config(out)["step"] == step + 2


@pytest.mark.parametrize("change, words", [
    ({"policy_overrides": {"temperature": 0.5}}, "--set temperature=0.5"),
    ({"policy_overrides": {"loss": "mse"}}, "--set loss"),
    ({"preset": "paper"}, "--preset 'paper'"),
    ({"batch_size": 7}, "--batch-size 7"),
    ({"lr": 0.5}, "--lr 0.5"),
    ({"tcp": True}, "--tcp (the run was trained without TCP positions)"),
])
def test_resume_refuses_a_changed_setting(short_run, dataset, change, words):
    before = ckpt.load_config(short_run)
    with pytest.raises(TrainError, match="--resume continues") as info:
        train(TrainConfig(dataset=str(dataset), out=str(short_run), resume=True, steps=4, device="cpu",
                          progress=False, **change))
    assert words in str(info.value)
    assert ckpt.load_config(short_run) == before


def test_resume_accepts_the_same_settings(short_run, dataset):
    saved = ckpt.load_config(short_run)
    same = {"temperature": saved["policy_config"]["temperature"]}
    res = train(TrainConfig(dataset=str(dataset), out=str(short_run), resume=True, steps=4, until=3, preset="tiny",
                            policy_overrides=same, device="cpu", progress=False))
    assert res.step == 3


def test_a_fresh_run_that_fails_leaves_no_folder(dataset, tmp_path, monkeypatch):
    from dfmp.train import trainer

    def broken_step(self):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(trainer._Run, "train_step", broken_step)  # a failure after the step-0 save
    out = tmp_path / "new" / "run"
    with pytest.raises(RuntimeError, match="disk on fire"):
        train(TrainConfig(dataset=str(dataset), out=str(out), preset="tiny", steps=4, device="cpu", progress=False))
    assert not out.exists()
    kept = tmp_path / "kept"
    kept.mkdir()
    with pytest.raises(RuntimeError):
        train(TrainConfig(dataset=str(dataset), out=str(kept), preset="tiny", steps=4, device="cpu", progress=False))
    assert kept.is_dir() and not any(kept.iterdir())


def test_untrained_weights_are_refused(dataset, tmp_path):
    out = tmp_path / "run"
    train(TrainConfig(dataset=str(dataset), out=str(out), preset="tiny", steps=4, until=1, device="cpu",
                      progress=False, val_fraction=0.0))
    config = ckpt.load_config(out)
    ckpt.check_trained(out, config)  # step 1: trained
    with pytest.raises(ckpt.CheckpointError, match="untrained step-0"):
        ckpt.check_trained(out, {**config, "step": 0})


def test_fresh_run_with_zero_steps_says_so(dataset, tmp_path):
    with pytest.raises(TrainError, match="--steps 0 trains nothing"):
        train(TrainConfig(dataset=str(dataset), out=str(tmp_path / "r"), preset="tiny", steps=0, device="cpu"))
    assert not (tmp_path / "r").exists()


def test_out_inside_the_dataset_or_a_file_is_refused(dataset, tmp_path):
    with pytest.raises(TrainError, match="inside the dataset"):
        train(TrainConfig(dataset=str(dataset), out=str(dataset / "runs" / "x"), preset="tiny", steps=2))
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(TrainError, match="is a file"):
        train(TrainConfig(dataset=str(dataset), out=str(f), preset="tiny", steps=2))
    assert not (dataset / "runs").exists() and f.read_text() == "x"


def test_config_json_is_never_written_with_nan(tmp_path):
    with pytest.raises(ckpt.CheckpointError, match="non-finite"):
        ckpt.save_config(tmp_path, {"policy_config": {"temperature": float("nan")}})
    assert not (tmp_path / ckpt.CONFIG_FILE).exists()


@pytest.mark.parametrize("setting, words", [
    ({"temperature": float("nan")}, "finite"),
    ({"temperature": "nan"}, "finite"),
    ({"temperature": float("inf")}, "finite"),
    ({"samples": 10**9}, "<= 1024"),
    ({"min_p": 1.0}, r"min_p is a fraction in \[0, 1\)"),
    ({"min_p": float("nan")}, "min_p"),
    ({"decode_smooth": -1.0}, "decode_smooth is a Gaussian's σ"),
    ({"decode_smooth": float("nan")}, "finite"),
    ({"choice_temperature": -1.0}, "choice_temperature scales the choice noise"),
])
def test_sampling_settings_must_be_finite_and_bounded(short_run, setting, words):
    from dfmp.train.inference import InferencePolicy

    policy = InferencePolicy.load(short_run, device="cpu")
    before = dict(policy.policy.config)
    with pytest.raises(TrainError, match=words):
        policy.set_sampling(setting)
    assert policy.policy.config == before


@pytest.mark.parametrize("overrides", [{"temperature": float("nan")}, {"eps": [1.0, float("inf")]}])
def test_train_refuses_non_finite_overrides_before_writing(dataset, tmp_path, overrides):
    with pytest.raises(TrainError, match="finite"):
        TrainConfig(dataset=str(dataset), out=str(tmp_path / "r"), preset="tiny", steps=2, policy_overrides=overrides)
    assert not (tmp_path / "r").exists()


def test_a_cut_weights_file_is_a_checkpoint_error(short_run, tmp_path):
    blob = (short_run / ckpt.MODEL_FILE).read_bytes()
    for n in (0, 7, 300, len(blob) // 2):
        cut = tmp_path / f"cut{n}.safetensors"
        cut.write_bytes(blob[:n])
        with pytest.raises(ckpt.CheckpointError, match="truncated or not a safetensors file"):
            ckpt.load_weights(cut)
