"""Study 6: the appliance's own figures — bus, recorder, controller, deploy loop — in one table.

Runs ``python -m dfmp.bench <cfg.systems> --json <cache>/studies/systems-*.json`` in a subprocess
(``DFMP_BENCH_QUICK=1`` when ``cfg.systems_quick``) and lists every row with its target; a row
that misses a numeric target (``<= x`` / ``>= x``) is marked.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time

from dfmp.bench.paper.config import PaperConfig
from dfmp.bench.paper.errors import PaperBenchError
from dfmp.bench.paper.result import Provenance, StudyResult, Table
from dfmp.bench.paper.study import study
from dfmp.bench.paper.workspace import Workspace

_TARGET = re.compile(r"^\s*(<=|>=|≤|≥|<|>)?\s*([0-9.eE+-]+)")


NOMINAL_TOLERANCE = 0.01
"""A bare-number target is a nominal figure (``500`` Hz, ``0`` frames): met within this relative tolerance."""


def meets(value: float, target: str) -> bool | None:
    """Whether ``value`` meets a target like ``<= 20 µs``, ``≥ 25x`` or a nominal ``500`` (within
    :data:`NOMINAL_TOLERANCE`; ``0`` is exact) — None when there is no number."""
    m = _TARGET.match(target or "")
    if not m:
        return None
    op, bound = m.group(1) or "==", float(m.group(2))
    return {"<=": value <= bound, "≤": value <= bound, "<": value < bound, ">=": value >= bound, "≥": value >= bound,
            ">": value > bound, "==": abs(value - bound) <= NOMINAL_TOLERANCE * abs(bound)}[op]


def _fmt(v: float, digits: int = 4) -> str:
    return f"{v:.{digits}g}" if isinstance(v, float) else str(v)


@study("systems", section=6, priority=1, title="Systems",
       claim="(not a paper claim) The appliance around the policy keeps up: bus latency, recorder load, controller jitter.")
def run(cfg: PaperConfig, ws: Workspace) -> StudyResult:
    t0 = time.perf_counter()
    out = ws.root / "studies" / f"systems-{'-'.join(cfg.systems)}{'-quick' if cfg.systems_quick else ''}.json"
    if not out.exists():
        ws.log(f"systems: python -m dfmp.bench {' '.join(cfg.systems)}")
        env = {**os.environ, "DFMP_BENCH_QUICK": "1" if cfg.systems_quick else "0"}
        proc = subprocess.run([sys.executable, "-m", "dfmp.bench", *cfg.systems, "--json", str(out)], env=env,
                              capture_output=True, text=True)
        if not out.exists():
            raise PaperBenchError(f"`python -m dfmp.bench {' '.join(cfg.systems)}` wrote no figures (exit {proc.returncode}): "
                                  f"{proc.stderr[-800:]}")
    rows_in = json.loads(out.read_text())["rows"]
    rows, missed = [], []
    for r in rows_in:
        ok = meets(r["value"], r.get("target", ""))
        mark = "" if ok is None else ("yes" if ok else "**no**")
        if ok is False:  # a miss shows 7 digits: 99.99 is not 100
            missed.append(f"{r['bench']}: {r['metric']} = {_fmt(r['value'], 7)} {r['unit']} (target {r['target']})")
        rows.append((r["bench"], r["metric"], _fmt(r["value"]), r.get("unit", ""), r.get("target", ""), mark))
    findings = [f"{len(rows)} figures from {', '.join(cfg.systems)}; "
                + (f"{len(missed)} {'misses its' if len(missed) == 1 else 'miss their'} target: " + "; ".join(missed) if missed else "every figure with a target meets it") + "."]
    return StudyResult(
        name="systems",
        tables=(Table(f"python -m dfmp.bench {' '.join(cfg.systems)}{' (DFMP_BENCH_QUICK=1)' if cfg.systems_quick else ''}",
                      ("bench", "metric", "value", "unit", "target", "met"), tuple(rows)),),
        findings=tuple(findings),
        notes=("Live-loop figures (jitter, overruns, servo threads) are wall-clock measurements on a CPU shared with "
               "other jobs; they are the machine's, not only the code's.",),
        provenance=Provenance(f"DFMP_BENCH_QUICK={int(cfg.systems_quick)} python -m dfmp.bench {' '.join(cfg.systems)} --json F "
                              f"(via {cfg.command()})", "the benchmarks' own fixed seeds", "n/a", ws.hardware,
                              time.perf_counter() - t0),
        data={"missed": missed, "rows": len(rows)},
    )
