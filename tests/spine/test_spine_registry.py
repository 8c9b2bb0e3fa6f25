"""The one registry type: names written once, clear errors, lazy discovery."""

import sys

import pytest

from dfmp.errors import ConfigError
from dfmp.registry import Registry


def test_register_get_alias_and_errors():
    reg: Registry[type] = Registry("widget", error=ConfigError)

    @reg.register("a", "alpha")
    class A:
        pass

    assert reg.get("a") is A and reg["alpha"] is A and A.name == "a"
    assert list(reg) == ["a"] and "alpha" in reg and len(reg) == 1
    with pytest.raises(ConfigError, match=r"unknown widget 'b'; known: a"):
        reg.get("b")
    with pytest.raises(ConfigError, match="already registered"):

        @reg.register("a")
        class B:
            pass


def test_discovery_imports_the_package_lazily():
    # `dfmp.commands` has submodules doctor/echo/nodes; discovery imports them only on first lookup
    for m in ("dfmp.commands.echo",):
        sys.modules.pop(m, None)
    reg: Registry = Registry("command", package="dfmp.commands", skip=("doctor", "nodes"))
    assert "dfmp.commands.echo" not in sys.modules
    assert len(reg) == 0
    assert "dfmp.commands.echo" in sys.modules
