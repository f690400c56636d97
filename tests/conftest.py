"""Suite-wide collection rules.

The suite runs in parallel with pytest-xdist (``scripts/test.sh``: ``-n auto --dist loadgroup``).
The tests that start local Ray instances (the grid, the Ray collector) share one xdist group, so
they run one after another on one worker: two local Ray clusters starting at the same time on a
2-core machine compete for ports, /tmp/ray sessions and the cores their timeouts were sized for.
"""
import pytest

RAY_MODULES = ("test_grid.py", "test_ray_collector.py")


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.name in RAY_MODULES:
            item.add_marker(pytest.mark.xdist_group("ray"))
