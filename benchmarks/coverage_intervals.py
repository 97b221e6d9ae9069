"""Empirical coverage of 90 % intervals per parameter group over the accuracy grid.

From the accuracy runs (no extra fits): bayescal's Laplace intervals ``estimate ± 1.645·se`` on
every run, and the posterior's own 90 % intervals on the runs where the posterior was sampled
(when :mod:`bayescal.posterior.sample` exists). A parameter bayescal called undetermined has an
infinite standard error: its interval covers trivially, so those are counted apart
(``undetermined %``) and left out of the coverage. So are the parameters the fit reports as held
by the prior (the prior's share of their precision above ½, ``quality["held_by_prior"]``): their
interval is the prior's, not the data's (``prior-held %``). Parameters in the fit's own gauge
(triangular for the accelerometer, symmetric for the magnetometer); the truth is mapped to it.
"""

from __future__ import annotations

import numpy as np

from .common import fmt, table

Z90 = 1.6448536269514722
GROUPS = ("offset", "scale", "misalignment")


def _coverage(zs: list, helds: list | None = None) -> dict:
    out = {}
    for g in GROUPS:
        z = np.array([v for d in zs for v in d.get(g, [])], dtype=float)
        if not len(z):
            continue
        held = (np.array([v for d in helds for v in d.get(g, [])], dtype=bool) if helds
                else np.zeros(len(z), dtype=bool))
        finite = np.isfinite(z)
        use = finite & ~held
        out[g] = {"coverage": float(np.mean(np.abs(z[use]) <= Z90)) if use.any() else float("nan"),
                  "count": int(use.sum()), "undetermined": float(np.mean(~finite)),
                  "held": float(np.mean(finite & held))}
    return out


def _hits(hs: list) -> dict:
    out = {}
    for g in GROUPS:
        h = np.array([v for d in hs for v in d.get(g, [])], dtype=float)
        if len(h):
            out[g] = {"coverage": float(np.mean(h)), "count": int(len(h)), "undetermined": 0.0}
    return out


def run(accuracy_result: dict) -> dict:
    by_cell = {}
    for r in accuracy_result["runs"]:
        by_cell.setdefault(r["cell"], []).append(r)
    laplace = {cell: _coverage([r["z"] for r in rs], [r.get("held", {}) for r in rs]) for cell, rs in by_cell.items()}
    posterior = {}
    for cell, c in accuracy_result["cells"].items():
        pz = c.get("posterior_z") or []
        if pz:
            zs = [p["z"] for p in pz if "z" in p]
            hs = [p["hits"] for p in pz if "hits" in p]
            posterior[cell] = _hits(hs) if hs else _coverage(zs)
    return {"laplace": laplace, "posterior": posterior, "cells": accuracy_result["cells"]}


def pooled_coverage(per_cell: dict, cells: dict, coverage: str) -> dict:
    """Coverage pooled over the cells of one coverage kind, weighted by counts."""
    out = {}
    for g in GROUPS:
        num = den = und = held = tot = 0.0
        for key, d in per_cell.items():
            if cells[key]["coverage"] != coverage or g not in d:
                continue
            c = d[g]
            if np.isfinite(c["coverage"]):
                num += c["coverage"] * c["count"]
                den += c["count"]
            left_out = c["undetermined"] + c.get("held", 0.0)
            tot_cell = c["count"] / max(1 - left_out, 1e-12) if left_out < 1 else 0
            und += c["undetermined"] * tot_cell
            held += c.get("held", 0.0) * tot_cell
            tot += tot_cell
        if den or tot:
            out[g] = (num / den if den else float("nan"), und / tot if tot else float("nan"), int(den),
                      held / tot if tot else float("nan"))
    return out


def markdown(result: dict) -> str:
    parts = ["Nominal 90 %. Pooled over each coverage kind (all noises, n, distortions); per-cell numbers are in "
             "`benchmarks/results.json`. *undetermined %*: parameters reported with an infinite standard error; "
             "*prior-held %*: parameters the fit reports as held by the prior (prior share of the precision "
             "above ½). Both are left out of the coverage."]
    for label, per_cell in (("bayescal fit (estimate ± 1.645 se)", result["laplace"]),
                            ("posterior 90 % intervals", result["posterior"])):
        if not per_cell:
            parts += ["", f"**{label}**: not run (no `bayescal.posterior.sample` yet)." if "posterior" in label else ""]
            continue
        rows = []
        for cov in ("full", "band", "cap"):
            pooled = pooled_coverage(per_cell, result["cells"], cov)
            if pooled:
                rows.append([cov] + [f"{fmt(100 * pooled[g][0], 3)} ({pooled[g][2]}) · {fmt(100 * pooled[g][1], 2)}"
                                     f" · {fmt(100 * pooled[g][3], 2)}" if g in pooled else "–" for g in GROUPS])
        parts += ["", f"**{label}**", "",
                  table(["coverage", *(f"{g}: covered % (count) · undetermined % · prior-held %" for g in GROUPS)],
                        rows)]
        full = [(key, d) for key, d in per_cell.items() if result["cells"][key]["coverage"] == "full"]
        if full:
            rows = []
            for key, d in full:
                c = result["cells"][key]
                rows.append([c["distortion"], fmt(100 * c["noise"], 2), c["n"],
                             *(fmt(100 * d[g]["coverage"], 3) if g in d else "–" for g in GROUPS)])
            parts += ["", f"{label}, full coverage, per cell:", "",
                      table(["distortion", "noise %", "n", *(f"{g} %" for g in GROUPS)], rows)]
    return "\n".join(parts)
