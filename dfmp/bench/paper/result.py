"""What a study returns: tables, figures, findings and the provenance of every number.

A :class:`StudyResult` is plain data (JSON round-trip with :meth:`StudyResult.to_json` /
:meth:`StudyResult.from_json`); :mod:`dfmp.bench.paper.report` turns a list of them into Markdown.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class Table:
    """A table: a caption, column headers and rows of already formatted cells."""

    caption: str
    columns: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "columns", tuple(self.columns))
        object.__setattr__(self, "rows", tuple(tuple(str(c) for c in r) for r in self.rows))
        bad = [r for r in self.rows if len(r) != len(self.columns)]
        if bad:
            from dfmp.bench.paper.errors import PaperBenchError

            raise PaperBenchError(f"table {self.caption!r}: rows {bad[:2]} do not have {len(self.columns)} cells")


@dataclass(frozen=True)
class Figure:
    """A PNG written by a study (absolute or working-directory path) and its caption."""

    path: str
    caption: str


@dataclass(frozen=True)
class Provenance:
    """What produced a study's numbers: command, seeds, episodes, hardware, wall time [s]."""

    command: str
    seeds: str
    episodes: str
    hardware: str
    wall_s: float


@dataclass(frozen=True)
class StudyResult:
    """One study's output.

    Attributes:
        name: registry name (``success``).
        title: section title (``Success (paper Table 1)``); the runner fills it from the registry.
        claim: what the paper claims, in one sentence (also filled by the runner).
        tables: the tables, in order.
        figures: the plots, in order.
        findings: sentences computed from the numbers (the reading).
        notes: caveats of this run (sizes smaller than the paper's, substitutions).
        provenance: what produced it.
        data: the raw numbers (for other studies, the reading and tests).
    """

    name: str
    title: str = ""
    claim: str = ""
    tables: tuple[Table, ...] = ()
    figures: tuple[Figure, ...] = ()
    findings: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()
    provenance: Provenance | None = None
    data: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> StudyResult:
        return cls(
            name=d["name"], title=d["title"], claim=d["claim"],
            tables=tuple(Table(t["caption"], tuple(t["columns"]), tuple(tuple(r) for r in t["rows"])) for t in d["tables"]),
            figures=tuple(Figure(**f) for f in d["figures"]),
            findings=tuple(d["findings"]), notes=tuple(d["notes"]),
            provenance=Provenance(**d["provenance"]) if d.get("provenance") else None,
            data=d.get("data", {}),
        )


def pct(k: int, n: int) -> str:
    """``k/n (p %)``, the way every success cell is written."""
    return f"{k}/{n} ({100.0 * k / n:.0f} %)" if n else "—"


def figure_path(figures_dir: Path, name: str) -> Path:
    """``figures_dir / name`` with the folder created."""
    figures_dir = Path(figures_dir)
    figures_dir.mkdir(parents=True, exist_ok=True)
    return figures_dir / name
