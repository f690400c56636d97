"""One process at a time in a run directory (a training run's, a grid's): an exclusive ``flock`` on
``<dir>/.lock``, taken before anything is written there and held for the whole run.

The lock file holds ``{"pid", "host", "started"}`` of its holder, for the message that refuses a
second process. The kernel releases a ``flock`` when its holder dies, however it dies (SIGKILL
included), so a lock file left by a dead process is taken over, with a note. A lock still held
although its recorded holder is gone (a process it forked, e.g. a worker, keeps the open file) is
refused too, naming the recorded PID.

Locks are per process and reentrant: a process taking a lock it already holds (a grid's driver
around ``run_grid``) counts it, and the last :func:`release` frees it. A released lock's file is
removed, and so is a directory that :func:`acquire` created and that is empty again (a refused start
leaves nothing behind). A file whose name starts with a dot is neither a run's marker nor one of its
outputs, so the lock never makes a directory look as if it held a run.
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

LOCK_NAME = ".lock"


class DirInUse(RuntimeError):
    """The directory is locked by another live process; the message names its PID and host."""


@dataclass
class DirLock:
    """A held lock: the directory, the lock file's descriptor, how often this process took it."""

    directory: Path
    fd: int
    created: Path | None  # the outermost directory acquire() created (None: the directory existed)
    depth: int = 1

    @property
    def path(self) -> Path:
        return self.directory / LOCK_NAME


#: the locks this process holds, by the directory's real path
_HELD: dict[str, DirLock] = {}


def _host() -> str:
    return socket.gethostname()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _read_holder(fd: int) -> dict | None:
    """The lock file's JSON (``None`` when empty or not ours: a holder between its flock and its write)."""
    try:
        raw = os.pread(fd, 4096, 0)
        info = json.loads(raw.decode())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    return info if isinstance(info, dict) and isinstance(info.get("pid"), int) else None


def _describe(info: dict | None) -> str:
    if info is None:
        return "a process that has not written its PID yet"
    return f"PID {info['pid']} on host {info.get('host', '?')} (since {info.get('started', '?')})"


def _same_file(fd: int, path: Path) -> bool:
    """Whether ``path`` still names the open file ``fd`` (a holder removes the file on release)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return False
    own = os.fstat(fd)
    return (st.st_dev, st.st_ino) == (own.st_dev, own.st_ino)


def acquire(directory: str | os.PathLike, what: str = "the directory", advice: str = "",
            note: Callable[[str], None] = lambda s: print(s, file=sys.stderr, flush=True)) -> DirLock:
    """Lock ``directory`` (created if needed) for this process, or raise :class:`DirInUse` naming the
    holder's PID and host. ``what`` names the directory in messages (``output_dir 'runs/x'``),
    ``advice`` ends the refusal (what to do instead). Raises ``OSError`` if the directory or its lock
    file cannot be created (not writable)."""
    directory = Path(directory)
    key = os.path.realpath(directory)
    held = _HELD.get(key)
    if held is not None:
        held.depth += 1
        return held
    created = None
    for d in (directory, *directory.parents):  # the outermost one that does not exist yet
        if d.exists():
            break
        created = d
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / LOCK_NAME
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            if err.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                os.close(fd)
                raise
            info = None
            for _ in range(20):  # a holder that has just taken the lock writes its PID next
                info = _read_holder(fd)
                if info is not None:
                    break
                time.sleep(0.05)
            os.close(fd)
            if info is not None and info.get("host") == _host() and not _pid_alive(info["pid"]):
                raise DirInUse(f"{what} is locked ({path}) by a process that outlived its recorded holder "
                               f"{_describe(info)}, which is no longer running: a process it started still "
                               f"holds the lock (`fuser {path}` names it); end that process") from None
            raise DirInUse(f"{what} is in use by another process: {_describe(info)} holds {path}"
                           + (f"; {advice}" if advice else "")) from None
        if _same_file(fd, path):
            break
        os.close(fd)  # the previous holder removed it on release: lock the file now there
    previous = _read_holder(fd)
    if previous is not None and previous["pid"] != os.getpid():
        note(f"note: took over the lock {path} left by {_describe(previous)}, which ended without releasing it")
    data = json.dumps({"pid": os.getpid(), "host": _host(),
                       "started": datetime.now(timezone.utc).isoformat(timespec="seconds")}).encode()
    os.ftruncate(fd, 0)
    os.pwrite(fd, data, 0)
    lock = DirLock(directory, fd, created)
    _HELD[key] = lock
    return lock


def release(lock: DirLock) -> None:
    """Undo one :func:`acquire`; the last removes the lock file (and the directory, if it created it
    and nothing else is there) and frees the lock."""
    lock.depth -= 1
    if lock.depth > 0:
        return
    for key, held in list(_HELD.items()):
        if held is lock:
            del _HELD[key]
    try:
        if _same_file(lock.fd, lock.path):
            lock.path.unlink()  # still locked: a process that opens the old file sees it gone and retries
    finally:
        os.close(lock.fd)
    if lock.created is not None:
        d = lock.directory
        while True:
            try:
                d.rmdir()  # only if empty
            except OSError:
                break
            if d == lock.created:
                break
            d = d.parent


def held(directory: str | os.PathLike) -> DirLock | None:
    """The lock this process holds on ``directory``, if any."""
    return _HELD.get(os.path.realpath(directory))
