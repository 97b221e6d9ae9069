"""Run the PyPI peers on saved arrays, inside their own virtual environment (no bayescal import here).

Usage: ``PEER_PYTHON _peer_worker.py IN.npz OUT.json``. ``IN.npz`` holds ``r0, r1, …`` ((n, 3)
arrays) and ``jobs`` (JSON text: for each array, the peers to run on it). ``OUT.json`` gets, for
each array, ``{peer: {"offset", "matrix", "seconds"} or {"error", "seconds"}}`` where
``matrix`` maps a raw reading to the unit sphere: ``c = matrix @ (r − offset)``.

- ``mag_cal`` (circuitpython-mag-cal): ``Sensor().fit_ellipsoid(data)``, a 9-term algebraic
  quadric; it applies ``(r − centre) @ transform``, so ``matrix = transformᵀ``.
- ``ctef``: ``ctef.ctef(X)``, Cayley-transform ellipsoid fit (scipy ``least_squares``, trust-region
  reflective, per-point Python loop); ``matrix = Lambda_inv`` (``diag(a) R Vᵀ``, any rotation).
"""

import json
import sys
import time

import numpy as np


def fit_mag_cal(r):
    import mag_cal

    s = mag_cal.Sensor()
    s.fit_ellipsoid(np.array(r, dtype=float))
    t = np.asarray(s.transform)
    if np.iscomplexobj(t):
        if np.max(np.abs(t.imag)) > 1e-9 * max(np.max(np.abs(t.real)), 1e-300):
            raise ValueError("complex transform: the fitted quadric is not an ellipsoid")
        t = t.real
    return np.real(np.asarray(s.centre, dtype=complex)).astype(float).reshape(3), t.T


def fit_ctef(r):
    import ctef

    out = ctef.ctef(np.array(r, dtype=float))
    return np.asarray(out["center"], dtype=float).reshape(3), np.asarray(out["Lambda_inv"], dtype=float)


FITS = {"mag_cal": fit_mag_cal, "ctef": fit_ctef}


def main(argv):
    src, dst = argv[1], argv[2]
    data = np.load(src)
    jobs = json.loads(str(data["jobs"]))
    results = []
    for i, peers in enumerate(jobs):
        r = data[f"r{i}"]
        res = {}
        for peer in peers:
            t = time.perf_counter()
            try:
                b, a = FITS[peer](r)
                if not (np.all(np.isfinite(b)) and np.all(np.isfinite(a))):
                    raise ValueError("non-finite result")
                res[peer] = {"offset": b.tolist(), "matrix": a.tolist(), "seconds": time.perf_counter() - t}
            except Exception as e:  # a peer failing is a result, not a crash
                res[peer] = {"error": f"{type(e).__name__}: {e}"[:200], "seconds": time.perf_counter() - t}
        results.append(res)
    with open(dst, "w") as f:
        json.dump(results, f)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
