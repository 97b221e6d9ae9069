"""Coverage of the sphere of directions: MotionCal's 100 equal-area regions."""

from __future__ import annotations

import numpy as np
import pytest

from bayescal import coverage as cv
from bayescal.simulate import directions, distort, random_truth


def test_the_hundred_regions_have_equal_area():
    # 400 000 uniform directions: each region's count is Binomial(n, 1/100); a chi-square test at 99 dof
    rng = np.random.default_rng(0)
    n = 400_000
    counts = cv.bin_counts(rng.normal(size=(n, 3)), center=np.zeros(3))
    assert counts.shape == (100,) and counts.sum() == n
    chi2 = np.sum((counts - n / 100) ** 2 / (n / 100))
    assert chi2 < 150  # the 99.9th percentile of chi-square(99) is 148.2


def test_band_layout_matches_motioncal():
    # 1 + 15 + 34 + 34 + 15 + 1 regions; the band edges at latitudes 78.52° and 42.84°
    def region(lat_deg, lon_deg):
        la, lo = np.deg2rad(lat_deg), np.deg2rad(lon_deg)
        return int(cv.bin_index([[np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)]])[0])

    assert region(90, 0) == 0 and region(-90, 0) == 99
    assert region(78.6, 0) == 0 and region(78.4, -179.9) == 1
    assert region(42.9, 179.9) == 15 and region(42.8, -179.9) == 16
    assert region(0.0, -179.9) == 16 and region(-0.01, -179.9) == 50
    assert region(-42.8, 179.9) == 83 and region(-78.6, 0) == 99
    lons = np.linspace(-179.99, 179.99, 2000)
    assert len({region(60, lo) for lo in lons}) == 15 and len({region(20, lo) for lo in lons}) == 34


@pytest.mark.parametrize("cap_deg, regions", [(11.4, 1), (47.1, 16), (89.9, 50), (180, 100)])
def test_a_cap_ending_on_a_band_edge_covers_exactly_its_area(cap_deg, regions):
    # the band edges are at polar angles 11.48°, 47.16° and 90°: a cap just inside one fills whole regions
    rng = np.random.default_rng(regions)
    u = directions(50_000, "cap", rng, cap_deg=cap_deg) if cap_deg < 180 else directions(50_000, "full", rng)
    assert cv.coverage(u) == regions / 100
    assert cv.coverage(u) >= (1 - np.cos(np.deg2rad(cap_deg))) / 2 - 1e-12  # never less than the area


def test_raw_readings_are_taken_about_a_fitted_centre():
    rng = np.random.default_rng(3)
    truth = random_truth("mag", rng)  # hard iron up to 3x the field, 10 % soft iron
    for cov in ("full", "cap"):
        u = directions(3000, cov, rng, cap_deg=60)
        raw = distort(u, truth) + rng.normal(0, 2.0, (3000, 3))
        assert abs(cv.coverage(raw) - cv.coverage(u)) <= 0.05, cov
    # on a 60° cap the mid-range sits on the cap itself and would claim far more
    u = directions(3000, "cap", rng, cap_deg=60)
    raw = distort(u, truth)
    mid = 0.5 * (raw.max(axis=0) + raw.min(axis=0))
    assert cv.coverage(raw, center=mid) > cv.coverage(raw) + 0.2


def test_rough_center_recovers_a_sphere_centre_from_a_cap():
    rng = np.random.default_rng(4)
    u = directions(2000, "cap", rng, cap_deg=60)
    c = np.array([300.0, -200.0, 50.0])
    x = c + 500 * u + rng.normal(0, 2.0, u.shape)
    assert np.linalg.norm(cv.rough_center(x) - c) < 15  # 3 % of the radius
    few = x[:5]  # too few for a fit: the mid-range
    assert np.allclose(cv.rough_center(few), 0.5 * (few.max(axis=0) + few.min(axis=0)))


def test_small_and_degenerate_inputs():
    assert cv.coverage(np.empty((0, 3))) == 0.0
    assert cv.coverage([[0, 0, 1.0]]) == 0.01  # a unit vector is a direction
    assert cv.coverage([[1.0, 2.0, np.nan], [0.0, 0.0, -1.0]]) == 0.01  # NaN rows are ignored
    still = np.tile([10.0, 20.0, 900.0], (50, 1))  # a board lying still: one point, no direction
    assert cv.coverage(still) == 0.0
    assert cv.coverage(still, center=np.zeros(3)) == 0.01


def test_gap_error_weights_as_motioncal():
    counts = np.zeros(100, dtype=int)
    assert cv.gap_error(counts) == 100.0
    counts[:50], counts[50:60], counts[60:70] = 5, 1, 2
    assert cv.gap_error(counts) == pytest.approx(30 + 10 * 0.2 + 10 * 0.01)
