"""Stage ``export``: the trained policy as ONNX or as dependency-free C, written to a folder of the user's."""

from __future__ import annotations

from pathlib import Path

from ghcli import export as ex
from ghcli.context import RunContext, StageResult
from ghcli.errors import GhcliError
from stages import train as train_stage

STAGE = "export"
FORMATS = ("onnx", "c")


def check_args(fmt: str, out: Path) -> None:
    """Refuse a bad format or an output that is not a folder before any work."""
    if fmt not in FORMATS:
        raise GhcliError(f"--format {fmt!r}: use onnx or c")
    if out.exists() and not out.is_dir():
        raise GhcliError(f"--out {out}: exists and is not a folder")


def run(ctx: RunContext, fmt: str, out: Path, model: str | None = None) -> StageResult:
    """Export the policy of train artifact ``model`` (a key or unique prefix), or the configured pipeline's."""
    check_args(fmt, out)
    if model is None:
        art, _ = train_stage.get(ctx, train_stage.default_dataset(ctx))
    else:
        key = ctx.store.resolve(train_stage.STAGE, model, "--model")
        art = ctx.store.get(train_stage.STAGE, key)
        if art is None:
            raise GhcliError(f"--model {model}: the train artifact was damaged and is quarantined; retrain with ghcli train")
    weights = train_stage.load_weights(art)
    out.mkdir(parents=True, exist_ok=True)
    paths = [ex.to_onnx(weights, out / "ghcli_policy.onnx")] if fmt == "onnx" else list(ex.to_c(weights, out))
    metrics = {"params": art.meta["metrics"]["params"], "bytes_fp32": art.meta["metrics"]["bytes"],
               "files": {p.name: p.stat().st_size for p in paths}}
    return StageResult(STAGE, art.key, True, [str(p) for p in paths], metrics)
