"""The log of a ``ghcli control`` run: every step appended, in Parquet chunks that survive a crash.

``<store>/runs/<name>/`` holds ``run.json`` (what the run is: configuration, controller, network,
first day; rewritten atomically when a plan changes), ``log-<first step>.parquet`` chunks of at
most ``CHUNK_STEPS`` rows (one hour at 60 s), and ``plans/<day>-<step>.parquet``, the references
adopted at that step.  A chunk is written to a temporary file and renamed, by a background thread
so that no answer waits for the disk; ``kill -9`` loses at most the open chunk.  ``--resume``
reads the chunks back and continues after the last logged step.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import pickle
import re
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from ghcli.config import Config
from ghcli.errors import GhcliError
from ghcli.model.economics import score
from ghcli.model.signals import INPUT_NAMES, STATE_NAMES
from ghcli.store.artifacts import RUNS, Store


# rows per chunk: one hour of 60 s steps (GHCLI_CONTROL_CHUNK_STEPS, 1 to 60, makes them smaller: tests)
def _chunk_steps() -> int:
    text = os.environ.get("GHCLI_CONTROL_CHUNK_STEPS", "60")
    return max(1, min(60, int(text))) if text.isdigit() else 60


CHUNK_STEPS = _chunk_steps()
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


def run_dir(store: Store, name: str) -> Path:
    """The folder of run ``name`` (a plain name, never a path)."""
    if not NAME_RE.match(name):
        raise GhcliError(f"--run {name!r}: a run name is 1-64 letters, digits, '.', '_' or '-', starting with "
                         "a letter or digit")
    return store.root / RUNS / name


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _atomic_table(path: Path, table: pa.Table) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    pq.write_table(table, tmp)
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)


class RunLog:
    """Append-only step log of one run (``create`` a new one or ``open`` an existing one to resume)."""

    def __init__(self, path: Path, about: dict[str, Any]) -> None:
        self.path, self.about = path, about
        self.rows: list[dict[str, Any]] = []
        self.first_step: int | None = None  # global step index of the open chunk's first row
        self._writer: subprocess.Popen | None = None  # a process of its own: Parquet never delays an answer
        self._error: BaseException | None = None

    @classmethod
    def create(cls, store: Store, name: str, about: dict[str, Any]) -> RunLog:
        path = run_dir(store, name)
        if path.exists():
            raise GhcliError(f"--run {name}: a run of that name exists in {path.parent}; use --resume to continue it")
        store.ensure_store()
        (path / "plans").mkdir(parents=True)
        log = cls(path, about)
        log.save_about()
        return log

    @classmethod
    def open(cls, store: Store, name: str) -> RunLog:
        path = run_dir(store, name)
        try:
            about = json.loads((path / "run.json").read_text())
        except FileNotFoundError:
            raise GhcliError(f"--run {name}: no such run in {path.parent}") from None
        except (OSError, json.JSONDecodeError) as exc:
            raise GhcliError(f"--run {name}: run.json cannot be read ({type(exc).__name__})") from None
        return cls(path, about)

    @staticmethod
    def latest(store: Store) -> str:
        """The name of the most recently changed run."""
        root = store.root / RUNS
        runs = sorted((p for p in root.iterdir() if (p / "run.json").is_file()), key=lambda p: p.stat().st_mtime) \
            if root.is_dir() else []
        if not runs:
            raise GhcliError(f"--resume: no run to resume in {root}")
        return runs[-1].name

    def save_about(self) -> None:
        _atomic_write(self.path / "run.json", json.dumps(self.about, indent=1, default=str).encode())

    def save_plan(self, day: str, step: int, x_ref: Any, u_ref: Any, key: str) -> None:
        """References adopted at ``step`` of ``day`` (x_ref (m+1, 4), u_ref (m, 4)), for a resume."""
        cols = {f"x{j}": list(x_ref[:-1, j]) for j in range(4)} | {f"u{j}": list(u_ref[:, j]) for j in range(4)}
        table = pa.table(cols, metadata={"key": key, "x_end": json.dumps(list(map(float, x_ref[-1])))})
        _atomic_table(self.path / "plans" / f"{day}-{step:05d}.parquet", table)

    def latest_plan(self, day: str) -> tuple[int, Any, Any, str] | None:
        """The last references adopted on ``day``: (step, x_ref, u_ref, key), or None."""
        import numpy as np

        files = sorted((self.path / "plans").glob(f"{day}-*.parquet"))
        if not files:
            return None
        t = pq.read_table(files[-1])
        meta = {k.decode(): v.decode() for k, v in (t.schema.metadata or {}).items()}
        x = np.column_stack([t.column(f"x{j}").to_numpy() for j in range(4)])
        x = np.vstack([x, json.loads(meta["x_end"])])
        u = np.column_stack([t.column(f"u{j}").to_numpy() for j in range(4)])
        return int(files[-1].stem.rsplit("-", 1)[1]), x, u, meta["key"]

    def append(self, index: int, row: dict[str, Any]) -> None:
        """Row ``index`` (the run's step count); a full chunk goes to the writer process."""
        self._check()
        if self.first_step is None:
            self.first_step = index
        self.rows.append(row)
        if len(self.rows) >= CHUNK_STEPS:
            self._flush(background=True)

    def _check(self) -> None:
        if self._writer is not None and self._writer.poll() not in (None, 0):
            self._error = RuntimeError(f"the log writer exited with {self._writer.returncode}: "
                                       f"{self._writer.stderr.read().decode(errors='replace')[-300:]}")
        if self._error is not None:
            raise GhcliError(f"control log: writing a chunk failed ({self._error})")

    def start_writer(self) -> None:
        """Start the writer: a plain child process that turns pickled chunks on its stdin into Parquet files.
        The answer's process only pickles and writes a pipe (microseconds); a chunk already handed over is
        written even if this process is killed (the writer reads to the end of the pipe)."""
        if self._writer is None:
            self._writer = subprocess.Popen(
                [sys.executable, "-c", "from ghcli.control.runlog import writer_main; writer_main()"],
                stdin=subprocess.PIPE,
                stderr=subprocess.PIPE,
            )
            try:  # a pipe that holds several chunks, so that handing one over never waits for the writer
                import fcntl

                fcntl.fcntl(self._writer.stdin.fileno(), 1031, 1 << 20)  # F_SETPIPE_SZ (Linux)
            except (ImportError, OSError):
                pass

    def _flush(self, background: bool) -> None:
        if self.rows:
            if background:
                self.start_writer()
                cols = {n: [r[n] for r in self.rows] for n in self.rows[0]}  # a third of the rows' size
                blob = pickle.dumps((str(self.path), self.first_step, cols), protocol=pickle.HIGHEST_PROTOCOL)
                try:
                    self._writer.stdin.write(struct.pack("<Q", len(blob)) + blob)
                    self._writer.stdin.flush()
                except OSError as exc:
                    self._error = exc
                    self._check()
            else:
                write_chunk(self.path, self.first_step, self.rows)
            self.rows, self.first_step = [], None

    def close(self) -> None:
        """Write the open chunk (a clean end: end of input, a signal) and wait for the writer."""
        if self._writer is not None:
            self._writer.stdin.close()
            self._writer.wait()
            self._check()
            self._writer = None
        self._flush(background=False)

    def table(self) -> pd.DataFrame:
        """Every logged row, in step order."""
        return read_log(self.path)


def write_chunk(path: Path, first: int, rows: list[dict[str, Any]]) -> None:
    """Rows ``first``... as ``log-<first>.parquet``, atomically."""
    _atomic_table(path / f"log-{first:08d}.parquet", pa.table({n: [r[n] for r in rows] for n in rows[0]}))


def writer_main() -> None:
    """The writer process: length-prefixed pickled (folder, first step, rows) chunks from stdin, until its end."""
    import io

    os.nice(19)  # the answers' processes come first; the log can wait milliseconds
    pq.write_table(pa.table({"warm": [0.0]}), io.BytesIO())  # Arrow loaded before the first chunk
    src = sys.stdin.buffer
    while True:
        head = src.read(8)
        if len(head) < 8:
            return
        (size,) = struct.unpack("<Q", head)
        path, first, cols = pickle.loads(src.read(size))
        _atomic_table(Path(path) / f"log-{first:08d}.parquet", pa.table(cols))


def read_log(path: Path) -> pd.DataFrame:
    files = sorted(path.glob("log-*.parquet"))
    if not files:
        return pd.DataFrame()
    return pd.concat([pq.read_table(f).to_pandas() for f in files], ignore_index=True)


def resume_state(log: RunLog) -> dict[str, Any]:
    """What a resumed runtime continues from: the last logged row (time, B, command)."""
    df = log.table()
    ok = df[df["time"].notna()] if len(df) else df
    if not len(ok):
        return {"last_time": None, "steps": len(df), "B": None, "u": None}
    last = ok.iloc[-1]
    return {"last_time": dt.datetime.fromisoformat(last["time"]), "steps": int(df["index"].max()) + 1,
            "B": float(last["B"]), "u": np.array([float(last[n]) for n in INPUT_NAMES]),
            "day": dt.date.fromisoformat(last["day"])}


def report(store: Store, name: str, cfg: Config) -> dict[str, Any]:
    """S, L, V [EUR], violation minutes and the answers' sources of a run, per day, as ``evaluate`` scores them."""
    log = RunLog.open(store, name)
    df = log.table()
    if not len(df):
        raise GhcliError(f"--report {name}: the run has no complete chunk of steps yet")
    days = {}
    for day, g in df[df["step"] >= 0].groupby("day"):
        g = g.sort_values("step")
        x = g[list(STATE_NAMES)].to_numpy()
        u = g[list(INPUT_NAMES)].to_numpy()
        if len(g) < 2:
            continue
        m = score(x, u[:-1], cfg.nmpc.dt, cfg)  # x[i+1] is the state command i led to
        m["steps"] = int(len(g))
        m["sources"] = {str(k): int(v) for k, v in g["source"].value_counts().items()}
        m["errors"] = int((g["error"] != "").sum())
        m["answer_ms_p99"] = float(np.percentile(g["answer_ms"], 99))
        days[str(day)] = m
    refused = int((df["step"] < 0).sum())
    return {"run": name, "controller": log.about.get("controller"), "days": days, "refused": refused,
            "rows": int(len(df)), "first": str(df["time"].dropna().iloc[0]), "last": str(df["time"].dropna().iloc[-1])}
