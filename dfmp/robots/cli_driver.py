"""``dfmp robot ...``: run a robot node, press its e-stop, list the driver backends.

    dfmp robot drivers                                    # registered backends
    dfmp robot node --driver ur5 --host 192.168.1.10      # the UR5 on the bus as robot id "ur5"
    dfmp robot node --driver kinematic --robot panda      # a hardware-free Panda, for dry runs
    dfmp robot node --robot panda_bimanual --host left=172.16.0.2 --host right=172.16.1.2   # one backend per arm
    dfmp robot estop ur5                                  # latch the e-stop of robot "ur5"
    dfmp robot estop ur5 --clear --reason "cell checked"  # release it (on the robot's own machine)
    dfmp robot estop ur5 --status                         # only report
    dfmp robot status ur5                                 # e-stop, safety, and who holds the command lease

The sim robot runs inside ``dfmp collect --sim`` / ``dfmp deploy --sim`` (the world comes from
``sim``, which ``robots`` does not import). Wire the group with one line in ``robots/cli.py``'s
``register``: ``from dfmp.robots.cli_driver import register as register_driver_cli; register_driver_cli(app)``.
No torch / mujoco / pinocchio is imported until a command runs.
"""

from __future__ import annotations

import json

import typer

from dfmp.cli import fail
from dfmp.errors import DfmpError
from dfmp.log import make_console

console = make_console()
err_console = make_console(stderr=True)

robot_app = typer.Typer(help="Robot drivers: run a robot node, e-stop it, list the backends.", no_args_is_help=True)


@robot_app.command("drivers")
def drivers_cmd() -> None:
    """List the registered driver backends.

    Example: dfmp robot drivers
    """
    from dfmp.robots.driver import DRIVERS, driver_names

    for name in driver_names():
        cls = DRIVERS[name]
        alias = "" if cls.driver_name == name else f" (alias of {cls.driver_name})"
        console.print(f"{name}{alias}: {(cls.__doc__ or '').strip().splitlines()[0]}")


@robot_app.command("node")
def node_cmd(
    driver: str = typer.Option("", help="backend: ur5, franka (= panda), composite (a robot of several arms, one backend per "
                               "arm) or kinematic (no hardware); default: the --robot's own"),
    host: list[str] = typer.Option([], help="robot controller address (ur5, franka); a robot of several arms takes one "
                                   "ARM=ADDRESS per arm: --host left=172.16.0.2 --host right=172.16.1.2"),
    robot: str = typer.Option("", help="robot spec name (default: the driver's own robot)"),
    robot_id: str = typer.Option("", "--id", help="bus namespace dfmp/<id>/... (default: the robot name)"),
    watchdog_s: float = typer.Option(0.25, help="hold when no fresh command arrives within this \\[s]"),
    lease_timeout_s: float = typer.Option(2.0, help="the command lease lapses after this long without a command \\[s]"),
    state_every: int = typer.Option(1, help="publish the state every k-th driver cycle"),
    ee_pose_every: int = typer.Option(0, help="publish FK end-effector poses every k-th cycle (0 = off)"),
) -> None:
    """Run a robot node in the foreground until Ctrl-C: state out, commands in, e-stop queryable.

    Examples: dfmp robot node --driver ur5 --host 192.168.1.10
              dfmp robot node --robot panda_bimanual --host left=172.16.0.2 --host right=172.16.1.2
    """
    from dfmp.robots.driver import driver_class
    from dfmp.robots.drivers.composite import host_option
    from dfmp.robots.node import DriverFactory, run_robot_node
    from dfmp.robots.safety import SafetyConfig
    from dfmp.robots.spec import get_robot_spec, robots_driven_by

    try:
        if not driver and not robot:
            raise DfmpError("give --driver or --robot (its own driver is used)")
        driver = driver or robot
        if driver == "sim":
            raise DfmpError("the sim robot runs inside `dfmp collect --sim` or `dfmp deploy --sim`")
        cls = driver_class(driver)  # an unknown name: the registry's error lists the known ones
        kwargs: dict[str, object] = {}
        name = cls.driver_name
        if name == "kinematic":
            kwargs["robot"] = robot or "ur5"
        elif cls.stands_in:  # the composite: one backend per arm of a multi-arm robot, each on its own host
            spec = get_robot_spec(robot or driver)
            kwargs["robot"] = spec.name
            if not host:
                raise DfmpError(f"{spec.name} needs --host ARM=ADDRESS for each of its arms")
            kwargs["host"] = host_option(host, spec)
        else:
            if not host:
                raise DfmpError(f"the {driver} driver needs --host (the robot controller's address)")
            if robot:
                kwargs["spec"] = get_robot_spec(robot)
            kwargs["host"] = host_option(host, kwargs.get("spec") or get_robot_spec(next(iter(robots_driven_by(name)), name)))
        default_robot = kwargs.get("robot") or next(iter(robots_driven_by(name)), name)
        rid = robot_id or robot or default_robot
        if not lease_timeout_s > 0:
            raise DfmpError(f"--lease-timeout-s must be > 0, got {lease_timeout_s:g}")
        safety = SafetyConfig(watchdog_timeout_s=watchdog_s)
        console.print(f"robot node [bold]{rid}[/bold]: driver {name}; Ctrl-C to stop")
        run_robot_node(str(rid), DriverFactory(driver, kwargs), safety=safety, state_every=state_every,
                       ee_pose_every=ee_pose_every, lease_timeout_s=lease_timeout_s)
    except DfmpError as e:
        raise fail(e) from None


def _query(robot_id: str, payload: bytes, timeout_s: float) -> dict:
    """Ask robot ``robot_id``'s e-stop queryable (:meth:`Node.ask`); a failure is one error line."""
    from dfmp.bus import Node, keys

    try:
        with Node("estop-cli", kind="tool", robot_id=robot_id, handle_signals=False, liveliness=False) as node:
            return node.ask(keys.estop(robot_id), payload, timeout_s, error=DfmpError, who=f"a robot node for {robot_id!r}")
    except DfmpError as e:
        raise fail(e) from None


def _print_status(st: dict) -> None:
    from rich.markup import escape

    colour = "red" if st["estop"] else "green"
    console.print(f"[{colour}]e-stop {'LATCHED' if st['estop'] else 'released'}[/{colour}]  status {st['status']}  {escape(st['reason'])}")
    lease = st.get("lease") or {}
    holder = lease.get("holder")
    console.print(escape(f"commanded by {holder} (for {lease.get('held_s', 0):.0f} s)") if holder else "commanded by nobody (lease free)")
    console.print(escape(json.dumps({"safety": st["safety"], "refused": lease.get("refused", {}), "cycles": st["cycles"]})))


@robot_app.command("estop")
def estop_cmd(
    robot_id: str = typer.Argument(..., help="the robot's bus id (dfmp/<id>/estop)"),
    clear: bool = typer.Option(False, "--clear", help="release the e-stop instead (only on the robot's own machine)"),
    reason: str = typer.Option("", help="why it is cleared (logged by the robot node)"),
    status: bool = typer.Option(False, "--status", help="only report the robot's safety status"),
    timeout_s: float = typer.Option(2.0, help="how long to wait for the robot node \\[s]"),
) -> None:
    """Latch (default), release or query a robot node's e-stop over the bus.

    Anyone may latch it. Clearing takes the commander holding the robot's lease, or this command on
    the robot's own machine: it sends the key the robot node keeps in this user's private runtime folder.

    Example: dfmp robot estop ur5
    """
    import getpass

    from dfmp.robots.lease import read_local_key

    if clear:
        key = read_local_key(robot_id)
        if not key:
            raise fail(DfmpError(f"no local e-stop key for robot {robot_id!r} on this machine: clear it on the robot's own "
                                 "machine (as the user running its node), or as the commander holding its lease"))
        why = reason or f"cleared by {getpass.getuser()} at the robot's machine"
        payload = json.dumps({"verb": "clear", "reason": why, "key": key}).encode()
    else:
        payload = b"status" if status else b"estop"
    _print_status(_query(robot_id, payload, timeout_s))


@robot_app.command("status")
def status_cmd(
    robot_id: str = typer.Argument(..., help="the robot's bus id"),
    timeout_s: float = typer.Option(2.0, help="how long to wait for the robot node \\[s]"),
) -> None:
    """Show a robot node's e-stop, safety status and the commander holding its lease.

    Example: dfmp robot status ur5
    """
    _print_status(_query(robot_id, b"status", timeout_s))


def register(app: typer.Typer) -> None:
    """Add ``dfmp robot ...`` to the root app."""
    app.add_typer(robot_app, name="robot")
