"""Named layouts of the optimisers' vectors: decision variables, parameters, constraints.

Each vector is a sequence of named blocks; a block is a (rows, cols) matrix stored column by column
(CasADi's ``vec``), one column per node or interval of the horizon.  The planner and the NMPC build
their symbolic vectors, bounds, starting points and parameter vectors from one ``Layout`` each, and read
their solutions through it, so a new block (a disturbance estimate, say) is added in one place.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np


@dataclass(frozen=True)
class Block:
    """``rows`` x ``cols`` entries at ``offset`` in the vector."""

    name: str
    rows: int
    cols: int
    offset: int

    @property
    def size(self) -> int:
        return self.rows * self.cols

    @property
    def slice(self) -> slice:
        return slice(self.offset, self.offset + self.size)


class Layout:
    """An ordered set of named blocks; ``Layout(("X", 4, 6), ("U", 4, 5))``. Blocks of zero size are dropped
    (``in`` is False for them); values and symbols given for them are ignored, so a problem with an optional
    block is packed and built by one call whether the block is there or not."""

    def __init__(self, *blocks: tuple[str, int, int]) -> None:
        out, offset = [], 0
        self._empty = frozenset(name for name, rows, cols in blocks if rows * cols == 0)
        for name, rows, cols in blocks:
            if rows * cols == 0:
                continue
            out.append(Block(name, rows, cols, offset))
            offset += rows * cols
        self.blocks = tuple(out)
        self.size = offset
        self._by_name = {b.name: b for b in out}
        if len(self._by_name) != len(out):
            raise ValueError("layout: block names must be unique")

    def __contains__(self, name: str) -> bool:
        return name in self._by_name

    def __getitem__(self, name: str) -> Block:
        return self._by_name[name]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.blocks)

    def shapes(self) -> list[tuple[int, int]]:
        """(rows, cols) of every block, in order."""
        return [(b.rows, b.cols) for b in self.blocks]

    def view(self, v: np.ndarray, name: str) -> np.ndarray:
        """Block ``name`` of the vector ``v`` as a (cols, rows) array: one row per node or interval.
        A view: assigning to it writes into ``v``."""
        b = self[name]
        return v[b.slice].reshape(b.cols, b.rows)

    def pack(self, **values: Any) -> np.ndarray:
        """The vector with each block set to ``values[name]`` (a scalar, or anything that broadcasts to the
        block's (cols, rows) form); every block must be given."""
        missing, unknown = set(self.names) - set(values), set(values) - set(self.names) - self._empty
        if missing or unknown:
            raise ValueError(f"layout: blocks {sorted(missing)} missing, {sorted(unknown)} unknown")
        v = np.empty(self.size)
        for b in self.blocks:
            v[b.slice] = np.broadcast_to(np.asarray(values[b.name], float), (b.cols, b.rows)).ravel()
        return v

    def vertcat(self, **symbols: Any) -> Any:
        """The symbolic vector: ``vec`` of each block's (rows, cols) symbol, in order, shapes checked."""
        parts = []
        for b in self.blocks:
            s = symbols[b.name]
            if s.shape != (b.rows, b.cols):
                raise ValueError(f"layout: {b.name} is {s.shape}, expected {(b.rows, b.cols)}")
            parts.append(ca.vec(s))
        if set(symbols) - set(self.names) - self._empty:
            raise ValueError(f"layout: unknown blocks {sorted(set(symbols) - set(self.names) - self._empty)}")
        return ca.vertcat(*parts)
