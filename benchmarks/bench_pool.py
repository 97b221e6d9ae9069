"""``fit-many --pool`` (issue 21) on simulated lots: what pooling buys the boards that could only be tilted.

    .venv/bin/python -m benchmarks.bench_pool               # 5 lots
    .venv/bin/python -m benchmarks.bench_pool --write       # also into benchmarks/RESULTS.md

Each lot is :func:`bayescal.sim.lot.simulate_lot` (seed = the lot): 28 accelerometers turned fully, 12
only through a cap (z > 0.3), 1 defective (x offset 12 offset sd from the lot mean), offset sd 60
counts, scale sd 0.4 %, misalignment sd 0.003 rad, 500 readings with 0.5 % noise. A second set of lots
(seed 100 + lot) has 3 defective boards. For each lot:

- the cap boards' offset RMSE pooled, against plain ``fit_many`` (the radial least squares) and against
  ``bayescal.fit``'s default on the board alone (the ``unpooled_`` columns);
- the coverage of the pooled 95 % intervals (offsets, scales and misalignment angles, cap and full boards);
- the population's offset and scale sd against the truth (worst axis);
- the boards marked as outliers: defective ones found, sound ones marked;
- ``--prior-from``: 6 new cap boards of the lot (``first=100``), offset RMSE with the population
  prior against alone.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

MARK_BEGIN, MARK_END = "<!-- pool -->", "<!-- /pool -->"
RESULTS = Path(__file__).resolve().parent / "RESULTS.md"
AXES = "xyz"
PAIRS = ((1, 0), (2, 0), (2, 1))


def _vec(row, prefix):
    return np.array([row[f"{prefix}{a}"] for a in AXES], dtype=float)


def _covered(row, truth) -> list:
    out = list(np.abs(_vec(row, "offset_") - truth["offset"]) <= 1.96 * _vec(row, "sd_offset_"))
    out += list(np.abs(_vec(row, "scale_") - truth["scale"]) <= 1.96 * _vec(row, "sd_scale_"))
    for i, j in PAIRS:
        name = f"{AXES[i]}{AXES[j]}"
        out.append(abs(row[f"misalignment_{name}"] - truth["misalignment"][i, j]) <= 1.96 * row[f"sd_misalignment_{name}"])
    return out


def one_lot(seed: int, defective: int = 1) -> dict:
    from bayescal import fit
    from bayescal.fleet.pool import fit_pooled, prior_of
    from bayescal.fleet.tray import fit_many, table
    from bayescal.sim.lot import simulate_lot

    boards = simulate_lot(seed=seed, defective=defective)
    t0 = time.perf_counter()
    rows, pops = fit_pooled([b.readings for b in boards], sensor="accel", ids=[b.id for b in boards])
    seconds = time.perf_counter() - t0
    plain = table(fit_many([b.readings for b in boards], sensor="accel"))
    err = {"pooled": [], "plain": [], "alone": []}
    cov_cap, cov_full = [], []
    for b, r, p in zip(boards, rows, plain):
        if b.defective:
            continue
        if b.coverage == "cap":
            err["pooled"].append(_vec(r, "offset_") - b.truth["offset"])
            err["plain"].append(_vec(p, "offset_") - b.truth["offset"])
            err["alone"].append(_vec(r, "unpooled_offset_") - b.truth["offset"])
            cov_cap += _covered(r, b.truth)
        else:
            cov_full += _covered(r, b.truth)
    rmse = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in err.items()}
    pop = pops[0]
    new = simulate_lot(seed=seed, full=0, cap=6, defective=0, first=100)
    alone = [fit(b.readings).offset - b.truth["offset"] for b in new]
    pooled = [fit(b.readings, prior=prior_of(pop)).offset - b.truth["offset"] for b in new]
    return {
        "seed": seed, "defective": defective, "seconds": seconds, "rmse": rmse,
        "coverage_cap": float(np.mean(cov_cap)), "coverage_full": float(np.mean(cov_full)),
        "offset_sd_error": float(np.max(np.abs(np.array(pop["offset"]["sd"]) / 60.0 - 1))),
        "scale_sd_error": float(np.max(np.abs(np.array(pop["scale"]["sd"]) / (16384 * 0.004) - 1))),
        "found": sum(1 for b, r in zip(boards, rows) if b.defective and r["outlier"]),
        "false": sum(1 for b, r in zip(boards, rows) if not b.defective and r["outlier"]),
        "new_alone": float(np.sqrt(np.mean(np.square(alone)))),
        "new_pooled": float(np.sqrt(np.mean(np.square(pooled)))),
    }


def markdown(results: list[dict]) -> str:
    lines = ["Simulated lots of accelerometers (28 sound boards turned fully, 12 through a cap z > 0.3, and 1 or 3 defective ones; "
             "offset sd 60 counts, scale sd 0.4 %, misalignment sd 0.003 rad; 500 readings, 0.5 % noise), "
             "`python -m benchmarks.bench_pool`. RMSE of the 12 cap boards' offsets, in counts.", "",
             "| lot | defective | cap RMSE: plain fit-many | alone (fit) | pooled | pooled / plain | pooled / alone "
             "| 95 % coverage, cap / full | population offset sd, scale sd: worst error | outliers found / sound boards marked "
             "| new cap board, alone → --prior-from | --pool s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        m = r["rmse"]
        lines.append(f"| {r['seed']} | {r['defective']} | {m['plain']:.1f} | {m['alone']:.1f} | {m['pooled']:.1f} "
                     f"| {m['pooled'] / m['plain']:.2f} | {m['pooled'] / m['alone']:.2f} "
                     f"| {100 * r['coverage_cap']:.1f} / {100 * r['coverage_full']:.1f} % "
                     f"| {100 * r['offset_sd_error']:.0f} %, {100 * r['scale_sd_error']:.0f} % "
                     f"| {r['found']} / {r['false']} | {r['new_alone']:.1f} → {r['new_pooled']:.1f} | {r['seconds']:.1f} |")
    worst = max(x["rmse"]["pooled"] / x["rmse"]["plain"] for x in results)
    worst_alone = max(x["rmse"]["pooled"] / x["rmse"]["alone"] for x in results)
    cov = np.mean([x["coverage_cap"] for x in results])
    lines += ["", f"Worst lot: pooled / plain {worst:.2f}, pooled / alone {worst_alone:.2f} (goal ≤ 0.70); cap coverage "
              f"over all lots {100 * cov:.1f} % (goal ≥ 90 %); worst population offset-sd error "
              f"{100 * max(x['offset_sd_error'] for x in results):.0f} % (goal ≤ 30 %); defective found "
              f"{sum(x['found'] for x in results)} of {sum(x['defective'] for x in results)}, sound boards marked "
              f"{sum(x['false'] for x in results)} of {40 * len(results)}.", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--lots", type=int, default=5)
    p.add_argument("--write", action="store_true", help="write the table into benchmarks/RESULTS.md")
    args = p.parse_args(argv)
    results = [one_lot(s) for s in range(args.lots)] + [one_lot(100 + s, defective=3) for s in range(max(1, args.lots // 2))]
    text = markdown(results)
    print(text)
    if args.write:
        from benchmarks.common import write_block

        write_block(RESULTS, MARK_BEGIN, MARK_END, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
