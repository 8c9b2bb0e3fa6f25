"""One registry type for every "name → class" table (robots, drivers, leaders, tasks, tokenizers,
policies): each name is written once, in a decorator on the thing it names; factories read the
registry; built-in entries are discovered by importing a package's modules on first use (lazily,
so nothing heavy is imported until someone asks for a name). Entries from other distributions (or a
module of your own) come through the registry's ``plugins`` entry-point group: each entry point names
a module, which is imported at the same moment, so its decorators run::

    # a plugin's pyproject.toml
    [project.entry-points."dfmp.robots"]
    xarm7 = "my_package.xarm7"

    TOKENIZERS = Registry("tokenizer", error=TokenizerError, package="dfmp.train.tokenizers")

    @TOKENIZERS.register("bin")
    class BinTokenizer(Tokenizer): ...

    TOKENIZERS.get("bin")      # -> BinTokenizer; an unknown name raises `error` listing the known ones
    list(TOKENIZERS)           # -> ["bin", ...]
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable, Iterator, Mapping
from importlib.metadata import entry_points
from typing import Generic, TypeVar

from dfmp.errors import DfmpError

T = TypeVar("T")


class Registry(Mapping[str, T], Generic[T]):
    """A read-only mapping ``name -> entry`` filled by :meth:`register`.

    Args:
        kind: what is registered (``"policy"``), for error messages.
        error: exception type raised for unknown or duplicate names (a :class:`DfmpError` subclass).
        package: dotted package whose modules (recursively) are imported on first lookup so that their decorators run.
        skip: module names of ``package`` not to import during discovery.
        plugins: entry-point group whose entries (modules, ``name = "pkg.module"``) are imported on
            first lookup, after ``package``; a plugin that fails to import raises ``error`` naming it.
    """

    def __init__(self, kind: str, error: type[DfmpError] = DfmpError, package: str | None = None,
                 skip: tuple[str, ...] = (), plugins: str | None = None) -> None:
        self.kind = kind
        self.error = error
        self._package = package
        self._skip = set(skip)
        self._plugins = plugins
        self._entries: dict[str, T] = {}
        self._aliases: dict[str, str] = {}
        self._discovered = package is None and plugins is None

    def register(self, name: str, *aliases: str, name_attr: str | None = "name") -> Callable[[T], T]:
        """Decorator: register the decorated class/function under ``name`` (and ``aliases``).

        Sets ``entry.<name_attr> = name`` on classes (None: leave the class alone). Registering a
        different entry under a taken name raises ``error``.
        """

        def deco(entry: T) -> T:
            for n in (name, *aliases):
                prev = self._entries.get(n) or self._entries.get(self._aliases.get(n, ""))
                if prev is not None and prev is not entry:
                    raise self.error(f"{self.kind} name {n!r} is already registered by {getattr(prev, '__qualname__', prev)}")
            self._entries[name] = entry
            for a in aliases:
                self._aliases[a] = name
            if name_attr and isinstance(entry, type):
                setattr(entry, name_attr, name)
            return entry

        return deco

    def _discover(self) -> None:
        if self._discovered:
            return
        self._discovered = True
        if self._package is not None:
            pkg = importlib.import_module(self._package)
            for info in pkgutil.walk_packages(pkg.__path__, prefix=f"{pkg.__name__}."):
                leaf = info.name.rsplit(".", 1)[-1]
                if leaf not in self._skip and not leaf.startswith("_"):
                    importlib.import_module(info.name)
        if self._plugins is not None:
            for ep in sorted(entry_points(group=self._plugins), key=lambda e: e.name):
                try:
                    importlib.import_module(ep.value.split(":", 1)[0])
                except Exception as e:
                    self._discovered = False
                    raise self.error(f"{self.kind} plugin {ep.name!r} ({ep.value}) failed to import: {e}") from None

    def get(self, name: str) -> T:  # type: ignore[override]
        """The entry for ``name`` (or an alias); unknown names raise ``error`` listing the known ones."""
        self._discover()
        key = self._aliases.get(name, name)
        if key not in self._entries:
            raise self.error(f"unknown {self.kind} {name!r}; known: {', '.join(self.names(aliases=True)) or '(none)'}")
        return self._entries[key]

    def __getitem__(self, name: str) -> T:
        return self.get(name)

    def __contains__(self, name: object) -> bool:
        self._discover()
        return name in self._entries or name in self._aliases

    def __iter__(self) -> Iterator[str]:
        self._discover()
        return iter(sorted(self._entries))

    def __len__(self) -> int:
        self._discover()
        return len(self._entries)

    def names(self, aliases: bool = False) -> tuple[str, ...]:
        """Registered names, sorted (with ``aliases=True`` the aliases too)."""
        self._discover()
        return tuple(sorted([*self._entries, *(self._aliases if aliases else ())]))

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {list(self._entries)})"
