"""The numerical kernels every ghcli process runs with, fixed so that results do not depend on the CPU.

NumPy, PyTorch and MKL choose SIMD kernels at run time from what the CPU offers (SSE, AVX2,
AVX-512), and different kernels round differently in the last bit (NumPy's tanh differs
between its AVX2 and baseline paths on this project's machine; its AVX-512 exp and log differ
from glibc's).  Over a month of closed loops such bits decide which NMPC solve fails and
where a DAgger trajectory goes.  ``pin()`` sets, before NumPy and PyTorch are imported and
unless the user set them:

* ``NPY_DISABLE_CPU_FEATURES``: NumPy's dispatched kernels off, its x86-64-v2 baseline on;
* ``ATEN_CPU_CAPABILITY=avx2`` on a CPU with AVX2 (``default`` without), and ``MKL_CBWR=COMPATIBLE``:
  PyTorch's AVX2 kernels on every AVX2 machine (an AVX-512 one would otherwise take its own), and
  MKL's compatible path (training is one thread already: ``stages.train``), which gives the same fit
  on every CPU of one vendor but not across vendors (measured: docs/results.md).  PyTorch's
  ``default`` kernels would make a CPU without AVX2 agree too, at a third more training time
  (``benchmarks/kernel_dependence.py``), so they are used only where AVX2 is missing;
* ``OPENBLAS_NUM_THREADS=1``, ``OMP_NUM_THREADS=1``: no threaded reductions in BLAS or OpenMP,
  whose partition would follow the core count (processes are the parallelism: joblib).

CasADi's own OpenBLAS is built for one fixed target (CORE2) and its generated C is compiled
without ``-march``; the compiled policy keeps IEEE order (``ghcli.export.CFLAGS``).  What is
left is glibc's libm, which picks FMA or SSE2 variants of exp, log and pow by CPU (every x86-64
CPU since 2013-2015 takes the FMA ones).  ``kernel_settings()`` is what a run records.
"""

from __future__ import annotations

import os
import platform

# NumPy >= 2.3 names its dispatch groups X86_V3/X86_V4; older releases name the features
NPY_DISPATCH = "X86_V3 X86_V4 AVX512_ICL AVX512_SPR AVX2 FMA3 AVX512F AVX512CD AVX512_SKX AVX512_CLX AVX512_CNL"
PINNED = {"ATEN_CPU_CAPABILITY": "default", "MKL_CBWR": "COMPATIBLE", "OPENBLAS_NUM_THREADS": "1",
          "OMP_NUM_THREADS": "1"}


def pin() -> None:
    """Set the environment defaults above (a value the user set is kept)."""
    if os.environ.get("GHCLI_NATIVE_KERNELS"):  # opt out: the CPU's fastest kernels, results may differ by CPU
        return
    env = dict(PINNED)
    if platform.machine().lower() in ("x86_64", "amd64"):
        env["NPY_DISABLE_CPU_FEATURES"] = NPY_DISPATCH
        env["ATEN_CPU_CAPABILITY"] = "avx2" if _has_avx2() else "default"
    for name, value in env.items():
        os.environ.setdefault(name, value)


def _has_avx2() -> bool:
    """Whether the CPU reports AVX2 (Linux's /proc/cpuinfo; False where it cannot be read)."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    return " avx2" in line
    except OSError:
        pass
    return False


def kernel_settings() -> dict[str, str]:
    """The kernel settings of this process, as recorded in an artifact's metrics."""
    names = (*PINNED, "NPY_DISABLE_CPU_FEATURES", "GHCLI_NATIVE_KERNELS")
    return {name: os.environ.get(name, "") for name in names}
