"""``dfmp train --minutes``: the step total planned from the measured rate, the deadline, resume, refusals.

The trainer's clock is driven by a fake that advances a set time per optimizer step, so the plan is exact and
no test depends on this machine's speed.
"""

import json
import math

import pytest
from typer.testing import CliRunner

from dfmp.cli import build_app
from dfmp.train import trainer
from dfmp.train.budget import PLAN_MIN_STEPS, StepBudget
from dfmp.train.checkpoint import load_config, load_weights
from dfmp.train.data.synthetic import write_bimodal
from dfmp.train.errors import TrainError
from dfmp.train.trainer import TrainConfig, train


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return str(write_bimodal(tmp_path_factory.mktemp("data") / "bimodal.zarr", episodes=6, length=24))


@pytest.fixture
def fake_clock(monkeypatch):
    """``seconds_per_step(step)`` [s] of fake time per optimizer step (the step count before it); the clock reads 0
    when training starts."""
    state = {"now": 0.0, "per_step": lambda step: 0.5}
    original = trainer._Run.train_step

    def train_step(self):
        loss = original(self)
        state["now"] += state["per_step"](self.step)
        return loss

    monkeypatch.setattr(trainer, "_clock", lambda: state["now"])
    monkeypatch.setattr(trainer._Run, "train_step", train_step)
    return state


def rows(run_dir):
    return [json.loads(r) for r in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_the_plan_is_steps_done_plus_the_mean_rate_times_the_time_left():
    budget = StepBudget(100.0, start_s=0.0)
    assert budget.update(1, 1.0) is None  # the first step (start-up costs) only starts the measurement
    assert budget.update(2, 3.0) == 2 + int(1 / 2.0 * 97.0)  # 1 step in 2 s, 97 s left
    for k in range(3, PLAN_MIN_STEPS + 1):  # from here 1 s a step
        assert budget.update(k, k + 1.0) == k + int((k - 1) / k * (100.0 - k - 1.0)) and not budget.measured
    budget.update(PLAN_MIN_STEPS + 1, PLAN_MIN_STEPS + 2.0)
    assert budget.measured  # 20 steps measured, and past 5 % of the budget
    assert budget.update(60, 99.5) == 60  # half a second left at ~0.6 steps/s: no further step fits
    assert budget.update(61, 101.0) == 61  # past the deadline: the plan is what was done
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="finite number of seconds"):
            StepBudget(bad, 0.0)


def test_a_budget_run_plans_its_steps_and_ends_its_cosine_at_the_budget(tmp_path, dataset, fake_clock):
    out = tmp_path / "run"
    result = train(TrainConfig(dataset=dataset, out=str(out), policy="flow", preset="tiny", minutes=1.0,
                               log_every=10, progress=False))
    # 0.5 s a step, 60 s: the rate measured from step 1 on plans 120 steps, and the run does them all
    assert result.planned_steps == 120 and result.step == 120
    config = load_config(out)
    assert config["step"] == 120 and config["train"]["preset"]["steps"] == 120 and config["train"]["minutes"] == 1.0
    logged = [r for r in rows(out) if "lr" in r]
    assert logged[-1]["step"] == 120 and logged[-1]["lr"] == pytest.approx(0.0, abs=1e-12)  # the cosine's end
    assert max(r["lr"] for r in logged) == pytest.approx(config["train"]["preset"]["lr"], rel=0.05)
    assert rows(out)[-1]["done"] and rows(out)[-1]["planned_steps"] == 120
    # the plan is logged when it is fixed: 20 steps measured after the first, and 5 % of the 60 s gone
    assert [r for r in rows(out) if "budget_minutes" in r] == [{"step": 21, "planned_steps": 120, "budget_minutes": 1.0}]


def test_a_run_that_slows_down_compresses_its_cosine_to_end_at_the_deadline(tmp_path, dataset, fake_clock):
    fake_clock["per_step"] = lambda step: 0.5 if step <= 30 else 2.0  # planned at 2 steps/s, then 0.5 steps/s
    out = tmp_path / "run"
    result = train(TrainConfig(dataset=dataset, out=str(out), policy="flow", preset="tiny", minutes=1.0,
                               log_every=1, progress=False))
    assert [r["planned_steps"] for r in rows(out) if "budget_minutes" in r] == [120]  # the plan as first measured ...
    # ... re-planned as the rate fell: the run ends where the time does, its cosine at zero
    assert result.step == result.planned_steps
    assert 58.0 <= fake_clock["now"] <= 60.0 + 2.0 and 30 < result.step < 60
    logged = [r for r in rows(out) if "lr" in r]
    peak = load_config(out)["train"]["preset"]["lr"]
    assert logged[-1]["step"] == result.step and logged[-1]["lr"] < 0.01 * peak  # the last plan came a step late
    assert load_config(out)["train"]["preset"]["steps"] == result.step


def test_a_step_that_outlasts_the_deadline_ends_the_run_there(tmp_path, dataset, fake_clock):
    fake_clock["per_step"] = lambda step: 0.5 if step < 40 else 30.0  # step 40 ends at 49.5 s, step 41 at 79.5 s
    out = tmp_path / "run"
    result = train(TrainConfig(dataset=dataset, out=str(out), policy="flow", preset="tiny", minutes=1.0,
                               log_every=10, checkpoint_every=100, progress=False))
    assert result.step == result.planned_steps == 41 and result.seconds == 79.5
    _, meta = load_weights(out / "train_state.safetensors")
    assert meta["step"] == 41 and load_config(out)["train"]["preset"]["steps"] == 41  # checkpointed, and done
    with pytest.raises(TrainError, match="already at step 41"):
        train(TrainConfig(dataset=dataset, out=str(out), resume=True, progress=False))


def test_minutes_is_refused_when_it_cannot_plan(tmp_path, dataset):
    base = dict(dataset=dataset, out=str(tmp_path / "run"), policy="flow", preset="tiny")
    for bad in (0, -1.0, math.nan, math.inf):
        with pytest.raises(TrainError, match="--minutes is a wall-clock budget in minutes, a finite number > 0"):
            TrainConfig(minutes=bad, **base)
    for extra, flag in (({"steps": 10}, "--steps"), ({"until": 5}, "--until"), ({"resume": True}, "--resume")):
        with pytest.raises(TrainError, match=f"cannot be combined with {flag}"):
            TrainConfig(minutes=1.0, **base, **extra)


def test_cli_budget_run_says_what_it_planned_and_refuses_a_bad_budget(tmp_path, dataset, fake_clock):
    app = build_app()
    runner = CliRunner()
    ok = runner.invoke(app, ["train", "--dataset", dataset, "--out", str(tmp_path / "r"), "--policy", "flow",
                             "--preset", "tiny", "--minutes", "0.5", "--no-progress"])
    assert ok.exit_code == 0, ok.output
    assert "0.5 min budget: 60 steps planned" in ok.output
    bad = runner.invoke(app, ["train", "--dataset", dataset, "--out", str(tmp_path / "s"), "--minutes", "0.5",
                              "--steps", "10"])
    assert bad.exit_code != 0 and "cannot be combined with --steps" in bad.output and "Traceback" not in bad.output
    bad = runner.invoke(app, ["train", "--dataset", dataset, "--out", str(tmp_path / "s"), "--minutes", "nan"])
    assert bad.exit_code != 0 and "finite number > 0" in bad.output
