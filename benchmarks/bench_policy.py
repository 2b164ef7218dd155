"""Policy latency: numpy and compiled C from Python (ctypes), and the C function alone in a C loop.

Usage:  python benchmarks/bench_policy.py
"""

from __future__ import annotations

import json
import subprocess
import tempfile
from pathlib import Path

from ghcli.bench import bench_policy
from ghcli.config import Config
from ghcli.export import compiler, to_c
from ghcli.policy import PolicyNet, PolicyWeights

HARNESS = r"""
#include <stdio.h>
#include <time.h>
#include "ghcli_policy.h"
int main(void) {
    float w[16], u[4]; volatile float sink = 0.0f;
    for (int i = 0; i < 16; ++i) w[i] = 0.1f * i;
    const int n = 2000000; struct timespec a, b;
    clock_gettime(CLOCK_MONOTONIC, &a);
    for (int k = 0; k < n; ++k) { w[0] = (float)(k & 1023) * 1e-3f; ghcli_policy(w, u); sink += u[0]; }
    clock_gettime(CLOCK_MONOTONIC, &b);
    printf("%.4f\n", ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec)) / n / 1e3);
    return sink < -1.0f;
}
"""


def main() -> None:
    import torch

    cfg = Config()
    out = {"python": bench_policy(cfg)}
    torch.manual_seed(0)
    w = PolicyWeights.from_net(PolicyNet(tuple(cfg.train.hidden), cfg.train.activation))
    d = Path(tempfile.mkdtemp())
    to_c(w, d)
    (d / "main.c").write_text(HARNESS)
    for flags in (["-O2"], ["-O3", "-march=native"]):
        subprocess.run([compiler(), *flags, "-o", str(d / "bench"), str(d / "main.c"), str(d / "ghcli_policy.c"), "-lm"],
                       check=True)
        us = float(subprocess.run([str(d / "bench")], capture_output=True, text=True, check=True).stdout)
        out[f"c_loop {' '.join(flags)}"] = {"us_per_call": us}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
