"""The run-directory lock (dsmop_torchrl/run_lock.py) against real processes: a live holder is
refused by PID and host, a killed holder's lock is taken over with a note, a lock that a forked
child keeps after its recorded holder died is refused, and a released lock leaves nothing behind."""
import json
import os
import signal
import socket
import subprocess

import pytest
from recipe_helpers import lock_holder as holder

from dsmop_torchrl import run_lock

def test_a_live_holder_is_refused_by_pid_and_host_and_a_killed_ones_lock_is_taken_over(tmp_path):
    d = tmp_path / "run"
    proc = holder(d)
    try:
        info = json.loads((d / run_lock.LOCK_NAME).read_text())
        assert info["pid"] == proc.pid and info["host"] == socket.gethostname()
        with pytest.raises(run_lock.DirInUse, match=rf"PID {proc.pid} on host {socket.gethostname()}"):
            run_lock.acquire(d, what="output_dir 'x'")
        assert run_lock.held(d) is None
    finally:
        proc.kill()
        proc.wait()
    # SIGKILL: the kernel released the flock; the file with the dead PID is still there
    assert json.loads((d / run_lock.LOCK_NAME).read_text())["pid"] == proc.pid
    notes = []
    lock = run_lock.acquire(d, note=notes.append)
    try:
        assert len(notes) == 1 and f"PID {proc.pid}" in notes[0] and "took over" in notes[0]
        assert json.loads((d / run_lock.LOCK_NAME).read_text())["pid"] == os.getpid()
    finally:
        run_lock.release(lock)
    assert not (d / run_lock.LOCK_NAME).exists() and d.is_dir()  # the directory existed before: kept


def test_a_lock_kept_by_a_forked_child_of_a_dead_holder_is_refused(tmp_path):
    d = tmp_path / "run"
    proc = holder(d, mode="fork")
    proc.kill()
    proc.wait()
    pid = json.loads((d / run_lock.LOCK_NAME).read_text())["pid"]
    try:
        with pytest.raises(run_lock.DirInUse, match=rf"recorded holder PID {pid} .* no longer running.*fuser"):
            run_lock.acquire(d)
    finally:
        out = subprocess.run(["pgrep", "-f", f"{d} fork"], capture_output=True, text=True).stdout.split()
        for child in {int(p) for p in out} - {os.getpid()}:  # the orphan this test made, found by its argument
            os.kill(child, signal.SIGKILL)


def test_reentrant_in_one_process_and_a_created_directory_goes_with_the_lock(tmp_path):
    d = tmp_path / "a" / "b" / "run"
    outer = run_lock.acquire(d)
    inner = run_lock.acquire(d)
    assert inner is outer and run_lock.held(d) is outer
    run_lock.release(inner)
    assert (d / run_lock.LOCK_NAME).exists()  # still held once
    run_lock.release(outer)
    assert not (tmp_path / "a").exists()  # acquire created a/b/run, nothing else came: all removed
    kept = tmp_path / "kept"
    lock = run_lock.acquire(kept)
    (kept / "metrics.jsonl").write_text("{}\n")
    run_lock.release(lock)
    assert sorted(p.name for p in kept.iterdir()) == ["metrics.jsonl"]
