"""Fleet calibration: fit_many against fit, limits, the fit-many command, Dask.

The tray: 200 simulated accelerometer sessions of five lengths (160 to 500 rows,
padded to 256 and 512), 150 good boards and 50 with one planted limit
violation each (10 of each kind), plus 2 corrupted files. Every calibration is
compared with one-at-a-time ``bayescal.fit`` on the same file: all 200 (five
distinct lengths keep fit's per-shape compilation to five).
"""

from __future__ import annotations

import csv
import math
import re

import numpy as np
import pytest

from bayescal import fit, model
from bayescal.cli.main import main
from bayescal.errors import InputError
from bayescal.fleet.limits import Limits
from bayescal.fleet.tray import COLUMNS, fit_many, table
from bayescal.readings.formats import read_readings
from bayescal.sim import sensor as sim
from bayescal.sim.sensor import simulate

LSB = sim.ACCEL_LSB_PER_G
LENGTHS = (160, 250, 330, 410, 500)
KINDS = ("offset", "scale", "misalignment", "residual", "undetermined")
EXPECTED = {  # planted violation -> its reason (the planted values: 800 counts, +8 %, 0.09, noise 2.5 %)
    "offset": r"z-offset [78]\d\d outside ±600$",
    "scale": r"x-scale deviation \+[78](\.\d+)?% beyond ±5%$",
    "misalignment": r"misalignment zy 0\.0[89]\d* outside ±0\.05$",
    "residual": r"residual [2-4]\.\d+% > 2%$",
    "undetermined": r"z-offset undetermined \(sd \d+(\.\d+)? > 40\)$",
}
LIMITS = """\
# limits for the simulated tray (counts, 16384 per g)
[offset]
max = 600
[scale]
nominal = 16384
max_deviation = 0.05
[misalignment]
max = 0.05
[residual]
max_percent = 2.0
[sd]
offset = 40.0
scale = 0.01
misalignment = 0.01
"""
REL = 1e-8


def _truth(rng, kind):
    """A board well inside the limits, with one quantity pushed outside for a planted ``kind``."""
    b = rng.uniform(-300, 300, 3)
    k = LSB * (1 + rng.uniform(-0.02, 0.02, 3))
    m = np.eye(3)
    m[1, 0], m[2, 0], m[2, 1] = np.clip(rng.normal(0, np.deg2rad(0.5), 3), -0.025, 0.025)
    if kind == "offset":
        b[2] = 800.0
    if kind == "scale":
        k[0] = LSB * 1.08
    if kind == "misalignment":
        m[2, 1] = 0.09
    theta = model.theta_from(b, m / k[None, :], "triangular")
    return {**model.derived(theta, "triangular", np), "theta": theta, "model": "triangular"}


def _directions(rng, n, upper_only):
    v = rng.normal(size=(4 * n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    if upper_only:  # the board never turned over: z-offset and z-scale trade off
        v = v[v[:, 2] > 0]
    return v[:n]


def _write_tray(folder):
    rng = np.random.default_rng(20240609)
    kinds = [None] * 150 + [k for k in KINDS for _ in range(10)]
    rng.shuffle(kinds)
    expected = {}
    for i, kind in enumerate(kinds):
        n = 500 if kind == "residual" else LENGTHS[i % len(LENGTHS)]  # long: only the residual is off
        c = _directions(rng, n, kind == "undetermined")
        noise = 0.025 if kind == "residual" else 0.005
        raw = sim.distort(c + rng.normal(0, noise, c.shape), _truth(rng, kind))
        path = folder / f"board_{i:03d}.csv"
        np.savetxt(path, raw, delimiter=",", header="ax,ay,az", comments="", fmt="%.6f")
        expected[str(path)] = kind
    binary = folder / "board_200.csv"
    binary.write_bytes(b"ax,ay,az\n\x00\x17\x99garbage from a flaky SD card\x00\n")
    expected[str(binary)] = "binary"
    cut = folder / "board_201.csv"
    cut.write_text("ax,ay,az\n100.5,200.25,16000\n101.0,201.0,16010\n101.5,20")
    expected[str(cut)] = "truncated"
    return expected


@pytest.fixture(scope="module")
def tray(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tray")
    expected = _write_tray(folder)
    limits = folder / "limits.toml"
    limits.write_text(LIMITS)
    rows = fit_many(list(expected), limits=limits)
    return folder, expected, limits, rows


def _read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _close(a, b, rel=REL):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    same_inf = np.array_equal(np.isinf(a), np.isinf(b)) and np.array_equal(a[np.isinf(a)], b[np.isinf(b)])
    fin = np.isfinite(b)
    return same_inf and np.all(np.abs(a[fin] - b[fin]) <= rel * np.maximum(np.abs(b[fin]), 1e-12))


def test_every_session_is_a_row_with_the_right_verdict(tray):
    _, expected, _, rows = tray
    assert len(rows) == 202
    assert [r.id for r in rows] == list(expected)
    for row in rows:
        kind = expected[row.id]
        if kind is None:
            assert row.passed and row.error is None and row.failures == [], (row.id, row.failures)
        elif kind in EXPECTED:
            assert not row.passed and row.error is None, row.id
            assert re.match(EXPECTED[kind], row.failures[0]), (row.id, kind, row.failures)
            if kind != "undetermined":  # one planted violation, one reason
                assert len(row.failures) == 1, (row.id, row.failures)
        else:
            assert not row.passed and row.calibration is None
    by_kind = {k: [r for r in rows if expected[r.id] == k] for k in (None, *KINDS)}
    assert len(by_kind[None]) == 150 and all(len(by_kind[k]) == 10 for k in KINDS)
    errors = {expected[r.id]: r.error for r in rows if r.error}
    assert set(errors) == {"binary", "truncated"}
    assert "board_200.csv" in errors["binary"] and "binary data" in errors["binary"]
    assert "board_201.csv:4" in errors["truncated"]  # the file and the line of the cut row


def test_every_calibration_matches_fit_on_the_same_file(tray):
    _, expected, _, rows = tray
    checked = 0
    for row in rows:
        if row.calibration is None:
            continue
        readings = read_readings(row.id)
        one = fit(readings.data("accel"), sensor="accel", source=row.id, residual="radial", lines=readings.lines,
                  rails=readings.rails("accel"))
        cal = row.calibration
        assert cal.converged == one.converged and cal.undetermined == one.undetermined, row.id
        assert cal.n == one.n
        for key in ("theta", "offset", "scale", "misalignment", "matrix"):
            assert _close(getattr(cal, key), getattr(one, key)), (row.id, key)
        for key in ("offset", "scale", "misalignment", "matrix"):
            assert _close(cal.uncertainty[key], one.uncertainty[key]), (row.id, "sd", key)
        assert _close(cal.cov, one.cov) and _close(cal.sigma, one.sigma), row.id
        for key in ("residual_percent", "residual_percent_raw", "coverage"):
            assert _close(cal.quality[key], one.quality[key]), (row.id, key)
        checked += 1
    assert checked == 200


def test_the_command_writes_the_same_table(tray, tmp_path, capsys):
    folder, expected, limits, rows = tray
    out = tmp_path / "results.csv"
    code = main(["fit-many", str(folder), "--limits", str(limits), "--out", str(out), "--workers", "1",
                 "--no-progress"])
    assert code == 0  # completed, although 52 boards did not pass
    err = capsys.readouterr().err
    assert "202 files: 150 passed, 50 failed the limits, 2 could not be fitted" in err
    got = _read_csv(out)
    assert list(got[0]) == COLUMNS
    _assert_same_table(got, table(rows))


def _assert_same_table(got, want, rel=REL):
    assert [g["id"] for g in got] == [w["id"] for w in want]
    for g, w in zip(got, want):
        for key in COLUMNS:
            gv, wv = g[key], w[key]
            if isinstance(wv, float):
                assert gv != "" and (math.isclose(float(gv), wv, rel_tol=rel, abs_tol=1e-12)
                                     or (math.isinf(wv) and float(gv) == wv)), (w["id"], key, gv, wv)
            elif wv is None:
                assert gv == "", (w["id"], key, gv)
            else:
                assert gv == str(wv), (w["id"], key, gv, wv)


def test_the_same_run_through_a_local_dask_cluster(tray, tmp_path, capsys):
    distributed = pytest.importorskip("distributed")
    folder, expected, limits, rows = tray
    out = tmp_path / "dask.csv"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, protocol="tcp",
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        code = main(["fit-many", str(folder / "board_*.csv"), "--limits", str(limits), "--out", str(out),
                     "--scheduler", cluster.scheduler_address, "--batch-files", "30", "--no-progress"])
    assert code == 0
    capsys.readouterr()
    _assert_same_table(_read_csv(out), table(rows))


def test_parquet_holds_the_same_rows(tray, tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    from bayescal.fleet.tray import write_table

    folder, expected, limits, rows = tray
    want = table(rows)
    out = write_table(want, tmp_path / "results.parquet")
    got = pq.read_table(out).to_pylist()
    assert [g["id"] for g in got] == [w["id"] for w in want]
    for g, w in zip(got, want):
        assert {k: g[k] for k in COLUMNS} == w


def test_a_straggler_does_not_change_the_others(tmp_path):
    """A partial-coverage session that runs off (256 steps) among quick ones: each still matches fit."""
    cap = sim.simulate("accel", n=250, seed=3, coverage="cap", noise=0.005).readings
    quick = [sim.simulate("accel", n=250, seed=s, noise=0.005).readings for s in (4, 5, 6)]
    rows = fit_many({"cap": cap, "a": quick[0], "b": quick[1], "c": quick[2], "stuck": np.ones((50, 3))})
    assert [r.id for r in rows] == ["cap", "a", "b", "c", "stuck"]
    assert "identical" in rows[4].error
    assert not rows[0].calibration.converged and rows[0].calibration.steps == 256
    assert "did not converge" in rows[0].failures
    for row, readings in zip(rows[:4], [cap, *quick]):
        one = fit(readings, residual="radial")
        assert row.calibration.converged == one.converged and row.calibration.undetermined == one.undetermined
        for key in ("theta", "offset", "scale", "misalignment"):
            assert _close(getattr(row.calibration, key), getattr(one, key)), (row.id, key)
    for row in rows[1:4]:
        assert row.passed and row.calibration.steps < 32


def _still_boards(rng):
    """Boards that did not move: noise about one reading (isotropic, one noisy axis, rounded to counts) and a
    board rocked by a degree or two."""
    g = np.array([0.02, -0.03, 1.01])
    tilt = rng.normal(scale=0.02, size=(250, 3))
    tilt[:, 2] = 0
    return {"blob": g + rng.normal(scale=0.01, size=(250, 3)),
            "one noisy axis": g + rng.normal(size=(250, 3)) * [0.004, 0.006, 0.02],
            "counts": np.round((g + rng.normal(scale=0.004, size=(250, 3))) * 4096) / 4096,
            "rocked": (g + tilt) / np.linalg.norm(g + tilt, axis=1, keepdims=True) + rng.normal(scale=0.01, size=(250, 3))}


def test_a_board_that_did_not_move_is_refused_as_fit_refuses_it():
    """fit raises CannotCalibrate for readings that show no ellipsoid; the tray's row has the same error (and no
    calibration), and the moving boards beside them are fitted as before."""
    from bayescal.errors import CannotCalibrate
    from bayescal.fleet.tray import error_message

    still = _still_boards(np.random.default_rng(7))
    moving = {f"m{s}": sim.simulate("accel", n=250, seed=s, noise=0.005).readings for s in (1, 2)}
    rows = {r.id: r for r in fit_many({**still, **moving}, sensor="accel")}
    for name, readings in still.items():
        with pytest.raises(CannotCalibrate) as e:
            fit(readings, sensor="accel", source=name, residual="radial")
        assert "show no ellipsoid" in str(e.value), name
        assert rows[name].error == error_message(e.value) and rows[name].calibration is None, name
        assert not rows[name].passed
    for name, readings in moving.items():
        assert rows[name].error is None and _close(rows[name].calibration.theta, fit(readings, residual="radial").theta)


def test_the_structure_from_the_algebraic_start_is_the_structure_check_s():
    """The still-board test the tray takes from its algebraic start's least squares equals
    verdict.ellipsoid_structure (the same least squares, whitened there) to 1e-9, moving boards and still ones."""
    from bayescal.fitting import ols
    from bayescal.fitting.verdict import ellipsoid_structure

    rng = np.random.default_rng(3)
    sessions = [sim.simulate(kind, n=300, seed=s, noise=0.01, coverage=cov).readings
                for kind in ("accel", "mag") for s, cov in ((1, "full"), (2, "cap"), (3, "band"))]
    sessions += list(_still_boards(rng).values())[:3]
    sessions = [x[:250] for x in sessions]
    _, got = ols.closed_form_starts_many(sessions, 1.0, "triangular", structure=True)
    want = np.array([ellipsoid_structure(x) for x in sessions])
    np.testing.assert_allclose(got, want, rtol=1e-9)
    assert want[:6].max() < 0.4 < want[6:].min()  # both sides of STILL_MAX


def test_the_pipelines_change_no_row(monkeypatch):
    """Cut into pipelines (one a thread, each its batches on one thread) or run as one (its batches on threads),
    the same sessions give the same table to rounding: the batches are padded to other widths (1, 4 or 16
    solves here), which moves the last digits, as a tray of another size does. A session that ran off (cap and band
    coverage, 256 steps) is continued in batches of other sizes: its values agree to 1e-9, its standard errors
    (an ill-conditioned covariance) are not compared."""
    from bayescal.fleet import tray as tray_module

    sessions = {f"s{k}": sim.simulate("accel", n=250, seed=40 + k, noise=0.01,
                                      coverage=("full", "band", "cap")[k % 3]).readings for k in range(12)}
    sessions["stuck"] = np.ones((50, 3))
    tables = []
    for threads, batch_size in ((1, 64), (2, 16), (3, 4)):  # one pipeline; one, batches on threads; two of 8 and 5
        monkeypatch.setattr(tray_module, "THREADS", threads)
        tables.append(table(fit_many(sessions, batch_size=batch_size)))
    assert tray_module._threads() == tray_module.THREADS  # no pipeline's setting is left on the calling thread
    assert len(tables[0]) == 13 and "identical" in tables[0][-1]["error"]
    assert [r["id"] for r in tables[0]] == list(sessions)
    converged = [row["converged"] for row in tables[0]]
    assert 2 < sum(bool(c) for c in converged) < 12  # both kinds are there
    for other in tables[1:]:
        assert [r["id"] for r in other] == list(sessions)
        for a, b, ok in zip(tables[0], other, converged):
            assert {k: v for k, v in a.items() if not isinstance(v, float)} == \
                   {k: v for k, v in b.items() if not isinstance(v, float)}, a["id"]
            for k, v in a.items():
                if isinstance(v, float) and (ok or not k.startswith("sd_")):
                    assert math.isclose(v, b[k], rel_tol=1e-9, abs_tol=1e-12), (a["id"], k, v, b[k])


def test_pipeline_chunks_are_whole_batches_one_a_thread_and_bounded():
    from bayescal.fleet.tray import CHUNK_SESSIONS, pipeline_chunks

    for n in (0, 1, 13, 64, 65, 100, 1000, 3000, 5000):
        for batch_size in (1, 4, 64, 2000):
            for threads in (1, 2, 3, 4):
                chunks = pipeline_chunks(n, batch_size, threads)
                if not n:
                    assert chunks == []
                    continue
                assert [lo for lo, _ in chunks] == [0] + [hi for _, hi in chunks[:-1]] and chunks[-1][1] == n
                most = max(1, CHUNK_SESSIONS // threads)  # in work at once: CHUNK_SESSIONS at most
                assert all(hi - lo <= most for lo, hi in chunks)
                if batch_size <= most:
                    assert all((hi - lo) % batch_size == 0 for lo, hi in chunks[:-1])  # whole batches
                batches = -(-n // batch_size)
                if threads > 1 and batches > 1 and batch_size <= most:
                    assert len(chunks) >= 2, (n, batch_size, threads, chunks)  # the threads share the work
                if n <= most:
                    assert len(chunks) <= threads, (n, batch_size, threads, chunks)  # no more than a thread each
    assert pipeline_chunks(1000, 64, 2) == [(0, 512), (512, 1000)]
    assert pipeline_chunks(64, 64, 2) == [(0, 64)]  # one batch: one pipeline (halves would each pad to 64)


# -- limits -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("text, message, line", [
    ("[offset]\nmax = \n", "not valid TOML", 2),
    ("[offset]\nmaximum = 400\n", "unknown key 'maximum' in [offset]", 2),
    ("[offsets]\nmax = 400\n", "unknown table [offsets]", 1),
    ("[scale]\nnominal = 0\n", "[scale] nominal must be a positive finite number", 2),
    ("[residual]\n\nmax_percent = \"1%\"\n", "[residual] max_percent must be a number", 3),
    ("[sd]\noffset = [1, 2]\n", "[sd] offset must be one number or [x, y, z]", 2),
    ("[fit]\nrequire_converged = 1\n", "[fit] require_converged must be true or false", 2),
    ("max = 3\n", "'max' is outside any table", 1),
])
def test_bad_limits_files_say_what_and_where(tmp_path, text, message, line):
    path = tmp_path / "limits.toml"
    path.write_text(text)
    with pytest.raises(InputError) as e:
        Limits.load(path)
    assert message in str(e.value) and e.value.line == line and e.value.path == str(path)


def test_limits_file_errors_stop_the_command_before_fitting(tmp_path, capsys):
    session = tmp_path / "s.csv"
    sim.simulate("accel", n=50, seed=1).to_csv(session)
    assert main(["fit-many", str(session), "--limits", str(tmp_path / "none.toml")]) == 2
    assert "no such limits file" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"[offset]\nmax = 4\xff00\n")
    assert main(["fit-many", str(session), "--limits", str(bad)]) == 2
    assert "not UTF-8" in capsys.readouterr().err
    assert main(["fit-many", str(tmp_path / "nothing_*.csv")]) == 2
    assert "no session files" in capsys.readouterr().err
    assert main(["fit-many", str(session), "--out", str(tmp_path / "t.xlsx")]) == 2
    assert "unknown table format" in capsys.readouterr().err


def test_limits_per_axis_and_without_a_nominal_scale():
    limits = Limits.from_dict({"offset": {"max": [100, 100, 1000]}, "scale": {"max_deviation": 0.01}})
    assert limits.offset_max == (100.0, 100.0, 1000.0) and limits.scale_nominal is None
    s = sim.simulate("accel", n=400, seed=2, noise=0.005)
    cal = fit(s.readings, residual="radial")
    reasons = limits.check(cal)
    k = cal.scale / cal.scale.mean() - 1  # no nominal: each axis against the mean of the three
    for i, ax in enumerate("xyz"):
        assert any(r.startswith(f"{ax}-scale deviation") for r in reasons) == (abs(k[i]) > 0.01)
        assert any(r.startswith(f"{ax}-offset") for r in reasons) == (abs(cal.offset[i]) > limits.offset_max[i])
    assert Limits().check(cal) == []  # no limits: converged and determined passes


@pytest.mark.parametrize("sensor, gauge", [("mag", "symmetric"), ("accel", "diagonal")])
def test_other_gauges_match_fit(sensor, gauge):
    """batch_lm's closed-form Jacobian per gauge: magnetometers (symmetric) and the paper's diagonal
    model give fit's calibrations too, partial coverage included. A band session runs off (256 steps,
    solved again by optimistix under vmap): its point matches to 1e-12, but its covariance, at a point
    that is not a minimum (condition number 1e19), only to about 1e-5 of sd_i·sd_j (batched sums round
    differently), so the covariance is compared where the fit converged."""
    sessions = {f"{cov}{s}": sim.simulate(sensor, n=200, seed=s, coverage=cov, noise=0.01, model=gauge).readings
                for cov in ("full", "band") for s in (1, 2)}
    rows = fit_many(sessions, sensor=sensor, model=gauge)
    for row in rows:
        one = fit(sessions[row.id], sensor=sensor, model=gauge, residual="radial")
        cal = row.calibration
        assert cal.converged == one.converged and cal.undetermined == one.undetermined, row.id
        for key in ("theta", "offset", "scale", "misalignment"):
            assert _close(getattr(cal, key), getattr(one, key)), (row.id, key)
        if one.converged:
            assert _close(cal.cov, one.cov), row.id
    assert {r.calibration.converged for r in rows} == {True, False}


def test_fit_many_skips_its_own_table_when_run_twice_in_a_folder(tmp_path, capsys):
    folder = tmp_path / "tray"
    folder.mkdir()
    for i in range(3):
        simulate("mag", n=300, noise=0.01, seed=40 + i).to_csv(folder / f"board_{i}.csv", truth_sidecar=False)
    out = folder / "results.csv"
    tables = []
    for _ in range(2):
        assert main(["fit-many", str(folder), "--sensor", "mag", "--out", str(out), "--workers", "1",
                     "--no-progress"]) == 0
        tables.append(out.read_text())
    assert tables[0] == tables[1] and len(tables[0].strip().splitlines()) == 4  # header + 3 boards
    other = folder / "old_table.csv"  # a table written before under another name is not a session either
    other.write_text(tables[0])
    assert main(["fit-many", str(folder), "--sensor", "mag", "--workers", "1", "--no-progress"]) == 0
    assert capsys.readouterr().out == tables[0]


def test_the_batched_steps_are_each_sessions_own_to_the_bit():
    """quality.reports (the tray's batched report) and the starts from the normaliser's mean and spread give each
    session exactly what quality.report and closed_form_starts give it alone: rows of fit_many and fit agree
    because the numbers are the same, not merely close."""
    from bayescal.fitting import nlls, ols, quality
    from bayescal.readings.sphere_coverage import sphere_fit

    raws = [sim.simulate(s, n=n, seed=k, coverage=c, noise=0.01).readings
            for k, (s, n, c) in enumerate([("accel", 160, "full"), ("mag", 250, "band"), ("accel", 250, "cap"),
                                           ("mag", 500, "full"), ("accel", 500, "full")])]
    cals = [r / np.linalg.norm(r, axis=1).mean() for r in raws]
    fields = [1.0, 2.5, 1.0, 2.5, 1.0]
    spheres = [sphere_fit(r) for r in raws]
    assert quality.reports(raws, cals, fields, spheres) == [quality.report(r, c, f) for r, c, f in zip(raws, cals, fields)]
    for r in raws:
        for gauge in model.GAUGES:
            alone = list(ols.closed_form_starts(r, 1.0, gauge))
            shared = list(ols.closed_form_starts(r, 1.0, gauge, sphere=sphere_fit(r), norm=nlls.Normaliser.of(r, 1.0)))
            assert [n for n, _ in alone] == [n for n, _ in shared]
            assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(alone, shared))


def test_the_batched_covariances_errors_and_values_are_each_sessions_own_to_the_bit():
    """inverse_psd_many, covariances_from, uncertainties_from_jacobians and derived_many (the tray's batched
    Laplace and delta method) give each sensor exactly what the one-sensor functions fit uses give it,
    undetermined directions (infinite variances) included."""
    from bayescal.fitting import nlls
    from bayescal.fitting.sensor import uncertainties_from_jacobians, uncertainty_from_jacobian
    from bayescal.linalg import inverse_psd, inverse_psd_many

    rng = np.random.default_rng(3)
    jacs = rng.normal(size=(12, 200, 9))
    jacs[::5, :, 4] = 0.0  # a direction the data do not inform
    jtj = np.swapaxes(jacs, 1, 2) @ jacs
    many = inverse_psd_many(jtj)
    assert np.isinf(many[0]).any() and np.isfinite(many[1]).all()
    assert all(np.array_equal(inverse_psd(h), m, equal_nan=True) for h, m in zip(jtj, many))
    norms = [nlls.Normaliser.of(rng.normal(size=(50, 3)) * 40 + 7, 9.81) for _ in jtj]
    sum_e2 = rng.uniform(0.1, 1.0, len(jtj))
    cov, sigma = nlls.covariances_from(jtj, sum_e2, [200] * len(jtj), [9.81] * len(jtj), "triangular",
                                       np.stack([n.diag("triangular") for n in norms]))
    for k, norm in enumerate(norms):
        c1, s1 = nlls.covariance_from(jtj[k], sum_e2[k], 200, 9.81, "triangular", norm)
        assert np.array_equal(c1, cov[k], equal_nan=True) and s1 == sigma[k]
    grads = rng.normal(size=(len(jtj), 24, 9))
    for g, c, u in zip(grads, cov, uncertainties_from_jacobians(grads, cov, "triangular")):
        alone = uncertainty_from_jacobian(g, c, "triangular")
        assert all(np.array_equal(alone[key], u[key]) for key in alone)
    thetas = np.column_stack([rng.normal(size=(6, 3)), rng.uniform(0.5, 2, (6, 3)), rng.normal(0, 0.1, (6, 3))])
    for gauge in model.GAUGES:
        t = thetas[:, :model.n_params(gauge)]
        d = model.derived_many(t, gauge)
        assert all(np.array_equal(d[key][k], np.asarray(model.derived(t[k], gauge, np)[key])) for k in range(6) for key in d)
