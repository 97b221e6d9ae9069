"""Real recordings in ../shared/realdata: residual % after calibration for every estimator and peer.

Every CSV recording there (the ``.mat`` originals of sunsided are the same data as their
``*_derived.csv``; ``paramters_mag.csv`` is a result, not a recording). The sensor comes from
the column names, else the file name (``compass``/``mag`` → magnetometer). Residual
``100·std(|c| − F)/F`` on all rows with F = 1 (the figure is scale-free). Beside it the
published reference where the recording's SOURCE.md gives one: tomisuarez's
``paramters_mag.csv`` (``m_cal = A m_raw + B``). Slow peers (ctef) fit an evenly spaced
subsample (``config.realdata_subsample``) and are scored on all rows. Without the folder the
section says so and the benchmark goes on.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import estimators
from . import peers as _peers
from .common import REALDATA, Config, fmt, table

REFERENCE = {"tomisuarez-qmc5883l": "paramters_mag.csv"}
NOT_RECORDINGS = {"paramters_mag.csv"}
NOTES = {
    "acc_mag_log.csv": "accel columns already calibrated by the source (SOURCE.md)",
    "set1_tilt-sphere_mpu6050_accelerometer_derived.csv": "hand-moved: motion adds to the spread",
    "set2_full-sphere_mpu6050_accelerometer_derived.csv": "hand-moved: motion adds to the spread",
}


def recordings(folder: Path = REALDATA) -> list[tuple[Path, str]]:
    """``(path, sensor)`` for every recording (a file holding both sensors appears twice)."""
    from bayescal.readings.formats import read_readings

    out = []
    if not folder.is_dir():
        return out
    for path in sorted(folder.glob("*/*.csv")):
        if path.name in NOT_RECORDINGS:
            continue
        try:
            sensors = read_readings(path).sensors()
        except Exception:  # an unreadable file is listed with an error by run()
            sensors = []
        if not sensors:
            low = path.name.lower()
            sensors = ["mag" if any(w in low for w in ("compass", "mag", "hmc", "qmc")) else "accel"]
        out += [(path, s) for s in sensors]
    return out


def reference(path: Path):
    """``(offset, A)`` of the published calibration for this recording, or None."""
    name = REFERENCE.get(path.parent.name)
    if not name or not (path.parent / name).exists() or "noisy" not in path.name and "filtered" not in path.name:
        return None
    p = np.loadtxt(path.parent / name)
    a, b = p[:9].reshape(3, 3), p[9:]
    return -np.linalg.solve(a, b), a


def run(config: Config, progress=None) -> dict:
    from bayescal import model
    from bayescal.fitting import ols, quality
    from bayescal.readings.formats import read_readings

    recs = recordings()
    if not recs:
        return {"present": False, "folder": str(REALDATA), "rows": []}
    names = [n for n in estimators.names(peers=False)]
    peer_ok, peer_note = (_peers.ensure(install=config.install_peers) if config.peers else (False, "peers not run (--no-peers)"))
    rows, arrays, jobs, idx = [], [], [], []
    for path, sensor in recs:
        row = {"file": f"{path.parent.name}/{path.name}", "sensor": sensor, "note": NOTES.get(path.name, "")}
        try:
            r = read_readings(path).data(sensor)
        except Exception as e:
            row["error"] = f"{type(e).__name__}: {e}"[:160]
            rows.append(row)
            continue
        row["n"] = len(r)
        row["raw"] = ols.sphere_residual_percent(r)
        res = {}
        for name in names:
            take = _rows(config, name, len(r))
            if take is None:
                continue
            est = estimators.run(name, r[take], sensor, 1.0, config.posterior_samples)
            res[name] = (quality.residual_percent(model.apply(r, est.offset, est.matrix), 1.0) if est.ok
                         else est.error or "failed")
        ref = reference(path)
        if ref is not None:
            row["reference"] = quality.residual_percent(model.apply(r, *ref), 1.0)
        row["residual"] = res
        rows.append(row)
        if peer_ok:
            for p in _peers.PEERS:
                take = _rows(config, p, len(r))
                if take is None:
                    continue
                arrays.append(r[take])
                jobs.append([p])
                idx.append((len(rows) - 1, p, r))
        if progress:
            progress(row["file"])
    for (i, p, r), res in zip(idx, _peers.fit(arrays, jobs)):
        est = estimators.from_peer(res[p])
        rows[i]["residual"][p] = (quality.residual_percent(model.apply(r, est.offset, est.matrix), 1.0) if est.ok
                                  else est.error or "failed")
    return {"present": True, "folder": str(REALDATA), "rows": rows, "estimators": names + (list(_peers.PEERS) if peer_ok else []),
            "peers": peer_note, "subsample": dict(config.realdata_subsample)}


def _rows(config: Config, name: str, n: int):
    """The rows ``name`` fits: all, an evenly spaced subsample, or None (not run on real data)."""
    sub = config.realdata_subsample
    if name not in sub:
        return slice(None)
    k = sub[name]
    if k is None:
        return None
    return np.linspace(0, n - 1, k).astype(int) if k < n else slice(None)


def markdown(result: dict) -> str:
    if not result["present"]:
        return f"Skipped: {result['folder']} is absent."
    names = result["estimators"]
    header = ["recording", "sensor", "n", "raw sphere fit", *(estimators.LABEL[n] for n in names), "published reference"]
    rows = []
    for r in result["rows"]:
        if "error" in r:
            rows.append([r["file"], r["sensor"], "–", r["error"]] + ["–"] * (len(names) + 1))
            continue
        cells = []
        best = min((v for v in r["residual"].values() if isinstance(v, float)), default=None)
        for n in names:
            v = r["residual"].get(n, "–")
            if isinstance(v, float):
                cells.append(f"**{fmt(v)}**" if v == best else fmt(v))
            else:
                cells.append("fail" if v != "–" else "–")
        rows.append([r["file"] + (f" ({r['note']})" if r["note"] else ""), r["sensor"], r["n"], fmt(r["raw"]), *cells,
                     fmt(r.get("reference"))])
    sub = "; ".join(f"{estimators.LABEL[k]} fits {v} evenly spaced rows" if v else f"{estimators.LABEL[k]} not run"
                    for k, v in result["subsample"].items())
    return "\n".join([
        f"Residual `100·std(|c| − F)/F` in % on all rows (lowest in bold). Subsamples: {sub} "
        "(a subsampled fit is scored on all rows). "
        f"Peers: {result['peers']}. A failed fit shows *fail*.",
        "",
        table(header, rows),
    ])
