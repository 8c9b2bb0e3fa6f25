"""``dfmp nodes``: the nodes alive on the bus, from their Zenoh liveliness tokens."""

from __future__ import annotations

import json

import typer


def nodes(
    timeout: float = typer.Option(1.0, "--timeout", min=0.05, help="How long to wait for replies \\[s]."),
    as_json: bool = typer.Option(False, "--json", help="Print a JSON list instead of a table."),
    connect: str = typer.Option("", "--connect", help="Zenoh endpoint(s) to connect to, comma-separated."),
) -> None:
    """List live dfmp nodes (robot id, kind, name).

    Example: [bold]dfmp nodes[/bold]
    """
    import zenoh
    from rich.table import Table

    from dfmp.bus import BusConfig, Node
    from dfmp.cli import fail
    from dfmp.log import make_console

    cfg = BusConfig.from_env(connect=tuple(c for c in connect.split(",") if c) or None)
    try:
        with Node("nodes-cli", kind="tool", robot_id="cli", config=cfg, liveliness=False) as node:
            found = node.alive_nodes(timeout_s=timeout)
    except zenoh.ZError as e:  # e.g. an endpoint of an unknown protocol
        raise fail(f"cannot open the bus: {str(e).split(' at /')[0]}; an endpoint looks like tcp/127.0.0.1:7447") from None
    if as_json:
        typer.echo(json.dumps([{"robot_id": r, "kind": k, "name": n} for r, k, n in found]))
        return
    console = make_console()
    if not found:
        console.print("[yellow]no dfmp nodes found[/yellow] (is anything running? `dfmp deploy --sim` starts some)")
        return
    table = Table("robot id", "kind", "name", box=None, header_style="bold")
    for row in found:
        table.add_row(*row)
    console.print(table)
