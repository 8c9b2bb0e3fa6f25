"""``dfmp doctor``: is this machine ready? One green/red line per check, with a fix hint."""

from __future__ import annotations

import typer


def doctor() -> None:
    """Check libraries, torch device, EGL offscreen rendering, a two-process Zenoh loopback test and
    the robot descriptions. Exits 1 if a required check fails.

    Example: [bold]dfmp doctor[/bold]
    """
    from rich.markup import escape
    from rich.table import Table

    from dfmp.doctor import run_checks
    from dfmp.log import make_console

    console = make_console()
    with console.status("running checks…"):
        rows = run_checks()
    table = Table(show_header=True, header_style="bold", box=None)
    for col in ("", "check", "found", "fix"):
        table.add_column(col)
    for r in rows:
        mark = "[green]✔[/green]" if r.ok else ("[red]✘[/red]" if r.required else "[yellow]–[/yellow]")
        table.add_row(mark, escape(r.name), escape(r.detail), "" if r.ok else escape(r.fix))
    console.print(table)
    bad = [r for r in rows if r.required and not r.ok]
    if bad:
        console.print(f"[red]{len(bad)} required check(s) failed: {', '.join(r.name for r in bad)}[/red]")
        raise typer.Exit(1)
    console.print("[green]all required checks passed[/green]")
