"""What the benchmarks share: the run configuration, simulated cells, the gauge-invariant parameters, timing.

**Gauge.** ``|A (r − b)|`` fixes only ``b`` and ``AᵀA``, so estimators that return ``A`` in
different gauges (the paper's diagonal ``A``, bayescal's triangular or symmetric ``A``, ctef's
``diag(a) R Vᵀ`` with an arbitrary rotation) are compared on one gauge-invariant vector:
the *triangular gauge* of ``(b, AᵀA)`` — offset, scale and three coupling angles
(:func:`bayescal.model.theta_from`). It is made dimensionless so that one trace means
something: ``φ = (b / k̄, k / k̄, m)`` with ``k̄`` the mean true scale (counts per field unit),
so offsets are in units of the field, scales relative, couplings in radians. The Cramér–Rao
bound (:mod:`benchmarks.crlb`) is computed for the same ``φ``.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from dataclasses import field as dc_field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
REALDATA = ROOT.parent / "shared" / "realdata"

COVERAGES = ("full", "band", "cap")
NOISES = (0.003, 0.01, 0.03)
NS = (200, 1000, 5000)
# distortion -> sensor it is simulated on
DISTORTIONS = {"aligned": "accel", "misaligned": "accel", "soft_iron": "mag"}
DISTORTION_TEXT = {
    "aligned": "accelerometer, axis-aligned (diagonal A)",
    "misaligned": "accelerometer, misaligned 1–3° (triangular A)",
    "soft_iron": "magnetometer, strong soft iron (symmetric A, terms up to ±30 %, hard iron up to 3 F)",
}
STRONG_SOFT_IRON = 0.3


@dataclass
class Config:
    """What one benchmark run covers. :meth:`full`, :meth:`quick` and :meth:`tiny` are the three sizes."""

    name: str = "full"
    coverages: tuple = COVERAGES
    noises: tuple = NOISES
    ns: tuple = NS
    distortions: tuple = tuple(DISTORTIONS)
    seeds: int = 50
    # slow estimators run on fewer seeds / smaller n (name -> (max seeds a cell, max n))
    limits: dict = dc_field(default_factory=lambda: {"ctef": (3, 1000), "posterior": (3, 1000)})
    posterior_samples: int = 500
    peers: bool = True
    install_peers: bool = True  # create benchmarks/.peers-venv from PyPI when missing
    crlb_seeds: int = 200
    crlb_n: int = 200
    speed_ns: tuple = (1_000, 10_000, 100_000, 1_000_000)
    speed_repeats: int = 5
    batch: tuple = (1000, 500)  # sensors, points
    batch_scipy_sensors: int = 1000  # scipy loop measured on this many and scaled
    cli_rows: int = 10_000
    cli_repeats: int = 5
    goal_rows: int = 100_000  # issue 16: bayescal.fit against one scipy solve
    goal_fleet: tuple = (1000, 500)  # issue 16: fit_many sessions × rows against a scipy loop
    goal_samples: int = 2000  # issue 16: bayescal fit --samples on a magnetometer file of goal_mag_rows
    goal_mag_rows: int = 2000
    # slow estimators fit an evenly spaced subsample of a real recording (None: not run on real data)
    realdata_subsample: dict = dc_field(default_factory=lambda: {"ctef": 2000, "posterior": 2000})
    realdata: bool = True
    out_dir: Path = HERE
    figures: bool = True

    @classmethod
    def full(cls, **kw) -> "Config":
        return cls(**kw)

    @classmethod
    def quick(cls, **kw) -> "Config":
        base = dict(
            name="quick", noises=(0.01,), ns=(200, 1000), seeds=4,
            limits={"ctef": (1, 200), "posterior": (1, 1000)}, posterior_samples=300,
            crlb_seeds=200, speed_ns=(1_000, 10_000, 100_000), speed_repeats=3, batch=(1000, 500),
            batch_scipy_sensors=100, cli_repeats=2, realdata_subsample={"ctef": 1000, "posterior": None},
        )
        base.update(kw)
        return cls(**base)

    @classmethod
    def tiny(cls, out_dir, **kw) -> "Config":
        base = dict(
            name="tiny", coverages=("full", "cap"), noises=(0.01,), ns=(60,), distortions=("misaligned", "soft_iron"),
            seeds=2, limits={"ctef": (1, 60), "posterior": (1, 60)}, posterior_samples=100, crlb_seeds=8,
            crlb_n=60, speed_ns=(500,), speed_repeats=1, batch=(8, 60), batch_scipy_sensors=4, cli_rows=60,
            cli_repeats=1, goal_rows=60, goal_fleet=(4, 60), goal_samples=200, goal_mag_rows=60, realdata=False,
            out_dir=Path(out_dir), figures=True, install_peers=False,  # n = 60 throughout: the shapes compiled once
            realdata_subsample={"ctef": 300, "posterior": None},
        )
        base.update(kw)
        return cls(**base)

    def seeds_for(self, estimator: str, n: int) -> int:
        """How many of a cell's seeds ``estimator`` runs on (0: the cell is skipped for it)."""
        lim = self.limits.get(estimator)
        if lim is None:
            return self.seeds
        max_seeds, max_n = lim
        return min(self.seeds, max_seeds) if n <= max_n else 0


# ----------------------------------------------------------------------------- simulated cells


def make_truth(distortion: str, rng) -> dict:
    """The true distortion of one session: see :data:`DISTORTION_TEXT`."""
    from bayescal import model
    from bayescal.sim import sensor as simulate

    if distortion == "aligned":
        return simulate.random_truth("accel", rng, model="diagonal")
    if distortion == "misaligned":
        k = simulate.ACCEL_LSB_PER_G * (1 + rng.uniform(-0.03, 0.03, 3))
        b = rng.uniform(-400, 400, 3)
        m = np.deg2rad(rng.uniform(1.0, 3.0, 3)) * rng.choice([-1.0, 1.0], 3)
        theta = np.concatenate([b, k, m])
        d = model.derived(theta, "triangular", np)
        return {**{key: np.asarray(v) for key, v in d.items()}, "theta": theta, "model": "triangular"}
    if distortion == "soft_iron":
        return simulate.random_truth("mag", rng, model="symmetric", soft_iron=STRONG_SOFT_IRON)
    raise ValueError(f"unknown distortion {distortion!r}: choose one of {', '.join(DISTORTIONS)}")


def session(distortion: str, coverage: str, noise: float, n: int, seed: int):
    """One simulated session; noise is isotropic Gaussian on the raw readings (``noise_in="raw"``).

    The truth depends on ``seed`` only (common random numbers: the same sensors in every cell).
    """
    from bayescal.sim import sensor as simulate

    truth = make_truth(distortion, np.random.default_rng([seed, 7919]))
    return simulate.simulate(DISTORTIONS[distortion], n=n, noise=noise, coverage=coverage, seed=seed,
                             noise_in="raw", truth=truth)


def cells(config: Config):
    """Every (distortion, coverage, noise, n) of the grid, in a fixed order."""
    for distortion in config.distortions:
        for coverage in config.coverages:
            for noise in config.noises:
                for n in config.ns:
                    yield distortion, coverage, noise, n


# ----------------------------------------------------------------------------- gauge-invariant parameters


def phi(offset, a, kbar: float) -> np.ndarray:
    """Dimensionless triangular-gauge vector ``(b/k̄, k/k̄, m)`` of a calibration ``(b, A)``."""
    from bayescal import model

    th = model.theta_from(offset, a, "triangular")
    out = np.array(th, dtype=float)
    out[:6] /= kbar
    return out


def kbar_of(truth: dict) -> float:
    return float(np.mean(truth["scale"]))


PHI_GROUPS = {"offset": slice(0, 3), "scale": slice(3, 6), "misalignment": slice(6, 9)}


# ----------------------------------------------------------------------------- environment, timing


def environment() -> dict:
    """Date, machine, CPU count, load and package versions, for the head of RESULTS.md."""
    from importlib import metadata

    versions = {}
    for name in ("bayescal", "jax", "jaxlib", "optimistix", "lineax", "equinox", "numpy", "scipy", "emcee", "arviz"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "absent"
    try:
        load = os.getloadavg()
    except OSError:
        load = (float("nan"),) * 3
    return {
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": f"{platform.node()} · {platform.machine()} · {cpu_model()}",
        "os": platform.platform(),
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "load": [round(x, 2) for x in load],
        "versions": versions,
        "git": _git_head(),
    }


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def _git_head() -> str:
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=10)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def best_time(fn, repeats: int) -> tuple[float, object]:
    """``(min seconds, last result)`` over ``repeats`` calls of ``fn()`` (block on JAX outputs)."""
    import jax

    best, out = float("inf"), None
    for _ in range(max(repeats, 1)):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return best, out


def python() -> str:
    """The interpreter running the benchmarks (the project's venv under ``make``)."""
    return sys.executable


def fmt(x, digits: int = 3) -> str:
    """A number for a Markdown table with ``digits`` significant figures: ``–`` for missing, ``∞``/``nan`` spelt out,
    scientific notation only outside [1e-3, 1e5)."""
    if x is None:
        return "–"
    try:
        x = float(x)
    except (TypeError, ValueError):
        return str(x)
    if np.isnan(x):
        return "nan"
    if np.isinf(x):
        return "∞" if x > 0 else "−∞"
    if x == 0:
        return "0"
    if not 1e-3 <= abs(x) < 1e5:
        return f"{x:.{max(digits - 1, 0)}e}"
    decimals = max(0, digits - 1 - int(np.floor(np.log10(abs(x)))))
    return f"{x:.{decimals}f}"


def table(header: list, rows: list) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def write_block(path: Path, begin: str, end: str, text: str) -> bool:
    """Replace the text between the markers ``begin`` and ``end`` of ``path`` (append the block if absent).

    The section scripts (fleet, posterior) own their blocks of RESULTS.md; ``run.py`` owns the rest.
    Returns False if the file does not exist.
    """
    if not path.exists():
        return False
    old = path.read_text()
    block = f"{begin}\n{text}{end}"
    if begin in old and end in old:
        head, rest = old.split(begin, 1)
        new = head + block + rest.split(end, 1)[1]
    else:
        new = old.rstrip("\n") + "\n\n" + block + "\n"
    path.write_text(new)
    return True
