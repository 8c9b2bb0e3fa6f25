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


def test_the_plan_is_steps_done_plus_the_measured_rate_times_the_time_left():
    budget = StepBudget(100.0, start_s=0.0)
    assert budget.update(1, 1.0) is None  # the first step (start-up costs) only starts the measurement
    assert budget.update(2, 3.0) == 2 + int(1 / 2.0 * 97.0)  # 1 step in 2 s, 97 s left
    plans = [budget.update(k, 3.0 + (k - 2) * 1.0) for k in range(3, PLAN_MIN_STEPS + 5)]
    assert budget.fixed and budget.planned == plans[-1]
    assert budget.update(1000, 99.0) == plans[-1]  # fixed: a later rate no longer moves the schedule
    assert not budget.expired(99.9) and budget.expired(100.0)
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="finite number of seconds"):
            StepBudget(bad, 0.0)


def test_a_budget_run_plans_its_steps_and_ends_its_cosine_at_the_budget(tmp_path, dataset, fake_clock):
    out = tmp_path / "run"
    result = train(TrainConfig(dataset=dataset, out=str(out), policy="flow", preset="tiny", minutes=1.0,
                               log_every=10, progress=False))
    # 0.5 s a step, 60 s: the rate measured from step 1 on plans 120 steps, and the run does them all
    assert result.planned_steps == 120 and result.step == 120 and not result.budget_reached
    config = load_config(out)
    assert config["step"] == 120 and config["train"]["preset"]["steps"] == 120 and config["train"]["minutes"] == 1.0
    logged = [r for r in rows(out) if "lr" in r]
    assert logged[-1]["step"] == 120 and logged[-1]["lr"] == pytest.approx(0.0, abs=1e-12)  # the cosine's end
    assert max(r["lr"] for r in logged) == pytest.approx(config["train"]["preset"]["lr"], rel=0.05)
    assert rows(out)[-1]["done"] and rows(out)[-1]["planned_steps"] == 120
    # the plan is logged when it is fixed: 20 steps measured after the first, and 5 % of the 60 s gone
    assert [r for r in rows(out) if "budget_minutes" in r] == [{"step": 21, "planned_steps": 120, "budget_minutes": 1.0}]


def test_a_run_that_slows_down_stops_at_the_deadline_and_resumes_to_its_plan(tmp_path, dataset, fake_clock):
    fake_clock["per_step"] = lambda step: 0.5 if step <= 30 else 2.0  # the rate is measured fast, then drops
    out = tmp_path / "run"
    result = train(TrainConfig(dataset=dataset, out=str(out), policy="flow", preset="tiny", minutes=1.0,
                               log_every=10, checkpoint_every=100, progress=False))
    # 30 steps in 15 s, then 2 s a step: the 60 s pass at step 53, well short of the 120 planned
    assert result.budget_reached and result.planned_steps == 120 and result.step == 53
    _, meta = load_weights(out / "train_state.safetensors")
    assert meta["step"] == 53  # checkpointed where the deadline stopped it
    assert rows(out)[-1] == {"step": 53, "budget_reached": True, "planned_steps": 120}
    assert load_config(out)["train"]["preset"]["steps"] == 120
    resumed = train(TrainConfig(dataset=dataset, out=str(out), resume=True, progress=False))
    assert resumed.step == 120 and not resumed.budget_reached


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
