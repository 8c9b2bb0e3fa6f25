"""`dfmp eval`, `dfmp deploy`, `dfmp demo` (registered via the `dfmp.commands` entry point).

Examples::

    dfmp eval --checkpoint runs/demo/run --episodes 50 --seed 0 --json
    dfmp eval --checkpoint runs/demo/run --episodes 20 --switch replace --latency-steps 2 --video runs/demo/videos
    dfmp deploy --robot ur5 --sim --task avoid --checkpoint runs/reach --duration 30
    dfmp deploy --robot ur5 --sim --task avoid --checkpoint runs/reach --view      (then Foxglove: ws://127.0.0.1:8765)
    dfmp demo

Heavy libraries (torch, mujoco) are imported inside the command bodies, so `dfmp --help` stays fast.
"""

from __future__ import annotations

import json
import time
from contextlib import ExitStack
from pathlib import Path

import typer

from dfmp.cli import fail, parse_settings
from dfmp.errors import DfmpError
from dfmp.train.policies.dfmp.defaults import SAMPLING_KEYS as DFMP_SAMPLING_KEYS

DTYPE_HELP = ("U-Net weights: auto (default: for a paper-size network on a CPU, int8 weights where fbgemm runs and "
              "the CPU has no AMX, bf16 GEMMs on AMX; fp32 otherwise), fp32 (the exact reference), bf16, or int8 "
              "(int8 weights and GEMM inputs, fbgemm; CPU only).")
COMPILE_HELP = ("torch.compile the U-Net (default: on for a CPU device, off on a GPU; --no-compile for eager): "
                "faster chunks after a warm-up of seconds to minutes.")
SWITCH_HELP = ("Chunk switching: auto (default: prefix for a policy that can continue a plan, DFMP; else replace), "
               "prefix (DFMP inpainting), replace, or ensemble (ACT temporal ensembling).")
SET_HELP = ("Sampling setting of the checkpoint's policy, KEY=JSON, repeatable (DFMP: "
            + ", ".join(sorted(DFMP_SAMPLING_KEYS)) + "; e.g. --set samples=16).")
BLEND_HELP = ("Ease each chunk switch over this many control steps: the command continues the executed motion and "
              "hands over to the new chunk on a cosine ramp (smoother boundaries, a new plan takes full effect this "
              "much later); 0 = switch at once. Not used by --switch ensemble.")


def _load_checked(checkpoint: Path, device: str | None, dtype: str | None, compile_: bool | None = False):
    """Load a run folder for inference after refusing what would fail later, or inside a child process:
    a missing, cut or untrained checkpoint, a bad device or dtype. ``dtype`` None: the fast path's
    (:data:`~dfmp.train.inference.FAST_DTYPE`); ``compile_`` None: :func:`~dfmp.train.inference.resolve_compile`.
    Raises DfmpError."""
    from dfmp.train import checkpoint as ckpt
    from dfmp.train.inference import FAST_DTYPE, InferencePolicy

    ckpt.check_trained(checkpoint, ckpt.load_config(checkpoint))
    return InferencePolicy.load(checkpoint, device=device, dtype=dtype or FAST_DTYPE, compile=compile_)


def _check_finite(name: str, value: float, low: float, high: float = float("inf")) -> None:
    import math

    if not (math.isfinite(value) and low < value <= high):
        raise DfmpError(f"{name} must be a finite number > {low:g}" + ("" if math.isinf(high) else f" and <= {high:g}")
                        + f", got {value!r}")


def eval_cmd(
    checkpoint: Path = typer.Option(..., "--checkpoint", "-c", help="Run folder (config.json + model.safetensors)."),
    episodes: int = typer.Option(50, "--episodes", "-n", min=1, help="Episodes to run."),
    seed: int = typer.Option(0, "--seed", help="Master seed: same seed, same result."),
    task: str = typer.Option(None, "--task", help="Sim task (default: the checkpoint's)."),
    robot: str = typer.Option(None, "--robot", help="Robot (default: the checkpoint's)."),
    switch: str = typer.Option("auto", "--switch", help=SWITCH_HELP),
    latency_steps: int = typer.Option(0, "--latency-steps", min=0, help="Simulated inference latency \\[control steps]."),
    blend: int = typer.Option(0, "--blend", min=0, help=BLEND_HELP),
    max_steps: int = typer.Option(None, "--max-steps", help="Control steps per episode (default: the task's)."),
    flow_steps: int = typer.Option(None, "--flow-steps", help="Sampler steps (default: the checkpoint's)."),
    robot_path: bool = typer.Option(False, "--robot-path", help="Drive the sim arm through the robot node's safety "
                                    "layer and jerk-limited interpolator, as dfmp collect --fast records and a live "
                                    "dfmp deploy --sim drives it (default: each target straight to the actuators)."),
    infer_every: int = typer.Option(None, "--infer-every", min=1, help="Control steps between inferences (default: the checkpoint's T_a; "
                                    "fewer give --switch ensemble more chunks to average)."),
    as_json: bool = typer.Option(False, "--json", help='Print {"success_rate", "episodes", "ci95", "modes", ...} only.'),
    compare: bool = typer.Option(False, "--compare", help="Run the same episodes with prefix and with replace switching "
                                 "(replace and ensemble for a policy without prefix support): success and boundary jerk."),
    against: Path = typer.Option(None, "--against", help="A saved dfmp eval --json output of another checkpoint or "
                                 "setting on the same --episodes and --seed: also print this run's success minus "
                                 "that one's, paired episode by episode, with its 95% interval (a paired interval "
                                 "can separate two runs whose own intervals overlap)."),
    video: Path = typer.Option(None, "--video", help="Write mp4s of the first episodes to this folder."),
    device: str = typer.Option("cpu", "--device", help="torch device for inference (cpu, cuda)."),
    threads: int = typer.Option(1, "--threads", help="torch CPU threads (batch-1 inference: 1 is fastest on a busy CPU)."),
    dtype: str | None = typer.Option(None, "--dtype", show_default=False, help=DTYPE_HELP),
    compile_: bool | None = typer.Option(None, "--compile/--no-compile", show_default=False, help=COMPILE_HELP + " Done before the first episode."),
    set_: list[str] = typer.Option(None, "--set", help=SET_HELP),
) -> None:
    """Evaluate a checkpoint lock-step on its sim task: success rate with a Wilson 95% interval.

    Example: [bold]dfmp eval --checkpoint runs/demo/run --episodes 50 --seed 0 --json > a.json[/bold], then
    [bold]dfmp eval --checkpoint runs/other --episodes 50 --seed 0 --against a.json[/bold]
    """
    from rich.progress import Progress

    from dfmp.log import make_console

    console = make_console(stderr=True)
    try:
        import torch

        from dfmp.deploy.eval import EvalConfig, evaluate, paired_against, read_outcomes

        if against is not None and compare:
            raise DfmpError("--against pairs one evaluation with a saved one; it does not combine with --compare")
        other = read_outcomes(against) if against is not None else None  # a bad file fails before the episodes run
        if threads:
            torch.set_num_threads(threads)
        cfg = EvalConfig(task=task, robot=robot, episodes=episodes, seed=seed, latency_steps=latency_steps,
                         switch=switch, max_steps=max_steps, video_dir=video, flow_steps=flow_steps,
                         infer_every=infer_every, robot_path=robot_path, blend_steps=blend)
        if threads < 1:
            raise DfmpError(f"--threads must be >= 1, got {threads}")
        policy = _load_checked(checkpoint, device, dtype, compile_)
        policy.set_sampling(parse_settings(set_))
        with Progress(console=console, transient=True, disable=as_json) as bar:
            tid = bar.add_task("evaluating", total=episodes * (2 if compare else 1))
            done = [0]

            def step(i: int, n: int) -> None:
                bar.update(tid, completed=done[0] + i)
                if i == n:
                    done[0] += n

            if compare:
                from dfmp.deploy.eval import compare_switching

                both = compare_switching(policy, cfg, progress=step)
            else:
                res = evaluate(policy, cfg, progress=step)
                paired = paired_against(res, other, str(against)) if other is not None else None
    except DfmpError as e:
        raise fail(e) from None
    if compare:
        if as_json:
            typer.echo(json.dumps({m: r.to_json() for m, r in both.items()}))
            return
        for m, r in both.items():
            typer.echo(f"{m:>8}: success {r.success_rate:.1%} (95% CI {r.ci95[0]:.1%} – {r.ci95[1]:.1%}), jerk at "
                       f"chunk boundaries {r.jerk_boundary:.1f} rad/s³ (interior {r.jerk_interior:.1f})")
        return
    if as_json:
        typer.echo(json.dumps({**res.to_json(), **({"against": {"file": str(against), **paired}} if paired else {})}))
        return
    lo, hi = res.ci95
    typer.echo(f"success {res.success_rate:.1%} over {res.episodes} episodes (95% CI {lo:.1%} – {hi:.1%})")
    if res.modes:
        typer.echo("modes: " + ", ".join(f"{k} {v}" for k, v in sorted(res.modes.items())))
    failed_at = res.failed_at()
    if failed_at:
        typer.echo("failed episodes by the furthest stage reached: " + ", ".join(f"{k} {v}" for k, v in failed_at.items()))
    typer.echo(f"jerk at chunk boundaries {res.jerk_boundary:.1f} rad/s³ (interior {res.jerk_interior:.1f}), "
               f"switch={res.switch}, latency {res.latency_steps} steps, inference p50 {res.inference_ms_p50:.1f} ms")
    if paired:
        d, (plo, phi) = paired["difference"], paired["ci95"]
        verdict = ("ahead" if plo > 0 else "behind" if phi < 0 else "not separated: the interval holds 0")
        typer.echo(f"against {against}: {d:+.1%} (paired 95% CI {plo:+.1%} – {phi:+.1%}; {paired['only_this']} episodes "
                   f"only this run passed, {paired['only_other']} only the other): {verdict}")


def deploy_cmd(
    checkpoint: Path = typer.Option(..., "--checkpoint", "-c", help="Run folder to deploy."),
    robot: str = typer.Option("ur5", "--robot", help="Robot name: any registered robot, e.g. ur5 or panda."),
    sim: bool = typer.Option(False, "--sim", help="Drive the MuJoCo sim robot instead of the real one."),
    task: str = typer.Option("pick_place", "--task", help="Sim scene to load with --sim."),
    host: list[str] = typer.Option([], "--host", help="Robot address for the real driver (without --sim); a robot of several "
                                   "arms takes ARM=ADDRESS per arm: --host left=172.16.0.2 --host right=172.16.1.2."),
    robot_id: str = typer.Option(None, "--robot-id", help="Bus namespace (default: the robot name)."),
    hz: float = typer.Option(30.0, "--hz", help="Control rate [Hz]."),
    switch: str = typer.Option("auto", "--switch", help=SWITCH_HELP),
    blend: int = typer.Option(0, "--blend", min=0, help=BLEND_HELP),
    chunk_timeout: float = typer.Option(0.5, "--chunk-timeout", help="Hold when no chunk arrived for this long \\[s]."),
    duration: float = typer.Option(0.0, "--duration", min=0.0, help="Stop after this many seconds (0 = until Ctrl-C)."),
    episodes: int = typer.Option(0, "--episodes", "-n", min=0, help="With --sim: run this many live episodes (reset between "
                                 "them, success from the task) and report the live success rate; 0 = just run."),
    as_json: bool = typer.Option(False, "--json", help="Print the final JSON line only."),
    device: str = typer.Option(None, "--device", help="torch device of the policy (default: cuda when present)."),
    dtype: str | None = typer.Option(None, "--dtype", show_default=False, help=DTYPE_HELP),
    compile_: bool | None = typer.Option(None, "--compile/--no-compile", show_default=False, help=COMPILE_HELP + " The policy process compiles before it reports ready."),
    seed: int = typer.Option(0, "--seed", help="Seed of the sim scene and the sampling noise (and of the --episodes seeds, as dfmp eval's)."),
    set_: list[str] = typer.Option(None, "--set", help=SET_HELP),
    camera: list[str] = typer.Option([], "--camera", help="Real camera NAME=SOURCE (V4L2 index, video file, realsense or realsense:SERIAL), as for dfmp collect; "
                                     "repeat for more. With --sim the sim node renders the checkpoint's cameras."),
    view: bool = typer.Option(False, "--view", help="Also serve the live view for Foxglove (state, commands, the policy's chunk, "
                              "cameras, controller and safety status; see `dfmp view`)."),
    view_port: int = typer.Option(8765, "--view-port", help="Port of the --view WebSocket server on 127.0.0.1 (0 = a free one, printed)."),
) -> None:
    """Run robot node, policy node and 30 Hz controller as processes over Zenoh, in real time.

    The checkpoint's observation features are checked against what the launched graph publishes before
    anything starts. Exit code 1 (and ``"status": "process_died"``) when one of the processes died.

    Examples: [bold]dfmp deploy --robot ur5 --sim --checkpoint runs/reach --duration 30[/bold]
              [bold]dfmp deploy --robot ur5 --sim --task pick_place --checkpoint runs/demo/run --episodes 10 --json[/bold]
    """
    from dfmp.deploy.nodes import check_sampling, launch
    from dfmp.deploy.scheduler import AUTO, SwitchMode
    from dfmp.log import make_console

    console = make_console(stderr=as_json, quiet=as_json)
    rid = robot_id or robot
    if switch != AUTO and switch not in {m.value for m in SwitchMode}:
        raise fail(DfmpError(f"--switch must be one of {[AUTO, *(m.value for m in SwitchMode)]}, got {switch!r}"))
    try:  # everything a child process would trip over is checked here, before any process starts
        from dfmp.robots.spec import get_robot_spec

        _check_finite("--hz", hz, 0.0, 1000.0)
        _check_finite("--chunk-timeout", chunk_timeout, 0.0)
        if duration != duration or duration == float("inf"):
            raise DfmpError(f"--duration must be a finite number of seconds (0 = until Ctrl-C), got {duration!r}")
        from dfmp.bus.keys import check_id

        check_id(rid, "--robot-id")
        from dfmp.robots.drivers.composite import host_option

        hosts = host_option(host, get_robot_spec(robot))
        if sim:
            from dfmp.sim.tasks import TASKS

            TASKS.get(task)
        _load_checked(checkpoint, device, dtype)  # the policy process loads it again; this copy is dropped
        if episodes and not sim:
            raise DfmpError("--episodes runs live sim episodes; pass --sim (a real robot has no task monitor)")
    except DfmpError as e:
        raise fail(e) from None
    from dfmp.collect.view import background_view

    with ExitStack() as stack:  # the live view (--view) starts before the graph and stops after it
        try:
            from dfmp.robots.cameras.node import parse_camera_option

            sampling = parse_settings(set_)
            check_sampling(sampling)
            cams = tuple(parse_camera_option(c) for c in camera)
            from dfmp.train.inference import FAST_DTYPE

            if view:
                bound = stack.enter_context(background_view(rid, port=view_port))
                console.print(f"live view on ws://127.0.0.1:{bound}")
            with console.status("starting robot, policy and controller processes (a compiled policy warms up first)…"):
                dep = launch(rid, checkpoint, robot=robot, sim_task=task if sim else None, host=hosts, hz=hz,
                             switch=switch, seed=seed, chunk_timeout_s=chunk_timeout, device=device,
                             dtype=dtype or FAST_DTYPE, compile=compile_, sampling=sampling, cameras=cams,
                             blend_steps=blend)
        except DfmpError as e:
            raise fail(e) from None
        eased = f", each switch eased over {blend} control steps" if blend and dep.switch is not SwitchMode.ENSEMBLE else ""
        console.print(f"chunk switching: [bold]{dep.switch.value}[/bold]{eased}")
        try:
            summary = _supervise(dep, rid, console, duration, episodes, task, seed)
        finally:
            dep.stop()
    typer.echo(json.dumps(summary))
    if summary["status"] == "process_died":
        raise typer.Exit(1)


def _supervise(dep, rid: str, console, duration: float, episodes: int, task: str, seed: int) -> dict:
    """Watch the deployment (controller status line, process liveness); with ``episodes``, run them live.
    Returns the final JSON summary; ``status`` is ``process_died`` (naming ``died``) when a child died."""
    from rich.live import Live

    from dfmp.bus import Node
    from dfmp.deploy.errors import DeployError
    from dfmp.deploy.nodes import policy_status_key, status_key

    st: dict = {}
    extra: dict = {}
    t_end = time.monotonic() + duration if duration else None

    def poll(node: Node) -> None:
        try:
            st.update(json.loads(node.get(status_key(rid), timeout_s=1.0)[0]))
            pol = json.loads(node.get(policy_status_key(rid), timeout_s=1.0)[0])
            st["waiting_for"] = pol.get("waiting_for", [])
        except Exception:  # a process may be restarting or gone; keep the last line (liveness is checked apart)
            pass

    with Node("deploy-cli", kind="tool", robot_id=rid) as node:
        if episodes:
            from dfmp.deploy.eval import EvalConfig
            from dfmp.deploy.live_episodes import SLOW_SIM, run_live_episodes
            from dfmp.sim.tasks.base import TASKS

            t = TASKS.get(task)
            seeds = EvalConfig(task=task, episodes=episodes, seed=seed).episode_seeds()
            try:
                res = run_live_episodes(node, rid, seeds, t.max_steps / t.control_hz, dep.alive,
                                        progress=lambda i, e: console.print(
                                            f"live episode {i + 1}/{episodes} seed {e.seed}: "
                                            f"{'success' if e.success else 'failure'} ({e.sim_s:.1f} s sim, {e.wall_s:.1f} s wall, "
                                            f"sim at {e.realtime:.0%} of real time)"))
                extra = res.to_json()
                if res.realtime_factor is not None and res.realtime_factor < SLOW_SIM:
                    console.print(f"[yellow]the sim kept only {res.realtime_factor:.0%} of real time (this machine could not "
                                  "run physics, cameras, policy and controller at speed): the live success rate measures "
                                  "the machine as much as the policy[/yellow]")
            except DeployError as e:
                extra = {"error": str(e)}
            poll(node)
        else:
            with Live(console=console, refresh_per_second=2) as live:
                while not node.stopping and (t_end is None or time.monotonic() < t_end):
                    poll(node)
                    r = st.get("rate", {})
                    colour = "green" if st.get("status") == "ok" else "yellow"
                    waiting = f"  waiting for {', '.join(st['waiting_for'])}" if st.get("waiting_for") else ""
                    live.update(
                        f"[{colour}]{st.get('status', '?')}[/{colour}] {st.get('reason', '')}{waiting}  "
                        f"policy {'alive' if st.get('policy_alive') else 'GONE'}  commands {st.get('commands', 0)}  "
                        f"jitter p99 {r.get('jitter_p99_ms', 0):.2f} ms  overruns {r.get('overruns', 0)}"
                    )
                    if not all(dep.alive().values()):
                        break
                    node.wait(0.5)
        user_stop = node.stopping  # read before the node closes (closing sets it)
    died = dep.died(stopping=user_stop)
    out = {k: st.get(k) for k in ("status", "commands", "rate", "obs_to_command_ms_p50", "realtime", "waiting_for")}
    if died:
        out["status"], out["died"] = "process_died", died
        console.print(f"[red]the {', '.join(died)} process died[/red]")
    return {**out, **extra}


def demo_cmd(
    out: Path = typer.Option(None, "--out", help="Folder for the data, the run and report.json "
                             "(default runs/demo, with --vision runs/demo-vision, else runs/demo-ROBOT-TASK, with -ee for --action-space ee)."),
    robot: str = typer.Option("ur5", "--robot", help="Sim robot (a two-arm task needs a two-arm robot: panda_bimanual, ur5_bimanual)."),
    task: str = typer.Option("pick_place", "--task", help="Sim task (pick_place, avoid; cup_stack on two arms)."),
    episodes: int = typer.Option(100, "--episodes", help="Scripted episodes of the task to collect."),
    eval_episodes: int = typer.Option(50, "--eval-episodes", help="Episodes to evaluate."),
    steps: int = typer.Option(None, "--steps", help="Training steps (default: the demo's preset)."),
    seed: int = typer.Option(0, "--seed", help="Seed of collection, training and evaluation."),
    vision: bool = typer.Option(False, "--vision", help="Camera DFMP: collect with front + wrist cameras, train on "
                                "cameras + proprioception (no object state), evaluate, then deploy live in sim."),
    action_space: str = typer.Option("joint", "--action-space", help="joint, or ee: end-effector actions per arm (xyz, wxyz, "
                                     "gripper), deployed through IK per arm."),
) -> None:
    """Collect 100 scripted pick_place episodes, train a small state-based DFMP on CPU, evaluate 50 episodes.

    Example: [bold]dfmp demo[/bold]  (writes runs/demo/report.json); [bold]dfmp demo --vision[/bold]
    (runs/demo-vision/report.json); [bold]dfmp demo --robot panda_bimanual --task cup_stack --out runs/demo-bi[/bold]
    (the state demo on two arms, 16-D actions)
    """
    try:
        if out is not None and out.exists() and not out.is_dir():
            raise DfmpError(f"--out {out} is a file; the demo writes a folder (data, run, report.json): choose another --out")
        from dfmp.deploy.demo import DemoConfig, run_demo, vision_config
        from dfmp.robots.spec import get_robot_spec
        from dfmp.sim.tasks import make_task

        get_robot_spec(robot)  # unknown names list the known ones
        make_task(task, robot).close()  # a task refuses a robot with the wrong number of arms, in one line
        if vision and (robot, task) != ("ur5", "pick_place"):
            raise DfmpError("--vision is the camera demo of pick_place on the ur5; drop --robot/--task")
        kw = {"robot": robot, "task": task, "action_space": action_space, **({"steps": steps} if steps else {})}
        if vision and action_space != "joint":
            raise DfmpError("--vision is the camera demo with joint actions; drop --action-space")
        if out is None and (robot, task, action_space) != ("ur5", "pick_place", "joint"):
            # never reuse the default demo's data for another task or action space
            out = Path(f"runs/demo-{robot}-{task}" + ("" if action_space == "joint" else f"-{action_space}"))
        if out is not None:
            kw["out"] = out
        make = vision_config if vision else DemoConfig
        report = run_demo(make(episodes=episodes, eval_episodes=eval_episodes, seed=seed, **kw))
    except DfmpError as e:
        raise fail(e) from None
    typer.echo(json.dumps(report, indent=1))


def register(app: typer.Typer) -> None:
    """Add this package's commands to the root `dfmp` app."""
    app.command("eval")(eval_cmd)
    app.command("deploy")(deploy_cmd)
    app.command("demo")(demo_cmd)
