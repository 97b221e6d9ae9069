"""The fit on real recordings in ../shared/realdata (skipped when the folder is absent)."""

from pathlib import Path

import numpy as np
import pytest

import bayescal
from bayescal.readings.formats import read_readings

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "realdata"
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
    cal = bayescal.fit(data, sensor="mag", residual="radial")  # the reference minimises this figure too
    assert cal.quality["residual_percent"] <= ref
    default = bayescal.fit(data, sensor="mag")  # the geometric residual: within 2 % of it in the radial figure
    assert default.quality["residual_percent"] <= 1.02 * ref


# -- the point fit's own standard errors hold on real data -----------------

HALVES = [  # every recording, both sensors where there are two
    ("ckexplorer-accmag/acc_log.csv", "accel"),
    ("ckexplorer-accmag/acc_mag_log.csv", "accel"),
    ("ckexplorer-accmag/acc_mag_log.csv", "mag"),
    ("sunsided-mpu6050-hmc5883l/set1_tilt-sphere_hmc5883l_compass_derived.csv", "mag"),
    ("sunsided-mpu6050-hmc5883l/set1_tilt-sphere_mpu6050_accelerometer_derived.csv", "accel"),
    ("sunsided-mpu6050-hmc5883l/set2_full-sphere_hmc5883l_compass_derived.csv", "mag"),
    ("sunsided-mpu6050-hmc5883l/set2_full-sphere_mpu6050_accelerometer_derived.csv", "accel"),
    ("tomisuarez-qmc5883l/filtered_raw_data.csv", "mag"),
    ("tomisuarez-qmc5883l/noisy_raw_data.csv", "mag"),
]


@pytest.mark.slow
def test_point_fit_split_halves_agree_within_their_standard_errors():
    """The two halves of each recording, fitted alone: offsets differ by RMS z ≤ 1.5, none above 4.5, in the point
    fit's own standard errors (measured: RMS 1.48, max 3.91 over 27 offsets; the radial least squares with an i.i.d.
    Laplace covariance gave RMS 5.3, max 11.6 on five of them)."""
    zs = []
    for rel, sensor in HALVES:
        r = read_readings(_path(rel)).data(sensor)
        h = len(r) // 2
        a, b = (bayescal.fit(part, sensor=sensor) for part in (r[:h], r[h:]))
        zs.append((a.offset - b.offset) / np.hypot(a.uncertainty["offset"], b.uncertainty["offset"]))
    z = np.concatenate(zs)
    assert np.sqrt(np.mean(z ** 2)) <= 1.5, np.round(zs, 2)
    assert np.max(np.abs(z)) <= 4.5, np.round(zs, 2)


def _scipy_geometric(r):
    """What a user would write: scipy least squares of the geometric residual, symmetric A, from a sphere fit."""
    from scipy.optimize import least_squares

    from bayescal import model as _model
    from bayescal.readings.sphere_coverage import sphere_fit

    c, radius = sphere_fit(r)
    mu, s = r.mean(axis=0), np.sqrt(np.mean(np.sum((r - r.mean(axis=0)) ** 2, axis=1)))
    x = (r - mu) / s
    th0 = _model.theta_from((c - mu) / s, np.eye(3) * s / radius, "symmetric")

    def res(th):
        a = _model.matrix(th, "symmetric", np)
        cc = (x - th[:3]) @ a.T
        rho = np.linalg.norm(cc, axis=1)
        return (rho - 1) * rho / np.linalg.norm(cc @ a, axis=1)

    th = least_squares(res, th0, method="lm").x
    return th[:3] * s + mu, _model.matrix(th, "symmetric", np) / s


def _field_error_against(offset, a, ref_offset, ref_a, m=3000):
    rng = np.random.default_rng(0)
    v = rng.normal(size=(m, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    raw = ref_offset + v @ np.linalg.inv(ref_a).T
    return 100 * np.sqrt(np.mean((np.linalg.norm((raw - offset) @ np.asarray(a).T, axis=1) - 1) ** 2))


@pytest.mark.slow
def test_real_caps_of_72_degrees_are_calibrated_not_refused():
    """A full magnetometer recording cut to the rows within 72° of an axis (through the full recording's own fit):
    a real cap. None is refused, and its field error (against the full recording's fit) is within 1.5× that of
    scipy on the geometric residual, the best of the other tools on the issue's real caps. Measured figures are
    printed on failure."""

    rows = []
    for rel in ("ckexplorer-accmag/acc_mag_log.csv", "sunsided-mpu6050-hmc5883l/set2_full-sphere_hmc5883l_compass_derived.csv",
                "tomisuarez-qmc5883l/filtered_raw_data.csv"):
        r = read_readings(_path(rel)).data("mag")
        full = bayescal.fit(r, sensor="mag")
        u = full.apply(r)
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        for axis in np.eye(3):
            keep = u @ axis > np.cos(np.radians(72))
            cap = bayescal.fit(r[keep], sensor="mag")
            ours = _field_error_against(cap.offset, cap.matrix, full.offset, full.matrix)
            theirs = _field_error_against(*_scipy_geometric(r[keep]), full.offset, full.matrix)
            rows.append((rel.split("/")[0], int(np.argmax(axis)), cap.quality["verdict"], round(ours, 2), round(theirs, 2)))
    assert all(v != "redo" for _, _, v, _, _ in rows), rows
    assert all(ours <= 1.5 * theirs + 0.5 for *_, ours, theirs in rows), rows
