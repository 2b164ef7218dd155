"""Policy latency: numpy and compiled C from Python (ctypes), and the C function alone in a C loop, with and
without the guard (``ghcli_policy_d2`` after every call), under the export's flags and others in one run.

Usage:  python benchmarks/bench_policy.py [--out benchmarks/results/bench_policy.json]
"""

from __future__ import annotations

import json
import subprocess
import tempfile
from pathlib import Path

from ghcli.bench import bench_policy
from ghcli.config import Config
from ghcli.learning.export import to_c
from ghcli.learning.fit import PolicyNet, weights_of
from ghcli.toolchain import c_compiler

HARNESS = r"""
#include <stdio.h>
#include <time.h>
#include "ghcli_policy.h"
int main(void) {
    float w[16], u[4]; volatile float sink = 0.0f;
    for (int i = 0; i < 16; ++i) w[i] = 0.1f * i;
    const int n = 2000000; struct timespec a, b;
    clock_gettime(CLOCK_MONOTONIC, &a);
    for (int k = 0; k < n; ++k) {
        w[0] = (float)(k & 1023) * 1e-3f; ghcli_policy(w, u); sink += u[0];
#ifdef WITH_GUARD
        sink += ghcli_policy_score(w);  /* the box, then d2: what the closed loop runs */
#endif
    }
    clock_gettime(CLOCK_MONOTONIC, &b);
    printf("%.4f\n", ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec)) / n / 1e3);
    return sink < -1.0f;
}
"""


def main() -> None:
    import argparse

    import numpy as np
    import torch

    from ghcli.learning.export import CFLAGS
    from ghcli.learning.guard import Guard

    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    cfg = Config()
    out = {"python": bench_policy(cfg)}
    torch.manual_seed(0)
    w = weights_of(PolicyNet(tuple(cfg.train.hidden), cfg.train.activation))
    rng = np.random.default_rng(0)
    w.guard = Guard.fit(rng.normal(size=(5000, 16)), rng.normal(size=(2000, 16)), 0.999)
    d = Path(tempfile.mkdtemp())
    to_c(w, d)
    (d / "main.c").write_text(HARNESS)
    for flags in (["-O2"], list(CFLAGS), ["-O3", "-march=native", "-ffast-math"]):
        for guard in (False, True):
            extra = ["-DWITH_GUARD"] if guard else []
            subprocess.run([c_compiler().path, *flags, *extra, "-o", str(d / "bench"), str(d / "main.c"),
                            str(d / "ghcli_policy.c"), "-lm"], check=True)
            runs = [float(subprocess.run([str(d / "bench")], capture_output=True, text=True, check=True).stdout)
                    for _ in range(5)]
            out[f"c_loop {' '.join(flags)}{' +guard' if guard else ''}"] = {
                "us_per_call_median": float(np.median(runs)),
                "runs": runs,
            }
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
