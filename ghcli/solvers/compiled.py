"""Solvers compiled once with the system C compiler and kept in the store.

Building the day planner's expanded SX graph costs ~7 s in every process.  Instead, the
planner's NLP (an MX graph with mapped collocation, built in ~0.3 s) is written out as C by
CasADi (``generate_dependencies``), compiled once into a shared library, and stored as the
artifact ``solver/<key>/``; every later process loads it in milliseconds (``nlpsol`` from a
``.so``).  The key covers everything the generated code depends on: the configuration the
NLP is built from, the CasADi version, the compiler and its flags.

With ``GHCLI_SOLVER_CACHE`` set to a folder, compiled solvers are also kept there and a new store takes
them from it (checked like any artifact) instead of compiling again: a folder shared by one's stores, or
by the test suite's workers.  Without a C compiler (or if compiling fails) the caller falls back to the
in-process SX solver, with a one-line notice.
"""

from __future__ import annotations

import os
import re
import subprocess
import tempfile
from collections.abc import Callable
from pathlib import Path

import casadi as ca

from ghcli.config import Config
from ghcli.errors import GhcliError
from ghcli.store.artifacts import Artifact, Store
from ghcli.store.keys import stage_key
from ghcli.toolchain import CCompiler, c_compiler

STAGE = "solver"
VERSION = 1
REVISION = {"replan": 2}  # a kind's generated problem changed (replan 2: the disturbance parameter)
READS = ("model", "economics", "bounds", "plan")  # what the planner's NLP is built from
NMPC_READS = ("model", "bounds", "nmpc")  # what the tracking NMPC is built from
SHARED_ENV = "GHCLI_SOLVER_CACHE"  # a folder of compiled solvers shared by stores (``shared_cache``)
MAX_INSTANCES = 64  # solver memories in one library: CasADi's generated code holds 1 unless told otherwise
CFLAGS = {"plan": ("-O1", "-fPIC", "-shared"),  # -O1: 11 s to compile its 10 MB of C; -O2 took 3x longer
          "replan": ("-O1", "-fPIC", "-shared"),  # the planner with a remaining-horizon mask (re-planning)
          "plan_coarse": ("-O1", "-fPIC", "-shared"),  # the planner on a coarser grid (plan.start = "coarse")
          "plan_mid": ("-O1", "-fPIC", "-shared"),  # the planner on the intermediate grid (plan.mid_factor)
          "nmpc": ("-O2", "-fPIC", "-shared", f"-DCASADI_MAX_NUM_THREADS={MAX_INSTANCES}")}  # 1.5 MB, 20 s
LIBRARY = {"plan": "plan_nlp.so", "replan": "replan_nlp.so", "plan_coarse": "plan_coarse_nlp.so",
           "plan_mid": "plan_mid_nlp.so", "nmpc": "nmpc.so"}


def key(cfg: Config, cc_version: str, kind: str = "plan") -> str:
    reads = NMPC_READS if kind == "nmpc" else READS
    return stage_key(STAGE, VERSION, cfg, reads, {"casadi": ca.__version__, "compiler": cc_version,
                                                 "cflags": list(CFLAGS[kind]), "kind": kind,
                                                 **({"revision": REVISION[kind]} if kind in REVISION else {})})


_FALLBACK = {"plan": "the planner is built in-process (~7 s per process)",
             "replan": "the re-planner is built in-process (~7 s per process)",
             "plan_coarse": "the coarse planner is built in-process (~1 s per process)",
             "plan_mid": "the intermediate planner is built in-process (~3-5 s per process)",
             "nmpc": "the NMPC runs in CasADi's virtual machine (about 2-3x slower per step)"}


def shared_cache() -> Store | None:
    """The solver cache shared by stores (``$GHCLI_SOLVER_CACHE``, a folder kept as a store of ``solver``
    artifacts only), or None: a new store then takes a compiled solver from there instead of compiling it."""
    root = os.environ.get(SHARED_ENV, "").strip()
    return Store(root) if root else None


def _adopt(store: Store, shared: Store | None, k: str) -> Artifact | None:
    """The compiled solver ``k`` copied into ``store`` from the shared cache (checked there as any artifact)."""
    art = shared.get(STAGE, k) if shared is not None else None
    if art is None:
        return None
    return store.put(STAGE, k, art.meta["payload"], files={n: art.file(n).read_bytes() for n in art.meta["files"]},
                     metrics=art.meta["metrics"])


def _keep(store: Store, shared: Store | None, k: str, kind: str, cc_version: str, lib: Path,
          notice: Callable[[str], None] | None) -> Artifact:
    """A freshly compiled library as an artifact of ``store`` and, if there is one, of the shared cache."""
    payload = {"version": VERSION, "kind": kind, "casadi": ca.__version__, "compiler": cc_version}
    files, metrics = {LIBRARY[kind]: lib.read_bytes()}, {"bytes": lib.stat().st_size}
    if shared is not None:
        try:
            shared.put(STAGE, k, payload, files=files, metrics=metrics)
        except (GhcliError, OSError) as exc:  # the shared cache is a convenience: a store of one's own still works
            if notice:
                notice(f"{SHARED_ENV}: cannot keep the {kind} solver there ({exc})")
    return store.put(STAGE, k, payload, files=files, metrics=metrics)


def libraries(requests: list[tuple[str, Config, Callable[[Path], None]]], store: Store,
              notice: Callable[[str], None] | None = None) -> dict[str, Path | None]:
    """The compiled solvers (kind, cfg, generate) of ``requests``, kind "plan", "replan" or "nmpc", from the store
    (or the shared cache, ``shared_cache``): each missing one's C is generated in turn and handed to the compiler
    at once, so that the compilers run side by side (planner and NMPC: 14 s on two cores against 25 s one after
    the other; the same source, compiler and flags give the same libraries).  A kind maps to None without a
    compiler or if compiling it fails (the caller then builds that solver in-process), with a notice."""
    cc = c_compiler()
    if cc is None:
        if notice:
            for kind, _, _ in requests:
                notice(f"no C compiler found (cc, gcc, clang): {_FALLBACK[kind]}")
        return {kind: None for kind, _, _ in requests}
    keys = {kind: key(cfg, cc.version, kind) for kind, cfg, _ in requests}
    found = {kind: store.get(STAGE, k) for kind, k in keys.items()}
    if any(a is None for a in found.values()):
        store.ensure_store()  # a store that cannot be made is refused before minutes of compiling
        shared = shared_cache()
        found = {kind: a if a is not None else _adopt(store, shared, keys[kind]) for kind, a in found.items()}
    out: dict[str, Path | None] = {kind: a.file(LIBRARY[kind]) for kind, a in found.items() if a is not None}
    missing = [(kind, generate) for kind, _, generate in requests if found[kind] is None]
    if missing:
        out |= _compile(missing, keys, cc, store, shared_cache(), notice)
    return {kind: out.get(kind) for kind, _, _ in requests}


def _compile(missing: list[tuple[str, Callable[[Path], None]]], keys: dict[str, str], cc: CCompiler, store: Store,
             shared: Store | None, notice: Callable[[str], None] | None) -> dict[str, Path | None]:
    """Generate the C of each ``missing`` kind and compile them side by side; the libraries kept in the store."""
    out: dict[str, Path | None] = {}
    with tempfile.TemporaryDirectory(prefix="ghcli-cc-") as tmp:
        running: dict[str, subprocess.Popen] = {}
        try:
            for kind, generate in missing:
                src = Path(tmp) / f"{kind}.c"
                generate(src)
                try:
                    running[kind] = subprocess.Popen([cc.path, *CFLAGS[kind], str(src), "-o",
                                                      str(Path(tmp) / LIBRARY[kind]), "-lm"],
                                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
                except OSError as exc:
                    _failed(kind, str(exc), notice)
                    out[kind] = None
            for kind, proc in running.items():
                try:
                    _, err = proc.communicate(timeout=1800)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    _, err = proc.communicate()
                    err = (err or "") + "\ntimed out after 1800 s"
                lib = Path(tmp) / LIBRARY[kind]
                if proc.returncode != 0 or not lib.exists():
                    _failed(kind, err or f"exit code {proc.returncode}", notice)
                    out[kind] = None
                    continue
                out[kind] = _keep(store, shared, keys[kind], kind, cc.version, lib, notice).file(LIBRARY[kind])
        finally:
            for proc in running.values():  # interrupted: no compiler left running
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
    return out


def _failed(kind: str, detail: str, notice: Callable[[str], None] | None) -> None:
    if notice:
        lines = detail.strip().splitlines()
        notice(f"compiling the {kind} solver failed ({lines[-1] if lines else 'no message'}); {_FALLBACK[kind]}")


_CONVERGED = re.compile(r"if \(iter_count >= 0 && pr_inf < ([0-9.eE+-]+) && du_inf < ([0-9.eE+-]+)\) break;")
SMALL_STEP_FEASIBLE = 2  # the entry point's return value for a vanishing step at a primal-feasible iterate
_SMALL_STEP = re.compile(r"if \(iter_count >= 1 && iter_count >= 0 && dx_norminf <= ([0-9.eE+-]+)\) break;")


def sqp_source_with_status(source: str, name: str) -> str:
    """CasADi's generated ``sqpmethod`` returns 0 whether or not it converged; make the entry point
    ``name`` return 0 only if the iterate met the convergence test (primal and dual infeasibility
    below tolerance), as the in-process solver's ``success``; 2 if it stopped on a vanishing step at a
    primal-feasible iterate (``SMALL_STEP_FEASIBLE``: the QP found nothing to improve there); 1
    otherwise (iteration limit, a vanishing step at an infeasible iterate).  Raises if the generated
    code does not have the expected shape."""
    start = source.find("static int casadi_f0(const casadi_real** arg")
    if start < 0 or len(_CONVERGED.findall(source)) != 1 or len(_SMALL_STEP.findall(source)) != 1:
        raise RuntimeError("unexpected shape of the generated sqpmethod code")
    tol_pr = _CONVERGED.search(source).group(1)
    body_start = source.index("{", start) + 1
    end = source.index("\n  return 0;\n}", start)
    head, body, tail = source[:body_start], source[body_start:end], source[end:]
    body = "\n  int ghcli_converged = 0;" + _CONVERGED.sub(
        lambda m: (
            f"if (iter_count >= 0 && pr_inf < {m.group(1)} && du_inf < {m.group(2)}) {{ ghcli_converged = 1; break; }}"
        ),
        body,
    )
    body = _SMALL_STEP.sub(
        lambda m: (
            f"if (iter_count >= 1 && dx_norminf <= {m.group(1)}) "
            f"{{ if (pr_inf < {tol_pr}) ghcli_converged = 2; break; }}"
        ),
        body,
    )
    codes = "ghcli_converged == 1 ? 0 : (ghcli_converged == 2 ? 2 : 1)"
    tail = tail.replace("\n  return 0;\n}", f"\n  return {codes};\n}}", 1)
    out = head + body + tail
    if f"int {name}(" not in out:
        raise RuntimeError(f"generated code has no entry point {name}")
    return out
