"""One Zenoh configuration for every dfmp process.

The default is safe: peer mode, listening on ``tcp/127.0.0.1`` (an ephemeral port) and scouting by
multicast on the loopback interface only — local peers find each other with no configuration, and
nothing is reachable from beyond this machine. For several machines either name endpoints
(``listen``/``connect``) or a zenohd router (``mode="client"``, ``connect=("tcp/router:7447",)``).
TLS, access control and anything else Zenoh supports come from a Zenoh JSON5 file
(``config_file``), which is the base the explicit fields are applied on.

Environment overrides (so every process of a deployment agrees): ``DFMP_ZENOH_CONFIG`` (file),
``DFMP_ZENOH_MODE``, ``DFMP_ZENOH_CONNECT`` and ``DFMP_ZENOH_LISTEN`` (comma-separated endpoints).
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, replace
from pathlib import Path

from dfmp.errors import ConfigError

log = logging.getLogger("dfmp.bus")

MODES = ("peer", "client", "router")
LOOPBACK_LISTEN = ("tcp/127.0.0.1:0",)


@dataclass(frozen=True)
class BusConfig:
    """How a process joins the bus.

    Attributes:
        mode: Zenoh mode: ``peer`` (default), ``client`` (through a router) or ``router``.
        listen: endpoints to listen on; None = loopback only (``tcp/127.0.0.1:0``) unless the file says.
        connect: endpoints to connect to (peers or a router).
        multicast: scout peers by UDP multicast.
        multicast_interface: interface used for scouting; ``lo`` keeps discovery on this machine.
        config_file: a Zenoh JSON5 config (TLS, ACL, ...) used as the base.
        shm: allow shared-memory transport for large payloads between local processes.
    """

    mode: str = "peer"
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] = ()
    multicast: bool = True
    multicast_interface: str | None = "lo"
    config_file: Path | None = None
    shm: bool = True

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"bus mode {self.mode!r} is not one of {MODES}")
        for ep in (*(self.listen or ()), *self.connect):
            if "/" not in ep:
                raise ConfigError(f"endpoint {ep!r} must look like 'tcp/127.0.0.1:7447'")
        if self.config_file is not None and not Path(self.config_file).is_file():
            raise ConfigError(f"Zenoh config file {self.config_file} does not exist")

    @classmethod
    def from_env(cls, **overrides: object) -> BusConfig:
        """The default config with ``DFMP_ZENOH_*`` environment overrides, then ``overrides``."""
        kw: dict[str, object] = {}
        if f := os.environ.get("DFMP_ZENOH_CONFIG"):
            kw["config_file"] = Path(f)
        if m := os.environ.get("DFMP_ZENOH_MODE"):
            kw["mode"] = m
        if c := os.environ.get("DFMP_ZENOH_CONNECT"):
            kw["connect"] = tuple(e.strip() for e in c.split(",") if e.strip())
        if li := os.environ.get("DFMP_ZENOH_LISTEN"):
            kw["listen"] = tuple(e.strip() for e in li.split(",") if e.strip())
        kw.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**kw)  # type: ignore[arg-type]

    def with_endpoints(self, listen: tuple[str, ...] | None = None, connect: tuple[str, ...] = ()) -> BusConfig:
        return replace(self, listen=listen if listen is not None else self.listen, connect=connect or self.connect)

    def to_json5(self) -> dict[str, str]:
        """The settings this config inserts into Zenoh's config, as ``path -> json`` pairs."""
        out: dict[str, str] = {"mode": json.dumps(self.mode)}
        if self.listen is not None:
            out["listen/endpoints"] = json.dumps(list(self.listen))
        elif self.config_file is None:
            out["listen/endpoints"] = json.dumps(list(LOOPBACK_LISTEN))
        if self.connect:
            out["connect/endpoints"] = json.dumps(list(self.connect))
        out["scouting/multicast/enabled"] = json.dumps(self.multicast)
        if self.multicast and self.multicast_interface and self.config_file is None:
            out["scouting/multicast/interface"] = json.dumps(self.multicast_interface)
        if not self.shm:
            out["transport/shared_memory/enabled"] = "false"
        return out

    def exposure_warnings(self) -> list[str]:
        """Why this config may reach beyond this machine (empty for the loopback default)."""
        out = []
        if self.config_file is not None and self.listen is None:
            out.append(f"bus: listen endpoints and scouting come from {self.config_file}; "
                       "without them Zenoh listens on all interfaces")
        if self.multicast and self.multicast_interface is None and self.config_file is None:
            out.append("bus: multicast scouting on all interfaces: peers on the LAN can discover this process")
        for ep in self.listen or ():
            if "127.0.0.1" not in ep and "localhost" not in ep and "[::1]" not in ep:
                out.append(f"bus: listening on {ep}, which is reachable beyond loopback")
        return out

    def to_zenoh(self):  # -> zenoh.Config
        """Build the ``zenoh.Config``."""
        import zenoh

        conf = zenoh.Config.from_file(str(self.config_file)) if self.config_file is not None else zenoh.Config()
        for warning in self.exposure_warnings():
            log.warning(warning)
        for path, value in self.to_json5().items():
            try:
                conf.insert_json5(path, value)
            except Exception as e:  # zenoh raises ZError with the reason
                raise ConfigError(f"Zenoh rejected {path} = {value}: {e}") from None
        return conf
