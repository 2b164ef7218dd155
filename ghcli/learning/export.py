"""Export of the trained policy: ONNX (onnx.helper), and dependency-free C for microcontrollers.

The C export is one header and one source: static const float weights, normalisation and
clipping inside, no allocation, no libc beyond <math.h> for tanh/erf activations.
``compile_extension`` builds it, with the system compiler, as a CPython extension with static
buffers (``ExtensionPolicy``, the path the closed loop uses when a compiler is available);
``compile_c`` / ``CPolicy`` build and call the same code through ctypes (kept for comparison in
``ghcli bench`` and the latency benchmark).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import subprocess
from pathlib import Path

import numpy as np

from ghcli.errors import GhcliError
from ghcli.learning.policy import N_OUT, PolicyWeights
from ghcli.model.signals import N_W
from ghcli.toolchain import c_compiler

# Built where it runs, in IEEE order: the axpy loops vectorise without reassociation, and with contraction
# off every output is the same sum of products on any x86-64 (no FMA on one CPU and not on another), so
# a closed loop or a DAgger round does not depend on the CPU it ran on.
CFLAGS = ("-O3", "-march=native", "-ffp-contract=off")
F64_WRAPPER = """/* Host-side convenience for ctypes: double in/out around the float32 policy. */
#include "ghcli_policy.h"
void ghcli_policy_f64(const double *w, double *u) {
    float wf[GHCLI_POLICY_N_IN], uf[GHCLI_POLICY_N_OUT];
    for (int i = 0; i < GHCLI_POLICY_N_IN; ++i) wf[i] = (float)w[i];
    ghcli_policy(wf, uf);
    for (int j = 0; j < GHCLI_POLICY_N_OUT; ++j) u[j] = uf[j];
}
#ifdef GHCLI_POLICY_HAS_GUARD
double ghcli_policy_d2_f64(const double *w) {
    float wf[GHCLI_POLICY_N_IN];
    for (int i = 0; i < GHCLI_POLICY_N_IN; ++i) wf[i] = (float)w[i];
    return ghcli_policy_d2(wf);
}
double ghcli_policy_score_f64(const double *w) {
    float wf[GHCLI_POLICY_N_IN];
    for (int i = 0; i < GHCLI_POLICY_N_IN; ++i) wf[i] = (float)w[i];
    return ghcli_policy_score(wf);
}
#endif
"""


def to_onnx(weights: PolicyWeights, path: Path) -> Path:
    """Write an ONNX model: input ``w`` [batch, 16] float32 -> output ``u`` [batch, 4] in [0, 1]; with a
    guard also ``d2`` [batch] (squared Mahalanobis distance) and ``known`` [batch] (every feature inside
    the training box and d2 <= the threshold)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    inits = [numpy_helper.from_array(weights.mean.astype(np.float32), "mean"),
             numpy_helper.from_array(weights.std.astype(np.float32), "std"),
             numpy_helper.from_array(np.array(0.0, np.float32), "lo"),
             numpy_helper.from_array(np.array(1.0, np.float32), "hi")]
    nodes = [helper.make_node("Sub", ["w", "mean"], ["c"]), helper.make_node("Div", ["c", "std"], ["h0"])]
    act = {"relu": "Relu", "tanh": "Tanh", "gelu": "Gelu"}[weights.activation]
    h = "h0"
    for i, (W, b) in enumerate(weights.layers):
        inits += [numpy_helper.from_array(W.astype(np.float32), f"W{i}"),
                  numpy_helper.from_array(b.astype(np.float32), f"b{i}")]
        z = f"z{i}"
        nodes.append(helper.make_node("Gemm", [h, f"W{i}", f"b{i}"], [z], transB=1))
        if i < len(weights.layers) - 1:
            h = f"h{i + 1}"
            nodes.append(helper.make_node(act, [z], [h]))
        else:
            nodes.append(helper.make_node("Clip", [z, "lo", "hi"], ["u"]))
    outputs = [helper.make_tensor_value_info("u", TensorProto.FLOAT, ["batch", N_OUT])]
    g = weights.guard
    if g is not None:  # d2 = sum((P (w - mu))^2) per row, and whether it is inside the trained region
        inits += [numpy_helper.from_array(g.mean.astype(np.float32), "guard_mean"),
                  numpy_helper.from_array(np.ascontiguousarray(g.P.T.astype(np.float32)), "guard_PT"),
                  numpy_helper.from_array(np.array(np.float32(g.d2_max)), "guard_d2_max"),
                  numpy_helper.from_array(np.array([1], np.int64), "guard_axis"),
                  numpy_helper.from_array(g.lo.astype(np.float32), "guard_lo"),
                  numpy_helper.from_array(g.hi.astype(np.float32), "guard_hi")]
        nodes += [
            helper.make_node("Sub", ["w", "guard_mean"], ["gz"]),
            helper.make_node("MatMul", ["gz", "guard_PT"], ["gy"]),
            helper.make_node("Mul", ["gy", "gy"], ["gy2"]),
            helper.make_node("ReduceSum", ["gy2", "guard_axis"], ["d2"], keepdims=0),
            helper.make_node("LessOrEqual", ["d2", "guard_d2_max"], ["near"]),
            helper.make_node("GreaterOrEqual", ["w", "guard_lo"], ["above_lo"]),
            helper.make_node("LessOrEqual", ["w", "guard_hi"], ["below_hi"]),
            helper.make_node("And", ["above_lo", "below_hi"], ["inside"]),
            helper.make_node("Cast", ["inside"], ["inside_f"], to=TensorProto.FLOAT),
            helper.make_node("ReduceMin", ["inside_f", "guard_axis"], ["box_f"], keepdims=0),
            helper.make_node("Greater", ["box_f", "lo"], ["in_box"]),  # lo is 0.0: every feature inside
            helper.make_node("And", ["in_box", "near"], ["known"]),
        ]
        outputs += [helper.make_tensor_value_info("d2", TensorProto.FLOAT, ["batch"]),
                    helper.make_tensor_value_info("known", TensorProto.BOOL, ["batch"])]
    graph = helper.make_graph(nodes, "ghcli_policy",
                              [helper.make_tensor_value_info("w", TensorProto.FLOAT, ["batch", N_W])], outputs, inits)
    opset = 20 if weights.activation == "gelu" else 18  # 18: ReduceMin takes its axes as an input
    model = helper.make_model(graph, producer_name="ghcli", opset_imports=[helper.make_opsetid("", opset)])
    onnx.checker.check_model(model)
    path = Path(path)
    onnx.save(model, str(path))
    return path


def _arr(name: str, a: np.ndarray) -> str:
    vals = ", ".join(f"{float(v):.9e}f" for v in np.asarray(a, np.float32).ravel())
    return f"static const float {name}[{a.size}] = {{{vals}}};\n"


def to_c(weights: PolicyWeights, out_dir: Path, name: str = "ghcli_policy") -> tuple[Path, Path]:
    """Write ``<name>.h`` and ``<name>.c``: ``void <name>(const float w[16], float u[4])``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    widths = [W.shape[0] for W, _ in weights.layers]
    max_w = max(widths + [N_W])
    act = {"relu": "a > 0.0f ? a : 0.0f", "tanh": "tanhf(a)", "gelu": "0.5f * a * (1.0f + erff(a * 0.70710678f))"}[
        weights.activation
    ]
    guard = name.upper() + "_H"
    g = weights.guard
    prefix = guard[:-2]
    guard_decl = (
        ""
        if g is None
        else (f"/* The guard: d2 = squared Mahalanobis distance of w from the training rows; above\n"
              f"   {prefix}_D2_MAX, w lies outside the region the network was trained on (hand the step on).\n"
              f"   A feature outside the training box gives a score of +inf.  {name}_known: 1 inside the box with\n"
              f"   d2 <= {prefix}_D2_MAX (0 for NaN). */\n"
              f"#define {prefix}_HAS_GUARD 1\n#define {prefix}_D2_MAX {np.float32(g.d2_max):.9e}f\n"
              f"float {name}_d2(const float w[{N_W}]);\nfloat {name}_score(const float w[{N_W}]);\n"
              f"int {name}_known(const float w[{N_W}]);\n")
    )
    header = (f"/* ghcli policy network: u = pi_NN(w), w = [x, x_ref, u_ref, d] (16), u in [0,1]^4. */\n"
              f"#ifndef {guard}\n#define {guard}\n#define {prefix}_N_IN {N_W}\n#define {prefix}_N_OUT {N_OUT}\n"
              f"void {name}(const float w[{N_W}], float u[{N_OUT}]);\n{guard_decl}#endif\n")
    body = [f"/* Generated by ghcli export; {sum(W.size + b.size for W, b in weights.layers)} parameters, "
            f'hidden {list(weights.hidden)}, {weights.activation}. */\n#include <math.h>\n#include "{name}.h"\n\n',
            _arr("MEAN", weights.mean), _arr("INV_STD", 1.0 / weights.std.astype(np.float64))]
    for i, (W, b) in enumerate(weights.layers):
        body += [_arr(f"WT{i}", np.ascontiguousarray(W.T)), _arr(f"B{i}", b)]  # transposed: axpy form
    body.append(f"\nvoid {name}(const float w[{N_W}], float u[{N_OUT}]) {{\n"
                f"    float h0[{max_w}], h1[{max_w}];\n    float *in = h0, *out = h1, *t;\n"
                f"    for (int i = 0; i < {N_W}; ++i) h0[i] = (w[i] - MEAN[i]) * INV_STD[i];\n")
    n_prev = N_W
    for i, n in enumerate(widths):
        last = i == len(widths) - 1
        store = "out[j] = a < 0.0f ? 0.0f : (a > 1.0f ? 1.0f : a);" if last else f"out[j] = {act};"
        body.append(f"    for (int j = 0; j < {n}; ++j) out[j] = B{i}[j];\n"
                    f"    for (int k = 0; k < {n_prev}; ++k) {{\n        const float x = in[k];\n"
                    f"        for (int j = 0; j < {n}; ++j) out[j] += WT{i}[k * {n} + j] * x;\n    }}\n"
                    f"    for (int j = 0; j < {n}; ++j) {{\n        const float a = out[j];\n        {store}\n    }}\n"
                    f"    t = in; in = out; out = t;\n")
        n_prev = n
    body.append(f"    for (int j = 0; j < {N_OUT}; ++j) u[j] = in[j];\n}}\n")
    if g is not None:  # P's lower triangle, row by row: 136 multiply-adds
        tri = np.concatenate([g.P[i, : i + 1] for i in range(N_W)])
        body += ["\n", _arr("GUARD_LO", g.lo), _arr("GUARD_HI", g.hi), _arr("GUARD_MEAN", g.mean), _arr("GUARD_P", tri),
                 f"\nfloat {name}_d2(const float w[{N_W}]) {{\n    float z[{N_W}], d2 = 0.0f;\n    int p = 0;\n"
                 f"    for (int i = 0; i < {N_W}; ++i) z[i] = w[i] - GUARD_MEAN[i];\n"
                 f"    for (int i = 0; i < {N_W}; ++i) {{\n        float a = 0.0f;\n"
                 f"        for (int j = 0; j <= i; ++j) a += GUARD_P[p++] * z[j];\n        d2 += a * a;\n    }}\n"
                 f"    return d2;\n}}\n\nfloat {name}_score(const float w[{N_W}]) {{\n"
                 f"    for (int i = 0; i < {N_W}; ++i)\n"
                 f"        if (!(w[i] >= GUARD_LO[i] && w[i] <= GUARD_HI[i])) return INFINITY;  /* NaN too */\n"
                 f"    return {name}_d2(w);\n}}\n\nint {name}_known(const float w[{N_W}]) {{\n"
                 f"    return {name}_score(w) <= {prefix}_D2_MAX;\n}}\n"]
    h_path, c_path = out_dir / f"{name}.h", out_dir / f"{name}.c"
    h_path.write_text(header)
    c_path.write_text("".join(body))
    return h_path, c_path


def _shared_library(out: Path, sources: list[Path], extra: tuple[str, ...] = ()) -> Path:
    """Compile ``sources`` into the shared library ``out`` unless it exists (names carry a content hash)."""
    cc = c_compiler()
    if cc is None:
        raise GhcliError("no C compiler found (install gcc) for the compiled policy")
    if not out.exists():
        tmp = out.parent / f".{out.name}.{os.getpid()}.tmp"
        cmd = [cc.path, *CFLAGS, *extra, "-shared", "-fPIC", "-o", str(tmp), *map(str, sources), "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise GhcliError(f"compiling the C policy failed: {proc.stderr.strip()[:300]}")
        tmp.replace(out)
    return out


def compile_c(weights: PolicyWeights, build_dir: Path) -> Path:
    """Build the C export (plus a double-precision wrapper) as a shared library for ctypes."""
    build_dir = Path(build_dir)
    _, c_path = to_c(weights, build_dir)
    wrapper = build_dir / "ghcli_policy_f64.c"
    wrapper.write_text(F64_WRAPPER)
    digest = hashlib.sha256(c_path.read_bytes() + wrapper.read_bytes() + " ".join(CFLAGS).encode()).hexdigest()[:16]
    return _shared_library(build_dir / f"libghcli_policy_{digest}.so", [c_path, wrapper])


EXT_TEMPLATE = """/* CPython extension around the float32 policy: static float64 buffers, no argument parsing. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include "ghcli_policy.h"
static double w_in[GHCLI_POLICY_N_IN], u_out[GHCLI_POLICY_N_OUT], d2_out[1];
static PyObject *run(PyObject *self, PyObject *unused) {
    float wf[GHCLI_POLICY_N_IN], uf[GHCLI_POLICY_N_OUT];
    for (int i = 0; i < GHCLI_POLICY_N_IN; ++i) wf[i] = (float)w_in[i];
    ghcli_policy(wf, uf);
    for (int j = 0; j < GHCLI_POLICY_N_OUT; ++j) u_out[j] = uf[j];
#ifdef GHCLI_POLICY_HAS_GUARD
    d2_out[0] = ghcli_policy_score(wf);
#endif
    Py_RETURN_NONE;
}
static PyObject *buffers(PyObject *self, PyObject *unused) {
    return Py_BuildValue("(NNN)", PyMemoryView_FromMemory((char *)w_in, sizeof w_in, PyBUF_WRITE),
                         PyMemoryView_FromMemory((char *)u_out, sizeof u_out, PyBUF_WRITE),
                         PyMemoryView_FromMemory((char *)d2_out, sizeof d2_out, PyBUF_WRITE));
}
static PyMethodDef methods[] = {{"run", run, METH_NOARGS, "evaluate the input buffer"},
                                {"buffers", buffers, METH_NOARGS, "(input, output) memoryviews"},
                                {NULL, NULL, 0, NULL}};
static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "@NAME@", NULL, -1, methods};
PyMODINIT_FUNC PyInit_@NAME@(void) { return PyModule_Create(&module); }
"""


def compile_extension(weights: PolicyWeights, build_dir: Path) -> Path:
    """Build the C export as a CPython extension module (cached by content hash); returns its path."""
    import sysconfig

    build_dir = Path(build_dir)
    _, c_path = to_c(weights, build_dir)
    digest = hashlib.sha256(c_path.read_bytes() + EXT_TEMPLATE.encode() + " ".join(CFLAGS).encode()).hexdigest()[:16]
    name = f"ghcli_policy_{digest}"
    src = build_dir / f"{name}.c"
    src.write_text(EXT_TEMPLATE.replace("@NAME@", name))
    ext = build_dir / f"{name}{sysconfig.get_config_var('EXT_SUFFIX') or '.so'}"
    return _shared_library(ext, [c_path, src], (f"-I{sysconfig.get_paths()['include']}",))


class ExtensionPolicy:
    """The compiled policy as a CPython extension: fill ``input``, call ``run()`` (the C function
    itself, returns None), read ``output`` (and the guard's ``d2``); views on the module's static buffers."""

    def __init__(self, ext_path: Path) -> None:
        import importlib.machinery
        import importlib.util

        name = Path(ext_path).name.split(".")[0]
        loader = importlib.machinery.ExtensionFileLoader(name, str(ext_path))
        spec = importlib.util.spec_from_file_location(name, str(ext_path), loader=loader)
        mod = importlib.util.module_from_spec(spec)
        loader.exec_module(mod)
        w, u, d2 = mod.buffers()
        self.input = np.frombuffer(w, dtype=np.float64)
        self.output = np.frombuffer(u, dtype=np.float64)
        self.d2 = np.frombuffer(d2, dtype=np.float64)  # the guard's d2 of the last run (0 without a guard)
        self._run = self.run = mod.run

    def __call__(self, w: np.ndarray) -> np.ndarray:
        self.input[:] = w
        self._run()
        return self.output.copy()


class CPolicy:
    """The compiled C policy called through ctypes on preallocated float64 buffers.

    ``input`` is the 16-vector buffer; ``run()`` evaluates it into ``output`` (a view, 4 values).
    """

    def __init__(self, lib_path: Path) -> None:
        self._lib = ctypes.CDLL(str(lib_path))
        self._fn = self._lib.ghcli_policy_f64
        self._fn.restype = None
        self._fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
        self.input = np.zeros(N_W, np.float64)
        self.output = np.zeros(N_OUT, np.float64)
        self._wp, self._up = self.input.ctypes.data, self.output.ctypes.data

    def run(self) -> None:
        self._fn(self._wp, self._up)

    def d2(self, w: np.ndarray, score: bool = False) -> float:
        """The guard's d2 of ``w`` from the C code (``score``: +inf outside the box); the library must
        have been built with a guard."""
        fn = self._lib.ghcli_policy_score_f64 if score else self._lib.ghcli_policy_d2_f64
        fn.restype, fn.argtypes = ctypes.c_double, [ctypes.c_void_p]
        buf = np.ascontiguousarray(w, np.float64)
        return float(fn(buf.ctypes.data))

    def __call__(self, w: np.ndarray) -> np.ndarray:
        self.input[:] = w
        self._fn(self._wp, self._up)
        return self.output.copy()
