"""Policy registry: ``@register_policy("name")`` on a :class:`~dfmp.train.policies.base.Policy` subclass,
``make_policy(name, shapes, config)`` to build one, ``POLICIES`` (name -> class).

Each name is written once, in its decorator. The built-in policy modules of this package are
discovered (not listed) and imported the first time the registry is read, so importing
``dfmp.train.policies`` stays cheap.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dfmp.registry import Registry
from dfmp.train.errors import TrainError

if TYPE_CHECKING:
    from dfmp.train.policies.base import Policy, PolicyShapes

POLICIES: Registry[type[Policy]] = Registry("policy", error=TrainError, package="dfmp.train.policies", skip=("base",))
"""Policy classes by name (``dfmp``, ``diffusion``, ``flow``, ``imle``), discovered on first read."""
register_policy = POLICIES.register
"""Class decorator: register a Policy subclass under ``name`` (also sets ``cls.name``)."""


def policy_names() -> list[str]:
    """Registered policy names, sorted."""
    return list(POLICIES.names())


def make_policy(name: str, shapes: PolicyShapes, config: dict | None = None) -> Policy:
    """Build the policy registered as ``name``; unknown names list what is available."""
    return POLICIES.get(name)(shapes, dict(config or {}))
