"""Content-addressed artifact store: ``<root>/<stage>/<key>/`` with Parquet files and meta.json.

The key is SHA-256 of canonical JSON of {stage, version, config, upstream keys}.  An
artifact is complete only when its ``meta.json`` exists; it is written into a temporary
directory and renamed into place, so a crash never leaves a half-written artifact that a
later run trusts.  Every file's SHA-256 is recorded in ``meta.json`` and checked on read;
a truncated or altered artifact is removed and recomputed.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from ghcli.errors import GhcliError

DEFAULT_ROOT = Path("cache")
ENV_VAR = "GHCLI_CACHE_DIR"


def canonical_json(obj: Any) -> str:
    """Sorted-key, NaN-free JSON (floats via repr), the byte form that is hashed."""
    try:
        return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)
    except ValueError as exc:
        raise GhcliError(f"cache key: {exc}") from None


def make_key(stage: str, version: int, config: dict[str, Any], upstream: dict[str, str]) -> str:
    """SHA-256 hex of {stage, version, config, upstream}."""
    payload = {"stage": stage, "version": version, "config": config, "upstream": upstream}
    return hashlib.sha256(canonical_json(payload).encode()).hexdigest()


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass(frozen=True)
class Artifact:
    """A complete, verified artifact directory."""

    stage: str
    key: str
    path: Path
    meta: dict[str, Any]

    def file(self, name: str) -> Path:
        return self.path / name

    def table(self, name: str = "data.parquet") -> pa.Table:
        return pq.read_table(self.path / name)


class Store:
    """The artifact store rooted at ``root``."""

    def __init__(self, root: Path | str | None = None) -> None:
        self.root = Path(root if root is not None else os.environ.get(ENV_VAR, DEFAULT_ROOT))

    def path(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    def get(self, stage: str, key: str) -> Artifact | None:
        """The verified artifact, or None (a corrupt one is removed first)."""
        path = self.path(stage, key)
        meta_path = path / "meta.json"
        if not meta_path.is_file():
            return None
        problem = self._problem(path)
        if problem:
            shutil.rmtree(path, ignore_errors=True)
            return None
        return Artifact(stage, key, path, json.loads(meta_path.read_text()))

    def _problem(self, path: Path) -> str | None:
        try:
            meta = json.loads((path / "meta.json").read_text())
        except (OSError, ValueError):
            return "unreadable meta.json"
        for name, info in meta.get("files", {}).items():
            f = path / name
            if not f.is_file():
                return f"missing {name}"
            if f.stat().st_size != info["bytes"] or file_sha256(f) != info["sha256"]:
                return f"{name} does not match its recorded hash"
        return None

    def put(self, stage: str, key: str, payload: dict[str, Any], tables: dict[str, pa.Table] | None = None,
            files: dict[str, bytes] | None = None, metrics: dict[str, Any] | None = None) -> Artifact:
        """Write tables (Parquet, payload in the schema metadata) and raw files atomically."""
        final = self.path(stage, key)
        tmp = self.root / stage / f".tmp-{key[:12]}-{uuid.uuid4().hex}-{os.getpid()}"
        tmp.mkdir(parents=True)
        try:
            record: dict[str, dict[str, Any]] = {}
            for name, tbl in (tables or {}).items():
                meta = dict(tbl.schema.metadata or {})
                meta[b"ghcli"] = canonical_json({"stage": stage, "key": key, "payload": payload}).encode()
                pq.write_table(tbl.replace_schema_metadata(meta), tmp / name, compression="zstd")
            for name, blob in (files or {}).items():
                (tmp / name).write_bytes(blob)
            for f in sorted(tmp.iterdir()):
                record[f.name] = {"sha256": file_sha256(f), "bytes": f.stat().st_size}
            meta_doc = {"stage": stage, "key": key, "created": time.time(), "payload": payload,
                        "files": record, "metrics": metrics or {}}
            (tmp / "meta.json").write_text(json.dumps(meta_doc, indent=1, sort_keys=True))
            if final.exists():
                shutil.rmtree(final)  # an incomplete or corrupt leftover; get() already rejected it
            os.replace(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return Artifact(stage, key, final, meta_doc)

    def entries(self) -> list[dict[str, Any]]:
        """All artifact directories: stage, key, size [B], age [s], ok, problem, version."""
        rows = []
        if not self.root.is_dir():
            return rows
        now = time.time()
        for stage_dir in sorted(p for p in self.root.iterdir() if p.is_dir() and not p.name.startswith(".")):
            for d in sorted(p for p in stage_dir.iterdir() if p.is_dir()):
                size = sum(f.stat().st_size for f in d.rglob("*") if f.is_file())
                tmp = d.name.startswith(".tmp-")
                problem = "temporary leftover" if tmp else self._problem(d)
                meta: dict[str, Any] = {}
                if not problem:
                    meta = json.loads((d / "meta.json").read_text())
                rows.append({"stage": stage_dir.name, "key": d.name, "bytes": size,
                             "age_s": now - (d / "meta.json").stat().st_mtime if not problem else now - d.stat().st_mtime,
                             "ok": problem is None, "problem": problem,
                             "version": meta.get("payload", {}).get("version")})
        return rows

    def gc(self, current_versions: dict[str, int]) -> list[dict[str, Any]]:
        """Remove corrupt artifacts, temporary leftovers and artifacts of outdated stage versions."""
        removed = []
        for row in self.entries():
            stale = row["ok"] and row["stage"] in current_versions and row["version"] != current_versions[row["stage"]]
            if not row["ok"] or stale:
                shutil.rmtree(self.root / row["stage"] / row["key"], ignore_errors=True)
                removed.append({**row, "reason": row["problem"] or "outdated stage version"})
        return removed
