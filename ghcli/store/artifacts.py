"""Content-addressed artifact store: ``<root>/<stage>/<key>/`` with Parquet files and meta.json.

The key is SHA-256 of canonical JSON of {stage, version, config, upstream keys}.  Rules that
keep a user's data safe:

* **Only a marked store is ever written or cleaned.**  The root carries a marker file
  ``.ghcli-store``; a folder without it is adopted only if it is empty or holds nothing but
  store-shaped entries (stage folders, dot-folders, a README).  Anything else (``--cache-dir .``
  in a source tree) is refused before a byte is written or removed.
* **A key is 64 lower-case hex digits**, never a path; prefixes are resolved among the keys
  present.
* **Atomic, first writer wins.**  An artifact is written into a temporary folder named after
  the writer's PID and renamed into place; if another writer got there first with a valid
  artifact, ours is discarded.  Readers never see a half-written artifact.
* **Verified reads.**  ``meta.json`` records the SHA-256 of every file and of itself (over its
  canonical JSON); a missing, altered or malformed artifact is *quarantined* (moved to
  ``.trash/`` with a reason file), never deleted, and ``gc`` empties the trash.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from ghcli.errors import GhcliError

DEFAULT_ROOT = Path("cache")
ENV_VAR = "GHCLI_CACHE_DIR"
MARKER = ".ghcli-store"
TRASH = ".trash"
KEY_RE = re.compile(r"^[0-9a-f]{64}$")
PREFIX_RE = re.compile(r"^[0-9a-f]{6,64}$")
STAGE_RE = re.compile(r"^[a-z][a-z0-9_]*$")
TMP_RE = re.compile(r"^\.tmp-[0-9a-f]*-[0-9a-f]{32}-(\d+)$")
STALE_TMP_S = 7 * 86400.0  # a temporary older than this is a leftover even if its PID was reused
ADOPTABLE = {"README.md", ".gitignore", ".gitkeep"}
RUNS = "runs"  # logs of ``ghcli control`` runs (append-only, named, not content-addressed): never listed or cleaned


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


def _meta_digest(doc: dict[str, Any]) -> str:
    body = {k: v for k, v in doc.items() if k != "meta_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":"), default=str).encode()).hexdigest()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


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
    """The artifact store rooted at ``root`` (``--cache-dir``, ``GHCLI_CACHE_DIR`` or ./cache)."""

    def __init__(self, root: Path | str | None = None, notice: Callable[[str], None] | None = None) -> None:
        raw = root if root is not None else os.environ.get(ENV_VAR, str(DEFAULT_ROOT))
        if str(raw).strip() == "":
            raise GhcliError(f"store: the store path is empty (check --cache-dir or {ENV_VAR})")
        self.root = Path(raw)
        if self.root.exists() and not self.root.is_dir():
            raise GhcliError(f"store: {self.root} is a file, not a folder (choose a folder for --cache-dir)")
        self.notice = notice or (lambda _msg: None)
        self.quarantined: list[dict[str, str]] = []

    # ---- the marker: only a folder the store made (or an empty one) is ever written or cleaned ----
    def is_marked(self) -> bool:
        return (self.root / MARKER).is_file()

    def _foreign_entries(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir()
                      if not (p.name.startswith(".") or p.name in ADOPTABLE or (p.name == RUNS and p.is_dir())
                              or (p.is_dir() and STAGE_RE.match(p.name) and self._store_shaped(p))))

    @staticmethod
    def _store_shaped(stage_dir: Path) -> bool:
        return all(KEY_RE.match(d.name) or TMP_RE.match(d.name) or d.name.startswith(".")
                   for d in stage_dir.iterdir())

    def ensure_store(self) -> None:
        """Mark the root as a store, or refuse if it holds anything a store would not."""
        if self.is_marked():
            return
        foreign = self._foreign_entries()
        if foreign:
            shown = ", ".join(foreign[:3]) + (" ..." if len(foreign) > 3 else "")
            raise GhcliError(f"store: {self.root} is not a ghcli store and is not empty (it holds {shown}); "
                             "choose a new or empty folder for --cache-dir")
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            (self.root / MARKER).write_text(json.dumps({"ghcli_store": 1}) + "\n")
        except OSError as exc:
            raise GhcliError(f"store: cannot create the store at {self.root} ({exc.strerror or exc}); "
                             "choose a writable folder for --cache-dir") from None

    # ---- keys ----
    @staticmethod
    def check_key(key: str, what: str = "key") -> str:
        if not isinstance(key, str) or not KEY_RE.match(key):
            raise GhcliError(f"{what} {key!r} is not a key (64 hex digits)")
        return key

    def resolve(self, stage: str, text: str, option: str) -> str:
        """A full key from a key or a unique prefix of at least 6 hex digits; never a path."""
        if not isinstance(text, str) or not PREFIX_RE.match(text):
            raise GhcliError(f"{option} {text!r}: expected a {stage} key (6 to 64 hex digits), not a path or name")
        d = self.root / stage
        matches = sorted(p.name for p in d.iterdir() if KEY_RE.match(p.name) and p.name.startswith(text)) \
            if d.is_dir() else []
        if len(matches) != 1:
            found = "no" if not matches else f"{len(matches)}"
            raise GhcliError(f"{option} {text}: {found} {stage} artifacts with that key in {self.root}")
        return matches[0]

    def path(self, stage: str, key: str) -> Path:
        if not STAGE_RE.match(stage):
            raise GhcliError(f"store: bad stage name {stage!r}")
        return self.root / stage / self.check_key(key)

    # ---- reading ----
    def get(self, stage: str, key: str) -> Artifact | None:
        """The verified artifact, or None; a damaged one is quarantined (and reported) first."""
        path = self.path(stage, key)
        if not path.exists():
            return None
        meta, problem = self._read(path, stage, key)
        if problem:
            self.quarantine(path, problem)
            return None
        return Artifact(stage, key, path, meta)

    def _read(self, path: Path, stage: str, key: str) -> tuple[dict[str, Any], str | None]:
        try:
            meta = json.loads((path / "meta.json").read_text())
        except FileNotFoundError:
            return {}, "no meta.json (incomplete artifact)"
        except (OSError, ValueError):
            return {}, "unreadable meta.json"
        if not isinstance(meta, dict):
            return {}, "malformed meta.json (not an object)"
        for name, kind in (("files", dict), ("metrics", dict), ("payload", dict), ("meta_sha256", str)):
            if not isinstance(meta.get(name), kind):
                return {}, f"malformed meta.json (no {name})"
        if meta.get("stage") != stage or meta.get("key") != key:
            return {}, "meta.json names another artifact"
        if _meta_digest(meta) != meta["meta_sha256"]:
            return {}, "meta.json does not match its recorded hash (edited)"
        present = {p.name for p in path.iterdir()} - {"meta.json"}
        for name, info in meta["files"].items():
            f = path / name
            if not isinstance(info, dict) or "/" in name or name.startswith("."):
                return {}, "malformed meta.json (file table)"
            if not f.is_file():
                return {}, f"missing {name}"
            if f.stat().st_size != info.get("bytes") or file_sha256(f) != info.get("sha256"):
                return {}, f"{name} does not match its recorded hash"
        extra = present - set(meta["files"])
        if extra:
            return {}, f"unrecorded file {sorted(extra)[0]}"
        return meta, None

    def quarantine(self, path: Path, reason: str) -> Path | None:
        """Move a damaged artifact into ``.trash/`` with a reason file; report it."""
        dest = self.root / TRASH / f"{path.parent.name}-{path.name[:16]}-{int(time.time())}-{uuid.uuid4().hex[:6]}"
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.rename(path, dest)
        except FileNotFoundError:
            return None  # another process moved it first
        (dest / "QUARANTINED.txt").write_text(f"{path.parent.name}/{path.name}: {reason}\n")
        self.quarantined.append({"stage": path.parent.name, "key": path.name, "reason": reason, "to": str(dest)})
        self.notice(f"{path.parent.name}/{path.name[:12]}: {reason}; moved to {dest} and recomputed if needed")
        return dest

    # ---- writing ----
    def put(self, stage: str, key: str, payload: dict[str, Any], tables: dict[str, pa.Table] | None = None,
            files: dict[str, bytes] | None = None, metrics: dict[str, Any] | None = None) -> Artifact:
        """Write tables (Parquet, payload in the schema metadata) and raw files atomically; first writer wins."""
        final = self.path(stage, key)
        self.ensure_store()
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
            meta_doc = json.loads(json.dumps({"stage": stage, "key": key, "created": time.time(), "payload": payload,
                                              "files": record, "metrics": metrics or {}}, default=float))
            meta_doc["meta_sha256"] = _meta_digest(meta_doc)
            (tmp / "meta.json").write_text(json.dumps(meta_doc, indent=1, sort_keys=True))
            return self._commit(tmp, final, stage, key, meta_doc)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    def _commit(self, tmp: Path, final: Path, stage: str, key: str, meta_doc: dict[str, Any]) -> Artifact:
        for _ in range(3):
            try:
                os.rename(tmp, final)  # fails if ``final`` exists and is not empty: never replaces a winner
                return Artifact(stage, key, final, meta_doc)
            except OSError as exc:
                if exc.errno not in (errno.ENOTEMPTY, errno.EEXIST, errno.EISDIR, errno.ENOTDIR):
                    raise
            existing, problem = self._read(final, stage, key)
            if not problem:
                return Artifact(stage, key, final, existing)  # another writer won; ours is discarded
            if problem.startswith("no meta.json"):
                time.sleep(0.05)  # possibly a writer mid-rename elsewhere; look again
                existing, problem = self._read(final, stage, key)
                if not problem:
                    return Artifact(stage, key, final, existing)
            self.quarantine(final, problem)
        raise GhcliError(f"store: could not place {stage}/{key[:12]} in {self.root}")

    # ---- listing and cleaning ----
    def entries(self) -> list[dict[str, Any]]:
        """All artifact directories: stage, key, size [B], age [s], ok, problem, version."""
        rows: list[dict[str, Any]] = []
        if not self.root.is_dir():
            return rows
        if not self.is_marked() and self._foreign_entries():
            raise GhcliError(f"store: {self.root} is not a ghcli store (no {MARKER} marker and it holds other files)")
        now = time.time()
        for stage_dir in sorted(p for p in self.root.iterdir()
                                if p.is_dir() and STAGE_RE.match(p.name) and p.name != RUNS):
            for d in sorted(p for p in stage_dir.iterdir() if p.is_dir()):
                size = sum(f.stat().st_size for f in d.rglob("*") if f.is_file())
                m = TMP_RE.match(d.name)
                if m:
                    live = _pid_alive(int(m.group(1))) and now - d.stat().st_mtime < STALE_TMP_S
                    rows.append(
                        {"stage": stage_dir.name, "key": d.name, "bytes": size, "age_s": now - d.stat().st_mtime,
                         "ok": False, "problem": "in progress (live writer)" if live else "temporary leftover",
                         "version": None, "live": live}
                    )
                    continue
                if not KEY_RE.match(d.name):
                    continue
                meta, problem = self._read(d, stage_dir.name, d.name)
                rows.append(
                    {"stage": stage_dir.name, "key": d.name, "bytes": size, "age_s": now - d.stat().st_mtime,
                     "ok": problem is None, "problem": problem, "version": meta.get("payload", {}).get("version"),
                     "live": False}
                )
        return rows

    def gc(self, current_versions: dict[str, int]) -> list[dict[str, Any]]:
        """Quarantine damaged artifacts, then empty the trash; remove dead temporaries and outdated versions."""
        if not self.root.is_dir():
            return []
        if not self.is_marked():
            self.ensure_store()  # refuses a folder that is not a store
        removed = []
        for row in self.entries():
            if row["live"]:
                continue
            path = self.root / row["stage"] / row["key"]
            stale = row["ok"] and row["stage"] in current_versions and row["version"] != current_versions[row["stage"]]
            if not row["ok"] or stale:
                shutil.rmtree(path, ignore_errors=True)
                removed.append({**row, "reason": row["problem"] or "outdated stage version"})
        trash = self.root / TRASH
        if trash.is_dir():
            for d in sorted(trash.iterdir()):
                size = sum(f.stat().st_size for f in d.rglob("*") if f.is_file()) if d.is_dir() else d.stat().st_size
                shutil.rmtree(d, ignore_errors=True) if d.is_dir() else d.unlink()
                removed.append({"stage": TRASH, "key": d.name, "bytes": size, "reason": "quarantined"})
        return removed
