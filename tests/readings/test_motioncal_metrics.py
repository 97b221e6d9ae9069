"""MotionCal's four quality figures (bayescal.readings.motioncal_metrics), checked against a line-by-line port of quality.c."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bayescal.readings import motioncal_metrics as mm


def unit_sphere(n, seed):
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


# ---- an independent, point-by-point transcription of PJRC MotionCal quality.c -------------------------------

def c_sphere_region(x, y, z):
    longitude = math.atan2(y, x) + math.pi
    latitude = math.pi / 2 - math.atan2(math.sqrt(x * x + y * y), z)
    if latitude > 1.37046:
        return 0
    if latitude < -1.37046:
        return 99
    if latitude > 0.74776 or latitude < -0.74776:
        region = min(max(math.floor(longitude * 15 / (2 * math.pi)), 0), 14)
        return region + 1 if latitude > 0 else region + 84
    region = min(max(math.floor(longitude * 34 / (2 * math.pi)), 0), 33)
    return region + 16 if latitude >= 0 else region + 50


def c_sphereideal():
    ideal = [(0.0, 0.0, 1.0)] + [None] * 98 + [(0.0, 0.0, -1.0)]
    for i in range(1, 16):
        lon = ((i - 1) + 0.5) * (2 * math.pi / 15)
        ideal[i] = (-math.cos(lon) * math.cos(1.05911), -math.sin(lon) * math.cos(1.05911), math.sin(1.05911))
    for i in range(16, 50):
        lon = ((i - 16) + 0.5) * (2 * math.pi / 34)
        ideal[i] = (-math.cos(lon) * math.cos(0.37388), -math.sin(lon) * math.cos(0.37388), math.sin(0.37388))
    for i in range(50, 84):
        lon = ((i - 50) + 0.5) * (2 * math.pi / 34)
        ideal[i] = (-math.cos(lon) * math.cos(0.37388), -math.sin(lon) * math.cos(0.37388), math.sin(-0.37388))
    for i in range(84, 99):
        lon = ((i - 1) + 0.5) * (2 * math.pi / 15)  # sic: quality.c uses i - 1 here
        ideal[i] = (-math.cos(lon) * math.cos(1.05911), -math.sin(lon) * math.cos(1.05911), math.sin(-1.05911))
    return ideal


def c_quality(points, radius=None):
    """quality_update over every point, then the gaps, variance and wobble figures (radius None: MotionCal's mean)."""
    dist, data, mags = [0] * 100, [[0.0, 0.0, 0.0] for _ in range(100)], []
    for x, y, z in points:
        mags.append(math.sqrt(x * x + y * y + z * z))
        r = c_sphere_region(x, y, z)
        dist[r] += 1
        data[r][0] += x
        data[r][1] += y
        data[r][2] += z
    gaps = sum(1.0 if k == 0 else 0.2 if k == 1 else 0.01 if k == 2 else 0.0 for k in dist)
    mean = sum(mags) / len(mags)
    ref = mean if radius is None else radius
    variance = math.sqrt(sum((m - ref) ** 2 for m in mags) / len(mags)) / ref * 100
    ideal, off, n = c_sphereideal(), [0.0, 0.0, 0.0], 0
    for i in range(100):
        if dist[i] > 0:
            for k in range(3):
                off[k] += data[i][k] / dist[i] - ideal[i][k] * ref
            n += 1
    wobble = math.sqrt(sum((o / n) ** 2 for o in off)) / ref * 100
    return gaps, variance, wobble


# ---- tests ---------------------------------------------------------------------------------------------------

def test_thresholds_are_motioncals():
    assert mm.THRESHOLDS == {"gaps": 15.0, "variance": 4.5, "wobble": 4.0, "fit_error": 5.0}
    assert (mm.GAPS_MAX, mm.VARIANCE_MAX, mm.WOBBLE_MAX, mm.FIT_ERROR_MAX) == (15.0, 4.5, 4.0, 5.0)
    assert mm.DISABLE_ABOVE == {"gaps": 20.0, "variance": 5.0, "wobble": 5.0, "fit_error": 6.0}


def test_ideal_table_is_quality_c_as_written():
    np.testing.assert_allclose(mm._IDEAL, np.array(c_sphereideal()), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(mm._IDEAL, axis=1), 1.0, atol=1e-12)


def test_perfect_full_sphere_scores_zero_and_passes():
    x = 3.0 * unit_sphere(20_000, 0)
    m = mm.metrics(x, 3.0)
    assert set(m) == {"gaps", "variance", "wobble", "fit_error"}
    assert m["gaps"] == 0.0
    assert m["variance"] < 1e-9 and m["fit_error"] < 1e-9
    assert m["wobble"] < 0.3  # only sampling noise of the region means
    assert mm.passes(m)


@pytest.mark.parametrize("seed, n", [(1, 150), (2, 400), (3, 5000)])
def test_figures_match_the_c_transcription(seed, n):
    # a sparse cloud (many regions holding 0, 1 or 2 readings) and dense ones, off-centre and noisy
    rng = np.random.default_rng(seed)
    x = 2.0 * unit_sphere(n, seed) * (1 + 0.03 * rng.normal(size=(n, 1))) + [0.1, -0.05, 0.2]
    gaps, var_f, wob_f = c_quality(x, radius=2.0)
    _, var_mc, wob_mc = c_quality(x)
    m = mm.metrics(x, 2.0)
    assert m["gaps"] == pytest.approx(gaps, abs=1e-9)
    assert m["variance"] == pytest.approx(var_f, rel=1e-9)
    assert m["wobble"] == pytest.approx(wob_f, rel=1e-9)
    # radius=None is MotionCal's own normalisation by the mean magnitude
    assert mm.variance(x) == pytest.approx(var_mc, rel=1e-9)
    assert mm.wobble(x) == pytest.approx(wob_mc, rel=1e-9)


def test_wobble_of_a_sphere_offset_by_a_fifth_of_the_field():
    F = 1.0
    x = unit_sphere(40_000, 4) * F + [0.2 * F, 0.0, 0.0]
    w = mm.metrics(x, F)["wobble"]
    assert w == pytest.approx(c_quality(x, radius=F)[2], rel=1e-9)
    # each region counts once: to first order the offset shows as mean_i(c_i c_iᵀ) d ≈ d / 3, not d
    # (c_i: the mean unit direction of region i, from a separate uniform sample)
    u = unit_sphere(20_000, 5)
    idx = np.array([c_sphere_region(*p) for p in u])
    cent = np.array([u[idx == i].mean(axis=0) for i in range(100)])
    first_order = 100 * np.linalg.norm((cent.T @ cent / 100) @ [0.2, 0.0, 0.0]) / F
    assert 6.0 < first_order < 7.0
    assert w == pytest.approx(first_order, rel=0.1)
    assert w > mm.WOBBLE_MAX


def test_a_cap_of_directions_leaves_large_gaps():
    u = unit_sphere(20_000, 6)
    cap = u[u[:, 2] > 0.8]  # polar angle < 36.9°: the north cap region and all 15 temperate ones, nothing else
    regions = {c_sphere_region(*p) for p in cap}
    assert regions == set(range(16))
    m = mm.metrics(cap, 1.0)
    assert m["gaps"] == pytest.approx(100 - 16)
    assert not mm.passes(m)


def test_one_percent_noise_gives_about_one_percent_variance_and_fit_error():
    rng = np.random.default_rng(7)
    n = 50_000
    x = 5.0 * unit_sphere(n, 7) * (1 + 0.01 * rng.normal(size=(n, 1)))
    m = mm.metrics(x, 5.0)
    assert m["variance"] == pytest.approx(1.0, rel=0.03)
    assert m["fit_error"] == pytest.approx(1.0, rel=0.03)
    assert m["gaps"] == 0.0 and m["wobble"] < 0.3
    assert mm.passes(m)


def test_wrong_scale_is_caught_by_variance_and_fit_error():
    x = 1.1 * unit_sphere(10_000, 8)
    m = mm.metrics(x, 1.0)
    assert m["variance"] == pytest.approx(10.0, rel=1e-9)  # RMS(|c| - F) / F
    assert m["fit_error"] == pytest.approx(50 * (1.21 - 1.0), rel=1e-9)  # 50 |(|c|² - F²) / F²|
    assert not mm.passes(m)
    assert mm.variance(x) < 1e-9  # MotionCal's own normalisation cannot see a scale error


def test_a_run_off_answer_is_bad_by_every_figure():
    F = 1.0
    x = unit_sphere(5_000, 9) * F + [200 * F, 0.0, 0.0]
    m = mm.metrics(x, F)
    for key, limit in mm.DISABLE_ABOVE.items():
        assert m[key] > limit, key
    assert not mm.passes(m)
    # with the sample mean as radius (MotionCal as is) the variance would look fine: hence F
    assert mm.variance(x) < mm.VARIANCE_MAX


def test_fit_error_keeps_motioncals_solver_floors():
    assert mm.fit_error(unit_sphere(39, 10), 1.0) == 100.0
    assert mm.fit_error(unit_sphere(60, 10), 1.0) == 12.0
    assert mm.fit_error(unit_sphere(120, 10), 1.0) == 7.5
    assert mm.fit_error(unit_sphere(150, 10), 1.0) < 1e-9
    assert mm.fit_error(1.5 * unit_sphere(60, 10), 1.0) == pytest.approx(62.5)  # above the floor it shows


def test_scale_invariance_and_bad_input():
    x = unit_sphere(3_000, 11) * (1 + 0.02 * np.random.default_rng(11).normal(size=(3_000, 1))) + 0.05
    a, b = mm.metrics(x, 1.0), mm.metrics(1e3 * x, 1e3)
    for k in a:
        assert b[k] == pytest.approx(a[k], rel=1e-9)
    with_nan = np.vstack([x, [[np.nan, 0.0, 0.0]]])
    assert mm.metrics(with_nan, 1.0) == pytest.approx(a)
    assert mm.metrics(np.empty((0, 3)), 1.0) == {"gaps": 100.0, "variance": 100.0, "wobble": 100.0,
                                                 "fit_error": 100.0}
    for bad in (0.0, -1.0, np.nan):
        with pytest.raises(ValueError):
            mm.metrics(x, bad)


def test_ardupilot_constants():
    c, a = mm.ARDUPILOT["compass"], mm.ARDUPILOT["accel"]
    assert c["fitness_default"] == 16.0 and c["radius_range"] == (150.0, 950.0)
    assert c["diag_range"] == (0.2, 5.0) and c["offdiag_max"] == 1.0
    assert a["fitness_tolerance"] == 0.1 and a["diag_range"] == (0.8, 1.2)


@pytest.mark.parametrize("n", [0, 30, 120, 5000])
def test_metrics_in_one_pass_are_the_four_figures(n):
    """metrics() computes the rows, norms and regions once: the same figures as the four functions, with
    non-finite rows and a row on the origin among the readings."""
    rng = np.random.default_rng(n)
    x = rng.normal(size=(n, 3)) * [1.0, 0.8, 0.5] + [0.1, 0.0, -0.2]
    if n:
        x[0] = np.nan
        x[-1] = 0.0
    got = mm.metrics(x, 1.2)
    want = {"gaps": mm.gaps(x), "variance": mm.variance(x, 1.2), "wobble": mm.wobble(x, 1.2),
            "fit_error": mm.fit_error(x, 1.2)}
    assert got.keys() == want.keys()
    for key in want:
        np.testing.assert_allclose(got[key], want[key], rtol=1e-12, err_msg=key)
