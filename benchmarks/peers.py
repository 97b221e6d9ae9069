"""Peer calibration tools from PyPI, run in their own virtual environment (``benchmarks/.peers-venv``).

``circuitpython-mag-cal`` pulls in Adafruit-Blinka and friends and ``ctef`` scikit-learn; neither
belongs in bayescal's environment, so they live in a venv of their own (gitignored) and run
in a subprocess on arrays saved to a temporary ``.npz`` (see :mod:`benchmarks._peer_worker`).
:func:`ensure` creates the venv on first use (``pip install`` from PyPI); without it, or with
``--no-peers``, the peers are reported as not run.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from .common import HERE

VENV = HERE / ".peers-venv"
PACKAGES = ("circuitpython-mag-cal", "ctef")
PEERS = ("mag_cal", "ctef")
WORKER = HERE / "_peer_worker.py"


def python_path() -> Path:
    return VENV / "bin" / "python"


def available() -> bool:
    py = python_path()
    if not py.exists():
        return False
    out = subprocess.run([str(py), "-c", "import mag_cal, ctef"], capture_output=True, timeout=120)
    return out.returncode == 0


def ensure(install: bool = True) -> tuple[bool, str]:
    """``(ok, note)``: the peers venv is ready (created and filled from PyPI when ``install``)."""
    if available():
        return True, versions_note()
    if not install:
        return False, f"peers not run: {VENV.name} missing (make bench creates it)"
    try:
        if not python_path().exists():
            subprocess.run([_base_python(), "-m", "venv", str(VENV)], check=True, capture_output=True, timeout=300)
        subprocess.run([str(python_path()), "-m", "pip", "install", "--quiet", *PACKAGES], check=True,
                       capture_output=True, timeout=900)
    except (OSError, subprocess.SubprocessError) as e:
        return False, f"peers not run: could not install {', '.join(PACKAGES)} ({type(e).__name__})"
    return (True, versions_note()) if available() else (False, "peers not run: import failed after install")


def versions_note() -> str:
    code = ("from importlib import metadata as m; "
            "print(', '.join(f'{p} {m.version(p)}' for p in ('circuitpython-mag-cal', 'ctef', 'numpy', 'scipy', "
            "'scikit-learn')))")
    out = subprocess.run([str(python_path()), "-c", code], capture_output=True, text=True, timeout=120)
    return out.stdout.strip() or "versions unknown"


def _base_python() -> str:
    """A Python to make the venv with: the interpreter behind this one's venv, else this one."""
    base = getattr(sys, "_base_executable", None)
    return base if base and Path(base).exists() else sys.executable


def fit(arrays: list, jobs: list, field: float = 1.0, timeout: float = 3600) -> list[dict]:
    """Run ``jobs[i]`` (peer names) on ``arrays[i]``; returns for each ``{peer: (offset, A, seconds) | error}``.

    ``A`` maps a raw reading to a vector of magnitude ``field``.
    """
    if not arrays:
        return []
    with tempfile.TemporaryDirectory(prefix="bayescal-peers-") as tmp:
        src, dst = Path(tmp) / "in.npz", Path(tmp) / "out.json"
        np.savez(src, jobs=np.array(json.dumps([list(j) for j in jobs])),
                 **{f"r{i}": np.asarray(a, dtype=float) for i, a in enumerate(arrays)})
        out = subprocess.run([str(python_path()), str(WORKER), str(src), str(dst)], capture_output=True, text=True,
                             timeout=timeout)
        if out.returncode != 0:
            err = (out.stderr.strip().splitlines() or ["peer worker failed"])[-1][:200]
            return [{p: {"error": err} for p in job} for job in jobs]
        raw = json.loads(dst.read_text())
    results = []
    for res in raw:
        one = {}
        for peer, r in res.items():
            if "error" in r:
                one[peer] = {"error": r["error"], "seconds": r.get("seconds")}
            else:
                one[peer] = {"offset": np.asarray(r["offset"]), "matrix": field * np.asarray(r["matrix"]),
                             "seconds": r["seconds"]}
        results.append(one)
    return results
