"""The live view's suggestion (issue 18): readings until ``--until-sd`` when the board follows the
suggestion, against the same hand turning at random, in one run.

    .venv/bin/python -m benchmarks.bench_guidance               # 8 seeds, --until-sd 0.01 and 0.003
    .venv/bin/python -m benchmarks.bench_guidance --write       # also into benchmarks/RESULTS.md

Each session is the emulator's board (:class:`bayescal.device.emulator.Emulator`, both sensors,
100 Hz, 1 % noise, hand turning at 90 °/s rms), seeded: the same distortion and the same first
orientation for both arms. Every 25 readings (a quarter of a second) the live fit
(:class:`bayescal.live.session.LiveSession`) is updated, synchronously, so that the comparison
counts readings, not the speed of this machine. In the followed arm the board is then turned
towards the latest suggestion, as ``bayescal emulate --follow`` does; in the other it goes on
turning at random. The figure is the readings at which every offset and scale sd of both
sensors first falls below the target (capped at 6 000).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

MARK_BEGIN, MARK_END = "<!-- guidance -->", "<!-- /guidance -->"
RESULTS = Path(__file__).resolve().parent / "RESULTS.md"
CHUNK = 25
CAP = 6000


def readings_to_target(seed: int, follow: bool, until_sd: float, cap: int = CAP) -> int:
    """Readings until every offset and scale sd is below ``until_sd`` of the field (``cap`` if never)."""
    from bayescal.device.emulator import Emulator
    from bayescal.live.session import LiveSession

    emu = Emulator("both", 100, "raw", seed)
    live = LiveSession(until_sd=until_sd)
    while live.samples < cap:
        d = emu.samples(CHUNK)
        live.add({"accel": d["accel"], "mag": d["mag"]}, CHUNK)
        live.update()
        if live.sd_reached():
            return live.samples
        sg = live.state()["suggestion"]
        if follow and sg:
            emu.target = (sg["sensor"], np.asarray(sg["direction"], dtype=float))
    return cap


def compare(seeds, until_sd: float) -> dict:
    rows = [{"seed": s, "random": readings_to_target(s, False, until_sd), "followed": readings_to_target(s, True, until_sd)}
            for s in seeds]
    r = np.array([x["random"] for x in rows], dtype=float)
    f = np.array([x["followed"] for x in rows], dtype=float)
    return {"until_sd": until_sd, "rows": rows, "median_random": float(np.median(r)),
            "median_followed": float(np.median(f)), "ratio_of_medians": float(np.median(f) / np.median(r)),
            "ratio_of_totals": float(f.sum() / r.sum()), "followed_better": int(np.sum(f < r)),
            "followed_worse": int(np.sum(f > r))}


def markdown(results: list[dict]) -> str:
    lines = ["Readings until every offset and scale sd of both sensors is below the target, emulated board "
             "(100 Hz, 1 % noise, 90 °/s hand), live fit every 25 readings; `python -m benchmarks.bench_guidance`.", "",
             "| --until-sd | sessions | median, random turning | median, following the suggestion | ratio of medians "
             "| ratio of totals | followed fewer / more |", "|---|---|---|---|---|---|---|"]
    for res in results:
        lines.append(f"| {res['until_sd']:g} | {len(res['rows'])} | {res['median_random']:.0f} | {res['median_followed']:.0f} "
                     f"| {res['ratio_of_medians']:.2f} | {res['ratio_of_totals']:.2f} | "
                     f"{res['followed_better']} / {res['followed_worse']} |")
    lines += ["", "Per seed (random → followed): " + "; ".join(
        f"{res['until_sd']:g}: " + ", ".join(f"{x['random']}→{x['followed']}" for x in res["rows"]) for res in results), ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--until-sd", type=float, nargs="+", default=[0.01, 0.003])
    p.add_argument("--write", action="store_true", help="write the table into benchmarks/RESULTS.md")
    args = p.parse_args(argv)
    results = [compare(range(args.seeds), u) for u in args.until_sd]
    text = markdown(results)
    print(text)
    if args.write:
        from benchmarks.common import write_block

        write_block(RESULTS, MARK_BEGIN, MARK_END, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
