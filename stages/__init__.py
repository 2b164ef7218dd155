"""Pipeline stages, one module each; ``STAGE_VERSIONS`` lists every artifact kind the store may hold."""

import ghcli  # noqa: F401  (first: it fixes the numerical kernels before NumPy and PyTorch load)

STAGE_VERSIONS = {"weather": 1, "plan": 1, "nmpc": 1, "shard": 2, "generate": 1, "train": 4, "evaluate": 3, "solver": 1,
                  "identify": 1, "tune": 1}
