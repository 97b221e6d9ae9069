"""The next orientation to record, and how it is said."""

from __future__ import annotations

import numpy as np
import pytest

import bayescal
from bayescal.live.suggest import describe, fibonacci_sphere, next_orientation
from bayescal.readings.sphere_coverage import bin_index
from bayescal.sim.sensor import directions, distort, random_truth


def _cap_session(sensor, seed, n=1500, cap_deg=80.0, noise=0.01):
    """Readings of a random sensor whose calibrated directions fill a cap about +z."""
    rng = np.random.default_rng(seed)
    truth = random_truth(sensor, rng)
    u = directions(n, "cap", rng, cap_deg=cap_deg)
    return distort(u + rng.normal(0, noise, u.shape), truth), u


@pytest.mark.parametrize("sensor, seed", [("accel", 0), ("mag", 1), ("accel", 2)])
def test_the_suggestion_points_away_from_a_covered_cap_and_reduces_the_worst_sd(sensor, seed):
    r, u = _cap_session(sensor, seed)
    cal = bayescal.fit(r, sensor=sensor)
    s = next_orientation(cal.theta, cal.cov, cal.model, cal.field, cal.sigma, len(r))
    d = np.asarray(s["direction"])
    assert abs(np.linalg.norm(d) - 1) < 1e-9
    seen = set(bin_index(cal.apply(r)).tolist())
    assert int(bin_index(d[None])[0]) not in seen  # a region no reading has reached
    assert d[2] < np.cos(np.radians(80))  # outside the 80° cap about +z
    assert s["worst_after"] < s["worst_now"] and s["gain"] > 1.5
    # the figure it minimises: no candidate does better than the one chosen (and a covered one does much worse)
    inside = next_orientation(cal.theta, cal.cov, cal.model, cal.field, cal.sigma, len(r), candidates=[[0, 0, 1.0]])
    assert inside["worst_after"] > 1.5 * s["worst_after"]


def test_an_undetermined_parameter_is_what_the_suggestion_goes_after():
    """A band about the equator leaves the z-scale to the prior: the suggestion is a pole."""
    rng = np.random.default_rng(3)
    truth = random_truth("accel", rng)
    phi = rng.uniform(0, 2 * np.pi, 1200)
    u = np.column_stack([np.cos(phi), np.sin(phi), rng.normal(0, 0.05, phi.size)])
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    cal = bayescal.fit(distort(u + rng.normal(0, 0.01, u.shape), truth), sensor="accel")
    s = next_orientation(cal.theta, cal.cov, cal.model, cal.field, cal.sigma, 1200)
    assert abs(s["direction"][2]) > 0.8, s
    assert s["parameter"] in ("z-offset", "z-scale")


def test_candidates_cover_the_sphere_evenly():
    u = fibonacci_sphere(400)
    assert np.allclose(np.linalg.norm(u, axis=1), 1)
    counts = np.bincount(bin_index(u), minlength=100)
    assert counts.min() >= 2 and counts.max() <= 7  # every one of the 100 equal-area regions has candidates


@pytest.mark.parametrize("sensor, d, text", [
    ("accel", [0, 0, 1], "tilt the board so that its −Z face points down"),
    ("accel", [0, 0, -1], "tilt the board so that its +Z face points down"),
    ("accel", [-1, 0, 0], "tilt the board so that its +X face points down"),
    ("accel", [0.5, 0, np.sqrt(0.75)], "tilt the board so that its −Z face points down, tipped about 30° towards its −X face"),
    ("mag", [0, 1, 0], "turn the board so that its +Y axis points along the Earth's field (north and down)"),
    ("mag", [0, -0.6, 0.8], "turn the board so that its +Z axis points along the Earth's field (north and down), "
                            "leaning about 37° towards its −Y axis"),
])
def test_the_suggestion_in_words(sensor, d, text):
    assert describe(sensor, d) == text
