"""Trainer: schedule and EMA math, run folder contents, resume continues the same curve, CLI errors."""

import json

import pytest
import torch
from typer.testing import CliRunner

from dfmp.cli import build_app
from dfmp.train.checkpoint import CheckpointError, load_config, load_weights, save_weights
from dfmp.train.data.synthetic import write_bimodal
from dfmp.train.errors import TrainError
from dfmp.train.trainer import Ema, TrainConfig, lr_factor, train

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return str(write_bimodal(tmp_path_factory.mktemp("data") / "bimodal.zarr", episodes=6, length=24))


def rows(run_dir, key="loss"):
    return [r for r in map(json.loads, (run_dir / "metrics.jsonl").read_text().splitlines()) if key in r]


def test_lr_schedule_warms_up_linearly_then_follows_a_cosine():
    assert lr_factor(0, 10, 110) == pytest.approx(0.1)
    assert lr_factor(9, 10, 110) == pytest.approx(1.0)
    assert lr_factor(60, 10, 110) == pytest.approx(0.5)
    assert lr_factor(110, 10, 110) == pytest.approx(0.0)


def test_ema_decay_follows_power_schedule_and_averages():
    model = torch.nn.Linear(1, 1, bias=False)
    ema = Ema(model, power=0.75)
    assert ema.decay() == 0.0
    ema.step = 9
    assert ema.decay() == pytest.approx(1 - 10 ** -0.75)
    with torch.no_grad():
        model.weight.fill_(1.0)
        ema.model.weight.fill_(0.0)
    ema.update(model)
    assert float(ema.model.weight) == pytest.approx(10 ** -0.75)


def test_run_folder_holds_safetensors_json_metrics_and_plot(tmp_path, dataset):
    out = tmp_path / "run"
    result = train(TrainConfig(dataset=dataset, out=str(out), policy="flow", preset="tiny", steps=6,
                               log_every=2, val_every=3, checkpoint_every=3, progress=False))
    assert result.step == 6 and result.val is not None
    names = {p.name for p in out.iterdir()}
    assert names == {"config.json", "model.safetensors", "train_state.safetensors", "metrics.jsonl", "loss.png"}
    config = load_config(out)
    assert config["architecture_version"] == 1 and config["policy"] == "flow" and config["step"] == 6
    assert config["shapes"]["T_o"] == 2 and config["shapes"]["T_p"] == 16 and config["shapes"]["T_a"] == 8
    assert config["robot"] == "point2d" and config["action_space"] == "joint"
    assert set(config["normalizer"]) == {"action", "state"}
    assert config["policy_config"]["unet"]["down_dims"] == [32, 64]
    weights, _ = load_weights(out / "model.safetensors")
    assert any(k.startswith("net.") for k in weights)
    state, meta = load_weights(out / "train_state.safetensors")
    assert meta["step"] == 6 and any(k.startswith("optim.") for k in state)
    assert [r["step"] for r in rows(out)] == [2, 4, 6]
    assert [r["step"] for r in rows(out, "val_loss")] == [3, 6]
    assert (out / "loss.png").read_bytes()[:4] == b"\x89PNG"


def test_resume_continues_the_same_curve(tmp_path, dataset):
    common = dict(dataset=dataset, policy="diffusion", preset="tiny", steps=12, log_every=1, val_every=6,
                  checkpoint_every=6, progress=False)
    train(TrainConfig(out=str(tmp_path / "whole"), **common))
    train(TrainConfig(out=str(tmp_path / "sliced"), until=6, **common))
    assert rows(tmp_path / "sliced")[-1]["step"] == 6
    train(TrainConfig(out=str(tmp_path / "sliced"), resume=True, **common))
    whole = [r["loss"] for r in rows(tmp_path / "whole")]
    sliced = [r["loss"] for r in rows(tmp_path / "sliced")]
    assert len(whole) == len(sliced) == 12
    assert sliced == pytest.approx(whole, rel=1e-5, abs=1e-7)
    a, _ = load_weights(tmp_path / "whole" / "model.safetensors")
    b, _ = load_weights(tmp_path / "sliced" / "model.safetensors")
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=1e-6)


def test_adamw_runs_fused_and_a_resumed_run_keeps_the_implementation_it_was_saved_with(tmp_path, dataset):
    common = dict(dataset=dataset, policy="flow", preset="tiny", log_every=1, val_every=6, checkpoint_every=3,
                  progress=False)
    out = tmp_path / "run"
    train(TrainConfig(out=str(out), steps=3, **common))
    state, meta = load_weights(out / "train_state.safetensors")
    assert meta["optimizer"]["param_groups"][0]["fused"] is True
    # a run saved before the fused default (the group says None) continues on the per-tensor loop
    meta["optimizer"]["param_groups"][0]["fused"] = None
    save_weights(out / "train_state.safetensors", state, meta)
    train(TrainConfig(out=str(out), steps=6, resume=True, **common))
    _, meta = load_weights(out / "train_state.safetensors")
    assert meta["step"] == 6 and meta["optimizer"]["param_groups"][0]["fused"] is None


def test_refuses_to_overwrite_a_run_or_resume_nothing(tmp_path, dataset):
    out = tmp_path / "run"
    train(TrainConfig(dataset=dataset, out=str(out), policy="imle", preset="tiny", steps=2, progress=False,
                      policy_overrides={"imle_samples": 2}))
    with pytest.raises(TrainError, match="already holds a run"):
        train(TrainConfig(dataset=dataset, out=str(out), policy="imle", preset="tiny", steps=2, progress=False))
    with pytest.raises(TrainError, match="already at step 2"):
        train(TrainConfig(dataset=dataset, out=str(out), resume=True, progress=False))
    with pytest.raises(CheckpointError, match="not a run folder"):
        train(TrainConfig(dataset=dataset, out=str(tmp_path / "empty"), resume=True, progress=False))
    # resuming with another policy would silently train the saved one: refused, saying which
    with pytest.raises(TrainError, match=r"--policy 'dfmp' \(the run has 'imle'\)"):
        train(TrainConfig(dataset=dataset, out=str(out), policy="dfmp", steps=4, resume=True, progress=False))


def test_obs_noise_perturbs_the_training_states_and_is_validated(tmp_path, dataset):
    def weights(out, noise):
        train(TrainConfig(dataset=dataset, out=str(tmp_path / out), policy="dfmp", preset="tiny", steps=3,
                          obs_noise=noise, progress=False))
        return load_weights(tmp_path / out / "model.safetensors")[0]

    a, b, c = weights("a", 0.0), weights("b", 0.0), weights("c", 0.3)
    assert all(torch.equal(a[k], b[k]) for k in a)  # the runs are seeded ...
    assert any(not torch.equal(a[k], c[k]) for k in a)  # ... so only the noise changed these weights
    with pytest.raises(TrainError, match="obs-noise"):
        TrainConfig(dataset=dataset, out=str(tmp_path / "d"), obs_noise=-0.1).resolved_preset()


def test_cli_trains_and_reports_user_errors_without_traceback(tmp_path, dataset):
    runner = CliRunner()
    app = build_app()
    bad = runner.invoke(app, ["train", "--dataset", str(tmp_path / "missing.zarr"), "--out", str(tmp_path / "r")])
    assert bad.exit_code == 2
    assert "does not exist" in bad.output and "Traceback" not in bad.output
    bad = runner.invoke(app, ["train", "--dataset", dataset, "--out", str(tmp_path / "r"), "--policy", "nope"])
    assert bad.exit_code == 2 and "known: dfmp, diffusion, flow, imle" in bad.output
    ok = runner.invoke(app, ["train", "--dataset", dataset, "--out", str(tmp_path / "r"), "--policy", "flow",
                             "--preset", "tiny", "--steps", "3", "--no-progress", "--set", "flow_steps=4"])
    assert ok.exit_code == 0, ok.output
    assert load_config(tmp_path / "r")["policy_config"]["flow_steps"] == 4


def test_a_task_preset_carries_its_state_encoder_and_policy_options_and_resumes_with_them(tmp_path, dataset):
    common = dict(dataset=dataset, preset="cup_stack", log_every=1, val_every=2, checkpoint_every=2, progress=False)
    train(TrainConfig(out=str(tmp_path / "dfmp"), policy="dfmp", steps=2, **common))
    config = load_config(tmp_path / "dfmp")
    pc = config["policy_config"]
    assert pc["loss"] == "ce" and pc["label_sigma"] == 1.0 and pc["obs_encoder"] == {"state_hidden": [256, 256]}
    assert config["shapes"]["T_a"] == 12 and config["train"]["preset"]["lr"] == 2e-3
    train(TrainConfig(out=str(tmp_path / "dfmp"), policy="dfmp", steps=4, resume=True, **common))
    assert load_config(tmp_path / "dfmp")["step"] == 4
    # a policy that does not read a preset option is not given it; --set replaces the preset's encoder
    train(TrainConfig(out=str(tmp_path / "flow"), policy="flow", steps=2, **common,
                      policy_overrides={"obs_encoder": {"state_hidden": [32]}}))
    pc = load_config(tmp_path / "flow")["policy_config"]
    assert "loss" not in pc and "label_sigma" not in pc and pc["obs_encoder"] == {"state_hidden": [32]}
