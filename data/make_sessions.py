"""Regenerate the simulated sessions shipped in data/ (each with its truth as NAME.truth.json).

Run: `make data` (or `python data/make_sessions.py`). Deterministic: fixed seeds.
"""

from pathlib import Path

from bayescal.sim.sensor import simulate

HERE = Path(__file__).parent
SESSIONS = {
    "mpu9265_accel_full": dict(sensor="accel", n=2000, noise=0.005, coverage="full", seed=1),
    "ak8963_mag_full": dict(sensor="mag", n=2000, noise=0.01, coverage="full", seed=2),
    "ak8963_mag_cap": dict(sensor="mag", n=2000, noise=0.01, coverage="cap", seed=3),
    "ak8963_mag_band": dict(sensor="mag", n=2000, noise=0.01, coverage="band", seed=4),
}

if __name__ == "__main__":
    for name, opts in SESSIONS.items():
        path = simulate(**opts).to_csv(HERE / f"{name}.csv")
        print(f"wrote {path}")
