"""How many CPU cores this process may use (its affinity mask, not the machine's count)."""

from __future__ import annotations

import os

__all__ = ["usable_cores"]


def usable_cores() -> int:
    """Cores this process may run on: ``sched_getaffinity`` where the OS has it (a container
    or ``taskset`` limits it), else ``os.cpu_count()``; at least 1."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1
