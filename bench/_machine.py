"""Machine facts printed with every benchmark's JSON."""

from __future__ import annotations

import contextlib
import os
import platform
import sys
from importlib import metadata

PACKAGES = ("numpy", "torch", "gymnasium", "networkx", "lark", "nle", "minihack", "minigrid")


def machine_info() -> dict:
    info = {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": sys.version.split()[0],
    }
    with contextlib.suppress(OSError, AttributeError):
        info["load_average"] = [round(x, 2) for x in os.getloadavg()]
    for name in PACKAGES:
        with contextlib.suppress(metadata.PackageNotFoundError):
            info[name] = metadata.version(name)
    return info
