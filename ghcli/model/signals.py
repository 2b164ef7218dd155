"""The named vectors of the model and the controllers: state x, input u, weather d, and the network input w.

State     x = [T degC, C ppm, RH %, B kg m-2]        (public, as in the paper)
Input     u = [u_V, u_C, u_Qh, u_Qc] in [0, 1]        (vent, CO2 valve, heating, cooling)
Weather   d = [T_out degC, C_out ppm, H_out g m-3, Q_rad W m-2]
Network   w = [x, x_ref, u_ref, d]                    (paper Sec. IV; ``W``)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NX, NU, ND = 4, 4, 4
STATE_NAMES = ("T", "C", "RH", "B")
STATE_UNITS = ("degC", "ppm", "%", "kg m-2")
INPUT_NAMES = ("u_V", "u_C", "u_Qh", "u_Qc")
DIST_NAMES = ("T_out", "C_out", "H_out", "Q_rad")
DIST_UNITS = ("degC", "ppm", "g m-3", "W m-2")
IX = {name: i for i, name in enumerate(STATE_NAMES)}  # a state's row in x: ``x[IX["B"]]``


@dataclass(frozen=True)
class VectorLayout:
    """A flat vector made of named parts, each a tuple of element names, in order."""

    parts: tuple[tuple[str, tuple[str, ...]], ...]

    @property
    def names(self) -> tuple[str, ...]:
        """Every element's name, in order (the columns of a dataset)."""
        return tuple(n for _, names in self.parts for n in names)

    @property
    def size(self) -> int:
        return sum(len(names) for _, names in self.parts)

    def slice(self, part: str) -> slice:
        """Where ``part`` lies in the vector."""
        start = 0
        for name, names in self.parts:
            if name == part:
                return slice(start, start + len(names))
            start += len(names)
        raise KeyError(f"no part {part!r} in {[p for p, _ in self.parts]}")

    def pack(self, out: np.ndarray | None = None, **values: np.ndarray) -> np.ndarray:
        """The vector of the parts ``values`` (each of its part's length), written into ``out`` if given."""
        if set(values) != {p for p, _ in self.parts}:
            raise ValueError(f"layout: parts {sorted(values)} given, {[p for p, _ in self.parts]} expected")
        return np.concatenate([values[p] for p, _ in self.parts], out=out)


# the network's input: the measured state, the plan's state and input references, the measured weather
W = VectorLayout((("x", STATE_NAMES), ("x_ref", tuple(f"{n}_ref" for n in STATE_NAMES)),
                  ("u_ref", tuple(f"{n}_ref" for n in INPUT_NAMES)), ("d", DIST_NAMES)))
W_NAMES = W.names
N_W = W.size  # 16
