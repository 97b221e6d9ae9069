"""Empirical coverage of 90 % intervals per parameter group over the accuracy grid.

From the accuracy runs (no extra fits): bayescal's Laplace intervals ``estimate ± 1.645·se`` on
every run, and the posterior's own 90 % intervals on the runs where the posterior was sampled
(when :mod:`bayescal.posterior` exists). A parameter bayescal called undetermined has an
infinite standard error: its interval covers trivially, so those are counted apart
(``undetermined %``) and left out of the coverage. Parameters in the fit's own gauge
(triangular for the accelerometer, symmetric for the magnetometer); the truth is mapped to it.
"""

from __future__ import annotations

import numpy as np

from .common import fmt, table

Z90 = 1.6448536269514722
GROUPS = ("offset", "scale", "misalignment")


def _coverage(zs: list) -> dict:
    out = {}
    for g in GROUPS:
        z = np.array([v for d in zs for v in d.get(g, [])], dtype=float)
        if not len(z):
            continue
        finite = np.isfinite(z)
        out[g] = {"coverage": float(np.mean(np.abs(z[finite]) <= Z90)) if finite.any() else float("nan"),
                  "count": int(finite.sum()), "undetermined": float(np.mean(~finite))}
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
        by_cell.setdefault(r["cell"], []).append(r["z"])
    laplace = {cell: _coverage(zs) for cell, zs in by_cell.items()}
    posterior = {}
    for cell, c in accuracy_result["cells"].items():
        pz = c.get("posterior_z") or []
        if pz:
            zs = [p["z"] for p in pz if "z" in p]
            hs = [p["hits"] for p in pz if "hits" in p]
            posterior[cell] = _hits(hs) if hs else _coverage(zs)
    return {"laplace": laplace, "posterior": posterior, "cells": accuracy_result["cells"]}


def _pooled(per_cell: dict, cells: dict, coverage: str) -> dict:
    """Coverage pooled over the cells of one coverage kind, weighted by counts."""
    out = {}
    for g in GROUPS:
        num = den = und = tot = 0.0
        for key, d in per_cell.items():
            if cells[key]["coverage"] != coverage or g not in d:
                continue
            c = d[g]
            if np.isfinite(c["coverage"]):
                num += c["coverage"] * c["count"]
                den += c["count"]
            tot_cell = c["count"] / max(1 - c["undetermined"], 1e-12) if c["undetermined"] < 1 else 0
            und += c["undetermined"] * tot_cell
            tot += tot_cell
        if den or tot:
            out[g] = (num / den if den else float("nan"), und / tot if tot else float("nan"), int(den))
    return out


def markdown(result: dict) -> str:
    parts = ["Nominal 90 %. Pooled over each coverage kind (all noises, n, distortions); per-cell numbers are in "
             "`benchmarks/results.json`. *undetermined %*: parameters reported with an infinite standard error "
             "(left out of the coverage)."]
    for label, per_cell in (("bayescal Laplace (LS ± 1.645 se)", result["laplace"]),
                            ("posterior 90 % intervals", result["posterior"])):
        if not per_cell:
            parts += ["", f"**{label}**: not run (no `bayescal.posterior` yet)." if "posterior" in label else ""]
            continue
        rows = []
        for cov in ("full", "band", "cap"):
            pooled = _pooled(per_cell, result["cells"], cov)
            if pooled:
                rows.append([cov] + [f"{fmt(100 * pooled[g][0], 3)} ({pooled[g][2]}) · {fmt(100 * pooled[g][1], 2)}"
                                     if g in pooled else "–" for g in GROUPS])
        parts += ["", f"**{label}**", "",
                  table(["coverage", *(f"{g}: covered % (count) · undetermined %" for g in GROUPS)], rows)]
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
