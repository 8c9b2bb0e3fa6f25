"""`dfmp eval` / `dfmp deploy` / `dfmp demo` commands: JSON output, clear errors without tracebacks."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from dfmp.cli import build_app

runner = CliRunner()


def test_eval_json(avoid_run):
    res = runner.invoke(build_app(), ["eval", "--checkpoint", str(avoid_run), "--episodes", "1", "--max-steps", "12",
                                      "--seed", "3", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["episodes"] == 1 and out["success_rate"] in (0.0, 1.0) and len(out["ci95"]) == 2
    assert out["switch"] == "prefix" and isinstance(out["modes"], dict)
    res = runner.invoke(build_app(), ["eval", "--checkpoint", str(avoid_run), "--episodes", "1", "--max-steps", "12",
                                      "--seed", "3", "--json", "--compare"])
    assert res.exit_code == 0, res.output
    both = json.loads(res.stdout.strip().splitlines()[-1])
    assert set(both) == {"prefix", "replace"} and both["prefix"]["switch"] == "prefix"
    # the same seeded episodes as the plain run: every figure equal but the wall-clock inference time
    timing = "inference_ms_p50"
    assert {k: v for k, v in both["prefix"].items() if k != timing} == {k: v for k, v in out.items() if k != timing}
    assert both["replace"]["jerk_boundary_rad_s3"] != out["jerk_boundary_rad_s3"]  # another switching, another run
    res = runner.invoke(build_app(), ["eval", "--checkpoint", str(avoid_run), "--episodes", "1", "--max-steps", "12",
                                      "--switch", "ensemble", "--infer-every", "2", "--set", "samples=2", "--json",
                                      "--no-compile", "--dtype", "fp32"])  # the opt-out of the fast path
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout.strip().splitlines()[-1])["switch"] == "ensemble"
    # the switch blend eases the same episode's chunk boundaries (12 ticks: a switch at tick 8)
    res = runner.invoke(build_app(), ["eval", "--checkpoint", str(avoid_run), "--episodes", "1", "--max-steps", "12",
                                      "--seed", "3", "--json", "--blend", "3"])
    assert res.exit_code == 0, res.output
    eased = json.loads(res.stdout.strip().splitlines()[-1])
    assert eased["switch"] == "prefix" and eased["jerk_boundary_rad_s3"] != out["jerk_boundary_rad_s3"]


def test_eval_against_pairs_the_run_with_a_saved_one_episode_by_episode(avoid_run, tmp_path):
    args = ["eval", "--checkpoint", str(avoid_run), "--episodes", "2", "--max-steps", "12", "--seed", "3"]
    res = runner.invoke(build_app(), [*args, "--json"])
    assert res.exit_code == 0, res.output
    saved = json.loads(res.stdout.strip().splitlines()[-1])
    rows = saved["per_episode"]
    assert len(rows) == 2 and len({r["seed"] for r in rows}) == 2
    # the saved run differs from this one in episode 0 only: the difference is +1/2 or -1/2, by its sign
    rows[0]["success"] = not rows[0]["success"]
    (tmp_path / "a.json").write_text(json.dumps(saved))
    res = runner.invoke(build_app(), [*args, "--json", "--against", str(tmp_path / "a.json")])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout.strip().splitlines()[-1])
    mine = out["per_episode"][0]["success"]
    assert out["against"]["difference"] == (0.5 if mine else -0.5)
    assert (out["against"]["only_this"], out["against"]["only_other"]) == ((1, 0) if mine else (0, 1))
    lo, hi = out["against"]["ci95"]
    assert -1 <= lo < out["against"]["difference"] < hi <= 1
    res = runner.invoke(build_app(), [*args, "--against", str(tmp_path / "a.json")])
    assert res.exit_code == 0 and f"against {tmp_path / 'a.json'}: {'+' if mine else '-'}50.0%" in res.output, res.output
    assert "not separated" in res.output
    # other episodes, another kind of file, no file, with --compare: one clear line each
    res = runner.invoke(build_app(), [*args[:-1], "4", "--against", str(tmp_path / "a.json")])
    assert res.exit_code == 2 and "ran other episodes" in res.output and "--seed" in res.output, res.output
    (tmp_path / "b.json").write_text(json.dumps({"prefix": saved}))
    for bad, why in ((tmp_path / "b.json", "has no per_episode rows"), (tmp_path / "nope.json", "no such file")):
        res = runner.invoke(build_app(), [*args, "--against", str(bad)])
        assert res.exit_code == 2 and why in res.output and str(bad) in res.output and "Traceback" not in res.output
    res = runner.invoke(build_app(), [*args, "--compare", "--against", str(tmp_path / "a.json")])
    assert res.exit_code == 2 and "does not combine with --compare" in res.output


def test_errors_are_one_red_line(avoid_run, tmp_path):
    res = runner.invoke(build_app(), ["eval", "--checkpoint", str(tmp_path / "nope"), "--episodes", "1"])
    assert res.exit_code == 2 and "error:" in res.output and "Traceback" not in res.output
    res = runner.invoke(build_app(), ["eval", "--checkpoint", str(avoid_run), "--switch", "blend"])
    assert res.exit_code == 2 and "switch" in res.output
    for cmd in ("eval", "deploy"):
        res = runner.invoke(build_app(), [cmd, "--checkpoint", str(avoid_run), "--blend", "-1"])
        assert res.exit_code == 2 and "--blend" in res.output and "Traceback" not in res.output
    res = runner.invoke(build_app(), ["eval", "--checkpoint", str(avoid_run), "--set", "vocab_size=8"])
    assert res.exit_code == 2 and "cannot be changed" in res.output and "Traceback" not in res.output
    # a checkpoint that needs a task's object state runs only on that sim task: refused before anything starts
    res = runner.invoke(build_app(), ["deploy", "--checkpoint", str(avoid_run), "--sim", "--task", "pick_place"])
    assert res.exit_code == 2 and "observes state/objects (3 values of object state, privileged: sim only), but the sim " \
        "task 'pick_place' publishes 7 object-state values" in res.output, res.output
    res = runner.invoke(build_app(), ["deploy", "--checkpoint", str(avoid_run), "--host", "127.0.0.1"])
    assert res.exit_code == 2 and "which a real robot cannot publish" in res.output, res.output
    # --episodes needs the sim's task monitor; a non-finite sampling setting is refused before anything starts
    res = runner.invoke(build_app(), ["deploy", "--checkpoint", str(avoid_run), "--host", "127.0.0.1", "--episodes", "2"])
    assert res.exit_code == 2 and "--episodes runs live sim episodes" in res.output, res.output
    res = runner.invoke(build_app(), ["deploy", "--checkpoint", str(avoid_run), "--sim", "--task", "avoid", "--set", "temperature=NaN"])
    assert res.exit_code == 2 and "temperature=NaN" in res.output and "finite" in res.output, res.output
    res = runner.invoke(build_app(), ["deploy", "--checkpoint", str(avoid_run), "--robot", "panda", "--sim"])
    assert res.exit_code == 2 and "'ur5', this robot needs 'panda'" in res.output, res.output


def test_help_names_an_example():
    for cmd in ("eval", "deploy", "demo"):
        res = runner.invoke(build_app(), [cmd, "--help"])
        assert res.exit_code == 0 and "Example" in res.output
    import typer

    group = typer.main.get_command(build_app())
    for cmd in ("eval", "deploy"):  # the fast path is the default; its opt-outs are documented (read unwrapped)
        params = {p.name: p for p in group.commands[cmd].params}
        assert params["compile_"].default is None and "--no-compile" in params["compile_"].secondary_opts
        assert params["dtype"].default is None and "fp32 (the exact reference)" in params["dtype"].help
        from dfmp.train.policies.dfmp.policy import DFMPPolicy

        assert all(k in params["set_"].help for k in DFMPPolicy.SAMPLING_KEYS)  # the list is the policy's own


def test_demo_loop_measurement_runs_the_controller_with_async_inference(tiny_policy):
    from dfmp.deploy.demo import DemoConfig, measure_loop
    from dfmp.deploy.errors import DeployError

    m = measure_loop(tiny_policy, seconds=1.0)
    assert m["cycles"] >= 25 and m["inference_ms_p50"] > 0
    assert 0 <= m["jitter_p50_ms"] <= m["jitter_p99_ms"]
    with pytest.raises(DeployError, match="episodes >= 2"):
        DemoConfig(episodes=1)


def test_demo_refuses_to_reuse_a_run_trained_with_other_settings(tmp_path):
    import json

    from dfmp.deploy.demo import DemoConfig, train_policy
    from dfmp.deploy.errors import DeployError

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"step": 3000, "policy_config": {"loss": "ce"}}))
    with pytest.raises(DeployError, match="trained with .*'label_sigma': 0.0.* remove"):
        train_policy(DemoConfig(out=tmp_path), tmp_path / "data" / "dataset.zarr")


def test_demo_action_space_is_checked_and_a_dataset_of_the_other_is_not_reused(tmp_path):
    from dfmp.deploy.demo import DemoConfig, collect
    from dfmp.deploy.errors import DeployError
    from dfmp.train.data.replay import ReplayBuffer, write_replay

    res = runner.invoke(build_app(), ["demo", "--action-space", "nope", "--out", str(tmp_path / "a")])
    assert res.exit_code == 2 and "action space must be joint or ee, got 'nope'" in res.output
    res = runner.invoke(build_app(), ["demo", "--vision", "--action-space", "ee", "--out", str(tmp_path / "b")])
    assert res.exit_code == 2 and "drop --action-space" in res.output
    data = {"state": np.zeros((4, 2), np.float32), "action": np.zeros((4, 3), np.float32)}
    write_replay(tmp_path / "c" / "data" / "dataset.zarr", ReplayBuffer(data, np.array([4]), {"robot": "ur5", "action_space": "joint"}))
    with pytest.raises(DeployError, match="holds joint actions, the demo asks for ee"):
        collect(DemoConfig(out=tmp_path / "c", action_space="ee"))
