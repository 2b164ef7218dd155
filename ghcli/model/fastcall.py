"""A CasADi Function called through preallocated NumPy buffers.

Calling a ``casadi.Function`` with keyword arguments converts every argument and result (a quarter of an
NMPC solve, ten times a one-step model evaluation).  ``BufferedCall`` binds NumPy arrays to the function's
inputs and outputs once; a call is then ``eval()`` on whatever the arrays hold.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np


class BufferedCall:
    """``f``'s inputs ``arg[name]`` and outputs ``res[name]`` as arrays bound once; ``eval()`` evaluates them."""

    def __init__(self, f: ca.Function) -> None:
        self.f = f
        self.arg = {n: np.zeros(f.nnz_in(i)) for i, n in enumerate(f.name_in())}
        self.res = {n: np.zeros(f.nnz_out(i)) for i, n in enumerate(f.name_out())}
        self._buf, self.eval = f.buffer()
        for i, n in enumerate(f.name_in()):
            self._buf.set_arg(i, memoryview(self.arg[n]))
        for i, n in enumerate(f.name_out()):
            self._buf.set_res(i, memoryview(self.res[n]))

    def ret(self) -> int:
        """The last call's return code (0: success)."""
        return self._buf.ret()

    def stats(self) -> dict[str, Any]:
        """The last call's solver statistics (an in-process solver's)."""
        return self._buf.stats()
