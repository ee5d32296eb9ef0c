"""How much memory an analysis may take here, so that one that would not fit is refused up front
(saying how much it would need) instead of growing until the machine swaps or kills it."""

from __future__ import annotations

import os
import resource

from gaps.config import MEMORY_BUDGET


def available() -> tuple[int, str]:
    """(bytes an analysis may allocate, what bounds it): the project's budget, this process's
    address-space and data limits (less what it maps already), a cgroup's memory limit, and
    80% of the machine's memory -- whichever is smallest."""
    bounds = [(MEMORY_BUDGET, "the project's memory budget")]
    mapped = _mapped_bytes()
    for name in ("RLIMIT_AS", "RLIMIT_DATA"):
        soft = resource.getrlimit(getattr(resource, name))[0]
        if soft != resource.RLIM_INFINITY:
            bounds.append((max(soft - mapped, 0), f"this process's {name} (ulimit)"))
    cgroup = _read_int("/sys/fs/cgroup/memory.max")
    if cgroup is not None:
        bounds.append((cgroup, "the memory limit of this cgroup"))
    try:
        bounds.append((int(0.8 * os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")), "80% of this machine's memory"))
    except (ValueError, OSError, AttributeError):  # pragma: no cover - no sysconf
        pass
    return min(bounds)


def refuse_if_too_large(need: int, what: str, fewer: str) -> None:
    """ValueError (one line) when `need` bytes do not fit here; `fewer` says what would."""
    have, bound = available()
    if need > have:
        raise ValueError(f"{what} would need about {need / 1e9:.3g} GB of memory and {have / 1e9:.3g} GB fit here "
                         f"({bound}); {fewer}")


def _mapped_bytes() -> int:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def _read_int(path: str) -> int | None:
    try:
        with open(path) as f:
            text = f.read().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None
