"""Stage ``identify``: the model's parameters fitted to a compartment's measured climate (``ghcli.solvers.identify``).

The artifact is keyed by the measurements' content (``ghcli.control.measurements.digest``), the parameters
fitted and the settings (the configured model as the prior, ``[identify]``); it holds the estimates with
standard errors and the correlation matrix, and the fit's RMSE per channel and segment before and after.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa

from ghcli.control import measurements
from ghcli.errors import GhcliError
from ghcli.solvers.identify import Estimator, Fit, Segment, rmse, simulate
from ghcli.store.artifacts import Artifact
from ghcli.store.context import RunContext
from ghcli.store.keys import stage_key
from stages import STAGE_VERSIONS

STAGE = "identify"
VERSION = STAGE_VERSIONS[STAGE]
READS = ("model", "identify", "plan.x0", "weather.co2_out_ppm")  # the prior, the settings, B, C_out where missing
UPSTREAM: tuple[str, ...] = ()
CHANNELS = ("T", "C", "RH")


def load(ctx: RunContext, sources: list[str], rec: Any = None) -> list[Segment]:
    """The segments of every source; an error if they hold less than ``identify.min_duration_s`` in all."""
    if not sources:
        raise GhcliError("--data: give at least one run, plant-sim file, evaluate trajectory or export")
    segs: list[Segment] = []
    for src in sources:
        segs += measurements.read(src, ctx.store.root, rec, ctx.config.weather.co2_out_ppm, ctx.config.nmpc.dt)
    hours = measurements.describe(segs)["hours"]
    if hours * 3600 < ctx.config.identify.min_duration_s:
        raise GhcliError(f"--data {', '.join(sources)}: {hours * 60:.0f} minutes of contiguous measurements, less than "
                         f"the {ctx.config.identify.min_duration_s / 60:g} an identification needs "
                         "(identify.min_duration_s)")
    return segs


def key(ctx: RunContext, data_digest: str, names: tuple[str, ...]) -> str:
    return stage_key(STAGE, VERSION, ctx.config, READS, {"data": data_digest, "params": list(names)})


def identify(ctx: RunContext, segments: list[Segment], names: tuple[str, ...], k: str, sources: list[str]) -> Artifact:
    """Fit ``names`` to ``segments`` and store the identification under ``k``."""
    cfg = ctx.config
    ctx.log(f"identify: fitting {', '.join(names)} to {measurements.describe(segments)['hours']:.1f} h of measurements")
    fit = Estimator(cfg, names, segments).fit()
    after = fit.model(cfg)
    restart = cfg.identify.segment_s
    sims = {"before": simulate(cfg, segments, cfg.model, restart), "after": simulate(cfg, segments, after, restart)}
    rows = []
    for which, sim_w in sims.items():
        for i, (seg, sim) in enumerate(zip(segments, sim_w, strict=True)):
            for ch, v in rmse([seg], [sim]).items():
                rows.append({"fit": which, "segment": i, "source": seg.source, "start": str(seg.time[0]),
                             "channel": ch, "rmse": v})
    table = pd.DataFrame([{"name": n, "prior": p, "value": v, "std": s, "prior_sd": ps, "identified": bool(ok)}
                          for n, p, v, s, ps, ok in zip(fit.names, fit.prior, fit.value, fit.std, fit.prior_sd,
                                                        fit.identified, strict=True)])
    fit_rmse = pd.DataFrame(rows)
    overall = {which: rmse(segments, sim_w) for which, sim_w in sims.items()}
    metrics = {"params": params_json(fit), "success": fit.success, "status": fit.status, "iterations": fit.iterations,
               "solve_s": fit.solve_s, "chi2_red": fit.chi2_red, "residuals": fit.residuals,
               "not_identified": [n for n, ok in zip(fit.names, fit.identified, strict=True) if not ok],
               "fit_rmse": overall, "data": measurements.describe(segments)}
    corr = pd.DataFrame(fit.corr, columns=list(fit.names))
    corr.insert(0, "name", list(fit.names))
    payload = {"version": VERSION, "sources": sources, "params": list(names)}
    tables = {"params.parquet": pa.Table.from_pandas(table, preserve_index=False),
              "correlation.parquet": pa.Table.from_pandas(corr, preserve_index=False),
              "fit_rmse.parquet": pa.Table.from_pandas(fit_rmse, preserve_index=False)}
    return ctx.store.put(STAGE, k, payload, tables=tables, metrics=metrics)


def params_json(fit: Fit) -> dict[str, dict[str, Any]]:
    return {n: {"value": float(v), "std": float(s), "prior": float(p), "identified": bool(ok)}
            for n, v, s, p, ok in zip(fit.names, fit.value, fit.std, fit.prior, fit.identified, strict=True)}


def identified_model(ctx: RunContext, art: Artifact) -> Any:
    """The configured model with the artifact's identified estimates."""
    import dataclasses

    p = art.meta["metrics"]["params"]
    return dataclasses.replace(ctx.config.model, **{n: v["value"] for n, v in p.items() if v["identified"]})


def validate(ctx: RunContext, art: Artifact, segments: list[Segment]) -> dict[str, Any]:
    """Open-loop RMSE of T [K], C [ppm], RH [%] on ``segments`` (days not fitted) with the configuration before
    and after, simulated from each segment's first measured state and from hourly restarts."""
    cfg, after = ctx.config, identified_model(ctx, art)
    restart = cfg.identify.segment_s
    return {"before": rmse(segments, simulate(cfg, segments, cfg.model)),
            "after": rmse(segments, simulate(cfg, segments, after)),
            "hourly": {"before": rmse(segments, simulate(cfg, segments, cfg.model, restart)),
                       "after": rmse(segments, simulate(cfg, segments, after, restart))},
            "data": measurements.describe(segments)}


def toml_text(art: Artifact) -> str:
    """A ``[model]`` table of the identified parameters, for ``--config``."""
    m = art.meta["metrics"]
    lines = [f"# ghcli identify {art.key[:12]}: {m['data']['hours']:.1f} h of measurements from "
             f"{', '.join(art.meta['payload']['sources'])}", "[model]"]
    for name, p in m["params"].items():
        if p["identified"]:
            lines.append(f"{name} = {p['value']!r}  # +- {p['std']:.3g} (configured {p['prior']:.6g})")
        else:  # written all the same, so that the file alone is the model that was fitted
            lines.append(f"{name} = {p['prior']!r}  # not identified from these data: the configured value")
    return "\n".join(lines) + "\n"


def write_toml(art: Artifact, path: Path) -> Path:
    """``toml_text`` into ``path`` (atomically), only for a converged identification."""
    if not art.meta["metrics"]["success"]:
        raise GhcliError(f"identify {art.key[:12]} did not converge ({art.meta['metrics']['status']}): no TOML written")
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(toml_text(art), encoding="utf-8")
    tmp.replace(path)
    return path


def figures(ctx: RunContext, art: Artifact, segments: list[Segment], out_dir: Path, label: str) -> list[str]:
    """Measured against simulated (the configuration before and after), one PNG per segment (at most 6)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg, after = ctx.config, identified_model(ctx, art)
    sims = {"configured": simulate(cfg, segments, cfg.model), "identified": simulate(cfg, segments, after)}
    paths = []
    units = {"T": "degC", "C": "ppm", "RH": "%"}
    for i, seg in enumerate(segments[:6]):
        fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
        hours = (seg.time - seg.time[0]).astype("timedelta64[s]").astype(float) / 3600
        for j, ch in enumerate(CHANNELS):
            axes[j].plot(hours, seg.x[:, j], "k", lw=1.2, label="measured")
            for name, sim in sims.items():
                axes[j].plot(hours, sim[i][:, j], lw=1.0, label=name)
            axes[j].set_ylabel(f"{ch} [{units[ch]}]")
        axes[0].legend(fontsize=8)
        axes[-1].set_xlabel(f"hours from {seg.time[0]}")
        fig.suptitle(f"{label} segment {i + 1}: open loop from the first measured state")
        fig.tight_layout()
        p = Path(out_dir) / f"identify_{label}_{i + 1}.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        paths.append(str(p))
    return paths
