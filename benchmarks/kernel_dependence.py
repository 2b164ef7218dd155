"""Which results depend on the numerical kernels the CPU offers: the same work under several kernel settings.

Each setting runs in a fresh process (the settings are read when NumPy, PyTorch and MKL load): three plans
(IPOPT), one NMPC closed-loop day at 10 %, and a 15-epoch fit of the default network on 50,000 dataset
rows (the hash of the 60,000 sampled rows tells a different dataset from a different fit), and the same fit on
20,000 seeded synthetic rows, which depends on the training kernels only.  A setting that changes a hash means
that result depends on that kernel choice, i.e. on the CPU.

Usage:  python benchmarks/kernel_dependence.py --cache-dir STORE --dataset KEY [--out FILE]
(STORE holds the dataset KEY and the compiled solvers, e.g. after ``ghcli generate``.)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

WORK = r"""
import ghcli  # first: its kernel pins apply only before NumPy loads
import datetime as dt, hashlib, json, sys, time, dataclasses
import numpy as np
from ghcli.config import Config
from ghcli.store.artifacts import Store
from ghcli.solvers.factories import planner, tracking_nmpc, compile_solvers
from ghcli.weather.records import cached_record
from ghcli.control.day import simulate_day
from ghcli.weather.records import day_weather
store = Store(sys.argv[1]); cfg = Config()
compile_solvers(cfg, store, ("plan", "nmpc"))
pl = planner(cfg, store)
rec = cached_record(cfg.weather.source, cfg.weather.co2_out_ppm, cfg.weather.max_gap_s)
h, plans, out = hashlib.sha256(), [], {}
t0 = time.perf_counter()
for d in ["2001-02-10", "2001-06-15", "2001-09-01"]:
    _, w = day_weather(rec, dt.date.fromisoformat(d), cfg.plan.dt, cfg.plan.n_steps)
    sol = pl.solve(np.asarray(cfg.plan.x0, float), w)
    h.update(sol.u.tobytes()); plans.append(sol)
out["plans"], out["plans_s"] = h.hexdigest()[:12], time.perf_counter() - t0
t0 = time.perf_counter()
day = simulate_day(cfg, rec, dt.date(2001, 6, 15), plans[1].x, plans[1].u, tracking_nmpc(cfg, store), 0.1, 0, 1440)
out["nmpc_day"] = hashlib.sha256(day.result.u.tobytes() + day.result.x.tobytes()).hexdigest()[:12]
out["nmpc_day_s"] = time.perf_counter() - t0
import torch
torch.set_num_threads(1)
from ghcli.model.signals import W_NAMES
from ghcli.model.signals import INPUT_NAMES
from stages import generate
from ghcli.learning.fit import fit
key = store.resolve("generate", sys.argv[2], "--dataset")
rows = generate.load_rows(store, key).sample(60000, random_state=0)
X, Y = rows[list(W_NAMES)].to_numpy(), rows[list(INPUT_NAMES)].to_numpy()
out["rows"] = hashlib.sha256(np.ascontiguousarray(X).tobytes() + np.ascontiguousarray(Y).tobytes()).hexdigest()[:12]
def weights(net):
    return hashlib.sha256(b"".join(p.detach().numpy().tobytes() for p in net.parameters())).hexdigest()[:12]
t0 = time.perf_counter()
tc = dataclasses.replace(cfg.train, max_epochs=15)
net, _ = fit(X[:50000], Y[:50000], X[50000:], Y[50000:], tc, 1, (26,) * 5, "relu")
out["fit_s"] = time.perf_counter() - t0
out["fit"] = weights(net)
# the same fit on seeded synthetic rows: a training-only hash that does not depend on the dataset
rng = np.random.default_rng(0)
Xs = rng.uniform(-1.0, 1.0, (20000, X.shape[1])) * X.std(0).round(3) + X.mean(0).round(3)
mix = rng.standard_normal((X.shape[1], Y.shape[1])).T
Ys = np.clip(0.5 + 0.4 * np.tanh(mix @ ((Xs - Xs.mean(0)) / Xs.std(0)).T).T, 0, 1)
net, _ = fit(Xs[:16000], Ys[:16000], Xs[16000:], Ys[16000:], tc, 1, (26,) * 5, "relu")
out["fit_synthetic"] = weights(net)
out["torch_kernels"] = torch.backends.cpu.get_cpu_capability()
print(json.dumps(out))
"""

SETTINGS = {  # name: environment (GHCLI_NATIVE_KERNELS=1: ghcli pins nothing, the variables given here apply)
    "ghcli's pins (ghcli.kernels)": {},
    "nothing pinned (the CPU's own choice)": {"GHCLI_NATIVE_KERNELS": "1"},
    "PyTorch default kernels": {"GHCLI_NATIVE_KERNELS": "1", "ATEN_CPU_CAPABILITY": "default"},
    "MKL's AVX2 path": {"GHCLI_NATIVE_KERNELS": "1", "MKL_CBWR": "AVX2"},
    "MKL's compatible path": {"GHCLI_NATIVE_KERNELS": "1", "MKL_CBWR": "COMPATIBLE"},
    "NumPy without AVX2 kernels, 1 BLAS thread": {"GHCLI_NATIVE_KERNELS": "1", "NPY_DISABLE_CPU_FEATURES": "X86_V3",
                                                  "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"},
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cache-dir", required=True)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    results = {}
    for name, env in SETTINGS.items():
        clean = {k: v
                 for k, v in os.environ.items()
                 if k
                 not in ("ATEN_CPU_CAPABILITY", "MKL_CBWR", "NPY_DISABLE_CPU_FEATURES", "OPENBLAS_NUM_THREADS",
                         "OMP_NUM_THREADS", "GHCLI_NATIVE_KERNELS")}
        proc = subprocess.run([sys.executable, "-c", WORK, args.cache_dir, args.dataset], env={**clean, **env},
                              capture_output=True, text=True, check=True)
        results[name] = json.loads(proc.stdout.strip().splitlines()[-1])
        r = results[name]
        print(
            f"| {name} | {r['plans']} | {r['nmpc_day']} | {r['rows']} | {r['fit']} ({r['torch_kernels']}) | {r['fit_synthetic']} | "  # noqa: E501
            f"{r['fit_s']:.1f} |",
            flush=True,
        )
    if args.out:  # the settings' results, and the machine they ran on (its CPU's vendor matters: docs/results.md)
        from ghcli.bench import machine

        flags = next((line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags")), "")
        results["machine"] = {**machine(), "avx512f": " avx512f" in flags, "avx2": " avx2" in flags}
        args.out.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
