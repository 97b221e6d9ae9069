"""Coverage of the sphere of directions: MotionCal's 100 equal-area regions."""

from __future__ import annotations

import numpy as np
import pytest

from bayescal.readings import sphere_coverage as cv
from bayescal.sim.sensor import directions, distort, random_truth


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


# -- session coverage: from the raw cloud alone, never decreasing ------------------------------------

from bayescal.device.capture import _CoverageTracker  # noqa: E402
from bayescal.sim.sensor import simulate  # noqa: E402


def _true_coverage(u):
    return np.count_nonzero(cv.bin_counts(u, center=np.zeros(3))) / 100


def _walk_order(u, seed, step_deg=3.0, steps=3000):
    """An order of the directions ``u`` as a hand turning the board would give: along a random walk on the sphere."""
    rng = np.random.default_rng(seed)
    p = np.empty((steps, 3))
    p[0] = u[rng.integers(len(u))]
    a = np.deg2rad(step_deg)
    for t in range(1, steps):
        d = rng.normal(size=3)
        d -= (d @ p[t - 1]) * p[t - 1]
        q = np.cos(a) * p[t - 1] + np.sin(a) * d / np.linalg.norm(d)
        p[t] = q / np.linalg.norm(q)
    return np.argsort(np.argmax(u @ p.T, axis=1), kind="stable")


def _rotated_cap(sensor, cap_deg, seed, n=2000, noise=0.01):
    """A cap about a random axis (``simulate`` puts caps about +z, where the band edges are), raw and true."""
    rng = np.random.default_rng(seed)
    truth = random_truth(sensor, rng)  # mag: hard iron up to 3 fields, soft iron up to 10 %
    u = directions(n, "cap", rng, cap_deg=cap_deg)
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    u = u @ (q * np.sign(np.diag(r))).T
    return distort(u + rng.normal(0, noise, u.shape), truth), u


SESSIONS = [("mag", "cap", {"cap_deg": 72.5}), ("accel", "cap", {"cap_deg": 72.5}), ("mag", "band", {}),
            ("accel", "band", {}), ("mag", "full", {}), ("accel", "full", {})]


@pytest.mark.parametrize("sensor, kind, opts", SESSIONS)
@pytest.mark.parametrize("order", ["simulated", "hand-turned"])
def test_session_coverage_never_decreases_over_prefixes(sensor, kind, opts, order):
    for seed in (0, 1):
        s = simulate(sensor, n=2000, coverage=kind, seed=seed, **opts)
        r = s.readings if order == "simulated" else s.readings[_walk_order(s.directions, seed)]
        masks = [cv.session_bins(r[:m]) for m in range(50, 2001, 50)]
        for a, b in zip(masks, masks[1:]):
            assert np.all(b[a]), (seed, "a region once hit was lost")  # nested, so the figure never drops
        assert cv.session_coverage(r) == np.count_nonzero(masks[-1]) / 100


def test_hand_turned_rotated_caps_never_decrease_either():
    for seed in range(4):
        r, u = _rotated_cap("mag", 61.0, seed)
        r = r[_walk_order(u, seed)]
        f = [cv.session_coverage(r[:m]) for m in range(17, 2001, 37)]  # steps off the block boundaries
        assert np.all(np.diff(f) >= 0), seed


def test_incremental_is_the_same_whatever_the_batches():
    r = simulate("mag", n=3000, coverage="band", seed=5).readings
    whole = cv.session_bins(r)
    rng = np.random.default_rng(1)
    for _ in range(3):
        sc, i = cv.SessionCoverage(), 0
        while i < len(r):
            k = int(rng.integers(1, 400))
            before = sc.hit.copy()
            sc.add(r[i:i + k])
            assert np.all(sc.hit[before])
            i += k
        assert np.array_equal(sc.hit, whole)
    bad = r.copy()
    bad[::7] = np.nan  # rows that are not finite are skipped, as if never sent
    assert np.array_equal(cv.session_bins(bad), cv.session_bins(r[np.all(np.isfinite(bad), axis=1)]))


@pytest.mark.parametrize("sensor", ["mag", "accel"])
def test_raw_figure_matches_the_true_calibration_on_a_725_degree_cap(sensor):
    # the true coverage: the regions hit by the true directions; the raw figure never sees the calibration
    got = []
    for seed in range(6):
        s = simulate(sensor, n=2000, coverage="cap", cap_deg=72.5, seed=seed)  # about +z
        got.append((cv.session_coverage(s.readings), _true_coverage(s.directions)))
        r, u = _rotated_cap(sensor, 72.5, seed)  # about a random axis
        got.append((cv.session_coverage(r), _true_coverage(u)))
        got.append((cv.session_coverage(r[_walk_order(u, seed)]), _true_coverage(u)))
    got = np.array(got)
    # measured (mag): raw - true from -0.05 to +0.07 on these 18; (accel) -0.02 to +0.05
    assert np.all(np.abs(got[:, 0] - got[:, 1]) <= 0.08), got
    assert np.all(got[:, 1] >= 0.35)  # a 72.5° cap holds 35 % of the sphere's area


def test_small_patches_are_not_overstated():
    # the plain linear sphere fit on a noisy 10° patch finds a small sphere: the patch read as ~30 % of the sphere
    for cap in (5.0, 10.0, 20.0):
        for seed in range(4):
            r, u = _rotated_cap("mag", cap, seed)
            assert cv.session_coverage(r) <= _true_coverage(u) + 0.04, (cap, seed)


def test_a_still_board_covers_nothing_and_a_full_session_everything():
    rng = np.random.default_rng(0)
    for seed in range(3):
        still = (np.array([0.0, 0.0, 1.0]) + rng.uniform(-0.012, 0.012, (2000, 3))) * 16384
        assert cv.session_coverage(still) <= 0.02
        assert cv.coverage(still) > 0.5  # about its own rough centre, the blob reads as most of the sphere
    for sensor in ("mag", "accel"):
        for seed in range(3):
            assert cv.session_coverage(simulate(sensor, n=2000, coverage="full", seed=seed).readings) >= 0.95
    assert cv.session_coverage(np.empty((0, 3))) == 0.0
    assert cv.session_coverage(np.tile([1.0, 2.0, 3.0], (500, 1))) == 0.0


def test_a_fixed_centre_bins_every_row_about_it():
    rng = np.random.default_rng(7)
    u = directions(3000, "cap", rng, cap_deg=47.1)
    assert cv.session_coverage(u, center=np.zeros(3)) == cv.coverage(u, center=np.zeros(3)) == 0.16
    f = [cv.session_coverage(u[:m], center=[0, 0, 0]) for m in range(0, 3001, 100)]
    assert np.all(np.diff(f) >= 0)
    with pytest.raises(ValueError):
        cv.SessionCoverage(block=8)


def _feed(tracker, readings, rng, t0=0.0):
    """Add ``readings`` to a tracker in random batches, as the serial loop does; the coverage after each batch."""
    out, i = [], 0
    while i < len(readings):
        k = int(rng.integers(1, 120))
        tracker.add([(t0 + j, [f"{v:.3f}" for v in readings[j]]) for j in range(i, min(i + k, len(readings)))])
        out.append(tracker.coverage())
        i += k
    return out


@pytest.mark.parametrize("kind", ["cap", "band", "full"])
def test_the_live_coverage_never_decreases(kind):
    rng = np.random.default_rng(3)
    s = simulate("mag", n=2500, coverage=kind, seed=3)
    r = s.readings[_walk_order(s.directions, 3)]
    tracker = _CoverageTracker(["mx", "my", "mz"], None)
    live = [c["mag"] for c in _feed(tracker, r, rng)]
    assert np.all(np.diff(live) >= 0)
    assert live[-1] == cv.session_coverage(np.round(r, 3))  # the same figure as the recorded file's
    # measured 0.50 / 0.50 (cap), 0.42 / 0.30 (band), 1.00 / 1.00 (full). A band is the raw figure's worst
    # case: its edge follows a cone that 10 % soft iron tilts and widens (about the true offset it reads
    # 0.19 to 0.43 for true 0.28 to 0.32 over 8 seeds), and early centres fitted to an arc add a few regions.
    assert abs(live[-1] - _true_coverage(s.directions)) <= (0.15 if kind == "band" else 0.05)


def test_the_live_coverage_of_two_sensors_and_a_missing_one():
    rng = np.random.default_rng(4)
    acc = simulate("accel", n=1500, coverage="band", seed=4).readings
    mag = simulate("mag", n=1500, coverage="cap", cap_deg=72.5, seed=4).readings
    both = _CoverageTracker(["ax", "ay", "az", "mx", "my", "mz"], "both")
    live = _feed(both, np.column_stack([acc, mag]), rng)
    for k in ("accel", "mag"):
        f = [c[k] for c in live]
        assert np.all(np.diff(f) >= 0) and f[-1] > 0.1
    none = _CoverageTracker(["ax", "ay", "az", "mx", "my", "mz"], None)
    live = _feed(none, np.column_stack([acc, np.zeros_like(mag)]), rng)
    assert "mag" not in live[-1] and live[-1]["accel"] > 0.1  # a sensor that is not there prints zeros


def test_many_sessions_at_once_are_each_the_live_figure(monkeypatch):
    """session_bins_many (the fleet's batched coverage) gives every session what SessionCoverage fed row by row
    gives it: lengths on and off the block boundaries, still boards, too few rows, a session whose first 70 000
    rows never give a trusted centre (thinned by the live class), rows that are not finite."""
    rng = np.random.default_rng(3)
    sessions = [simulate(sensor, n=n, coverage=kind, seed=k, noise=noise).readings
                for k, (sensor, kind, n, noise) in enumerate(
                    [(s, c, n, e) for s in ("mag", "accel") for c in ("full", "cap", "band")
                     for n, e in ((12, 0.01), (16, 0.01), (100, 0.05), (256, 0.01), (257, 0.001), (500, 0.01),
                                  (1300, 0.01))])]
    still = (np.array([0.0, 0.0, 1.0]) + rng.uniform(-0.012, 0.012, (70_000, 3))) * 16384
    bad = sessions[5].copy()
    bad[::7] = np.nan
    sessions += [still[:2000], np.concatenate([still, simulate("accel", n=3000, seed=1).readings]), bad,
                 np.empty((0, 3)), np.tile([1.0, 2.0, 3.0], (500, 1))]
    many = cv.session_bins_many(sessions)
    for k, s in enumerate(sessions):
        live = cv.SessionCoverage()
        for lo in range(0, len(s), 97):  # fed in pieces, as a live session arrives
            live.add(s[lo:lo + 97])
        assert np.array_equal(many[k], live.hit), k
        assert np.array_equal(cv.session_bins_many([s])[0], many[k]), k  # alone or among others: the same
    monkeypatch.setattr(cv, "MANY_CHUNK", 2)  # the sessions of one length in chunks, binned on threads
    assert np.array_equal(cv.session_bins_many(sessions + sessions[::-1], threads=2), np.concatenate([many, many[::-1]]))


def test_bin_index_does_not_depend_on_its_pieces(monkeypatch):
    """``bin_index`` bins more than ``BIN_CHUNK`` directions a piece at a time: the regions are those of one pass,
    row for row, with non-finite rows and rows of zero length among them."""
    rng = np.random.default_rng(8)
    d = rng.normal(size=(40_003, 3))
    d[::97] = np.nan
    d[5::101] = 0.0
    with np.errstate(invalid="ignore"):
        pieces = cv.bin_index(d)
        monkeypatch.setattr(cv, "BIN_CHUNK", 10 ** 9)
        whole = cv.bin_index(d)
        monkeypatch.setattr(cv, "BIN_CHUNK", 7)
        small = cv.bin_index(d)
    assert pieces.shape == (len(d),) and np.array_equal(pieces, whole) and np.array_equal(small, whole)


def test_the_pairs_binned_a_piece_at_a_time_hit_what_all_of_them_hit(monkeypatch):
    """_bins_of_equal_length bins its (row, centre) pairs a piece at a time and stops once every region is hit: the
    same regions as the live class (every pair binned) for full, cap and band sessions of 3·10⁴ rows, whatever the
    piece (one segment, the default, all at once), alone and as a batch."""
    sessions = [simulate(sensor, n=30_000, coverage=kind, seed=k, noise=0.01).readings
                for k, (sensor, kind) in enumerate([(s, c) for s in ("accel", "mag") for c in ("full", "cap", "band")])]
    live = np.stack([cv.SessionCoverage().add(s).hit for s in sessions])
    assert live[0].all() and not live[1].all()  # a session the first piece covers, and ones no piece does
    for rows in (cv.PAIR_ROWS, 1, 10 ** 9):
        monkeypatch.setattr(cv, "PAIR_ROWS", rows)
        assert np.array_equal(np.concatenate([cv.session_bins_many([s]) for s in sessions]), live), rows
        assert np.array_equal(cv.session_bins_many(sessions), live), rows
