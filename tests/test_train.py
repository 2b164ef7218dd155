"""The policy network: size, determinism, safe artifacts, and exports that agree with torch."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch

from ghcli.errors import GhcliError
from ghcli.learning import fit as learning_fit
from ghcli.learning.export import CPolicy, ExtensionPolicy, compile_c, compile_extension, to_c, to_onnx
from ghcli.learning.fit import net_of
from ghcli.learning.policy import NumpyPolicy, PolicyWeights, param_count
from stages import generate, pipeline, train


def test_memory_budget():
    assert param_count((26,) * 5) == 3358 and param_count((26,) * 5) * 4 < 14000
    assert param_count((28,) * 5) * 4 > 14000  # why 26: 28 breaks the paper's "under 14 kB"


@pytest.fixture(scope="module")
def inputs(small_ctx, small_dataset):
    df = generate.load_rows(small_ctx.store, small_dataset)
    from ghcli.model.signals import W_NAMES

    w = df[list(W_NAMES)].to_numpy()
    rng = np.random.default_rng(0)
    return np.vstack([w, w[rng.integers(0, len(w), 200)] * rng.uniform(0.9, 1.1, (200, 16))]).astype(np.float32)[:300]


def _torch(weights, w):
    with torch.no_grad():
        return net_of(weights)(torch.from_numpy(w)).clamp(0, 1).numpy()


# Agreement in float32: torch's own float32 output lies up to ~4e-5 from the float64 reference on these
# inputs (a fifth of them pushed 10 % off the data), so every float32 path is held to 1e-4 of full scale
# (a wrong weight, bias or normalisation moves outputs by orders of magnitude more).
F32_TOL = 1e-4


def test_exports_agree_with_torch(weights, inputs, tmp_path):
    ref = _torch(weights, inputs)
    f64 = NumpyPolicy(weights)(inputs.astype(float))
    np.testing.assert_allclose(f64, ref, rtol=0, atol=F32_TOL)
    sess = ort.InferenceSession(str(to_onnx(weights, tmp_path / "p.onnx")), providers=["CPUExecutionProvider"])
    onnx_u = sess.run(None, {"w": inputs})[0]
    np.testing.assert_allclose(onnx_u, ref, rtol=0, atol=F32_TOL)
    for compiled in (CPolicy(compile_c(weights, tmp_path / "build")),
                     ExtensionPolicy(compile_extension(weights, tmp_path / "build"))):
        c_u = np.array([compiled(w) for w in inputs])
        np.testing.assert_allclose(c_u, ref, rtol=0, atol=F32_TOL)
        np.testing.assert_allclose(c_u, f64, rtol=0, atol=F32_TOL)
    h, src = to_c(weights, tmp_path / "c")
    text = src.read_text()
    assert "malloc" not in text and "#include <math.h>" in text and "ghcli_policy(const float w[16]" in h.read_text()


def test_policy_file_bytes_do_not_depend_on_header_order(weights, tmp_path):
    """safetensors writes its header metadata in hash-map order (another order in another process);
    the stored file is canonical, so equal weights give equal bytes and SHA-256."""
    import json

    from ghcli.learning.policy import PolicyWeights
    from ghcli.learning.tensors import canonical_header

    blob = weights.to_bytes()
    n = int.from_bytes(blob[:8], "little")
    header = json.loads(blob[8:8 + n])
    shuffled = {"__metadata__": dict(reversed(list(header["__metadata__"].items())))}
    shuffled.update(reversed([(k, v) for k, v in header.items() if k != "__metadata__"]))
    raw = json.dumps(shuffled, separators=(",", ":")).encode()
    other = blob[:8] + raw.ljust(n, b" ") + blob[8 + n:]
    assert other != blob and canonical_header(other) == blob == canonical_header(blob)
    (tmp_path / "p.safetensors").write_bytes(other)
    assert PolicyWeights.load(tmp_path / "p.safetensors").to_bytes() == blob


def test_reload_is_identical_and_tamper_is_rejected(small_policy, weights, inputs, tmp_path):
    again = train.load_weights(small_policy)
    np.testing.assert_array_equal(NumpyPolicy(again)(inputs), NumpyPolicy(weights)(inputs))
    bad = tmp_path / "policy.safetensors"
    blob = bytearray(small_policy.file(train.POLICY_FILE).read_bytes())
    blob[-7] ^= 0x55
    bad.write_bytes(bytes(blob))
    sha = small_policy.meta["files"][train.POLICY_FILE]["sha256"]
    with pytest.raises(GhcliError, match="tampered"):
        PolicyWeights.load(bad, sha256=sha)
    bad.write_bytes(b"not safetensors at all")
    with pytest.raises(GhcliError, match="not a readable policy"):
        PolicyWeights.load(bad)


def test_applied_loss_is_the_error_of_the_clipped_input():
    y = torch.tensor([[0.0, 1.0, 0.4, 0.0]])
    below = torch.tensor([[-0.3, 1.2, 0.4, -2.0]], requires_grad=True)  # beyond the labels' bounds
    assert learning_fit.applied_loss(below, y).item() == 0.0  # clip() applies exactly the label
    above = torch.tensor([[0.1, 0.8, 0.6, 0.0]], requires_grad=True)
    loss = learning_fit.applied_loss(above, y)
    assert loss.item() == pytest.approx((0.01 + 0.04 + 0.04) / 4)
    loss.backward()
    assert torch.all(above.grad[0, :3] != 0)  # gradients flow wherever the applied input is wrong
    inner = torch.tensor([[0.5, 0.5, -0.1, 0.5]])  # an interior label is plain MSE on both sides
    assert float(learning_fit.applied_loss(inner, torch.full((1, 4), 0.5))) == pytest.approx(0.36 / 4)


def test_applied_loss_power_is_free_beyond_the_bound_and_weights_small_errors_more():
    y = torch.tensor([[0.0, 1.0, 0.4, 0.0]])
    below = torch.tensor([[-0.3, 1.2, 0.4, -2.0]])
    assert learning_fit.applied_loss(below, y, 1.5).item() == 0.0  # the free side stays free at any power
    above = torch.tensor([[0.1, 0.8, 0.6, 0.0]])
    assert learning_fit.applied_loss(above, y, 1.5).item() == pytest.approx((0.1 ** 1.5 + 2 * 0.2 ** 1.5) / 4)
    assert learning_fit.applied_loss(above, y, 2.0).item() == learning_fit.applied_loss(above, y).item()
    small = torch.tensor([[0.01, 1.0, 0.4, 0.0]])  # one heater at 1 % where the NMPC's is off
    assert learning_fit.applied_loss(small, y, 1.5).item() / learning_fit.applied_loss(small,
                                                                                       y).item() == pytest.approx(10.0)
    # the validation criterion: the error of the clipped output, squared exactly at p = 2
    assert torch.equal(learning_fit.applied_error(above, y, 2.0), (above.clamp(0, 1) - y) ** 2)
    assert learning_fit.applied_error(below, y, 1.5).sum().item() == 0.0


def test_dagger_days_are_a_seeded_share_new_each_round():
    days = [f"2001-05-{i:02d}" for i in range(1, 31)]
    first = train.dagger_days(days, 0.6, seed=0, round_=0)
    assert first == train.dagger_days(days, 0.6, seed=0, round_=0) and len(first) == 18
    assert set(first) <= set(days) and first == sorted(first)
    assert first != train.dagger_days(days, 0.6, seed=0, round_=1)
    assert first != train.dagger_days(days, 0.6, seed=1, round_=0)
    assert train.dagger_days(days, 1.0, seed=0, round_=0) == days


def test_training_is_deterministic(small_ctx, small_dataset):
    df = generate.load_rows(small_ctx.store, small_dataset)
    from ghcli.model.signals import W_NAMES

    x, y = df[list(W_NAMES)].to_numpy(), df[["u_V", "u_C", "u_Qh", "u_Qc"]].to_numpy()
    tc = small_ctx.config.train
    import dataclasses

    tc = dataclasses.replace(tc, max_epochs=5)
    a, _ = learning_fit.fit(x[:120], y[:120], x[120:], y[120:], tc, 0, (26,) * 5, "relu")
    b, _ = learning_fit.fit(x[:120], y[:120], x[120:], y[120:], tc, 0, (26,) * 5, "relu")
    c, _ = learning_fit.fit(x[:120], y[:120], x[120:], y[120:], tc, 1, (26,) * 5, "relu")
    for (ka, va), (_, vb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(va, vb), ka
    assert any(not torch.equal(va, vc) for va, vc in zip(a.state_dict().values(), c.state_dict().values(), strict=True))
    # the DAgger refit continues from a network: its normalisation is kept (not refitted to the new rows)
    # and, at a vanishing learning rate, its weights barely move
    d, _ = learning_fit.fit(x[60:], y[60:], x[:60], y[:60], dataclasses.replace(tc, max_epochs=1, lr=1e-12), 0,
                            (26,) * 5, "relu", init=a)
    assert torch.equal(d.mean, a.mean) and torch.equal(d.std, a.std)
    assert not torch.equal(d.mean, torch.from_numpy(x[60:].mean(0).astype(np.float32)))
    for (k, va), vd in zip(a.state_dict().items(), d.state_dict().values(), strict=True):
        assert torch.allclose(va, vd, atol=1e-6), k
    # train.loss_power: another loss and criterion, another network; the history keeps the true MSE
    assert tc.loss_power == 1.5
    sq, hist_sq = learning_fit.fit(x[:120], y[:120], x[120:], y[120:], dataclasses.replace(tc, loss_power=2.0), 0,
                                   (26,) * 5, "relu")
    assert all(h["val_loss"] == h["val_mse"] for h in hist_sq)  # squared: the criterion is the MSE
    assert any(not torch.equal(va, vs) for va,
               vs in zip(a.state_dict().values(), sq.state_dict().values(), strict=True))
    e, hist = b, learning_fit.fit(x[:120], y[:120], x[120:], y[120:], tc, 0, (26,) * 5, "relu")[1]
    Xv, Yv = (torch.from_numpy(v.astype(np.float32)) for v in (x[120:], y[120:]))
    best = min(hist, key=lambda h: h["val_loss"])
    crit, mse = learning_fit.validation_errors(e, Xv, Yv, 1.5)
    assert best["val_loss"] == pytest.approx(crit, rel=1e-6)
    assert (learning_fit.best_val_mse(hist)
            == best["val_mse"]
            == pytest.approx(mse, rel=1e-6)
            == learning_fit.evaluate_mse(e, Xv, Yv))
    assert best["val_loss"] != best["val_mse"]


def test_train_metrics_and_split(small_policy, small_ctx, small_dataset):
    m = small_policy.meta["metrics"]
    assert m["params"] == 3358 and m["bytes"] == 13432
    assert m["days_train"] + m["days_val"] + m["days_test"] == 3
    assert {"params", "bytes", "val_mse", "test_mse", "epochs", "wall_s"} <= set(m)
    # 3 short days cannot generalise (the held-out day lies outside the 1-2 training days' normalisation;
    # the earlier bound test_mse < 0.2 held by luck), so this asserts that training learns (the training
    # loss falls) and that the test MSE of the
    # clipped output is a valid one; the full-size network's test MSE is in the README (1.22e-3)
    hist = small_policy.table("history.parquet").to_pandas()
    assert hist["train_loss"].min() < 0.95 * hist["train_loss"].iloc[0]  # 40 Adam steps on one batch
    # the epoch kept is the one with the smallest criterion (|error|^1.5), and its MSE is reported
    assert m["val_mse"] == pytest.approx(float(hist.loc[hist["val_loss"].idxmin(), "val_mse"]))
    tc = small_ctx.config.train
    # the history is the refit's after the DAgger round: continued from the first network on its own cycle
    assert tc.schedule == "onecycle" and tc.dagger_rounds == 1 and tc.refit_epochs > 0
    assert len(hist) == tc.refit_epochs != tc.max_epochs  # the whole schedule runs, no early stop
    lr = hist["lr"].to_numpy()  # warm-up to the peak, then annealed far below the start
    assert lr.max() <= tc.refit_lr * (1 + 1e-9) and lr.argmax() not in (0, len(lr) - 1) and lr[-1] < 1e-3 * lr[0]
    assert 0 <= m["test_mse"] <= 1


def test_export_cli(runner, small_ctx, small_policy, small_toml, tmp_path):
    from stages.cli import app

    for fmt, names in (("onnx", {"ghcli_policy.onnx"}), ("c", {"ghcli_policy.c", "ghcli_policy.h"})):
        res = runner.invoke(
            app,
            ["export", "--format", fmt, "--out", str(tmp_path / fmt), "--model", small_policy.key, "--cache-dir",
             str(small_ctx.store.root), "--config", str(small_toml)],
        )
        assert res.exit_code == 0, res.output
        assert {p.name for p in (tmp_path / fmt).iterdir()} == names
    res = runner.invoke(app, ["export", "--format", "tflite", "--cache-dir", str(tmp_path)])
    assert res.exit_code == 2 and "--format" in res.stderr


@pytest.mark.slow
def test_dagger_drives_the_climate_the_dataset_was_labelled_on(runner, small_toml, tmp_path):
    """generate --weather bleiswijk, then train --dataset KEY under a Greensboro configuration: the DAgger
    round plans and relabels Bleiswijk days (it once read weather.source and drove Greensboro)."""
    import json

    from tests.conftest import invoke_json

    cache = str(tmp_path / "c")
    toml = tmp_path / "nl.toml"
    toml.write_text(small_toml.read_text().replace('start = "07-10"', 'start = "2009-11-10"'))
    ds = invoke_json(runner, ["generate", "--weather", "bleiswijk", "--config", str(toml), "--cache-dir", cache])
    before = {p.parent.name for p in (tmp_path / "c" / "plan").glob("*/meta.json")}
    out = invoke_json(runner, ["train", "--dataset", ds["key"][:8], "--config", str(toml), "--cache-dir", cache])
    assert out["metrics"]["rows_dagger"] > 0
    plans = {p.parent.name: json.loads(p.read_text()) for p in (tmp_path / "c" / "plan").glob("*/meta.json")}
    assert set(plans) == before  # DAgger reused the dataset's Bleiswijk plans; no Greensboro plan was made
    assert {m["payload"]["weather"] for m in plans.values()} == {"bleiswijk"}
    meta = json.loads((tmp_path / "c" / "train" / out["key"] / "meta.json").read_text())
    assert meta["payload"]["weather"] == "bleiswijk" and meta["payload"]["dataset"] == ds["key"]


@pytest.mark.slow
def test_replanned_dagger_round_labels_replanned_references(small_ctx, small_policy):
    """A DAgger day that re-plans records, after its first re-plan, the re-planned references in w (the
    static day's before it), each labelled by the NMPC at the visited state."""
    import dataclasses

    from ghcli.model.signals import INPUT_NAMES, W_NAMES
    from stages.dagger import relabel_day

    cfg = small_ctx.config
    cfg = dataclasses.replace(cfg, replan=dataclasses.replace(cfg.replan, min_error=0.0))  # re-plan at every due time
    weights = train.load_weights(small_policy)
    day = "2001-07-10"  # the small dataset's first day
    root = str(small_ctx.store.root)
    static = relabel_day(cfg, root, day, weights, 0, pipeline.plan)
    replanned = relabel_day(cfg, root, day, weights, 0, pipeline.plan, replan_every_s=1800.0)
    refs = [f"{n}_ref" for n in ("T", "C", "RH")]
    k = int(1800 // cfg.nmpc.dt)
    assert len(static) == len(replanned) == cfg.dataset.steps_per_day
    assert set(replanned["origin"]) == {"dagger0_replan"} and set(static["origin"]) == {"dagger0"}
    np.testing.assert_array_equal(static[refs].to_numpy()[:k], replanned[refs].to_numpy()[:k])
    assert np.abs(static[refs].to_numpy()[k:] - replanned[refs].to_numpy()[k:]).max() > 1e-6
    assert replanned[list(INPUT_NAMES)].notna().all().all() and list(replanned.columns[1:17]) == list(W_NAMES)


@pytest.mark.slow
def test_mismatched_dagger_round_runs_on_a_drawn_plant(small_ctx, small_policy):
    """With ``train.dagger_plant_error`` a DAgger day runs on the random plant of its (day, round): the same
    start and plan as the nominal day, other visited states from the first step on, NMPC labels at each."""
    from ghcli.model.signals import INPUT_NAMES, STATE_NAMES
    from stages.dagger import relabel_day

    cfg, weights = small_ctx.config, train.load_weights(small_policy)
    day, root = "2001-07-10", str(small_ctx.store.root)
    nominal = relabel_day(cfg, root, day, weights, 0, pipeline.plan)
    mismatched = relabel_day(cfg, root, day, weights, 0, pipeline.plan, plant_error=0.3)
    refs = [f"{n}_ref" for n in ("T", "C", "RH")]
    x = list(STATE_NAMES)
    assert set(mismatched["origin"]) == {"dagger0_mismatch"}
    np.testing.assert_array_equal(nominal[x].to_numpy()[0], mismatched[x].to_numpy()[0])
    np.testing.assert_array_equal(nominal[refs].to_numpy(), mismatched[refs].to_numpy())
    assert np.abs(nominal["T"].to_numpy()[1:] - mismatched["T"].to_numpy()[1:]).max() > 0.05
    assert mismatched[list(INPUT_NAMES)].notna().all().all()
