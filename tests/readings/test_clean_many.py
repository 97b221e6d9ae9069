"""``clean_many`` returns what ``clean`` returns for each session, rows, notes and errors alike: on its stacked
path (sessions of one length that need no repair) and through ``clean`` for every other session."""

import numpy as np
import pytest

from bayescal.errors import BayescalError
from bayescal.readings import clean
from bayescal.sim import sensor as simulate


def _sessions():
    rng = np.random.default_rng(5)
    good = [simulate.simulate("accel", n=200, noise=0.01, seed=s).readings for s in range(6)]
    counts = np.round(simulate.simulate("accel", n=200, noise=0.01, seed=9).readings * 1000)  # int-valued, no rail
    out = [(g, f"good{i}.csv", None, None) for i, g in enumerate(good)]
    dup = good[0].copy()
    dup[7] = dup[3]  # one repeated row
    neg_zero = good[1].copy()
    neg_zero[[4, 9], 0] = [0.0, -0.0]  # the same row but for the sign of a zero: a repeat, as np.unique has it
    neg_zero[9, 1:] = neg_zero[4, 1:]
    rail = counts.copy()
    rail[5, 1] = 32767.0
    nan = good[2].copy()
    nan[11, 2] = np.nan
    huge = good[3].copy()
    huge[12, 0] = 1e13
    stuck = np.tile(good[4][:1], (200, 1))
    line = np.outer(rng.normal(size=200), [1.0, 2.0, 3.0]) + rng.normal(scale=1e-4, size=(200, 3))
    plane = np.column_stack([rng.normal(size=(200, 2)), np.zeros(200)]) @ np.array([[1, 0, 0], [0, 1, 1], [0, 0, 1.0]])
    repeats = np.repeat(good[5][:8], 25, axis=0)  # 8 distinct rows: too few
    out += [(dup, "dup.csv", None, None), (neg_zero, "negzero.csv", None, None), (rail, "rail.csv", None, None),
            (rail, "rail-off.csv", None, ()),
            (counts, "rails-given.csv", np.arange(200) + 2, (float(counts[0, 0]), -32768.0)),
            (nan, "nan.csv", np.arange(200) + 2, None), (huge, "huge.csv", None, None),
            (stuck, "stuck.csv", None, None),
            (line, "line.csv", None, None), (plane, "plane.csv", None, None), (repeats, "repeats.csv", None, None),
            (good[0][:150], "short.csv", None, None), (good[1][:5], "tiny.csv", None, None),
            (good[2][:, :2], "two-columns.csv", None, None), (counts, "counts.csv", None, None),
            ([[1.0, 2.0, 3.0], [4.0, 5.0]], "ragged.csv", None, None)]  # not an array at all: clean's error
    return out


@pytest.mark.parametrize("max_rows", [clean.FIT_MAX_ROWS, 150])
def test_clean_many_is_clean_of_each(max_rows):
    sessions = _sessions()
    got = clean.clean_many(sessions, max_rows=max_rows)
    for (readings, source, lines, rails), res in zip(sessions, got):
        try:
            want = clean.clean(readings, source=source, lines=lines, max_rows=max_rows,
                               **({} if rails is None else {"rails": rails}))
        except Exception as e:  # noqa: BLE001
            assert type(res) is type(e) and str(res) == str(e), source
            continue
        assert not isinstance(res, Exception), (source, res)
        np.testing.assert_array_equal(res[0], want[0])
        assert res[0].flags.c_contiguous and res[1] == want[1], source


def test_clean_many_stack_path_is_taken(monkeypatch):
    calls = []
    real = clean.clean
    monkeypatch.setattr(clean, "clean", lambda r, **kw: calls.append(kw.get("source")) or real(r, **kw))
    sessions = _sessions()
    clean.clean_many(sessions)
    assert not any(s.startswith("good") for s in calls)  # the six good sessions passed as one stack
    assert {"dup.csv", "rail.csv", "nan.csv", "stuck.csv", "short.csv"} <= set(calls)


def _near_thresholds(count=600):
    """Sessions around check_readings' thresholds (flattened to a plane or a line near the 0.05 ratio, nearly
    stuck (a spread near 10⁻⁹ of the largest value), rounded counts, two alternating rows) at scales from 10⁻³ to 10⁴ and offsets to 10⁶."""
    rng = np.random.default_rng(5)
    out = []
    for k in range(count):
        n = int(rng.choice([30, 64, 500]))
        x = rng.normal(size=(n, 3))
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        if k % 6 == 1:
            x[:, 2] *= rng.uniform(0.03, 0.08) * np.sqrt(3)
        if k % 6 == 2:
            x[:, 1:] *= rng.uniform(0.03, 0.08) * np.sqrt(3)
        off = rng.normal(size=3) * 10 ** rng.uniform(-2, 6)
        r = x * 10 ** rng.uniform(-3, 4) + off
        if k % 6 == 3:  # a spread of about 10⁻⁹ of the largest value: check_readings' "stuck"
            r = x * 10 ** rng.uniform(-9.6, -8.4) * np.abs(off).max() + off
        if k % 6 == 4:
            r = np.round(r)
        if k % 6 == 5:
            r = np.repeat(r[:1], n, axis=0) + (rng.uniform(size=(n, 1)) < 0.5) * 1e-3
        out.append((r, f"s{k}.csv", None, None))
    return out


def test_the_stack_path_decides_as_clean_near_its_thresholds(monkeypatch):
    """The stack path's spread test (eigenvalues of the moments, with a bound on their rounding) passes no
    session that clean refuses: near the line, plane and stuck thresholds every result is clean's (which shares the
    shortcut since round 18: test_check_readings_decides_as_the_svd_near_its_thresholds holds both to the SVD)."""
    sessions = _near_thresholds()
    calls = []
    real = clean.clean
    monkeypatch.setattr(clean, "clean", lambda r, **kw: calls.append(kw.get("source")) or real(r, **kw))
    got = clean.clean_many(sessions)
    monkeypatch.setattr(clean, "clean", real)
    refused = 0
    for (readings, source, _, _), res in zip(sessions, got):
        try:
            want = clean.clean(readings, source=source)
        except Exception as e:  # noqa: BLE001
            refused += 1
            assert type(res) is type(e) and str(res) == str(e), source
            continue
        np.testing.assert_array_equal(res[0], want[0])
        assert res[1] == want[1], source
    assert refused > 100 and len(sessions) - len(calls) > 200  # both outcomes, and the stack path taken


def _svd_decision(r):
    """check_readings' line, plane and stuck tests by the SVD alone (as it decided before the moments' shortcut)."""
    sv = np.linalg.svd((r - r.mean(axis=0)) / np.sqrt(len(r)), compute_uv=False)
    span = max(np.abs(r).max(), 1e-300)
    if sv[0] <= 1e-9 * span:
        return "stuck"
    if sv[1] < 0.05 * sv[0]:
        return "line"
    return "plane" if sv[2] < 0.05 * sv[0] else "ok"


def test_check_readings_decides_as_the_svd_near_its_thresholds():
    """check_readings passes readings clear of its thresholds by the moments' eigenvalues, without the SVD: on
    600 sessions around the line, plane and stuck thresholds, from 10⁻³ to 10⁴ and offsets to 10⁶, every decision
    is the SVD's, and both the shortcut and the SVD decided some."""
    words = {"stuck": "identical", "line": "on a line", "plane": "on a plane"}
    shortcut = 0
    for r, source, _, _ in _near_thresholds():
        want = _svd_decision(r)
        shortcut += bool(clean._clearly_spread(r[None], np.array([np.abs(r).max()]))[0])
        if want == "ok":
            assert clean.check_readings(r, source) is not None
        else:
            with pytest.raises(BayescalError, match=words[want]):
                clean.check_readings(r, source)
    assert 100 < shortcut < 550
