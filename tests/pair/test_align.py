"""Accelerometer–magnetometer alignment (rotation R and dip I from the invariant) and heading."""

import numpy as np
import pytest

from bayescal import model
from bayescal.errors import InputError
from bayescal.pair.align import Alignment, align, heading, heading_error, rotation_from_vector, rotation_vector
from bayescal.sim.pair import heading_of, random_rotations, simulate_pair


def _calibrated_with_truth(s):
    ta, tm = s.truth["accel"], s.truth["mag"]
    return model.apply(s.accel, ta["offset"], ta["matrix"]), model.apply(s.mag, tm["offset"], tm["matrix"])


def _rotation_error_deg(r_true, r_est):
    """The left error ``ε`` with ``R_true = exp([ε]×) R_est``, degrees about the accelerometer axes."""
    return np.degrees(rotation_vector(r_true @ r_est.T))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rotation_and_dip_recovered_within_4_sd(seed):
    s = simulate_pair(n=1500, seed=seed, rotation_deg=4.0, dip_deg=65.0)
    ca, cm = _calibrated_with_truth(s)
    al = align(ca, cm)
    assert al.converged and al.determined
    err = _rotation_error_deg(s.truth["rotation"], al.rotation)
    assert np.all(np.abs(err) <= 4 * al.rotation_sd_deg), (err, al.rotation_sd_deg)
    assert abs(al.dip_deg - 65.0) <= 4 * al.dip_sd_deg
    assert 3.5 < al.angle_deg < 4.5
    # The invariant: a few degrees of misalignment show as a spread of about sin(4°) before, noise after.
    assert al.rms_after < 0.3 * al.rms_before
    assert al.rms_after == pytest.approx(np.hypot(0.003, 0.005) * np.cos(np.radians(65)) * 1.2, rel=0.5)


def test_laplace_sd_matches_the_scatter_over_sessions():
    errs, sds, dips, dip_sds = [], [], [], []
    for seed in range(20):
        s = simulate_pair(n=400, seed=100 + seed, rotation_deg=[1.0, -2.0, 3.0], dip_deg=50.0)
        al = align(*_calibrated_with_truth(s))
        errs.append(_rotation_error_deg(s.truth["rotation"], al.rotation))
        sds.append(al.rotation_sd_deg)
        dips.append(al.dip_deg)
        dip_sds.append(al.dip_sd_deg)
    errs, sds = np.array(errs), np.array(sds)
    ratio = errs.std(axis=0) / sds.mean(axis=0)
    assert np.all((ratio > 0.6) & (ratio < 1.5)), ratio
    assert np.std(dips) / np.mean(dip_sds) == pytest.approx(1.0, abs=0.45)


def test_large_rotation_needs_no_guess():
    # The AK8963 in an MPU-9250: x and y swapped, z reversed, a 180° turn about (1, 1, 0)/√2.
    r = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    s = simulate_pair(n=800, seed=3, rotation_deg=r, dip_deg=-30.0)
    al = align(*_calibrated_with_truth(s))
    assert np.max(np.abs(_rotation_error_deg(r, al.rotation))) < 0.1
    assert al.dip_deg == pytest.approx(-30.0, abs=0.05)


def test_level_board_leaves_rotation_about_vertical_undetermined():
    s = simulate_pair(n=1500, seed=4, orientation="level", tilt_deg=0.3, rotation_deg=3.0)
    al = align(*_calibrated_with_truth(s))
    assert any("accelerometer z axis" in u for u in al.undetermined), al.undetermined
    # Tilt about x and y and the dip are still pinned down.
    assert al.rotation_sd_deg[0] < 0.1 and al.rotation_sd_deg[1] < 0.1 and al.dip_sd_deg < 0.05
    assert al.rotation_sd_deg[2] > 2.0
    full = align(*_calibrated_with_truth(simulate_pair(n=1500, seed=4, rotation_deg=3.0)))
    assert full.determined and np.all(full.rotation_sd_deg < 0.1)


def test_identity_when_frames_agree():
    s = simulate_pair(n=600, seed=5, rotation_deg=0.0, noise_accel=0.0, noise_mag=0.0)
    al = align(*_calibrated_with_truth(s))
    assert np.max(np.abs(al.rotation - np.eye(3))) < 1e-8
    assert al.dip_deg == pytest.approx(60.0, abs=1e-8)
    assert al.rms_after < 1e-10


def test_alignment_json_round_trip():
    s = simulate_pair(n=300, seed=6)
    al = align(*_calibrated_with_truth(s))
    back = Alignment.from_json(al.to_json())
    np.testing.assert_allclose(back.rotation, al.rotation)
    assert back.dip_deg == al.dip_deg and back.undetermined == al.undetermined
    assert "dip" in al.summary()
    bad = al.to_json()
    bad["rotation"] = (2 * np.eye(3)).tolist()
    with pytest.raises(InputError, match="not a rotation"):
        Alignment.from_json(bad)


def test_input_errors():
    with pytest.raises(InputError, match="pair row by row"):
        align(np.ones((20, 3)), np.ones((21, 3)))
    with pytest.raises(InputError, match="at least 10"):
        align(np.ones((5, 3)), np.ones((5, 3)))


# -- heading ------------------------------------------------------------------------------------

UP = np.array([0.0, 0.0, 1.0])


def _field(dip_deg):
    i = np.radians(dip_deg)
    return np.array([np.cos(i), 0.0, -np.sin(i)])  # world: x north, y west, z up


@pytest.mark.parametrize("yaw_deg", [0.0, 45.0, 90.0, 179.0, 270.0, 359.5])
def test_heading_level_board(yaw_deg):
    # A level board (z up) whose x axis points yaw_deg clockwise from north, seen from above.
    psi = np.radians(yaw_deg)
    b = np.array([[np.cos(psi), np.sin(psi), 0.0], [-np.sin(psi), np.cos(psi), 0.0], [0.0, 0.0, 1.0]])
    assert heading_of(b) == pytest.approx(yaw_deg)
    a, m = b.T @ UP, b.T @ _field(60.0)
    assert heading(a, m) == pytest.approx(yaw_deg, abs=1e-9)
    assert heading(a, m, declination_deg=10.0) == pytest.approx((yaw_deg + 10.0) % 360.0, abs=1e-9)


def test_heading_is_tilt_compensated():
    rng = np.random.default_rng(0)
    b = random_rotations(2000, rng)
    a = np.einsum("nji,j->ni", b, UP) * 9.81
    m = np.einsum("nji,j->ni", b, _field(70.0)) * 48.0
    h = heading(a, m)
    assert np.all((h >= 0) & (h < 360))
    assert np.max(np.abs(heading_error(h, heading_of(b)))) < 1e-7
    # one row works too, and a vertical x axis has no heading
    assert heading(a[0], m[0]) == pytest.approx(h[0])
    pointing_up = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])  # body x -> world up
    assert np.isnan(heading(pointing_up.T @ UP, pointing_up.T @ _field(60.0)))


def test_heading_needs_the_alignment():
    # With a 3° rotation between the chips left uncorrected, headings are off by up to about 3°.
    s = simulate_pair(n=1000, seed=8, rotation_deg=[0.0, 0.0, 3.0], noise_accel=0.0, noise_mag=0.0,
                      orientation="level", tilt_deg=20.0)
    ca, cm = _calibrated_with_truth(s)
    raw = heading_error(heading(ca, cm), s.truth["heading_deg"])
    fixed = heading_error(heading(ca, cm @ s.truth["rotation"].T), s.truth["heading_deg"])
    assert np.sqrt(np.mean(raw**2)) > 2.5
    assert np.max(np.abs(fixed)) < 1e-8


def test_rotation_vector_round_trip():
    rng = np.random.default_rng(2)
    for w in [np.zeros(3), [1e-9, 0, 0], [0.1, -0.2, 0.3], [np.pi - 1e-6, 0, 0], [0, 2.0, 2.0]]:
        w = np.asarray(w, float)
        np.testing.assert_allclose(rotation_vector(rotation_from_vector(w)), w, atol=1e-7)
    for r in random_rotations(50, rng):
        np.testing.assert_allclose(rotation_from_vector(rotation_vector(r)), r, atol=1e-9)


def test_never_tilted_board_is_reported_not_invented():
    # Exactly level, noise free: nothing at all constrains the rotation about the vertical.
    rng = np.random.default_rng(9)
    psi = rng.uniform(0, 2 * np.pi, 200)
    b = np.zeros((200, 3, 3))
    b[:, 0, 0], b[:, 0, 1], b[:, 1, 0], b[:, 1, 1], b[:, 2, 2] = np.cos(psi), -np.sin(psi), np.sin(psi), np.cos(psi), 1
    r = rotation_from_vector(np.radians([2.0, -1.0, 4.0]))
    a = np.einsum("nji,j->ni", b, UP)
    m = np.einsum("nji,j->ni", b, _field(60.0)) @ r  # magnetometer frame: Rᵀ v
    al = align(a, m)
    assert any("not constrained at all" in u and "z axis" in u for u in al.undetermined)
    assert np.isinf(al.rotation_sd_deg[2]) and np.all(np.isfinite(al.rotation_sd_deg[:2]))
    back = Alignment.from_json(al.to_json())
    assert np.isinf(back.rotation_sd_deg[2])


def test_batched_rotations_match_scipy():
    """rotation_from_vector and rotation_vectors on stacks (posterior draws) against scipy's Rotation."""
    from scipy.spatial.transform import Rotation

    from bayescal.pair.align import rotation_vectors

    rng = np.random.default_rng(0)
    w = rng.normal(size=(20, 3)) * 0.3
    w[0] = 0.0
    w[1] = 1e-9  # the small-angle series
    r = rotation_from_vector(w)
    np.testing.assert_allclose(r, Rotation.from_rotvec(w).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(rotation_from_vector(w[5]), r[5], atol=0)
    np.testing.assert_allclose(rotation_vectors(r), Rotation.from_matrix(r).as_rotvec(), atol=1e-10)
