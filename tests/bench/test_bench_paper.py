"""``dfmp bench paper --tiny`` end to end: every section of the Markdown is filled from a real run
(collected data, trained checkpoints, lock-step evaluations, timed inference, a real benchmark
subprocess), the figures exist, and a second run reuses the cache."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from dfmp.bench.paper.config import PROFILES, PaperConfig, get_profile
from dfmp.bench.paper.errors import PaperBenchError
from dfmp.bench.paper.result import StudyResult, Table
from dfmp.bench.paper.study import STUDIES, select
from dfmp.bench.paper.systems import meets

SECTIONS = ("tokenizers", "multimodality", "success", "convergence", "speed", "systems", "vision", "ablation", "continuation")


def test_profiles_validate_and_name_their_command():
    assert set(PROFILES) == {"tiny", "quick", "rank", "full"}
    assert get_profile("quick").command() == "dfmp bench paper --quick"
    rank = get_profile("rank")  # a profile that can rank: 50 episodes per figure, baselines at DFMP's wall time
    assert rank.command() == "dfmp bench paper --rank" and rank.trials >= 50 and rank.ablation_trials >= 50
    assert rank.rollouts >= 50 and rank.steps_of("dfmp") == rank.steps and rank.steps_of("imle") < rank.steps
    assert get_profile("full").command() == "dfmp bench paper"
    assert get_profile("quick").checkpoint_steps()[-1] == get_profile("quick").steps
    with pytest.raises(PaperBenchError, match="available: tiny, quick, rank, full"):
        get_profile("huge")
    with pytest.raises(PaperBenchError, match="checkpoints"):
        PaperConfig(profile="x", steps=2, checkpoints=3)
    with pytest.raises(PaperBenchError, match="policies must start with 'dfmp'"):
        PaperConfig(profile="x", policies=("flow", "dfmp"))


def test_registry_holds_the_nine_studies_and_refuses_unknown_names():
    assert sorted(STUDIES) == sorted(SECTIONS)
    assert [s.section for s in select(None)] != sorted(s.section for s in select(None))  # cheap studies run first
    with pytest.raises(PaperBenchError, match="unknown paper study 'nope'"):
        select(["nope"])


def test_target_parser():
    assert meets(14.0, "≤ 20 µs") is True
    assert meets(25.0, "<= 20 us") is False
    assert meets(30.0, ">= 25x") is True
    assert meets(0.0, "0") is True and meets(1.0, "0") is False
    assert meets(3.0, "") is None
    assert meets(498.7, "500") is True and meets(29.39, "30") is False and meets(270.0, "273") is False


def test_study_result_round_trips_and_checks_rows():
    r = StudyResult("x", "X", "c", tables=(Table("t", ("a", "b"), (("1", "2"),)),), data={"k": [1]})
    assert StudyResult.from_json(json.loads(json.dumps(r.to_json()))) == r
    with pytest.raises(PaperBenchError, match="do not have 2 cells"):
        Table("t", ("a", "b"), (("1",),))


def _number_cells(md: str, section: str) -> list[str]:
    body = md.split(f"## {SECTIONS.index(section) + 1}. ")[1].split("\n## ")[0]
    rows = [ln for ln in body.splitlines() if ln.startswith("| ") and not ln.startswith("| ---")]
    return [c for ln in rows[1:] for c in ln.strip("|").split("|") if re.search(r"\d", c)]


def test_tiny_run_fills_every_section(tmp_path: Path):
    from typer.testing import CliRunner

    from dfmp.cli import build_app

    app = build_app()

    out = tmp_path / "BENCHMARKS.md"
    args = ["bench", "paper", "--tiny", "--out", str(out), "--root", str(tmp_path / "runs")]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    md = out.read_text()
    assert "TINY run" in md and "not evidence" in md
    assert "| dfmp-T1 |" in md  # the DFMP checkpoint again at temperature 1 in the multimodality table
    assert "Not run yet" not in md
    for i, name in enumerate(SECTIONS, 1):
        assert f"## {i}. " in md
        assert len(_number_cells(md, name)) >= 4, f"section {name} has no numeric table"
    assert "<sub>Produced by `dfmp bench paper --tiny`" in md and "seeds:" in md and "hardware:" in md
    for png in re.findall(r"\]\((docs/bench/[^)]+\.png)\)", md):
        assert (tmp_path / png).stat().st_size > 1000
    assert len(re.findall(r"\]\((docs/bench/[^)]+\.png)\)", md)) == 7
    cache = tmp_path / "runs" / "tiny"
    # real artifacts behind the numbers: datasets, checkpoints per step, evaluations, systems JSON
    assert (cache / "data" / "pick_place" / "dataset.zarr").exists()
    steps = sorted(p.name for p in (cache / "runs" / "avoid").glob("dfmp-[0-9a-f]*/step_*"))
    assert steps == ["step_000001", "step_000002"]
    # DFMP runs use the demo's settings; label smoothing only where the tokenizer has ordinal bins
    pc = {p.parent.parent.name.rsplit("-", 1)[0]: json.loads(p.read_text())["policy_config"]
          for p in (cache / "runs" / "pick_place").glob("dfmp*/step_000002/config.json")}
    assert {"dfmp", "dfmp-quantile8", "dfmp-kdtree8"} <= set(pc)
    assert (pc["dfmp"]["loss"], pc["dfmp"]["label_sigma"], pc["dfmp"]["temperature"], pc["dfmp"]["samples"]) == ("ce", 1.0, 1.0, 1)
    assert pc["dfmp-quantile8"]["label_sigma"] == 1.0 and pc["dfmp-kdtree8"]["label_sigma"] == 0.0
    # the ablation trains its levers as runs of their own and samples them as asked; the continuation study's
    # cells ran with the latency and the chunk switching they name
    assert "| dct, mask, confidence, T 1 |" in md and "| bin, mask, confidence, T 1 |" in md
    dct = json.loads(next((cache / "runs" / "avoid").glob("dfmp-tokenizerdct-sourcemask-*/step_000002/config.json")).read_text())
    assert (dct["policy_config"]["tokenizer"], dct["policy_config"]["source"]) == ("dct", "mask")
    cell = json.loads(next((cache / "runs" / "pick_place").glob("flow-*/step_*/eval-*-lat6-prefix.json")).read_text())
    assert (cell["switch"], cell["latency_steps"]) == ("prefix", 6)
    cell = json.loads(next((cache / "runs" / "avoid").glob("dfmp-sourcemask-prefix_train0.5-*/step_*/eval-*-lat6-prefix.json")).read_text())
    assert (cell["switch"], cell["latency_steps"]) == ("prefix", 6)
    assert "| dfmp prefix-trained, prefix (inpainting) | 6 |" in md
    cell = json.loads(next((cache / "runs" / "pick_place").glob("flow-*/step_*/eval-*-lat6-replace-blend4.json")).read_text())
    assert (cell["switch"], cell["latency_steps"]) == ("replace", 6)  # the blend is in the name, the switch in the result
    assert "| flow replace + blend 4 | 6 |" in md and "| dfmp prefix-trained, prefix + blend 4 | 6 |" in md
    evals = list(cache.glob("runs/*/*/step_*/eval-*.json"))
    assert len(evals) >= 16
    assert all(json.loads(e.read_text())["episodes"] == 1 for e in evals)
    speed = json.loads((cache / "studies" / "result-speed.json").read_text())["data"]["latency_ms"]["cpu"]
    assert set(speed) >= {"dfmp", "flow", "diffusion", "imle"} and speed["diffusion"] > speed["dfmp"] > 0
    # a second run of one study reuses the cache and keeps the other sections
    res = CliRunner().invoke(app, [*args, "--only", "convergence"])
    assert res.exit_code == 0, res.output
    md2 = out.read_text()
    assert "Not run yet" not in md2 and "training " not in res.output


def test_cli_refuses_bad_input_without_traceback(tmp_path: Path):
    from typer.testing import CliRunner

    from dfmp.cli import build_app

    app = build_app()

    res = CliRunner().invoke(app, ["bench", "paper", "--tiny", "--only", "nope", "--root", str(tmp_path)])
    assert res.exit_code == 2 and "unknown paper study" in res.output and "Traceback" not in res.output
    res = CliRunner().invoke(app, ["bench", "paper", "--tiny", "--quick"])
    assert res.exit_code == 2 and "choose one" in res.output
    res = CliRunner().invoke(app, ["bench", "paper", "--tiny", "--device", "bogus", "--root", str(tmp_path)])
    assert res.exit_code == 2 and "unknown torch device 'bogus'" in res.output and "Traceback" not in res.output


def test_a_profile_borrows_the_studies_it_has_not_run_from_another_profiles_cache(tmp_path: Path):
    """``--quick`` and ``--rank --only ...`` write one BENCHMARKS.md: a section the quick cache lacks comes from
    the rank cache under the same root and says so; tiny never borrows."""
    from dfmp.bench.paper.report import render
    from dfmp.bench.paper.result import Provenance
    from dfmp.bench.paper.runner import merged_results
    from dfmp.bench.paper.study import studies_in_section_order

    def store(profile: str, name: str, finding: str) -> None:
        r = StudyResult(name, "T", "c", tables=(Table("t", ("a",), (("1",),)),), findings=(finding,),
                        provenance=Provenance(f"dfmp bench paper --{profile} --only {name}", "s", "e", "hw", 60.0))
        path = tmp_path / profile / "studies" / f"result-{name}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(r.to_json()))

    store("quick", "vision", "quick vision")
    store("rank", "ablation", "rank ablation")
    store("rank", "vision", "rank vision")  # the quick profile's own vision result wins
    store("tiny", "continuation", "tiny continuation")
    quick = get_profile("quick").replace(root=tmp_path)
    results, origin = merged_results(quick)
    assert origin == {"vision": "quick", "ablation": "rank"} and results["vision"].findings == ("quick vision",)
    md = render(quick, studies_in_section_order(), results, tmp_path / "B.md", 0.0, "now", origin)
    assert "From the `rank` profile" in md and "rank ablation" in md and "tiny continuation" not in md
    assert "Sections 8 (ablation) come from other profiles' caches" in md
    assert merged_results(get_profile("tiny").replace(root=tmp_path))[1] == {"continuation": "tiny"}


def test_a_runs_digest_leaves_out_its_sampling_settings(tmp_path: Path):
    """A sampling-only change (DFMP's temperature, decode) names the same trained run and is applied at evaluation;
    a training key names another run."""
    from dfmp.bench.paper.workspace import Checkpoint, Workspace, run_digest

    cfg = get_profile("tiny").replace(root=tmp_path)
    ws = Workspace(cfg, tmp_path / "fig")
    hot = ws._spec("avoid", "dfmp", "bin", 8, None, None, {"temperature": 1.0, "decode_window": 2})
    cold = ws._spec("avoid", "dfmp", "bin", 8, None, None, {"temperature": 0.3})
    assert hot["sampling"]["temperature"] == 1.0 and "temperature" not in hot["overrides"]
    assert hot["overrides"]["source"] == cold["overrides"]["source"]
    assert run_digest(hot) == run_digest(cold)
    assert run_digest(ws._spec("avoid", "dfmp", "bin", 8, None, None, {"label_sigma": 2.0})) != run_digest(cold)
    assert "sampling" not in ws._spec("avoid", "flow", None, None, None, None)
    ck = Checkpoint(1, tmp_path, tuple(sorted(hot["sampling"].items())))
    assert ck.sampling_with({"decode_window": 0}) == {**hot["sampling"], "decode_window": 0}
    assert Checkpoint(1, tmp_path).sampling_with(None) is None


def test_a_run_resumes_after_its_sampling_settings_changed(tmp_path: Path):
    """A run trained in slices keeps training when the profile's DFMP sampling changed between slices (the trainer
    refuses a resume that asks for other policy keys; sampling keys do not change the weights)."""
    from dfmp.bench.paper.workspace import Workspace

    cold = get_profile("tiny").replace(root=tmp_path, dfmp=(("loss", "ce"), ("temperature", 0.3)))
    hot = cold.replace(dfmp=(("loss", "ce"), ("temperature", 1.0)))
    a, b = Workspace(cold, tmp_path / "fig"), Workspace(hot, tmp_path / "fig")
    spec_a, spec_b = (ws._spec("avoid", "dfmp", "bin", 16, None, None) for ws in (a, b))
    home = tmp_path / "run"
    a._train_slice(spec_a, home, 1, "dfmp")
    b._train_slice(spec_b, home, 2, "dfmp")  # a resume: refused before the sampling keys were left out of it
    saved = json.loads((home / "train" / "config.json").read_text())
    assert saved["step"] == 2 and saved["policy_config"]["temperature"] == 0.3  # the run keeps what it was saved with


def test_continuation_findings_state_each_dfmp_prefix_schemes_drop_and_rank_the_jerk():
    from dfmp.bench.paper.continuation import SCHEMES, TARGET_LATENCY, findings

    def cell(pp: int, av: int, jerk: float) -> dict:
        return {"pick_place": {"successes": pp, "episodes": 50, "jerk_boundary_rad_s3": jerk},
                "avoid": {"successes": av, "episodes": 50, "jerk_boundary_rad_s3": 1.0}}

    labels = [s.label for s in SCHEMES]
    data = {label: {0: cell(30, 40, 9000.0), TARGET_LATENCY: cell(20 + i, 30, 1000.0 * (i + 1))}
            for i, label in enumerate(labels)}
    data["dfmp prefix-trained, prefix (inpainting)"][TARGET_LATENCY] = cell(33, 48, 500.0)
    out = findings(data)
    assert out[0].startswith("dfmp prefix (inpainting) at 6 ticks") and "pick_place 40 % vs 60 % (-20 points)" in out[0]
    assert out[1].startswith("dfmp prefix-trained, prefix (inpainting) at 6 ticks") and "avoid 96 % vs 80 % (+16 points)" in out[1]
    # one line per DFMP prefix scheme (blended or not), then the jerk ranking and the mean success
    assert [line.split(" at 6 ticks")[0] for line in out[:-2]] == [s.label for s in SCHEMES if s.switch == "prefix" and s.setting != "flow"]
    assert out[-2].startswith("Boundary jerk at 6 ticks (pick_place, rad/s³), lowest first: dfmp prefix-trained, prefix (inpainting) 500")
    assert "best dfmp prefix-trained, prefix (inpainting) (81 %)" in out[-1]
    assert findings({}) == []


def test_a_switch_counts_at_3_cm_and_as_wide_only_once_the_arm_had_committed_to_a_side():
    import numpy as np

    from dfmp.bench.paper.multimodality import WIDE_SWITCH_Y_M, mode_summary, switched_sides
    from dfmp.sim.tasks.avoid import OBSTACLE_XY_M

    x = np.linspace(0.30, 0.44, 8)  # all before the pillar
    dither = np.stack([x, [-0.024, -0.035, -0.02, 0.03, 0.08, 0.12, 0.13, 0.14]], axis=1)  # 1 cm right, then left
    swing = np.stack([x, [-0.024, -0.08, -0.12, -0.05, 0.04, 0.10, 0.12, 0.13]], axis=1)  # 12 cm right, then left
    past = np.stack([np.linspace(0.30, OBSTACLE_XY_M[0] + 0.1, 8), [-0.02, -0.12, -0.12, -0.12, 0.1, 0.12, 0.12, 0.12]], axis=1)
    assert switched_sides(dither.tolist()) and not switched_sides(dither.tolist(), WIDE_SWITCH_Y_M)
    assert switched_sides(swing.tolist()) and switched_sides(swing.tolist(), WIDE_SWITCH_Y_M)
    assert not switched_sides(past.tolist(), WIDE_SWITCH_Y_M)  # the left turn came after the pillar's x
    s = mode_summary({"sides": ["left", "left", "right"], "outcomes": ["left", "left", "failed"],
                      "paths": [dither.tolist(), swing.tolist(), past.tolist()]})
    assert (s["switched"], s["switched_wide"], s["successes"]) == (2, 1, 2)


def test_min_p_0_is_left_out_of_a_cached_evaluations_name_and_every_dfmp_row_names_its_min_p():
    """Evaluations cached before min-p sampling existed ran with min_p 0: their names stay valid for a row that asks
    for 0, while the default (min_p 0.1, from the demo's settings) is a new name; so every DFMP row names min_p."""
    from dfmp.bench.paper import ablation
    from dfmp.bench.paper.workspace import run_tag
    from dfmp.deploy.demo import DemoConfig, sampling, vision_config
    from dfmp.train.policies.dfmp.defaults import DEFAULTS

    assert run_tag({"temperature": 1.0, "min_p": 0.0}) == "-temperature1.0"
    assert run_tag({"temperature": 1.0, "min_p": 0.1}, 6, "prefix") == "-min_p0.1-temperature1.0-lat6-prefix"
    assert run_tag({"temperature": 1.0}, 6, "prefix", 4) == "-temperature1.0-lat6-prefix-blend4"  # without: as before
    assert DemoConfig().min_p == DEFAULTS["min_p"] == ablation.DEFAULT_MIN_P > 0
    assert sampling(DemoConfig())["min_p"] == DEFAULTS["min_p"] and sampling(vision_config())["min_p"] == 0.0
    assert ("min_p", DEFAULTS["min_p"]) in get_profile("rank").dfmp
    dfmp_rows = [s for s in ablation.SETTINGS if s.policy == "dfmp"]
    assert all("min_p" in dict(s.sampling) and "decode_window" in dict(s.sampling) for s in dfmp_rows)
    default = next(s for s in dfmp_rows if s.label == ablation.DEFAULT_LABEL)
    assert dict(default.sampling)["min_p"] == DEFAULTS["min_p"] and "(default)" in default.label
    # the same for decode_smooth: 0 is what every evaluation cached before it ran with, every DFMP row names it
    assert run_tag({"temperature": 1.0, "decode_smooth": 0.0}) == "-temperature1.0"
    assert all("decode_smooth" in dict(s.sampling) for s in dfmp_rows)
    assert dict(default.sampling)["decode_smooth"] == DEFAULTS["decode_smooth"] == DemoConfig().decode_smooth > 0
    assert sampling(DemoConfig())["decode_smooth"] == DEFAULTS["decode_smooth"] and sampling(vision_config())["decode_smooth"] == 0
    assert ("decode_smooth", DEFAULTS["decode_smooth"]) in get_profile("rank").dfmp
    assert len({s.label for s in ablation.SETTINGS}) == len(ablation.SETTINGS)


def test_the_continuation_study_trains_its_runs_and_measures_only_the_rows_its_schemes_read():
    from dfmp.bench.paper import continuation
    from dfmp.bench.paper.runner import training_jobs

    cfg = get_profile("rank")
    jobs = training_jobs(cfg, "continuation")
    runs = [j for j in jobs if j.continuation is None]
    need = {s.setting for s in continuation.schemes(cfg)}
    assert runs and all(j.ablation and set(j.ablation) <= need for j in runs)
    assert {label for j in runs for label in j.ablation} == need
    assert len([j for j in jobs if j.continuation is not None]) == len(continuation.schemes(cfg)) * len(continuation.LATENCIES)
