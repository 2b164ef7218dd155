"""Stage ``export``: the trained policy as ONNX or as dependency-free C, written to a folder of the user's."""

from __future__ import annotations

from pathlib import Path

from ghcli.errors import GhcliError
from ghcli.learning import export as ex
from ghcli.learning.policy import PolicyWeights
from ghcli.store.artifacts import Artifact
from ghcli.store.context import StageResult

STAGE = "export"
FORMATS = ("onnx", "c")


def check_args(fmt: str, out: Path) -> None:
    """Refuse a bad format or an output that is not a folder before any work."""
    if fmt not in FORMATS:
        raise GhcliError(f"--format {fmt!r}: use onnx or c")
    if out.exists() and not out.is_dir():
        raise GhcliError(f"--out {out}: exists and is not a folder")


def export(art: Artifact, weights: PolicyWeights, fmt: str, out: Path) -> StageResult:
    """Write the policy of train artifact ``art`` as ``fmt`` into the folder ``out``."""
    check_args(fmt, out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [ex.to_onnx(weights, out / "ghcli_policy.onnx")] if fmt == "onnx" else list(ex.to_c(weights, out))
    metrics = {"params": art.meta["metrics"]["params"], "bytes_fp32": art.meta["metrics"]["bytes"],
               "files": {p.name: p.stat().st_size for p in paths}}
    return StageResult(STAGE, art.key, True, [str(p) for p in paths], metrics)
