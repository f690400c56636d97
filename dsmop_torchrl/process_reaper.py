"""No process outlives its driver: a watchdog that ends a dead driver's descendants.

A local Ray instance is a tree of processes under the process that called ``ray.init``: the GCS
server and the raylet are its children, the dashboard and runtime-env agents and the workers the
raylet's. Ray ends the direct children when the driver dies (fate sharing), but after a SIGKILL of
the driver the raylet's own children are left running. :func:`start_reaper` starts a small
watchdog process beside the driver. Every ``poll_s`` it records the driver's descendants (from
``/proc``). Once the driver is gone, however it ended, the watchdog sends SIGTERM to every recorded
process still alive (the same PID *and* start time, so a reused PID is never hit). It waits
``grace_s``, sends SIGKILL to what is left, and exits. The watchdog runs in its own session, so a
Ctrl-C in the driver's terminal does not reach it. Linux only (``/proc``): elsewhere
:func:`start_reaper` returns None and nothing changes.

    python dsmop_torchrl/process_reaper.py <driver-pid> [poll_s] [grace_s]   # what start_reaper runs
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

PROC = Path("/proc")


def _stat(pid: int) -> tuple[int, int] | None:
    """``(ppid, start time)`` of a live process, None if it is gone (or a zombie)."""
    try:
        text = (PROC / str(pid) / "stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()  # the command name may hold spaces and parentheses
    if fields[0] in ("Z", "X"):
        return None
    return int(fields[1]), int(fields[19])


def process_table() -> dict[int, tuple[int, int]]:
    """Every live process: ``pid -> (ppid, start time)``."""
    table = {}
    for entry in PROC.iterdir():
        if entry.name.isdigit():
            st = _stat(int(entry.name))
            if st is not None:
                table[int(entry.name)] = st
    return table


def descendants(pid: int, table: dict[int, tuple[int, int]] | None = None) -> dict[int, int]:
    """The live descendants of ``pid``: ``pid -> start time``."""
    table = process_table() if table is None else table
    children: dict[int, list[int]] = {}
    for p, (ppid, _) in table.items():
        children.setdefault(ppid, []).append(p)
    found, stack = {}, list(children.get(pid, []))
    while stack:
        p = stack.pop()
        if p not in found:
            found[p] = table[p][1]
            stack.extend(children.get(p, []))
    return found


def _alive(pid: int, start: int) -> bool:
    st = _stat(pid)
    return st is not None and st[1] == start


def reap(tracked: dict[int, int], grace_s: float = 5.0) -> list[int]:
    """SIGTERM, then after ``grace_s`` SIGKILL, every tracked process still alive (its start time
    unchanged), with the descendants they have now. Returns the PIDs signalled."""
    table = process_table()
    tracked = dict(tracked)
    for pid in [p for p, start in tracked.items() if _alive(p, start)]:
        tracked.update(descendants(pid, table))
    live = [p for p, start in tracked.items() if _alive(p, start)]
    for sig, wait in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 0.0)):
        for p in live:
            if _alive(p, tracked[p]):
                try:
                    os.kill(p, sig)
                except OSError:
                    pass
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline and any(_alive(p, tracked[p]) for p in live):
            time.sleep(0.1)
    return live


def watch(driver: int, poll_s: float = 0.5, grace_s: float = 5.0, ready=None) -> list[int]:
    """Track ``driver``'s descendants until it is gone, then :func:`reap` them. ``ready``: called
    once the first record is taken."""
    me = os.getpid()
    first = _stat(driver)
    tracked: dict[int, int] = {}
    while first is not None and _alive(driver, first[1]):
        now = descendants(driver)
        now.pop(me, None)
        tracked.update(now)
        if ready is not None:
            ready()
            ready = None
        time.sleep(poll_s)
    return reap(tracked, grace_s)


def start_reaper(poll_s: float = 0.5, grace_s: float = 5.0) -> subprocess.Popen | None:
    """Start the watchdog of this process (the module docstring) and return once it has taken its
    first record; None where there is no ``/proc``. It runs this file as a script, so that it starts
    in milliseconds: the standard library only, not the package's torch imports."""
    if not (PROC / str(os.getpid()) / "stat").is_file():
        return None
    proc = subprocess.Popen([sys.executable, "-S", __file__, str(os.getpid()), str(poll_s), str(grace_s)],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True, start_new_session=True)
    proc.stdout.readline()  # "ready"
    proc.stdout.close()
    return proc


def main(argv: list[str]) -> int:
    if not 1 <= len(argv) <= 3:
        print(__doc__.strip().splitlines()[-1].strip(), file=sys.stderr)
        return 2
    def ready() -> None:
        try:
            print("ready", flush=True)
            sys.stdout.close()  # the driver may be gone: nothing more is written there
        except OSError:
            pass

    watch(int(argv[0]), *(float(a) for a in argv[1:]), ready=ready)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
