"""The guard of the network's trained region: what it flags, its exports, and the closed loop it hands over."""

from __future__ import annotations

import dataclasses

import numpy as np
import onnxruntime as ort
import pytest

from ghcli.learning.export import CPolicy, ExtensionPolicy, compile_c, compile_extension, to_c, to_onnx
from ghcli.learning.fit import split_days
from ghcli.learning.guard import Guard
from ghcli.model.signals import W_NAMES
from stages import generate


@pytest.fixture(scope="module")
def rows(small_ctx, small_dataset):
    df = generate.load_rows(small_ctx.store, small_dataset)
    return df[df["success"].astype(bool)][list(W_NAMES)].to_numpy()


def far_rows(rows: np.ndarray) -> np.ndarray:
    """Inputs the network never saw: outdoor air 25 K colder than in any row, and the greenhouse 10 K
    warmer than in any row."""
    a = rows[:50].copy()
    a[:, W_NAMES.index("T_out")] = rows[:, W_NAMES.index("T_out")].min() - 25.0
    b = rows[:50].copy()
    b[:, W_NAMES.index("T")] = rows[:, W_NAMES.index("T")].max() + 10.0
    return np.vstack([a, b])


def test_guard_flags_far_inputs_and_passes_the_training_rows(rows):
    """Fitted on half the rows (threshold on the other half), it passes the rows and flags what was never seen."""
    g = Guard.fit(rows[::2], rows[1::2], 0.999, box_budget=0.01)
    n = len(rows[1::2])
    floor = 1 - (1 - 0.999) - 0.01 - 1 / n
    assert g.known(rows[::2]).mean() >= floor
    val = rows[1::2]  # each test leaves out of these its share: d2 1 - q, the box its budget
    # (unless even min-max cannot)
    assert np.mean(g.d2(val) > g.d2_max) <= 1 - 0.999 + 1 / n
    assert np.mean(~g.in_box(val)) <= 0.01 or g.box_level == 1.0
    assert not np.any(g.known(far_rows(rows)))
    assert not g.known(np.full(16, np.nan))  # a non-finite input is never "known"


def test_trained_network_carries_its_guard(weights, small_policy, small_ctx, small_dataset):
    g, m = weights.guard, small_policy.meta["metrics"]
    assert g is not None and g.d2_max > 0 and g.quantile == m["guard_quantile"] == 0.999
    assert m["guard_d2_max"] == g.d2_max and m["guard_bytes"] == 740 and m["guard_box_level"] == g.box_level
    df = generate.load_rows(small_ctx.store, small_dataset)
    df = df[df["success"].astype(bool)]
    _, val, test = split_days(df["day"].to_numpy(), small_ctx.config.seed, small_ctx.config.train.val_fraction)
    for name, days in (("val", val), ("test", test)):  # the reported shares are the guard's on those rows
        x = df[df["day"].isin(days)][list(W_NAMES)].to_numpy()
        assert m[f"guard_outside_{name}"] == pytest.approx(float(np.mean(~g.known(x))))


def test_guard_fit_threshold_is_the_validation_quantile():
    rng = np.random.default_rng(3)
    cov = np.diag(np.r_[np.full(15, 1.0), 1e-12])  # one feature never varies: the ridge keeps P finite
    x = rng.multivariate_normal(np.arange(16.0), cov, size=4000)
    g = Guard.fit(x[:3000], x[3000:], 0.95)
    assert np.all(np.isfinite(g.P)) and np.all(np.triu(g.P, 1) == 0)
    assert np.mean(g.d2(x[3000:]) <= g.d2_max) == pytest.approx(0.95, abs=0.002)
    # for Gaussian rows d2 follows chi2(15) (the constant feature adds nothing): its 95 % point is 25.0
    assert g.d2_max == pytest.approx(25.0, rel=0.1)


def test_guard_box_is_the_narrowest_within_the_budget():
    from ghcli.learning.guard import BOX_LEVELS, BOX_MARGIN

    rng = np.random.default_rng(4)
    x = rng.normal(size=(40000, 16))
    g = Guard.fit(x[:30000], x[30000:], 0.999, box_budget=0.01)
    out = np.mean(~g.in_box(x[30000:]))
    assert out <= 0.01 and g.box_level in BOX_LEVELS
    i = BOX_LEVELS.index(g.box_level)
    if i > 0:  # the next narrower box leaves more than the budget out
        lo, hi = (np.quantile(x[:30000], 1 - BOX_LEVELS[i - 1], axis=0),
                  np.quantile(x[:30000], BOX_LEVELS[i - 1], axis=0))
        lo, hi = lo - BOX_MARGIN * (hi - lo), hi + BOX_MARGIN * (hi - lo)
        assert np.mean(np.any((x[30000:] < lo) | (x[30000:] > hi), axis=1)) > 0.01
    w = x[30000].copy()
    w[3] = g.hi[3] + 0.01  # one feature just past the box, d2 still small
    assert g.d2(w) <= g.d2_max and not g.known(w) and g.score(w) == np.inf


def test_guard_exports_agree_with_python(weights, rows, tmp_path):
    weights = dataclasses.replace(weights, guard=Guard.fit(rows[::2], rows[1::2], 0.999))
    g = weights.guard
    w = np.vstack([rows[::7][:300], far_rows(rows)]).astype(np.float32)
    ref = g.d2(w.astype(float))
    close = np.abs(ref - g.d2_max) <= 1e-4 * g.d2_max  # float32 rounding may decide these either way

    sess = ort.InferenceSession(str(to_onnx(weights, tmp_path / "p.onnx")), providers=["CPUExecutionProvider"])
    u, d2, known = sess.run(None, {"w": w})
    np.testing.assert_allclose(d2, ref, rtol=1e-4, atol=1e-4)

    box = g.in_box(w.astype(float))
    assert not box.all() and box.any()  # both cases are exercised
    assert np.all((known == (box & (ref <= g.d2_max))) | close)
    c = CPolicy(compile_c(weights, tmp_path / "build"))
    c_d2 = np.array([c.d2(r) for r in w])
    np.testing.assert_allclose(c_d2, ref, rtol=1e-4, atol=1e-4)
    c_score = np.array([c.d2(r, score=True) for r in w])
    edge = np.any(np.isclose(w, g.lo, rtol=1e-6, atol=0) | np.isclose(w, g.hi, rtol=1e-6, atol=0), axis=1)
    assert np.all((np.isinf(c_score) == ~box) | edge)  # float32 rounding may decide a value on the edge
    ext = ExtensionPolicy(compile_extension(weights, tmp_path / "build"))
    for r, want, inside in zip(w, ref, box, strict=True):
        ext.input[:] = r
        ext.run()
        if inside:
            assert ext.d2[0] == pytest.approx(want, rel=1e-4, abs=1e-4) or ext.d2[0] == np.inf
        else:
            assert ext.d2[0] == np.inf
    h, src = to_c(weights, tmp_path / "c")
    assert "ghcli_policy_known(const float w[16])" in h.read_text() and "GHCLI_POLICY_D2_MAX" in h.read_text()
    assert "ghcli_policy_score(const float w[16])" in h.read_text()
    assert "malloc" not in src.read_text()


def test_guard_file_is_checked(weights, tmp_path):
    p = tmp_path / "guard.safetensors"
    p.write_bytes(weights.guard.to_bytes())
    back = Guard.load(p)
    assert back.d2_max == weights.guard.d2_max and np.array_equal(back.P, weights.guard.P)
    p.write_bytes(b"not a guard")
    with pytest.raises(Exception, match="not a readable guard file"):
        Guard.load(p)


def test_guarded_steps_are_the_nmpc_and_counted(small_cfg, shared_store, weights, rows):
    """With a threshold no input meets, every network step is the NMPC's and counted as a guard
    fallback, not as a safety fallback; with the trained threshold the training-like steps stay the network's."""
    from ghcli.control.network import NetworkController
    from ghcli.learning.policy import NumpyPolicy
    from ghcli.solvers.factories import tracking_nmpc

    nmpc, ref = tracking_nmpc(small_cfg, shared_store), NumpyPolicy(weights)
    trained = Guard.fit(rows[::2], rows[1::2], 0.999)
    nothing = dataclasses.replace(trained, d2_max=1e-30)
    x, xref, uref, d = (rows[5, :4], np.tile(rows[5, 4:8], (6, 1)), np.tile(rows[5, 8:12], (5, 1)),
                        np.tile(rows[5, 12:], (5, 1)))
    net = NetworkController(small_cfg, ref, ref, safety=True, fallback=tracking_nmpc(small_cfg, shared_store),
                            guard=nothing)
    step = net.step(x, xref, uref, d)
    want = nmpc.step(x, xref, uref, d)
    assert step.guarded and not step.fallback and np.allclose(step.u, want.u, atol=1e-9)
    net = NetworkController(small_cfg, ref, ref, safety=True, fallback=tracking_nmpc(small_cfg, shared_store),
                            guard=trained)
    step = net.step(x, xref, uref, d)
    assert trained.known(rows[5]) == (not step.guarded)
    if not step.guarded:
        assert np.allclose(step.u, ref(rows[5]))


def test_band_steps_are_the_nmpc_and_counted(small_cfg, shared_store, weights, rows):
    """With ``evaluate.band`` a network step whose one-step prediction leaves the soft band (full heating at
    the band's upper edge of T, still inside the hard box) is the NMPC's u, counted as a band fallback apart
    from safety and guard fallbacks; without it, the network's u is applied."""
    from ghcli.control.network import NetworkController
    from ghcli.learning.policy import NumpyPolicy
    from ghcli.solvers.factories import tracking_nmpc

    def all_heat(w):
        return np.array([0.0, 0.0, 1.0, 0.0])

    b = small_cfg.bounds
    x = rows[5, :4].copy()
    x[0] = b.x_soft_max[0] - 0.05
    xref, uref, d = np.tile(x, (6, 1)), np.tile(rows[5, 8:12], (5, 1)), np.tile(rows[5, 12:], (5, 1))
    ref, nmpc = NumpyPolicy(weights), tracking_nmpc(small_cfg, shared_store)
    plain = NetworkController(small_cfg, all_heat, ref, safety=True, fallback=tracking_nmpc(small_cfg, shared_store))
    x_next = np.asarray(plain.F(x, np.array([0.0, 0.0, 1.0, 0.0]), d[0])).ravel()
    assert b.x_soft_max[0] < x_next[0] < b.x_hard_max[0]  # the case: out of the soft band, inside the hard box
    step = plain.step(x, xref, uref, d)
    assert not step.banded and not step.fallback and np.allclose(step.u, [0, 0, 1, 0])
    banded = NetworkController(small_cfg, all_heat, ref, safety=True, fallback=tracking_nmpc(small_cfg, shared_store),
                               band=True)
    step = banded.step(x, xref, uref, d)
    want = nmpc.step(x, xref, uref, d)
    assert step.banded and not step.fallback and not step.guarded and np.allclose(step.u, want.u, atol=1e-9)


def test_the_band_checks_fallback_nmpc_weighs_the_soft_band(small_cfg):
    """With the band check on, the fallback NMPC is built with ``nmpc.c_soft = evaluate.band_c_soft``
    (``ghcli.control.assembly.band_fallback_config``); with it off, the NMPC's own configuration."""
    from ghcli.control.assembly import band_fallback_config

    def with_eval(**ev):
        return dataclasses.replace(small_cfg, evaluate=dataclasses.replace(small_cfg.evaluate, **ev))

    assert band_fallback_config(with_eval(band=True, band_c_soft=(250.0, 25.0, 35.0))).nmpc.c_soft == (250.0, 25.0,
                                                                                                       35.0)
    assert band_fallback_config(with_eval(band=False, band_c_soft=(250.0, 25.0, 35.0))).nmpc == small_cfg.nmpc
    assert band_fallback_config(with_eval(band=True, band_c_soft=(0.0, 0.0, 0.0))).nmpc.c_soft == (0.0, 0.0, 0.0)
