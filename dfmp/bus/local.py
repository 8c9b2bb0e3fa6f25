"""The local bus: one unix socket per Zenoh session in a private per-user folder.

    /tmp/dfmp-<uid>/            mode 0700, owned by this user ($DFMP_RUNTIME_DIR overrides the place)
        <pid>-<n>-<hex>.sock    one per open session (Zenoh listens on it, and removes it on close;
                                its ``.sock.lock`` beside it may stay behind)

A session reserves its file *before* it lists the folder (a socket bound and closed at once leaves
the file), then connects to every other file there. Of two sessions that start at the same moment
at least one therefore sees the other; a file whose owner has not begun to listen yet is retried
by Zenoh, and gossip completes the mesh. A file whose process is gone (SIGKILL) is removed by the
next session that lists the folder.

Why a folder in ``/tmp`` and not ``$XDG_RUNTIME_DIR``: every process of a deployment must pick the
same folder, and ``XDG_RUNTIME_DIR`` is set in a login shell but not under ``env -i``, cron, ssh
commands or service managers. Like tmux (``/tmp/tmux-<uid>``), a folder that exists but is not a
real directory owned by this user is refused, so another user cannot plant one.
"""

from __future__ import annotations

import itertools
import os
import secrets
import socket
import stat
import tempfile
from dataclasses import dataclass
from pathlib import Path

from dfmp.errors import ConfigError

SUFFIX = ".sock"
_COUNTER = itertools.count()


@dataclass(frozen=True)
class LocalEndpoints:
    """One session's place in the local folder: the endpoint it listens on and those it connects to."""

    path: Path
    listen: str
    connect: tuple[str, ...]


def runtime_dir(configured: Path | None = None) -> Path:
    """The local folder: ``configured``, else ``$DFMP_RUNTIME_DIR``, else ``/tmp/dfmp-<uid>``."""
    if configured is not None:
        return Path(configured)
    if env := os.environ.get("DFMP_RUNTIME_DIR"):
        return Path(env)
    return Path(tempfile.gettempdir()) / f"dfmp-{os.geteuid()}"


def ensure_private_dir(path: Path) -> Path:
    """Create ``path`` with mode 0700, or check that the existing one is ours and private.

    Raises:
        ConfigError: it is a symlink or not a directory, or belongs to another user.
    """
    try:
        os.mkdir(path, 0o700)
    except FileExistsError:
        pass
    except OSError as e:
        raise ConfigError(f"cannot create the bus folder {path}: {e.strerror}") from None
    st = os.lstat(path)
    if not stat.S_ISDIR(st.st_mode):
        raise ConfigError(f"the bus folder {path} is not a directory (a symlink or a file): remove it or set DFMP_RUNTIME_DIR")
    if st.st_uid != os.geteuid():
        raise ConfigError(f"the bus folder {path} belongs to uid {st.st_uid}, not to this user ({os.geteuid()}): "
                          "remove it or set DFMP_RUNTIME_DIR")
    if stat.S_IMODE(st.st_mode) != 0o700:
        os.chmod(path, 0o700)
    return path


def endpoint(path: Path) -> str:
    return f"unixsock-stream/{path}"


def _pid_of(name: str) -> int | None:
    head = name.split("-", 1)[0]
    return int(head) if head.isdigit() else None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def reserve(configured: Path | None = None) -> LocalEndpoints:
    """Reserve this session's socket file, prune dead ones, and list the others to connect to."""
    folder = ensure_private_dir(runtime_dir(configured))
    path = folder / f"{os.getpid()}-{next(_COUNTER)}-{secrets.token_hex(3)}{SUFFIX}"
    if len(str(path).encode()) > 100:
        raise ConfigError(f"the bus folder path {folder} is too long for a unix socket (keep it under 60 characters)")
    placeholder = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        placeholder.bind(str(path))
    finally:
        placeholder.close()
    others = []
    for entry in sorted(folder.iterdir()):
        if entry.name == path.name or not entry.name.endswith((SUFFIX, SUFFIX + ".lock")):
            continue
        pid = _pid_of(entry.name)
        if pid is not None and not _alive(pid):  # a killed session's socket (and Zenoh's lock file beside it)
            entry.unlink(missing_ok=True)
        elif entry.name.endswith(SUFFIX):
            others.append(endpoint(entry))
    return LocalEndpoints(path, endpoint(path), tuple(others))


def release(local: LocalEndpoints) -> None:
    """Remove the session's socket file (Zenoh does on a clean close; this covers a failed open)."""
    local.path.unlink(missing_ok=True)
