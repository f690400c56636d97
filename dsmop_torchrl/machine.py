"""What machine produced a number: results.json files and the benchmarks record it, because the same
code rounds differently on another CPU (numpy's summation and BLAS paths), so a table mixes no
machine types without saying so."""
from __future__ import annotations

import os
import platform
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``'s ``model name``; else ``platform``'s)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def machine_info() -> dict:
    """``{"cpu", "cores", "python", "numpy", "torch"}`` of this process's machine and stack."""
    import numpy
    import torch

    return {"cpu": cpu_model(), "cores": os.cpu_count(), "python": platform.python_version(),
            "numpy": numpy.__version__, "torch": torch.__version__}
