"""Pipeline stages, one module each; ``STAGE_VERSIONS`` lists every artifact kind the store may hold."""

STAGE_VERSIONS = {"weather": 1, "plan": 1, "nmpc": 1, "shard": 2, "generate": 1, "train": 1, "evaluate": 2, "solver": 1}
