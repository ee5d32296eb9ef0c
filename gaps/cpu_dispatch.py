"""Pin the CPU-dependent code paths of numpy and OpenBLAS, so that a run computes the same bits
on every x86-64 CPU.

Two libraries choose their kernels by the CPU, once, when they load:

* numpy dispatches many float64 ufuncs (exp, log, power, sin, cos, tan, arctan2, ...) to
  AVX-512 kernels on CPUs that have AVX-512; those differ from the baseline kernels in the last
  bit (measured: docs/reproducibility.md). `gamma ** arange(H)` in the gradient and the
  split test's statistics go through them.
* OpenBLAS (numpy's and scipy's) picks dot/gemv/gemm kernels by CPU model (SkylakeX, Haswell,
  Zen, ...), which sum in different orders, and splits long reductions over threads.

`pin()` sets the environment variables both read at load time -- numpy on its baseline
(x86-64-v2: every target in `NUMPY_DISPATCH_X86` disabled), OpenBLAS on its Nehalem kernels,
one BLAS thread -- which every x86-64 CPU numpy supports can run. It must run before numpy is
imported, so `gaps/__init__.py` calls it first; processes the toolkit starts (sweep workers,
Ray workers, the Rerun writer) inherit the variables. A variable the user set is left as it
is, `GAPS_CPU_DISPATCH=native` leaves everything as the libraries would choose, and a numpy
imported before `gaps` keeps the paths it chose: the record's platform
(`recorders.platform_info`) says which paths a run used, whatever happened here.

No numpy import here: this module runs before numpy exists in the process.
"""

from __future__ import annotations

import os
import platform
import sys

POLICY = "x86-64-v2 baseline: numpy without dispatched SIMD kernels, OpenBLAS Nehalem kernels, 1 BLAS thread"
# numpy 2.4's x86 dispatch targets (numpy._core._multiarray_umath.__cpu_dispatch__). A name numpy
# does not dispatch is ignored (with an ImportWarning), one the CPU lacks is already off.
NUMPY_DISPATCH_X86 = ("X86_V3", "X86_V4", "AVX512_ICL", "AVX512_SPR")
PINNED_ENVIRONMENT = {
    "NPY_DISABLE_CPU_FEATURES": " ".join(NUMPY_DISPATCH_X86),
    "OPENBLAS_CORETYPE": "Nehalem",  # SSE kernels: run on any x86-64-v2 CPU (Haswell kernels need AVX2)
    "OPENBLAS_NUM_THREADS": "1",  # a reduction split over threads sums in another order
}
BLAS_CORE = PINNED_ENVIRONMENT["OPENBLAS_CORETYPE"]
OPT_OUT = "GAPS_CPU_DISPATCH"  # "native": do not pin
X86_64 = ("x86_64", "AMD64", "amd64")

_outcome: dict[str, str] = {}  # what pin() did in this process (a fact about the process, set once)


def _numpy_loaded() -> bool:
    return "numpy" in sys.modules or "numpy._core._multiarray_umath" in sys.modules


def pin() -> dict[str, str]:
    """Set the pinned environment (where the user has not set a variable; an empty one counts as
    unset, as numpy and OpenBLAS read it) if numpy is not yet loaded. Returns what was done:
    {"applied": "yes"|"partly"|"no", "reason": ..., and "ignored": ... when GAPS_CPU_DISPATCH
    has a value other than "native"}. Idempotent."""
    if _outcome:
        return dict(_outcome)
    choice = os.environ.get(OPT_OUT, "").strip()
    if choice and choice.lower() != "native":
        _outcome["ignored"] = f"{OPT_OUT}={choice!r} (only 'native' turns the pin off)"
    if platform.machine() not in X86_64:
        _outcome.update(applied="no", reason=f"{platform.machine()}: the pin is for x86-64 only")
    elif choice.lower() == "native":
        _outcome.update(applied="no", reason=f"{OPT_OUT}=native")
    elif _numpy_loaded():  # numpy read the environment this process started with (a child inherits the pin)
        differ = [k for k, v in PINNED_ENVIRONMENT.items() if os.environ.get(k) != v]
        if not differ:
            _outcome.update(applied="yes", reason="set before numpy was imported (inherited)")
        elif len(differ) < len(PINNED_ENVIRONMENT):
            _outcome.update(applied="partly", reason=f"set before numpy was imported (inherited), but for the user's "
                                                     f"{', '.join(differ)}")
        else:
            _outcome.update(applied="no", reason="numpy was imported before gaps: it keeps the paths it chose")
    else:
        kept = []
        for name, value in PINNED_ENVIRONMENT.items():
            if name == "NPY_DISABLE_CPU_FEATURES" and os.environ.get("NPY_ENABLE_CPU_FEATURES"):
                kept.append("NPY_ENABLE_CPU_FEATURES")  # numpy refuses both at once
                continue
            current = os.environ.get(name, "")
            if not current:
                os.environ[name] = value
            elif current != value:
                kept.append(name)
        _outcome.update(applied="partly" if kept else "yes",
                        reason=f"kept the user's {', '.join(kept)}" if kept else "set before numpy was imported")
    return dict(_outcome)


def outcome() -> dict[str, str]:
    """What `pin()` did in this process ({} if it never ran)."""
    return dict(_outcome)
