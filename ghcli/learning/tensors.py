"""safetensors files as ghcli writes and reads them: the header in a canonical order, the metadata read once."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
from safetensors.numpy import load, save


def canonical_header(blob: bytes) -> bytes:
    """A safetensors file with its JSON header written with sorted keys, so that the same tensors give the same
    bytes: safetensors writes the header metadata in hash-map order, which differs between processes (two
    trainings of identical weights gave files with different SHA-256).  The header keeps its length (the same
    JSON, reordered; padded with spaces as safetensors pads it)."""
    n = int.from_bytes(blob[:8], "little")
    header = json.dumps(json.loads(blob[8:8 + n]), sort_keys=True, separators=(",", ":")).encode()
    if len(header) > n:  # not the compact JSON safetensors writes: leave the file as it is
        return blob
    return blob[:8] + header.ljust(n, b" ") + blob[8 + n:]


def dump(tensors: dict[str, np.ndarray], metadata: dict[str, str]) -> bytes:
    """The canonical safetensors bytes of ``tensors`` with string ``metadata``."""
    return canonical_header(save(tensors, metadata=metadata))


def read(blob: bytes) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(tensors, metadata) of a safetensors file; raises on anything that is not one."""
    n = int.from_bytes(blob[:8], "little")
    meta = json.loads(blob[8:8 + n]).get("__metadata__") or {}
    return load(blob), meta
