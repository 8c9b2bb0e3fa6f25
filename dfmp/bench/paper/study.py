"""The study registry: ``@study(...)`` on a module's ``run(cfg, ws) -> StudyResult``.

    @study("speed", section=5, priority=0, title="Speed (paper Fig. 9)", claim="...")
    def run(cfg: PaperConfig, ws: Workspace) -> StudyResult: ...

``section`` orders the Markdown (the issue's numbering); ``priority`` orders execution (cheap and
headline studies first, so a run that is cut short still has them). Study modules of this
package are discovered on first lookup.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from dfmp.bench.paper.errors import PaperBenchError
from dfmp.registry import Registry

if TYPE_CHECKING:
    from dfmp.bench.paper.config import PaperConfig
    from dfmp.bench.paper.result import StudyResult
    from dfmp.bench.paper.workspace import Workspace

RunFn = Callable[["PaperConfig", "Workspace"], "StudyResult"]


@dataclass(frozen=True)
class StudySpec:
    """A registered study: name, Markdown section number, execution priority (low runs first), title, claim, run."""

    name: str
    section: int
    priority: int
    title: str
    claim: str
    run: RunFn


STUDIES: Registry[StudySpec] = Registry("paper study", error=PaperBenchError, package="dfmp.bench.paper")


def study(name: str, *, section: int, priority: int, title: str, claim: str) -> Callable[[RunFn], RunFn]:
    """Register the decorated ``run(cfg, ws)`` as study ``name`` (see the module docstring)."""

    def deco(fn: RunFn) -> RunFn:
        STUDIES.register(name, name_attr=None)(StudySpec(name, section, priority, title, claim, fn))
        return fn

    return deco


def studies_in_section_order() -> list[StudySpec]:
    return sorted((STUDIES[n] for n in STUDIES), key=lambda s: s.section)


def select(names: list[str] | None) -> list[StudySpec]:
    """The studies to run, in execution order (``names`` None = all); unknown names raise."""
    chosen = [STUDIES[n] for n in names] if names else [STUDIES[n] for n in STUDIES]
    return sorted(chosen, key=lambda s: (s.priority, s.section))
