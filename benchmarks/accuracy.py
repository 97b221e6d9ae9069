"""Accuracy suite: every estimator on simulated sessions over the grid, against the truth and the CRLB.

Grid: coverage (full, band, cap) × noise (0.3, 1, 3 % of F, isotropic on the raw readings) × n
(200, 1000, 5000) × distortion (accelerometer axis-aligned; accelerometer misaligned 1–3°;
magnetometer with strong soft iron), ``config.seeds`` sessions a cell (slow estimators on fewer:
``config.limits``). Metrics per cell and estimator, all on the gauge-invariant dimensionless
``φ = (b/k̄, k/k̄, m)`` (see :mod:`benchmarks.common`):

- RMSE of offset (% of F), scale (%), coupling (degrees), over the runs that did not fail;
- residual % after calibration, ``100·std(|c| − F)/F``, median over runs;
- heading error (magnetometer cells): RMS over 36 headings of a level compass at dip 60°, the
  estimate and the truth both taken in the symmetric gauge (no rotation), degrees;
- failure rate: an error, a non-finite result, or an absurd one (an offset more than 1 F off,
  a scale more than 50 % off, a coupling above 0.5 rad);
- efficiency ``trace(CRLB)/MSE`` with the CRLB averaged over the cell's sessions;
- for bayescal: how often the result was *flagged* (not converged or parameters named as
  undetermined), and *silent* failures (failed but not flagged).
"""

from __future__ import annotations

import numpy as np

from . import crlb, estimators
from . import peers as _peers
from .common import DISTORTION_TEXT, DISTORTIONS, PHI_GROUPS, Config, cells, fmt, kbar_of, phi, session, table

HEADINGS = np.deg2rad(np.arange(0.0, 360.0, 10.0))
DIP_DEG = 60.0
ABSURD = {"offset": 1.0, "scale": 0.5, "misalignment": 0.5}


def heading_rms_deg(offset, a, truth: dict, field: float = 1.0) -> float:
    """RMS heading error (degrees) of a level compass calibrated with ``(offset, A)``, over 36 headings."""
    from bayescal.sim import sensor as simulate

    dip = np.deg2rad(DIP_DEG)
    psi = HEADINGS
    # body-frame field of a level sensor at heading psi: Rz(psi)ᵀ (cos dip, 0, -sin dip)
    u = np.column_stack([np.cos(dip) * np.cos(psi), -np.cos(dip) * np.sin(psi), -np.sin(dip) * np.ones_like(psi)])
    raw = simulate.distort(field * u, truth)
    c = (raw - offset) @ symmetric_part(a).T
    est = np.arctan2(-c[:, 1], c[:, 0])
    err = np.angle(np.exp(1j * (est - psi)))
    return float(np.degrees(np.sqrt(np.mean(err**2))))


def symmetric_part(a) -> np.ndarray:
    """The symmetric gauge of ``A``: ``sqrtm(AᵀA)`` (removes any rotation an estimator left in)."""
    s = np.asarray(a, dtype=float).T @ np.asarray(a, dtype=float)
    w, v = np.linalg.eigh(0.5 * (s + s.T))
    return (v * np.sqrt(np.clip(w, 0, None))) @ v.T


def evaluate(est: estimators.Estimate, s, sensor: str) -> dict:
    """The metrics of one estimate on one session."""
    from bayescal import model
    from bayescal.fitting import quality

    rec = {"seconds": est.seconds, "flagged": est.flagged, "error": est.error}
    if not est.ok:
        return {**rec, "failed": True, "why": est.error or "non-finite"}
    try:
        kbar = kbar_of(s.truth)
        err = phi(est.offset, est.matrix, kbar) - phi(s.truth["offset"], s.truth["matrix"], kbar)
    except (np.linalg.LinAlgError, ValueError, FloatingPointError) as e:
        return {**rec, "failed": True, "why": f"{type(e).__name__}: {e}"}
    if not np.all(np.isfinite(err)):
        return {**rec, "failed": True, "why": "non-finite"}
    absurd = [g for g, sl in PHI_GROUPS.items() if np.max(np.abs(err[sl])) > ABSURD[g]]
    rec.update(err=err.tolist(), residual=quality.residual_percent(model.apply(s.readings, est.offset, est.matrix), 1.0))
    if sensor == "mag":
        rec["heading"] = heading_rms_deg(est.offset, est.matrix, s.truth)
    rec["failed"] = bool(absurd)
    rec["why"] = f"absurd {', '.join(absurd)}" if absurd else ""
    return rec


def interval_z(cal, truth: dict) -> dict:
    """``(estimate − truth) / standard error`` per parameter group, in the fit's own gauge (for interval coverage)."""
    def z(key, est, true, se):
        with np.errstate(divide="ignore", invalid="ignore"):  # se 0 (fixed by the gauge) or inf (undetermined)
            return (est - true) / se
    return _group_values(cal, truth, z)


def prior_held(cal, truth: dict) -> dict:
    """Per parameter group, whether the prior's share of that parameter's precision is above ½
    (``cal.quality["prior_share"]``): such a parameter's interval is the prior's, counted apart."""
    from bayescal.fitting.pointfit import PRIOR_HELD

    share = cal.quality.get("prior_share") or {}

    def held(key, est, true, se):
        v = share.get(key)
        return np.zeros_like(est) if v is None else (np.asarray(v, dtype=float) > PRIOR_HELD).astype(float)
    return _group_values(cal, truth, held)


def _group_values(cal, truth: dict, value) -> dict:
    """``value(key, estimate, truth, se)`` per free parameter of each group, in the fit's own gauge."""
    from bayescal import model

    gauge = cal.model
    true = model.derived(model.theta_from(truth["offset"], truth["matrix"], gauge), gauge, np)
    out = {}
    for key in ("offset", "scale"):
        se = np.asarray(cal.uncertainty[key], dtype=float)
        out[key] = np.asarray(value(key, np.asarray(getattr(cal, key), dtype=float), np.asarray(true[key]), se)).tolist()
    entries = [(i, j) for i, j in model.FREE_MISALIGNMENT[gauge] if not (gauge == "symmetric" and i < j)]
    if entries:
        se = np.asarray(cal.uncertainty["misalignment"], dtype=float)
        v = np.asarray(value("misalignment", np.asarray(cal.misalignment, dtype=float),
                             np.asarray(true["misalignment"]), se))
        out["misalignment"] = [float(v[i, j]) for i, j in entries]
    return out


def run(config: Config, progress=None) -> dict:
    """All cells; returns per-cell summaries (and the per-run records for the interval coverage)."""
    names = estimators.names(peers=False)
    peer_ok, peer_note = (_peers.ensure(install=config.install_peers) if config.peers else (False, "peers not run (--no-peers)"))
    if peer_ok:
        names += list(_peers.PEERS)
    out_cells, runs = {}, []
    for distortion, coverage, noise, n in cells(config):
        key = f"{distortion}|{coverage}|{noise}|{n}"
        sensor = DISTORTIONS[distortion]
        records = {name: [] for name in names}
        bounds, peer_arrays, peer_jobs, peer_sessions = [], [], [], []
        for seed in range(config.seeds):
            s = session(distortion, coverage, noise, n, seed)
            bounds.append(crlb.crlb_phi(s.truth, s.directions, 1.0, noise))
            for name in names:
                if name in _peers.PEERS or seed >= config.seeds_for(name, n):
                    continue
                est = estimators.run(name, s.readings, sensor, 1.0, config.posterior_samples)
                rec = evaluate(est, s, sensor)
                if name == "ls" and est.ok:
                    runs.append({"cell": key, "seed": seed, "z": interval_z(est.extra["cal"], s.truth),
                                 "held": prior_held(est.extra["cal"], s.truth), "flagged": est.flagged})
                if name == "posterior" and est.ok:
                    rec["posterior_z"] = _posterior_z(est.extra["cal"], s.truth)
                records[name].append(rec)
            if peer_ok:
                job = [p for p in _peers.PEERS if seed < config.seeds_for(p, n)]
                if job:
                    peer_arrays.append(s.readings)
                    peer_jobs.append(job)
                    peer_sessions.append(s)
        for s, res in zip(peer_sessions, _peers.fit(peer_arrays, peer_jobs)):
            for peer, r in res.items():
                records[peer].append(evaluate(estimators.from_peer(r), s, sensor))
        trace_bound = float(np.mean([np.trace(b) for b in bounds]))
        group_bound = {g: float(np.mean([np.trace(b[sl, sl]) for b in bounds])) for g, sl in PHI_GROUPS.items()}
        out_cells[key] = {
            "distortion": distortion, "coverage": coverage, "noise": noise, "n": n, "sensor": sensor,
            "crlb_trace": trace_bound, "crlb_groups": group_bound,
            "estimators": {name: summarise(recs, trace_bound, group_bound) for name, recs in records.items() if recs},
            "posterior_z": [r["posterior_z"] for r in records.get("posterior", []) if "posterior_z" in r],
        }
        if progress:
            progress(key)
    return {"cells": out_cells, "runs": runs, "estimators": names, "peers": peer_note, "seeds": config.seeds,
            "limits": {k: list(v) for k, v in config.limits.items()}}


def _posterior_z(cal, truth):
    """Whether the posterior's 90 % equal-tailed interval holds the truth, per free parameter, in the fit's gauge."""
    from bayescal import model

    gauge = cal.model
    true = model.derived(model.theta_from(truth["offset"], truth["matrix"], gauge), gauge, np)
    hits = {}
    for key in ("offset", "scale", "misalignment"):
        lo, hi = estimators.posterior_interval(cal, key)
        t = np.asarray(true[key], dtype=float)
        if key == "misalignment":
            entries = [(i, j) for i, j in model.FREE_MISALIGNMENT[gauge] if not (gauge == "symmetric" and i < j)]
            vals = [float(lo[i, j] <= t[i, j] <= hi[i, j]) for i, j in entries]
        else:
            vals = ((t >= lo) & (t <= hi)).astype(float).tolist()
        if vals:
            hits[key] = vals
    return {"hits": hits}


def summarise(recs: list, trace_bound: float, group_bound: dict) -> dict:
    good = [r for r in recs if not r["failed"]]
    out = {
        "runs": len(recs), "failures": len(recs) - len(good), "failure_rate": (len(recs) - len(good)) / len(recs),
        "flagged_rate": float(np.mean([r["flagged"] for r in recs])),
        "silent_failure_rate": float(np.mean([r["failed"] and not r["flagged"] for r in recs])),
        "seconds": float(np.nanmedian([r["seconds"] for r in recs])) if recs else float("nan"),
        "why": sorted({r["why"] for r in recs if r["failed"]})[:3],
    }
    if good:
        err = np.array([r["err"] for r in good])
        mse = float(np.mean(np.sum(err**2, axis=1)))
        out.update(
            rmse_offset_pct=100 * float(np.sqrt(np.mean(err[:, 0:3] ** 2))),
            rmse_scale_pct=100 * float(np.sqrt(np.mean(err[:, 3:6] ** 2))),
            rmse_misalignment_deg=float(np.degrees(np.sqrt(np.mean(err[:, 6:9] ** 2)))),
            residual_pct=float(np.median([r["residual"] for r in good])),
            mse=mse, efficiency=_ratio(trace_bound, mse),
            efficiency_groups={g: _ratio(group_bound[g], float(np.mean(np.sum(err[:, sl] ** 2, axis=1))))
                               for g, sl in PHI_GROUPS.items()},
        )
        if "heading" in good[0]:
            out["heading_rms_deg"] = float(np.sqrt(np.mean([r["heading"] ** 2 for r in good])))
    return out


def _ratio(bound: float, mse: float) -> float:
    """``bound / mse``; an error of exactly 0 (the paper's diagonal A on an aligned sensor: m = 0 by
    construction) gives ∞."""
    return bound / mse if mse > 0 else float("inf")


# ----------------------------------------------------------------------------- report


def markdown(result: dict) -> str:
    names = [n for n in result["estimators"]]
    labels = [estimators.LABEL[n] for n in names]
    parts = [
        f"{result['seeds']} seeds a cell; slower estimators on fewer "
        f"({', '.join(f'{estimators.LABEL.get(k, k)}: {v[0]} seeds, n ≤ {v[1]}' for k, v in result['limits'].items())}). "
        f"Peers: {result['peers']}.",
        "",
        "Metrics on the gauge-invariant triangular gauge of (b, AᵀA), dimensionless φ = (b/k̄, k/k̄, m). "
        "RMSE over the runs that did not fail. *eff* = trace(CRLB)/MSE. "
        "Failure = error, non-finite, or absurd (offset > 1 F off, scale > 50 % off, coupling > 0.5 rad). "
        "*flag* = bayescal warned (not converged, undetermined or prior-held parameters, or verdict *redo*, which the "
        "CLI refuses to write); *silent* = failed without a flag.",
    ]
    by_dist = {}
    for key, c in result["cells"].items():
        by_dist.setdefault(c["distortion"], []).append(c)
    for distortion, cs in by_dist.items():
        parts += ["", f"#### {DISTORTION_TEXT[distortion]}", ""]
        mag = cs[0]["sensor"] == "mag"
        header = ["coverage", "noise %", "n", "√trace CRLB"]
        for lab in labels:
            header.append(f"{lab}: eff / fail % / off·scale·mis RMSE" + (" / heading °" if mag else ""))
        header.append("bayescal fit flag % / silent %")
        rows = []
        for c in cs:
            row = [c["coverage"], fmt(100 * c["noise"], 2), c["n"], fmt(np.sqrt(c["crlb_trace"]))]
            for name in names:
                e = c["estimators"].get(name)
                if not e:
                    row.append("–")
                    continue
                cell = f"{fmt(e.get('efficiency'), 2)} / {fmt(100 * e['failure_rate'], 2)}"
                if "mse" in e:
                    cell += (f" / {fmt(e['rmse_offset_pct'], 2)}·{fmt(e['rmse_scale_pct'], 2)}·"
                             f"{fmt(e['rmse_misalignment_deg'], 2)}")
                    if mag:
                        cell += f" / {fmt(e.get('heading_rms_deg'), 2)}"
                row.append(cell)
            ls = c["estimators"].get("ls", {})
            row.append(f"{fmt(100 * ls.get('flagged_rate', float('nan')), 2)} / "
                       f"{fmt(100 * ls.get('silent_failure_rate', float('nan')), 2)}")
            rows.append(row)
        parts.append(table(header, rows))
    return "\n".join(parts)


def headline(result: dict) -> dict:
    """The numbers the README quotes: efficiency on full coverage at 1 % noise, failure rates by coverage."""
    out = {"efficiency_full_1pct": {}, "efficiency_cap_1pct": {}, "failure_by_coverage": {}}
    for c in result["cells"].values():
        for name, e in c["estimators"].items():
            if c["coverage"] in ("full", "cap") and c["noise"] == 0.01:
                out[f"efficiency_{c['coverage']}_1pct"].setdefault(name, []).append(e.get("efficiency", float("nan")))
            out["failure_by_coverage"].setdefault(name, {}).setdefault(c["coverage"], []).append(e["failure_rate"])
    for key in ("efficiency_full_1pct", "efficiency_cap_1pct"):
        out[key] = {k: _spread(v) for k, v in out[key].items()}
    out["failure_by_coverage"] = {k: {cov: float(np.mean(v)) for cov, v in d.items()}
                                  for k, d in out["failure_by_coverage"].items()}
    return out


def _spread(values) -> list[float]:
    """``[min, median, max]`` of the finite values (NaN when there are none)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return [float(np.min(v)), float(np.median(v)), float(np.max(v))] if len(v) else [float("nan")] * 3


def figure(result: dict, path) -> None:
    """Efficiency per estimator against n, one panel per coverage, at 1 % noise (or the run's middle noise)."""
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cs = list(result["cells"].values())
    noises = sorted({c["noise"] for c in cs})
    noise = 0.01 if 0.01 in noises else noises[len(noises) // 2]
    covs = [cov for cov in ("full", "band", "cap") if any(c["coverage"] == cov for c in cs)]
    fig, axes = plt.subplots(1, len(covs), figsize=(4.2 * len(covs), 3.6), squeeze=False, sharey=True)
    styles = {"aligned": "-", "misaligned": "--", "soft_iron": ":"}
    for ax, cov in zip(axes[0], covs):
        for name in result["estimators"]:
            labelled = False
            for distortion in styles:
                pts = sorted((c["n"], c["estimators"].get(name, {}).get("efficiency", np.nan)) for c in cs
                             if c["coverage"] == cov and c["noise"] == noise and c["distortion"] == distortion)
                if pts:
                    x, y = zip(*pts)
                    ax.plot(x, y, styles[distortion], marker="o", ms=3,
                            color=f"C{result['estimators'].index(name)}",
                            label=None if labelled else estimators.LABEL[name])
                    labelled = True
        ax.set_xscale("log")
        ns = sorted({c["n"] for c in cs})
        ax.set_xticks(ns, [str(n) for n in ns])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_yscale("log")
        ax.axhline(1.0, color="k", lw=0.6)
        ax.set_title(f"{cov} coverage, noise {100 * noise:g} %")
        ax.set_xlabel("n")
    axes[0][0].set_ylabel("efficiency trace(CRLB)/MSE")
    axes[0][-1].legend(fontsize=7, loc="lower right")
    fig.text(0.01, 0.01, "solid: accel aligned · dashed: accel misaligned · dotted: mag soft iron", fontsize=7)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
