"""train -> checkpoint -> InferencePolicy.load -> predict, for every registered policy type."""

import numpy as np
import pytest
import torch

from dfmp.train.checkpoint import CheckpointError, load_config, save_config
from dfmp.train.data.synthetic import write_bimodal
from dfmp.train.errors import TrainError
from dfmp.train.inference import InferencePolicy
from dfmp.train.policies import POLICIES
from dfmp.train.trainer import TrainConfig, train

torch.set_num_threads(1)

OVERRIDES = {"imle": {"imle_samples": 2}, "diffusion": {"inference_steps": 10}}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return str(write_bimodal(tmp_path_factory.mktemp("data") / "d.zarr", episodes=4, length=24, image_size=(32, 32)))


def tiny_run(dataset, out, policy, **kw):
    train(TrainConfig(dataset=dataset, out=str(out), policy=policy, preset="tiny", steps=3, batch_size=8,
                      val_fraction=0.0, progress=False, vocab=16, policy_overrides=OVERRIDES.get(policy, {}), **kw))
    return out


@pytest.mark.parametrize("name", sorted(POLICIES))
def test_round_trip_predicts_chunks_in_robot_units(tmp_path, dataset, name):
    run = tiny_run(dataset, tmp_path / name, name)
    policy = InferencePolicy.load(run, device="cpu")
    assert policy.shapes.T_p == 16 and policy.action_start == 1
    window = {"state": np.array([[0.1, 0.05], [0.13, 0.07]], np.float32)}
    chunk = policy.predict(window, generator=torch.Generator().manual_seed(0))
    assert chunk.shape == (16, 2) and chunk.dtype == np.float32
    again = policy.predict(window, generator=torch.Generator().manual_seed(0))
    np.testing.assert_array_equal(chunk, again)
    # int8 weights for every policy type (layers whose K the int8 kernel cannot take stay float)
    int8 = InferencePolicy.load(run, device="cpu", dtype="int8").predict(window, generator=torch.Generator().manual_seed(0))
    assert int8.shape == (16, 2) and np.isfinite(int8).all()
    # robot units: the same sample through the normalized path, un-normalized by the checkpoint's stats
    obs = policy.obs_tensors(window)
    norm = policy.policy.predict_normalized(obs, generator=torch.Generator().manual_seed(0))[0].numpy()
    stats = load_config(run)["normalizer"]["action"]
    lo, hi = np.array(stats["min"]), np.array(stats["max"])
    np.testing.assert_allclose(chunk, (norm + 1) / 2 * (hi - lo) + lo, rtol=1e-5, atol=1e-5)


def test_camera_policy_round_trip_and_bf16(tmp_path, dataset):
    run = tiny_run(dataset, tmp_path / "cam", "flow", cameras=("front",))
    window = {"state": np.zeros((2, 2), np.float32), "images/front": np.zeros((2, 32, 32, 3), np.uint8)}
    fp32 = InferencePolicy.load(run, device="cpu").predict(window, generator=torch.Generator().manual_seed(0))
    bf16 = InferencePolicy.load(run, device="cpu", dtype="bf16")
    assert bf16.policy.net.final[0][0].weight.dtype == torch.bfloat16 and bf16.policy.net.final[1].weight.dtype == torch.float32
    out = bf16.predict(window, generator=torch.Generator().manual_seed(0))
    assert out.shape == (16, 2) and np.abs(out - fp32).max() < 0.1 * (np.abs(fp32).max() + 1e-3) + 0.05
    auto = InferencePolicy.load(run, device="cpu", dtype="auto")   # tiny network: stays fp32
    assert auto.dtype == "fp32" and auto.policy.net.final[1].weight.dtype == torch.float32
    with pytest.raises(TrainError, match=r"images/front.*uint8 \(2, 32, 32, 3\)"):
        bf16.predict({"state": window["state"]})


def test_compiled_dfmp_predicts_what_the_eager_one_does(tmp_path, dataset):
    """``compile=True`` (torch.compile of the U-Net) changes speed, not the sample: same seed, same
    tokens up to float rounding in the logits (so the decoded chunks agree to a bin)."""
    run = tiny_run(dataset, tmp_path / "d", "dfmp")
    window = {"state": np.array([[0.1, 0.05], [0.13, 0.07]], np.float32)}
    eager = InferencePolicy.load(run, device="cpu")
    compiled = InferencePolicy.load(run, device="cpu", compile=True)
    compiled.warm_up()  # what the deploy policy node does before it reports ready
    a = eager.predict(window, generator=torch.Generator().manual_seed(3))
    b = compiled.predict(window, generator=torch.Generator().manual_seed(3))
    width = (np.array(load_config(run)["normalizer"]["action"]["max"]) - load_config(run)["normalizer"]["action"]["min"]) / 16
    assert b.shape == (16, 2) and np.mean(np.abs(a - b) <= width + 1e-6) >= 0.95


def test_frozen_compile_of_bf16_weights_computes_with_each_policys_own_weights(tmp_path, dataset):
    """bf16 weights compile frozen (the weights folded into the compiled code): two loaded policies with
    different weights each give their own eager logits, not the first one's."""
    run = tiny_run(dataset, tmp_path / "d", "dfmp")
    loaded = {k: InferencePolicy.load(run, device="cpu", dtype="bf16", compile=k.startswith("compiled"))
              for k in ("compiled a", "compiled b", "eager a", "eager b")}
    with torch.no_grad():
        for k in ("compiled b", "eager b"):  # before the first call, when the compile happens: b is another net
            for w in loaded[k].policy.net.parameters():
                w.mul_(1.5)
    x = torch.randint(0, loaded["eager a"].policy.vocab_size, (1, loaded["eager a"].policy.num_tokens))
    t, cond = torch.full((1,), 0.4), torch.randn(1, loaded["eager a"].policy.cond_dim)
    with torch.inference_mode():
        out = {k: p.policy.posterior_logits(x, t, cond, p.policy.input_table()) for k, p in loaded.items()}
    for net in ("a", "b"):
        torch.testing.assert_close(out[f"compiled {net}"], out[f"eager {net}"], atol=2e-2, rtol=2e-2)
    assert (out["eager a"] - out["eager b"]).abs().max() > 0.1


def test_fast_path_settings_resolve_per_device_and_cpu(monkeypatch, tmp_path, dataset):
    """``dtype="auto"``: for a large network on a CPU int8 where fbgemm's kernel runs without AMX, bf16 on AMX or where
    only the weight-only int8 kernel runs on a CPU with native bf16; ``compile=None``: on for a CPU."""
    from dfmp.train import inference
    from dfmp.train.networks import int8

    cpu, gpu = torch.device("cpu"), torch.device("cuda")
    assert inference.resolve_compile(None, cpu) and not inference.resolve_compile(None, gpu)
    assert not inference.resolve_compile(False, cpu) and inference.resolve_compile(True, gpu)
    policy = InferencePolicy.load(tiny_run(dataset, tmp_path / "a", "dfmp"), device="cpu").policy
    assert inference.resolve_dtype("auto", policy, cpu) == "fp32"  # tiny: below AUTO_BF16_BYTES on any CPU
    monkeypatch.setattr(inference, "AUTO_BF16_BYTES", 0)
    for fbgemm, amx, native, want in ((True, False, True, "int8"), (True, False, False, "int8"), (True, True, True, "bf16"),
                                      (False, False, True, "bf16"), (False, False, False, "int8")):
        monkeypatch.setattr(int8, "dynamic_available", lambda f=fbgemm: f)
        monkeypatch.setattr(inference, "amx_cpu", lambda a=amx: a)
        monkeypatch.setattr(inference, "native_bf16_cpu", lambda n=native: n)
        assert inference.resolve_dtype("auto", policy, cpu) == want
        assert inference.resolve_dtype("auto", policy, gpu) == "fp32" and inference.resolve_dtype("bf16", policy, cpu) == "bf16"
    with pytest.raises(TrainError, match="dtype must be one of"):
        inference.resolve_dtype("fp16", policy, cpu)
    with pytest.raises(TrainError, match="'int8' runs on a CPU only.*'cuda'"):
        inference.resolve_dtype("int8", policy, gpu)


@pytest.mark.parametrize("compiled", [False, True])
def test_int8_weights_sample_what_fp32_does_up_to_rounding(tmp_path, dataset, compiled):
    """``dtype="int8"``: the state dict is untouched (an int8 copy sits beside each convolution weight), one
    network call stays within the quantization error of fp32, and with the same seed the chunk agrees with the
    fp32 one to a bin nearly everywhere (a token flips only where two logits were within rounding)."""
    run = tiny_run(dataset, tmp_path / "q", "dfmp")
    window = {"state": np.array([[0.1, 0.05], [0.13, 0.07]], np.float32)}
    fp32 = InferencePolicy.load(run, device="cpu")
    int8 = InferencePolicy.load(run, device="cpu", dtype="int8", compile=compiled)
    assert int8.dtype == "int8" and int8.compiled == compiled
    conv = int8.policy.net.down[0][0].blocks[1][0]
    assert conv.int8.qweight.dtype == torch.int8 and conv.weight.dtype == torch.float32
    for k, v in fp32.policy.state_dict().items():
        assert torch.equal(v, int8.policy.state_dict()[k]), k
    int8.warm_up()
    p = fp32.policy
    x = torch.randint(0, p.vocab_size, (1, p.num_tokens), generator=torch.Generator().manual_seed(0))
    t, cond = torch.full((1,), 0.4), torch.randn(1, p.cond_dim, generator=torch.Generator().manual_seed(1))
    with torch.inference_mode():
        want = p.posterior_logits(x, t, cond, p.input_table())
        got = int8.policy.posterior_logits(x, t, cond, int8.policy.input_table())
    err = (got - want).abs().max().item()
    assert 0 < err < 0.05 * want.abs().max().item()   # int8 is not fp32, and not far from it
    a = fp32.predict(window, generator=torch.Generator().manual_seed(3))
    b = int8.predict(window, generator=torch.Generator().manual_seed(3))
    stats = load_config(run)["normalizer"]["action"]
    width = (np.array(stats["max"]) - np.array(stats["min"])) / 16
    assert b.shape == (16, 2) and np.isfinite(b).all() and np.mean(np.abs(a - b) <= width + 1e-6) >= 0.9


def test_sampling_settings_change_on_a_loaded_checkpoint_and_bad_ones_are_refused(tmp_path, dataset):
    policy = InferencePolicy.load(tiny_run(dataset, tmp_path / "s", "dfmp"), device="cpu")
    window = {"state": np.zeros((2, 2), np.float32)}
    policy.set_sampling({"samples": 4, "consensus": 2, "temperature": 0.5})
    assert policy.policy.config["samples"] == 4
    assert policy.predict(window, generator=torch.Generator().manual_seed(0)).shape == (16, 2)
    with pytest.raises(TrainError, match=r"\['vocab_size'\] cannot be changed.*sampling settings: \[.*'consensus'.*'unmask'"):
        policy.set_sampling({"vocab_size": 8})
    with pytest.raises(TrainError, match="consensus <= samples"):
        policy.set_sampling({"consensus": 9})
    with pytest.raises(TrainError, match="bad sampling setting"):
        policy.set_sampling({"samples": "many"})
    assert policy.policy.config["samples"] == 4   # a refused change changes nothing


def test_incompatible_robot_or_action_dimension_is_refused_clearly(tmp_path, dataset):
    run = tiny_run(dataset, tmp_path / "f", "flow")
    policy = InferencePolicy.load(run, device="cpu")
    policy.check_compatible(robot="point2d", action_dim=2, action_space="joint")
    with pytest.raises(TrainError, match="action_dim: checkpoint has 2, asked for 7"):
        policy.check_compatible(robot="point2d", action_dim=7)
    with pytest.raises(TrainError, match="robot: checkpoint has 'point2d', asked for 'ur5'.*action_space"):
        policy.check_compatible(robot="ur5", action_space="ee")
    with pytest.raises(TrainError, match=r"obs_window\['state'\] must be \(2, 2\)"):
        policy.predict({"state": np.zeros((3, 2), np.float32)})
    with pytest.raises(TrainError, match="dtype must be one of"):
        InferencePolicy.load(run, dtype="fp8")
    # a config whose shapes do not match the weights (another action dimension) is refused on load
    config = load_config(run)
    config["shapes"]["action_dim"] = 3
    save_config(run, {k: v for k, v in config.items() if k != "architecture_version"})
    with pytest.raises(CheckpointError, match=r"do not match policy .*shape \(saved vs built\)"):
        InferencePolicy.load(run, device="cpu")
    config["architecture_version"] = 99
    (run / "config.json").write_text(__import__("json").dumps(config))
    with pytest.raises(CheckpointError, match="architecture_version 99"):
        InferencePolicy.load(run)
