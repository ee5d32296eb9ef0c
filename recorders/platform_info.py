"""The platform a run computed on, as every record names it (metadata record `gaps.platform`).

`describe()` returns a flat {key: string} map (MCAP metadata is a string map; keys are
`group.name`): the CPU (vendor, model, flags), numpy's SIMD targets (baseline, compiled for
dispatch, found on this CPU, in use), each loaded OpenBLAS (library, kernel core, threads),
libc, kernel, OS, Python, cores, what `gaps.cpu_dispatch.pin` did, and `numerics`: the one
line naming everything that decides the computed bits. Two processes with the same `numerics`
compute the same record from the same command (docs/reproducibility.md says how far that is
measured); `compare()` says so in a sentence for `diff`, `recheck` and `resume`.
"""

from __future__ import annotations

import ctypes
import functools
import os
import platform
import sys
from dataclasses import dataclass
from importlib import metadata as importlib_metadata

import numpy as np

from gaps import cpu_dispatch

# numpy's x86 dispatch targets and the /proc/cpuinfo flags each needs (numpy's own definitions,
# abridged to what tells them apart): what the CPU offers whatever the pin disabled.
_X86_TARGET_FLAGS = {
    "X86_V3": ("avx2", "fma", "bmi1", "bmi2", "f16c", "movbe"),
    "X86_V4": ("avx512f", "avx512cd", "avx512bw", "avx512dq", "avx512vl"),
    "AVX512_ICL": ("avx512vbmi", "avx512_vbmi2", "avx512_vnni", "avx512_bitalg", "avx512_vpopcntdq", "avx512ifma"),
    "AVX512_SPR": ("avx512_fp16",),
}
NUMERIC_VERSIONS = ("numpy", "scipy", "mujoco")  # the packages whose code computes a record's numbers


def _cpuinfo() -> dict[str, str]:
    """vendor_id, model name, flags of the first CPU in /proc/cpuinfo (Linux); {} elsewhere."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            text = f.read(1 << 16)
    except OSError:
        return {}
    out: dict[str, str] = {}
    for line in text.splitlines():
        if not line.strip():
            if out:
                break
            continue
        key, _, value = line.partition(":")
        out.setdefault(key.strip(), value.strip())
    return out


def _openblas_libraries() -> list[str]:
    """Paths of the OpenBLAS libraries loaded in this process (numpy's, and scipy's once loaded)."""
    try:
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as f:
            paths = {line.split(None, 5)[-1].strip() for line in f if "openblas" in line.lower()}
    except OSError:
        return []
    return sorted(p for p in paths if p.startswith("/") and ".so" in p)


def _openblas_info(path: str) -> dict[str, str]:
    """Core, configuration and threads of a loaded OpenBLAS, through its own functions (the
    scipy-openblas builds prefix them with scipy_ and, for 64-bit integers, suffix 64_)."""
    try:
        lib = ctypes.CDLL(path, mode=os.RTLD_NOLOAD if hasattr(os, "RTLD_NOLOAD") else 0)
    except OSError:
        return {}
    out: dict[str, str] = {}
    for prefix in ("scipy_openblas", "openblas"):
        for suffix in ("64_", ""):
            fn = getattr(lib, f"{prefix}_get_corename{suffix}", None)
            if fn is None:
                continue
            fn.restype = ctypes.c_char_p
            out["core"] = (fn() or b"").decode(errors="replace")
            config = getattr(lib, f"{prefix}_get_config{suffix}")
            config.restype = ctypes.c_char_p
            out["config"] = (config() or b"").decode(errors="replace").strip()
            threads = getattr(lib, f"{prefix}_get_num_threads{suffix}")
            threads.restype = ctypes.c_int
            out["threads"] = str(threads())
            return out
    return out


@functools.cache  # a fact about the installation; importlib.metadata scans sys.path (~5 ms a name)
def _version(name: str) -> str:
    try:
        return importlib_metadata.version(name)
    except importlib_metadata.PackageNotFoundError:
        return "not installed"


def _os_name() -> str:
    try:
        return platform.freedesktop_os_release().get("PRETTY_NAME", platform.system())
    except OSError:
        return f"{platform.system()} {platform.release()}"


def describe() -> dict[str, str]:
    """The platform of this process (see the module docstring)."""
    from numpy._core._multiarray_umath import __cpu_baseline__, __cpu_dispatch__, __cpu_features__  # noqa: PLC0415

    cpu = _cpuinfo()
    flags = cpu.get("flags", "")
    flag_set = set(flags.split())
    in_use = [t for t in __cpu_dispatch__ if __cpu_features__.get(t)]
    if flag_set and platform.machine() in cpu_dispatch.X86_64:
        found = [t for t in __cpu_dispatch__ if all(f in flag_set for f in _X86_TARGET_FLAGS.get(t, (t.lower(),)))]
    else:
        found = in_use
    out = {
        "machine": platform.machine(),
        "cpu.vendor": cpu.get("vendor_id", ""),
        "cpu.model": cpu.get("model name", platform.processor()),
        "cpu.flags": flags,
        "cpu.cores": str(os.cpu_count() or 0),
        "numpy.version": np.__version__,
        "numpy.simd_baseline": " ".join(__cpu_baseline__),
        "numpy.simd_dispatch": " ".join(__cpu_dispatch__),
        "numpy.simd_found": " ".join(found),
        "numpy.simd_in_use": " ".join(in_use),
        "numpy.disabled": os.environ.get("NPY_DISABLE_CPU_FEATURES", ""),
        "libc": " ".join(platform.libc_ver()).strip(),
        "kernel": platform.release(),
        "os": _os_name(),
        "python": sys.version.split()[0],
        "pin.policy": cpu_dispatch.POLICY,
        **{f"pin.{k}": v for k, v in cpu_dispatch.outcome().items()},
    }
    for path in _openblas_libraries():
        owner = "scipy" if "scipy.libs" in path or "scipy_openblas-" in os.path.basename(path) else "numpy"
        for key, value in _openblas_info(path).items():
            out[f"blas.{owner}.{key}"] = value
        out[f"blas.{owner}.library"] = os.path.basename(path)
    out["numerics"] = numerics(out)
    return out


def numerics(desc: dict[str, str]) -> str:
    """The one line that decides a record's bits: architecture, numpy's SIMD in use, numpy's
    OpenBLAS kernel and threads, libc, and the versions of the packages that compute."""
    simd = desc.get("numpy.simd_in_use") or f"baseline {desc.get('numpy.simd_baseline', '?')}"
    blas = f"OpenBLAS {desc.get('blas.numpy.core', '?')} x{desc.get('blas.numpy.threads', '?')}"
    versions = " ".join(f"{name} {_version(name) if name != 'numpy' else desc.get('numpy.version', '?')}"
                        for name in NUMERIC_VERSIONS)
    return f"{desc.get('machine', '?')}; numpy SIMD {simd}; {blas}; {desc.get('libc', '?')}; {versions}"


def as_json(desc: dict[str, str] | None) -> dict | None:
    """The flat map as nested JSON ({"cpu": {"vendor": ...}, ...}); lists stay strings. A key
    that collides with another's group (a hand-edited record: "cpu" beside "cpu.model") stays
    flat under its full name: nothing is dropped, nothing raises."""
    if not isinstance(desc, dict):
        return None
    out: dict = {}
    for key, value in sorted(desc.items(), key=lambda kv: str(kv[0])):
        parts = str(key).split(".")
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                break
        if isinstance(node, dict) and not isinstance(node.get(parts[-1]), dict):
            node[parts[-1]] = value
        else:
            out[str(key)] = value
    return out


SHOWN = 160  # characters of a recorded platform field shown in a sentence (a record is data, not trusted to be short)


def shown(value) -> str:
    """A recorded value for a sentence: cut to SHOWN characters, saying how long it was."""
    text = str(value)
    return text if len(text) <= SHOWN else f"{text[:SHOWN]}... ({len(text)} characters)"


def summary(desc: dict[str, str]) -> str:
    """One line for people: CPU, SIMD in use, BLAS kernel, OS."""
    def get(key: str, default: str = "?") -> str:
        return shown(desc.get(key) or default)

    cpu = get("cpu.model", desc.get("machine") or "?")
    simd = get("numpy.simd_in_use", "baseline only")
    pinned = "pinned" if desc.get("pin.applied") == "yes" else f"not pinned ({get('pin.reason', 'unknown')})"
    return (f"{cpu} ({get('cpu.vendor')}); numpy SIMD {simd}; OpenBLAS {get('blas.numpy.core')} "
            f"x{get('blas.numpy.threads')}; {pinned}; {get('os')}")


@dataclass(frozen=True)
class PlatformComparison:
    same_numerics: bool | None  # None: the record names no platform
    same_cpu: bool | None
    sentence: str


def compare(recorded: dict[str, str] | None, current: dict[str, str] | None,
            what: str = "the record") -> PlatformComparison:
    """What it means for exactness that `recorded` (a record's platform) is not `current` (this
    process's, or another record's: either may be damaged or lack its `numerics`)."""
    if not isinstance(recorded, dict) or "numerics" not in recorded:
        why = "made before records named theirs" if not recorded else "its platform record lacks the numerics line"
        return PlatformComparison(None, None, f"{what} names no platform ({why}): "
                                  "computed values may differ from it in the last bits; decisions are compared exactly")
    if not isinstance(current, dict) or "numerics" not in current:
        return PlatformComparison(None, None, f"{what} was made on {summary(recorded)}; the other side names no "
                                  "numerical paths: computed values may differ in the last bits, decisions are "
                                  "compared exactly")
    same_numerics = recorded["numerics"] == current["numerics"]
    same_cpu = (recorded.get("cpu.model"), recorded.get("cpu.vendor")) == (current.get("cpu.model"), current.get("cpu.vendor"))
    if same_numerics and same_cpu:
        return PlatformComparison(True, True, f"{what} was made on this platform ({summary(recorded)})")
    if same_numerics:
        return PlatformComparison(True, False, f"{what} was made on another CPU ({shown(recorded.get('cpu.model', '?'))}) "
                                  "with the same numerical paths: the same bits are expected")
    return PlatformComparison(False, same_cpu, f"{what} was made with other numerical paths ({shown(recorded['numerics'])}; "
                              f"here: {shown(current['numerics'])}): computed values may differ in the last bits, "
                              "decisions should agree")
