"""Issue 2 on real recordings in ../shared/realdata (skipped when the folder is absent)."""

from pathlib import Path

import numpy as np
import pytest

import bayescal
from bayescal.io import read_readings

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"
RECORDINGS = [
    ("ckexplorer-accmag/acc_log.csv", "accel"),
    ("ckexplorer-accmag/acc_mag_log.csv", "mag"),
    ("sunsided-mpu6050-hmc5883l/set1_tilt-sphere_hmc5883l_compass_derived.csv", "mag"),
    ("sunsided-mpu6050-hmc5883l/set2_full-sphere_hmc5883l_compass_derived.csv", "mag"),
    ("sunsided-mpu6050-hmc5883l/set1_tilt-sphere_mpu6050_accelerometer_derived.csv", "accel"),
    ("sunsided-mpu6050-hmc5883l/set2_full-sphere_mpu6050_accelerometer_derived.csv", "accel"),
    ("tomisuarez-qmc5883l/noisy_raw_data.csv", "mag"),
    ("tomisuarez-qmc5883l/filtered_raw_data.csv", "mag"),
]


def _path(rel):
    p = REAL / rel
    if not p.exists():
        pytest.skip(f"real recording {rel} not present")
    return p


@pytest.mark.parametrize("rel,sensor", RECORDINGS, ids=[r.split("/")[-1] for r, _ in RECORDINGS])
def test_residual_below_raw_sphere_fit(rel, sensor):
    data = read_readings(_path(rel)).data(sensor)
    cal = bayescal.fit(data, sensor=sensor)
    assert cal.converged
    assert cal.quality["residual_percent"] < cal.quality["residual_percent_raw"]


def test_not_above_published_reference_calibration():
    """tomisuarez publishes m_cal = A m_raw + B for the noisy recording (SOURCE.md)."""
    p = np.loadtxt(_path("tomisuarez-qmc5883l/paramters_mag.csv"))
    a, b = p[:9].reshape(3, 3), p[9:]
    data = read_readings(_path("tomisuarez-qmc5883l/noisy_raw_data.csv")).data("mag")
    ref = 100 * np.std(np.linalg.norm(data @ a.T + b, axis=1) - 1)
    cal = bayescal.fit(data, sensor="mag")
    assert cal.quality["residual_percent"] <= ref
