"""Ray, bounded: no process outlives its driver, even after a SIGKILL (dsmop_torchrl/process_reaper.py),
and a Ray address that answers nothing is refused within seconds, naming the address given
(dsmop_torchrl/local_ray.py::check_reachable), before any work."""
import importlib.util
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import pytest
from recipe_helpers import ROOT

from dsmop_torchrl.local_ray import check_reachable, ray_endpoint
from dsmop_torchrl.process_reaper import _stat, descendants

linux = pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="needs /proc")
needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="needs ray (pip install .[ray])")

# a driver that starts (or not) the reaper, then a child and a grandchild that would sleep for minutes
DRIVER = textwrap.dedent("""
    import subprocess, sys, time
    from dsmop_torchrl.process_reaper import start_reaper
    if sys.argv[1] == "reaper":
        start_reaper(poll_s=0.2, grace_s=2.0)
    child = subprocess.Popen([sys.executable, "-c",
        "import subprocess, sys, time; g = subprocess.Popen(['sleep', '300']); print(g.pid, flush=True); time.sleep(300)"],
        stdout=subprocess.PIPE, text=True)
    print(child.pid, child.stdout.readline().strip(), flush=True)
    time.sleep(300)
""")


def alive(pid: int) -> bool:
    return _stat(pid) is not None


def wait_gone(pids, timeout_s: float) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while any(alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.2)
    return [p for p in pids if alive(p)]


def kill_all(pids) -> None:
    for p in pids:
        try:
            os.kill(p, signal.SIGKILL)
        except OSError:
            pass


@linux
@pytest.mark.parametrize("reaper", [True, False], ids=["with_reaper", "without"])
def test_a_sigkilled_drivers_descendants_end_with_it_only_under_the_reaper(reaper):
    """The control (no reaper) shows what the reaper prevents: the orphans live on."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    driver = subprocess.Popen([sys.executable, "-c", DRIVER, "reaper" if reaper else "none"], stdout=subprocess.PIPE,
                              text=True, env=env)
    child, grandchild = (int(x) for x in driver.stdout.readline().split())
    try:
        time.sleep(0.6)  # a few polls: the reaper has seen both
        os.kill(driver.pid, signal.SIGKILL)
        driver.wait()
        left = wait_gone([child, grandchild], timeout_s=10.0 if reaper else 2.0)
        assert left == ([] if reaper else [child, grandchild])
    finally:
        kill_all([child, grandchild])


@linux
def test_descendants_are_the_whole_tree_below_a_process():
    proc = subprocess.Popen([sys.executable, "-c",
                             "import subprocess, time; subprocess.Popen(['sleep', '30']); time.sleep(30)"])
    try:
        deadline = time.monotonic() + 10
        while len(descendants(proc.pid)) < 1 and time.monotonic() < deadline:
            time.sleep(0.1)
        below = descendants(os.getpid())
        assert proc.pid in below and len(descendants(proc.pid)) == 1
        assert set(descendants(proc.pid)) <= set(below)  # the grandchild too
    finally:
        kill_all([*descendants(proc.pid), proc.pid])
        proc.wait()


def closed_port() -> int:
    """A local TCP port nothing listens on (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("address, endpoint", [
    ("10.0.0.1:6379", ("10.0.0.1", 6379)),
    ("ray://head:10001", ("head", 10001)),
    ("ray://head", ("head", 10001)),
    ("[::1]:6379", ("::1", 6379)),
])
def test_ray_addresses_parse_to_their_endpoint(address, endpoint):
    assert ray_endpoint(address) == endpoint


@pytest.mark.parametrize("address", ["head", "head:port", "head:0", ":6379", " "])
def test_a_ray_address_of_no_known_form_names_itself(address):
    with pytest.raises(ValueError, match="Ray address|non-empty"):
        ray_endpoint(address)


def test_an_address_nothing_answers_is_refused_within_seconds_naming_it():
    address = f"127.0.0.1:{closed_port()}"
    t0 = time.monotonic()
    with pytest.raises(ConnectionError, match=f"no Ray cluster answers at '{address}'"):
        check_reachable(address, timeout_s=2.0)
    assert time.monotonic() - t0 < 3.0
    with socket.socket() as server:  # and one that listens is accepted
        server.bind(("127.0.0.1", 0))
        server.listen()
        assert check_reachable(f"127.0.0.1:{server.getsockname()[1]}", timeout_s=2.0)[1] == server.getsockname()[1]


@needs_ray
def test_a_collector_address_nothing_answers_is_a_config_error_before_training():
    from test_ray_collector import validate

    from dsmop_torchrl.train.spec.schema import ConfigError

    address = f"127.0.0.1:{closed_port()}"
    with pytest.raises(ConfigError, match=f"collector.ray_address: no Ray cluster answers at '{address}'"):
        validate(["collector.backend=ray", f"collector.ray_address={address}"])


GRID = ROOT / "recipes" / "grid.py"
SMOKE = ROOT / "recipes" / "grids" / "smoke.yaml"


def grid_env(ray_tmpdir: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env.update(OMP_NUM_THREADS="1", RAY_USAGE_STATS_ENABLED="0", RAY_TMPDIR=ray_tmpdir, PYTHONPATH=str(ROOT))
    return env


@pytest.mark.slow
@needs_ray
def test_a_grid_address_nothing_answers_exits_2_within_seconds(tmp_path):
    address = f"127.0.0.1:{closed_port()}"
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, str(GRID), str(SMOKE), "--out", str(tmp_path / "g"), "--address", address],
                          capture_output=True, text=True, timeout=120, env=grid_env(tempfile.gettempdir()), cwd=ROOT)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert f"--address: no Ray cluster answers at '{address}'" in proc.stderr
    assert time.monotonic() - t0 < 60  # the imports, then a 5 s probe: not Ray's minutes of retries


@pytest.mark.slow
@needs_ray
@linux
def test_no_ray_process_is_left_after_a_sigkill_of_the_grid_driver(tmp_path):
    """The grid driver, SIGKILLed while its local Ray instance runs a trial: every process of that
    instance (marked by this test's RAY_TMPDIR in its environment) is gone within seconds."""
    from test_ray_collector import ray_processes

    ray_tmpdir = tempfile.mkdtemp(prefix="dsk", dir="/tmp")  # short: Ray's socket paths < 108 characters
    out = tmp_path / "g"
    driver = subprocess.Popen([sys.executable, str(GRID), str(SMOKE), "--out", str(out), "--num-cpus", "1",
                               "--seeds", "0", "--override", "epochs=50"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, env=grid_env(ray_tmpdir), cwd=ROOT)
    seen = []
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and not list(out.glob("*/seed0/metrics.jsonl")):
            assert driver.poll() is None, "the grid ended before its first trial started"
            time.sleep(0.5)
        assert list(out.glob("*/seed0/metrics.jsonl")), "no trial started within 240 s"
        seen = ray_processes(ray_tmpdir)
        assert len(seen) >= 3  # the GCS server, the raylet, the trial's worker at least
        os.kill(driver.pid, signal.SIGKILL)
        driver.wait()
        assert wait_gone(seen, timeout_s=30.0) == []
        assert ray_processes(ray_tmpdir) == []
    finally:
        if driver.poll() is None:
            driver.kill()
        kill_all(ray_processes(ray_tmpdir))
        shutil.rmtree(ray_tmpdir, ignore_errors=True)
