"""The system C compiler the compiled solvers and the compiled policy are built with (``$CC`` first)."""

from __future__ import annotations

import functools
import os
import shutil
import subprocess
from dataclasses import dataclass


@dataclass(frozen=True)
class CCompiler:
    """A C compiler: its path and the first line of its ``--version`` (which enters the solvers' keys)."""

    path: str
    version: str


@functools.lru_cache(maxsize=1)
def c_compiler() -> CCompiler | None:
    """``$CC``, else ``cc``, ``gcc`` or ``clang``, whichever answers ``--version`` first; None without one."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        path = shutil.which(name) if name else None
        if path:
            try:
                out = subprocess.run([path, "--version"], capture_output=True, text=True, timeout=30, check=True)
            except (OSError, subprocess.SubprocessError):
                continue
            return CCompiler(path, out.stdout.splitlines()[0] if out.stdout else name)
    return None
