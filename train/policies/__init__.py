"""Policy registry: ``@register_policy("name")`` on a :class:`~train.policies.base.Policy` subclass,
``make_policy(name, shapes, config)`` to build one, ``POLICIES`` (name -> class).

Each name is written once, in its decorator. The built-in policy modules of this package are
discovered (not listed) and imported the first time the registry is read, so importing
``train.policies`` stays cheap.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable, Iterator, Mapping
from typing import TYPE_CHECKING

from train.errors import TrainError

if TYPE_CHECKING:
    from train.policies.base import Policy, PolicyShapes

_REGISTRY: dict[str, type[Policy]] = {}
_discovered = False


def register_policy(name: str) -> Callable[[type[Policy]], type[Policy]]:
    """Class decorator: register a Policy subclass under ``name`` (also sets ``cls.name``)."""

    def deco(cls: type[Policy]) -> type[Policy]:
        if name in _REGISTRY and _REGISTRY[name] is not cls:
            raise TrainError(f"policy name {name!r} is already registered by {_REGISTRY[name].__qualname__}")
        cls.name = name
        _REGISTRY[name] = cls
        return cls

    return deco


def _discover() -> None:
    global _discovered
    if _discovered:
        return
    _discovered = True
    for info in pkgutil.walk_packages(__path__, prefix=f"{__name__}."):
        importlib.import_module(info.name)


class _Registry(Mapping):
    """``POLICIES``: a read-only view of the registry that discovers built-in policies on first use."""

    def _full(self) -> dict[str, type[Policy]]:
        _discover()
        return _REGISTRY

    def __getitem__(self, key: str) -> type[Policy]:
        return self._full()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(sorted(self._full()))

    def __len__(self) -> int:
        return len(self._full())


POLICIES: Mapping[str, type[Policy]] = _Registry()


def policy_names() -> list[str]:
    """Registered policy names, sorted."""
    return list(POLICIES.keys())


def make_policy(name: str, shapes: PolicyShapes, config: dict | None = None) -> Policy:
    """Build the policy registered as ``name``; unknown names list what is available."""
    cls = POLICIES.get(name)
    if cls is None:
        raise TrainError(f"unknown policy {name!r}; available: {', '.join(policy_names())}")
    return cls(shapes, dict(config or {}))
