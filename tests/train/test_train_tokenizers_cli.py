"""``dfmp tokenizers compare`` end to end on a small synthetic zarr dataset: JSON shape, the MSE
it reports against a direct computation, the plot, and clean errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from dfmp.cli import build_app
from dfmp.train.data.synthetic import write_bimodal
from dfmp.train.tokenizers.compare import action_chunks, reconstruction_mse


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_bimodal(tmp_path_factory.mktemp("tok") / "bimodal.zarr", episodes=8, length=24)


def test_action_chunks_are_normalized_training_windows(dataset):
    chunks = action_chunks(dataset, horizon=16)
    # T_o = T_a = 1: starts run from each episode's start to end - T_p, 24 - 16 + 1 = 9 per episode.
    assert chunks.shape == (8 * 9, 16, 2)
    assert chunks.min() >= -1 - 1e-6 and chunks.max() <= 1 + 1e-6
    assert np.isclose(chunks[..., 0].min(), -1, atol=0.05) and np.isclose(chunks[..., 0].max(), 1, atol=0.05)
    assert len(action_chunks(dataset, horizon=16, max_chunks=10)) == 10


def test_compare_prints_json_and_writes_a_plot(dataset, tmp_path):
    plot = tmp_path / "cmp.png"
    args = ["tokenizers", "compare", "--dataset", str(dataset), "--vocab", "4,16,128", "--only",
            "bin,quantile,kdtree,chunkvq", "--vq-steps", "20", "--json", "--plot", str(plot)]
    res = CliRunner().invoke(build_app(), args)
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout.strip().splitlines()[-1])
    assert set(data) == {"bin", "quantile", "kdtree", "chunkvq"}
    assert all(set(row) == {"4", "16", "128"} for row in data.values())
    assert data["chunkvq"]["128"] is None  # 72 chunks cannot support 128 whole-chunk codes
    assert data["bin"]["16"] < data["bin"]["4"] and data["kdtree"]["128"] < data["kdtree"]["4"]
    direct = reconstruction_mse("quantile", 16, action_chunks(dataset, horizon=16))
    assert data["quantile"]["16"] == pytest.approx(direct, rel=1e-6)
    assert plot.stat().st_size > 1000 and plot.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--dataset", "/nonexistent.zarr"], "does not exist"),
        (["--vocab", "16,abc"], "comma-separated integers"),
        (["--only", "bin,nope"], "unknown tokenizers"),
        (["--horizon", "200"], "long enough"),
    ],
)
def test_compare_reports_user_mistakes_without_a_traceback(dataset, args, message):
    full = ["tokenizers", "compare", "--dataset", str(dataset), *args]
    res = CliRunner().invoke(build_app(), full)
    assert res.exit_code == 2
    text = " ".join(res.output.split())  # rich wraps long lines
    assert message in text
    assert "Traceback" not in text
