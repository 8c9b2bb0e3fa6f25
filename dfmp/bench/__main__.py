"""``python -m dfmp.bench [NAME ...] [--json FILE]``: run benchmark modules and print one table.

Every ``bench/<name>.py`` exposes ``run() -> list[dict]`` with rows
``{"bench": str, "metric": str, "value": float, "unit": str}`` (optional ``"target"``: str).
Set ``DFMP_BENCH_QUICK=1`` for shorter runs (fewer samples; the figures are noisier).
Each module runs in its own interpreter, so one benchmark's threads, GL context or Zenoh session
never skews (or crashes) the next.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import pkgutil
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def discover() -> list[str]:
    here = Path(__file__).parent
    # benchmark modules only: not sub-packages (`paper`, run by `dfmp bench paper`) nor the CLI module
    return sorted(m.name for m in pkgutil.iter_modules([str(here)])
                  if not m.name.startswith("_") and not m.ispkg and m.name != "cli")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dfmp.bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("names", nargs="*", help=f"benchmarks to run (default: all of {discover()})")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows to this JSON file")
    ap.add_argument("--in-process", action="store_true", help=argparse.SUPPRESS)  # the child side of one module
    args = ap.parse_args(argv)
    if args.in_process:
        rows = importlib.import_module(f"dfmp.bench.{args.names[0]}").run()
        args.json.write_text(json.dumps(rows))
        return 0
    names = args.names or discover()
    unknown = sorted(set(names) - set(discover()))
    if unknown:
        ap.error(f"unknown benchmark(s) {unknown}; available: {discover()}")

    from rich.table import Table

    from dfmp.log import make_console

    console = make_console()
    rows: list[dict] = []
    failed: list[str] = []
    for name in names:
        t0 = time.perf_counter()
        console.print(f"[bold]bench/{name}.py[/bold] …")
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "rows.json"
            proc = subprocess.run([sys.executable, "-m", "dfmp.bench", "--in-process", name, "--json", str(out)])
            if proc.returncode != 0 or not out.exists():
                console.print(f"[red]bench/{name}.py failed (exit code {proc.returncode})[/red]")
                failed.append(name)
                continue
            got = json.loads(out.read_text())
        rows.extend(got)
        console.print(f"  {len(got)} figures in {time.perf_counter() - t0:.1f} s")

    table = Table(title=f"dfmp benchmarks — {platform.node()}, {os.cpu_count()} CPUs, Python {platform.python_version()}")
    for col in ("bench", "metric", "value", "unit", "target"):
        table.add_column(col, justify="right" if col == "value" else "left")
    for r in rows:
        v = r["value"]
        table.add_row(r["bench"], r["metric"], f"{v:.4g}" if isinstance(v, float) else str(v), r.get("unit", ""), r.get("target", ""))
    console.print(table)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"host": platform.node(), "cpus": os.cpu_count(), "rows": rows}, indent=1))
    if failed:
        console.print(f"[red]benchmarks that crashed: {failed}[/red]")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
