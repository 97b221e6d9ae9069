"""Property-based tests (hypothesis).

- the readers, on arbitrary bytes and text and on generated CSV-like files, either
  return finite (n, 3) arrays or raise the project's own InputError, never
  anything else, and read the same whatever the block size;
- a calibration file, however mangled, loads as a valid calibration or is an InputError;
- the fit, on random distortions within the supported range, recovers them.

With CI=true, tests/conftest.py selects the derandomised "ci" profile: the same
examples on every run.
"""

import json
import math
import re
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import bayescal
from bayescal.calibration import Calibration
from bayescal.errors import InputError
from bayescal.readings.formats import iter_readings, read_readings
from bayescal.sim.sensor import random_truth, simulate
from bayescal.vocabulary import MAX_ABS

READER = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module")
def folder():
    with tempfile.TemporaryDirectory(prefix="bayescal-props-") as d:
        yield Path(d)


def read_or_error(path, **kw):
    """The reader's answer: the Readings, or the InputError's message. Anything else fails the test."""
    try:
        r = read_readings(path, **kw)
    except InputError as e:
        assert str(e).startswith(str(path)), str(e)  # every message names the file
        return str(e)
    check_readings_object(r)
    return r


def check_readings_object(r):
    assert r.arrays, "a Readings with no arrays"
    for key, a in r.arrays.items():
        assert a.dtype == np.float64 and a.ndim == 2 and a.shape == (r.n, 3), (key, a.shape)
        assert np.all(np.isfinite(a)) and np.all(np.abs(a) <= MAX_ABS)
    assert r.lines.shape == (r.n,) and np.all(np.diff(r.lines) > 0) and (r.n == 0 or r.lines[0] >= 1)
    if r.time is not None:
        assert r.time.shape == (r.n,) and np.all(np.isfinite(r.time))
    assert r.skipped == len(r.skipped_lines)


@READER
@given(data=st.binary(max_size=3000))
def test_reader_on_arbitrary_bytes(folder, data):
    p = folder / "bytes.csv"
    p.write_bytes(data)
    read_or_error(p)
    read_or_error(p, skip_bad_rows=True)


@READER
@given(text=st.text(max_size=2000))
def test_reader_on_arbitrary_text(folder, text):
    assume(_encodable(text))
    p = folder / "text.csv"
    p.write_text(text, encoding="utf-8")
    read_or_error(p)
    read_or_error(p, skip_bad_rows=True, columns="0,1,2")


def _float(x):
    try:
        float(x)
        return True
    except ValueError:
        return False


def _encodable(text):
    try:
        text.encode("utf-8")
        return True
    except UnicodeEncodeError:  # lone surrogates cannot be written as UTF-8 at all
        return False


# -- generated CSV-like files: the reader's deeper paths --------------------------------------------------------------

GOOD = st.one_of(st.floats(-1e6, 1e6).map(lambda v: f"{v:.6g}"), st.integers(-40000, 40000).map(str))
NUMBERS = st.one_of(
    GOOD,
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-40000, 40000).map(str),
    st.sampled_from(["32767", "-32768", "1e400", "5e299", "-0", ".5", "5.", "+1", "1_000", "1,5", "nan", "-inf",
                     "0x10", "", " 7 ", "abc", "1e", "١٢٣"]),
)
DELIMS = st.sampled_from([",", ";", "\t", " ", ", "])
HEADERS = st.sampled_from([None, "ax,ay,az", "t,ax,ay,az", "x,y,z", "mx,my,mz", "ax,ay,az,mx,my,mz",
                           "t_s,ax [g],ay [g],az [g]", "a,b,c", "ax;ay;az", "Fs,50.00\nax,ay,az", "time x y z"])


@st.composite
def table_text(draw):
    header = draw(HEADERS)
    width = draw(st.integers(1, 7))
    delim = draw(DELIMS)
    lines = [] if header is None else header.split("\n")
    odd = ["comment", "blank", "short", "long", "raw", "garbage", "odd row"]
    dirt = draw(st.sampled_from([0, 1, 5]))  # odd lines in every 20, on average
    for _ in range(draw(st.integers(0, 120))):
        kind = "row" if draw(st.integers(0, 19)) >= dirt else draw(st.sampled_from(odd))
        if kind == "row":
            lines.append(delim.join(draw(st.lists(GOOD, min_size=width, max_size=width))))
        elif kind == "odd row":
            lines.append(delim.join(draw(st.lists(NUMBERS, min_size=width, max_size=width))))
        elif kind == "comment":
            lines.append("# " + draw(st.text(max_size=20)).replace("\n", " ").replace("\r", " "))
        elif kind == "blank":
            lines.append(draw(st.sampled_from(["", "  ", "\t"])))
        elif kind == "short":
            lines.append(delim.join(draw(st.lists(NUMBERS, max_size=max(width - 1, 0)))))
        elif kind == "long":
            lines.append(delim.join(draw(st.lists(NUMBERS, min_size=width + 1, max_size=width + 3))))
        elif kind == "raw":
            lines.append("Raw:" + ",".join(str(v) for v in draw(st.lists(st.integers(-33000, 33000), min_size=8, max_size=10))))
        else:
            lines.append(draw(st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=30))
                         .replace("\n", " ").replace("\r", " "))
    ending = draw(st.sampled_from(["\n", "\r\n"]))
    return ending.join(lines) + draw(st.sampled_from(["", ending]))


COLUMNS = st.sampled_from([None, None, None, "0,1,2", "1,2,3", "ax,ay,az", "x,y,z", "2,1,0", "0,1", "0,0,1", "5,6,7",
                           "a,b,c", "-1,0,1"])


BLOCKS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow])


@settings(max_examples=150, **BLOCKS)
@given(text=table_text(), columns=COLUMNS, skip=st.booleans())
def test_reader_on_generated_tables_is_the_same_in_any_block_size(folder, text, columns, skip):
    """Arrays or InputError; and reading in blocks of 256 bytes (numpy's fast path on some blocks, the
    line-by-line parser on others) gives exactly the same rows, line numbers and errors (150 tables; the slow
    test below draws 1 000)."""
    _same_in_any_block_size(folder, text, columns, skip)


@pytest.mark.slow
@settings(max_examples=1000, **BLOCKS)
@given(text=table_text(), columns=COLUMNS, skip=st.booleans())
def test_reader_on_1000_generated_tables_is_the_same_in_any_block_size(folder, text, columns, skip):
    _same_in_any_block_size(folder, text, columns, skip)


def _same_in_any_block_size(folder, text, columns, skip):
    p = folder / "table.csv"
    p.write_text(text, encoding="utf-8")
    whole = read_or_error(p, columns=columns, skip_bad_rows=skip)
    try:
        parts = list(iter_readings(p, columns=columns, skip_bad_rows=skip, block_bytes=256))
    except InputError as e:
        assert isinstance(whole, str), f"blocks: {e}, whole file: {whole}"
        if "without a line break" not in str(e):  # a line longer than the tiny block
            assert str(e) == whole
        return
    assert not isinstance(whole, str), f"whole file: {whole}, blocks read fine"
    text_lines = text.splitlines()
    for i in range(0, whole.n, 7):  # each row is on the line it says (checked against the text itself)
        tokens = {float(x) for x in re.split(r"[,;\t ]+", text_lines[whole.lines[i] - 1].strip()) if _float(x)}
        row = next(iter(whole.arrays.values()))[i]
        assert set(row.tolist()) <= tokens or whole.format == "raw", (whole.lines[i], row, text_lines[whole.lines[i] - 1])
    for part in parts:
        check_readings_object(part)
    for key, a in whole.arrays.items():
        np.testing.assert_array_equal(np.concatenate([q.arrays[key] for q in parts]), a)
    np.testing.assert_array_equal(np.concatenate([q.lines for q in parts]), whole.lines)
    assert [ln for q in parts for ln in q.skipped_lines] == whole.skipped_lines


# -- calibration files --------------------------------------------------------------------------------------------

JSON = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=10),
                    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
                    max_leaves=20)


@pytest.fixture(scope="module")
def calibration_dict():
    s = simulate("mag", n=300, noise=0.01, seed=12)
    return bayescal.fit(s.readings, sensor="mag").to_json()


def _load_or_error(data):
    try:
        cal = Calibration.from_json(data, path="cal.json")
    except InputError as e:
        assert str(e).startswith("cal.json: ")
        return None
    for key in ("offset", "scale", "misalignment", "matrix"):
        assert np.all(np.isfinite(getattr(cal, key)))
    assert np.all(np.isfinite(cal.apply(np.ones(3))))
    return cal


@settings(max_examples=200, deadline=None)
@given(data=JSON)
def test_calibration_from_arbitrary_json(data):
    _load_or_error(data)


def _paths(node, prefix=()):
    """Every key path into a JSON value, the root excluded."""
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for key, child in items:
        yield prefix + (key,)
        yield from _paths(child, prefix + (key,))


@settings(max_examples=300, deadline=None)
@given(data=st.data(), value=JSON)
def test_calibration_with_one_value_replaced_or_removed(calibration_dict, data, value):
    """A valid file with one value anywhere in it replaced (or removed): it loads, valid, or is an InputError."""
    mangled = json.loads(json.dumps(calibration_dict))
    path = data.draw(st.sampled_from(sorted(_paths(mangled), key=str)))
    node = mangled
    for key in path[:-1]:
        node = node[key]
    if data.draw(st.booleans()) and isinstance(node, dict):
        del node[path[-1]]
    else:
        node[path[-1]] = value
    _load_or_error(mangled)


# -- the fit recovers random distortions ------------------------------------------------------------------------------

@st.composite
def distortion(draw):
    sensor = draw(st.sampled_from(["accel", "mag"]))
    if sensor == "accel":
        model = draw(st.sampled_from(["triangular", "triangular", "diagonal"]))
        opts = {"misalignment_deg": draw(st.floats(0.0, 3.0))}
    else:
        model = draw(st.sampled_from(["symmetric", "symmetric", "diagonal"]))
        opts = {"soft_iron": draw(st.floats(0.0, 0.2))}
    seed = draw(st.integers(0, 2**32 - 1))
    noise = draw(st.floats(0.001, 0.01))
    return sensor, model, opts, seed, noise


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=distortion())
def test_fit_recovers_random_distortions(case):
    """Full coverage, 400 readings, noise 0.1-1 % of the field, the distortion drawn over the supported range
    (offsets to 400 counts or 3 fields, scales ±3 %, misalignment to 3°, soft iron to 20 %): every free
    parameter within 5 standard errors of the truth, and the calibrated norms at the field."""
    sensor, model, opts, seed, noise = case
    rng = np.random.default_rng(seed)
    truth = random_truth(sensor, rng, model, **opts)
    s = simulate(sensor, n=400, noise=noise, seed=seed, truth=truth)
    cal = bayescal.fit(s.readings, sensor=sensor, model=model)
    assert cal.converged and not cal.undetermined, (cal.quality["starts"], cal.undetermined)
    for key in ("offset", "scale", "misalignment"):
        sd = np.asarray(cal.uncertainty[key])
        free = sd > 0
        z = np.abs(np.asarray(getattr(cal, key)) - truth[key])[free] / sd[free]
        assert np.all(z < 5), (key, z)
    norms = np.linalg.norm(cal.apply(s.readings), axis=1)
    assert abs(np.mean(norms) - 1) < 3 * noise / math.sqrt(400) + 1e-3
    assert 0.8 * noise < np.std(norms) < 1.2 * noise
    again = Calibration.from_json(json.loads(json.dumps(cal.to_json())))
    np.testing.assert_array_equal(again.matrix, cal.matrix)
