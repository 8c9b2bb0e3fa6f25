"""One Zenoh configuration for every dfmp process.

The default is local: peer mode over Zenoh's ``unixsock-stream`` transport in a private runtime
folder (:mod:`dfmp.bus.local`: ``$DFMP_RUNTIME_DIR`` or ``/tmp/dfmp-<uid>``, mode 0700), with
multicast scouting off. Every session listens on its own socket file there and connects to the
sockets already present, so local processes find each other in any start order; the process holds
no IP socket at all, so nothing from the network can reach it or make it connect out (a UDP
scouting socket would: one forged HELLO makes Zenoh connect to the locator it advertises), and
other local users cannot open the folder. For several machines either name endpoints
(``listen``/``connect``) or a zenohd router (``mode="client"``, ``connect=("tcp/router:7447",)``).
TLS, access control and anything else Zenoh supports come from a Zenoh JSON5 file
(``config_file``), which is the base the explicit fields are applied on. A peer that only names
``connect`` endpoints still joins the local folder, so its local peers keep finding it.

Environment overrides (so every process of a deployment agrees): ``DFMP_ZENOH_CONFIG`` (file),
``DFMP_ZENOH_MODE``, ``DFMP_ZENOH_CONNECT`` and ``DFMP_ZENOH_LISTEN`` (comma-separated endpoints),
``DFMP_RUNTIME_DIR`` (the local folder).
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, replace
from pathlib import Path

from dfmp.bus.local import LocalEndpoints
from dfmp.errors import ConfigError

log = logging.getLogger("dfmp.bus")

MODES = ("peer", "client", "router")
# a placeholder socket not yet listening is retried soon; a dead one costs one cheap try every 4 s
LOCAL_RETRY = "{ period_init_ms: 100, period_max_ms: 4000, period_increase_factor: 2 }"


@dataclass(frozen=True)
class BusConfig:
    """How a process joins the bus.

    Attributes:
        mode: Zenoh mode: ``peer`` (default), ``client`` (through a router) or ``router``.
        listen: endpoints to listen on; None = the local unix-socket folder (peer mode, no config file).
        connect: endpoints to connect to (peers or a router), besides the local folder's sockets.
        multicast: scout peers by UDP multicast; None = off unless the file says (its socket is bound
            on all interfaces, whatever the interface setting).
        multicast_interface: interface used for scouting when ``multicast`` is on.
        config_file: a Zenoh JSON5 config (TLS, ACL, ...) used as the base.
        shm: allow shared-memory transport for large payloads between local processes.
        runtime_dir: the local folder; None = ``$DFMP_RUNTIME_DIR`` or ``/tmp/dfmp-<uid>``.
        settings: more Zenoh settings of this one session, ``(path, json5)`` pairs inserted last (e.g. the
            live view's ingress ``downsampling``); never read from the environment.
    """

    mode: str = "peer"
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] = ()
    multicast: bool | None = None
    multicast_interface: str | None = "lo"
    config_file: Path | None = None
    shm: bool = True
    runtime_dir: Path | None = None
    settings: tuple[tuple[str, str], ...] = ()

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

    @property
    def local(self) -> bool:
        """True when sessions join the local unix-socket folder (peer mode, no listen endpoints, no file)."""
        return self.mode == "peer" and self.listen is None and self.config_file is None

    def to_json5(self, local: LocalEndpoints | None = None) -> dict[str, str]:
        """The settings this config inserts into Zenoh's config, as ``path -> json`` pairs.

        Args:
            local: this session's place in the local folder (:func:`dfmp.bus.local.reserve`), when
                :attr:`local`; without it a local config listens nowhere (never on Zenoh's default,
                all interfaces).
        """
        out: dict[str, str] = {"mode": json.dumps(self.mode)}
        connect = list(self.connect)
        if self.listen is not None:
            out["listen/endpoints"] = json.dumps(list(self.listen))
        elif local is not None:
            out["listen/endpoints"] = json.dumps([local.listen])
            connect += list(local.connect)
            out["connect/retry"] = LOCAL_RETRY
        elif self.local:
            out["listen/endpoints"] = "[]"
        if connect:
            out["connect/endpoints"] = json.dumps(connect)
        if self.multicast is not None or self.config_file is None:
            out["scouting/multicast/enabled"] = json.dumps(bool(self.multicast))
        if self.multicast and self.multicast_interface and self.config_file is None:
            out["scouting/multicast/interface"] = json.dumps(self.multicast_interface)
        if not self.shm:
            out["transport/shared_memory/enabled"] = "false"
        out.update(dict(self.settings))
        return out

    def exposure_warnings(self) -> list[str]:
        """Why this config may reach beyond this machine (empty for the loopback default)."""
        out = []
        if self.multicast:
            out.append("bus: multicast scouting holds a UDP socket on all interfaces: a datagram from "
                       "beyond this machine can make this process connect out")
        if self.config_file is not None and self.listen is None:
            out.append(f"bus: listen endpoints and scouting come from {self.config_file}; "
                       "without them Zenoh listens on all interfaces")
        if self.multicast and self.multicast_interface is None and self.config_file is None:
            out.append("bus: multicast scouting on all interfaces: peers on the LAN can discover this process")
        for ep in self.listen or ():
            if "127.0.0.1" not in ep and "localhost" not in ep and "[::1]" not in ep:
                out.append(f"bus: listening on {ep}, which is reachable beyond loopback")
        return out

    def to_zenoh(self, local: LocalEndpoints | None = None):  # -> zenoh.Config
        """Build the ``zenoh.Config`` (``local``: this session's socket, when :attr:`local`)."""
        import zenoh

        conf = zenoh.Config.from_file(str(self.config_file)) if self.config_file is not None else zenoh.Config()
        for warning in self.exposure_warnings():
            log.warning(warning)
        for path, value in self.to_json5(local).items():
            try:
                conf.insert_json5(path, value)
            except Exception as e:  # zenoh raises ZError with the reason
                raise ConfigError(f"Zenoh rejected {path} = {value}: {e}") from None
        return conf
