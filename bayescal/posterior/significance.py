"""Is each offset and coupling term different from 0, and is the chosen model better than ``diagonal``?

:func:`significance`: per term whether the 94 % HDI excludes 0 and the posterior probability of its
sign; :func:`compare_diagonal`: PSIS-LOO of the chosen model against ``diagonal`` (the paper's model)
on the same data, sampled again; :func:`significance_sentences`: both in words for the report. They
fill ``cal.significance`` (:mod:`bayescal.posterior.sample`).
"""

from __future__ import annotations

import math

import numpy as np

from bayescal import model as _model
from bayescal.posterior import psis
from bayescal.posterior.diagnostics import ess_mean
from bayescal.posterior.problem import Problem
from bayescal.posterior.summary import CI_PROB

LOO_DRAWS = 240  # draws used for PSIS-LOO (memory and time: draws × n)
LOO_MAX_ROWS = 20000  # ... and at most this many (evenly spaced) readings


def significance(draws, prob, post) -> dict:
    """Per offset and coupling term of ``draws`` (:class:`~bayescal.draws.Draws`): does the 94 % HDI exclude 0, and
    the posterior probability of its sign."""
    draws = draws.posterior
    out = {"ci_prob": CI_PROB, "null": 0.0, "terms": {}}
    for key, idx, label in _model.derived_labels(prob.gauge):
        if key == "scale":
            continue
        x = draws[key][(..., *idx)].ravel()
        lo, hi = post[key]["hdi_low"][idx], post[key]["hdi_high"][idx]
        p_pos = float(np.mean(x > 0))
        out["terms"][label] = {
            "hdi_excludes_0": bool(lo > 0 or hi < 0),
            "p_sign": max(p_pos, 1 - p_pos),
            "sign": "+" if p_pos >= 0.5 else "-",
        }
    return out


def compare_diagonal(prob, run, samples, seed) -> dict:
    """PSIS-LOO of ``prob``'s model against ``diagonal`` on the same data, likelihood and checks."""
    diag = Problem.build(prob.r, prob.field, "diagonal", prob.prior, prob.kind, w=float(prob.args["w"]))
    diag.args["phi_v"], diag.args["g_eig"], diag.args["s2d"] = prob.args["phi_v"], prob.args["g_eig"], prob.args["s2d"]
    theta_full = prob.theta_of(run.phis.reshape(-1, prob.p + 1).mean(axis=0))
    d = _model.derived(theta_full, prob.gauge, np)
    start = _model.theta_from(d["offset"], d["matrix"], "diagonal")
    sigma = float(np.median(prob.sigma_of(run.phis)))
    phi = diag.find_mode([diag.to_phi(start, sigma)] + diag.starts(None))
    steps = min(samples, max(300, samples // 10))  # enough for LOO_DRAWS draws of a well-mixed chain
    drun = diag.run_emcee(phi, steps, None, seed + 1, False)

    rows = np.unique(np.linspace(0, prob.n - 1, min(prob.n, LOO_MAX_ROWS)).astype(int))  # memory: draws × rows
    factor = prob.n / len(rows)  # LOO on evenly spaced readings when there are many: sums scale up
    elpd_i, k_bad = {}, 0
    for name, pr, rn in ((prob.gauge, prob, run), ("diagonal", diag, drun)):
        phis = _subsample(rn.phis, LOO_DRAWS)
        ll = np.stack([pr.pointwise(c)[:, rows] for c in phis])  # (chain, draw, reading)
        sig = pr.sigma_of(phis)  # r_eff as ArviZ's loo takes it: the relative ESS of the posterior's variables
        r_eff = float(ess_mean(sig)) / sig.size
        elpd_i[name], k = psis.loo_pointwise(ll.reshape(-1, len(rows)), r_eff)
        k_bad += int(np.sum(k > 0.7))
    w = float(prob.args["w"])
    d = elpd_i[prob.gauge] - elpd_i["diagonal"]
    d = d[np.isfinite(d)]
    dse = float(np.sqrt(d.size * np.var(d)))  # ArviZ's compare: the sd of the pointwise differences
    diff = factor * float(np.sum(d))
    se = factor * dse / math.sqrt(w)  # correlated readings: the pointwise differences are not independent
    return {
        "model": prob.gauge, "against": "diagonal", "elpd_diff": diff, "se": se,
        "supported": bool(diff > 2 * se and diff > 2.0),
        "elpd": {k: factor * float(np.sum(v)) for k, v in elpd_i.items()},
        "pareto_k_above_0.7": k_bad, "diagonal_steps": steps, "readings_used": int(len(rows)),
    }


def _subsample(phis, count):
    walkers, draws = phis.shape[:2]
    per = max(1, int(math.ceil(count / walkers)))
    idx = np.unique(np.linspace(0, draws - 1, min(per, draws)).astype(int))
    return phis[:, idx]


def significance_sentences(sig, gauge) -> list[str]:
    """``sig`` (:func:`significance`, with ``"loo"`` from :func:`compare_diagonal` if any) in sentences."""
    out = []
    offs = [k for k, v in sig["terms"].items() if k.endswith("offset") and v["hdi_excludes_0"]]
    if offs:
        out.append(f"offset differs from 0 (94% HDI excludes 0) for {', '.join(o[0] for o in offs)}")
    else:
        out.append("no offset differs from 0 (every 94% HDI contains 0)")
    coup = {k: v for k, v in sig["terms"].items() if k.startswith("misalignment")}
    if coup:
        sig_terms = [k.split()[1] for k, v in coup.items() if v["hdi_excludes_0"]]
        probs = ", ".join(f"{k.split()[1]} {v['p_sign']:.2f}" for k, v in coup.items())
        what = "coupling" if gauge == "symmetric" else "misalignment"
        out.append(f"{what} terms whose 94% HDI excludes 0: {', '.join(sig_terms) or 'none'} "
                   f"(posterior probability of the sign: {probs})")
    loo = sig.get("loo")
    if loo:
        terms = "soft-iron coupling terms" if gauge == "symmetric" else "misalignment terms"
        verdict = "supported" if loo["supported"] else "not supported"
        line = (f"the {terms} are {verdict}: elpd difference {loo['elpd_diff']:.1f} ± {loo['se']:.1f} "
                f"(PSIS-LOO, {loo['model']} against diagonal)")
        if loo["pareto_k_above_0.7"]:
            line += f"; {loo['pareto_k_above_0.7']} readings have Pareto k > 0.7, so LOO is approximate"
        out.append(line)
    return out
