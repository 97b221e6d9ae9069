"""The gyro bias that follows the temperature (bayescal.gyro.temperature), and ``fit --sensor imu`` with a
temperature column."""

from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pytest

import bayescal
from bayescal.cli.main import main
from bayescal.gyro.imu import fit_imu
from bayescal.gyro.temperature import bias_slopes
from bayescal.sim.imu import simulate_imu
from bayescal.sim.temperature import warm_imu


def _intervals(rng, k=37, first=5000):
    """Static intervals as fit_imu finds them: a long initial still period, then pauses of 250-400 rows."""
    out, at = [(0, first)], first
    for _ in range(k - 1):
        at += int(rng.integers(100, 200))  # the motion
        n = int(rng.integers(250, 400))
        out.append((at, at + n))
        at += n
    return out, at


def _static_session(seed, slope):
    rng = np.random.default_rng(seed)
    intervals, n = _intervals(rng)
    u = np.arange(n) / (n - 1)
    temp = 45 - 25 * np.exp(-3 * u) + rng.normal(0, 0.05, n)
    s = slope * rng.choice([-1.0, 1.0], 3)
    gyro = 0.5 + rng.normal(0, 0.1, (n, 3)) + (temp - np.median(temp))[:, None] * s
    return gyro, temp, intervals, s


def test_the_bias_slope_test_holds_its_level_and_finds_a_drift():
    """200 drift-free sessions of white noise: the test's false-positive rate; 200 with a 0.002 °/s/°C drift:
    the slopes' z-scores against the truth."""
    called = [bias_slopes(*_static_session(seed, 0.0)[:3])["significant"] for seed in range(200)]
    assert sum(called) <= 6, sum(called)  # nominal 1 %: 2 of 200; 7 or more has probability < 0.5 %
    z = []
    for seed in range(200, 400):
        gyro, temp, intervals, s = _static_session(seed, 0.002)
        t = bias_slopes(gyro, temp, intervals)
        z.append((np.array(t["offset_slope"]) - s) / np.array(t["uncertainty"]["offset_slope"]))
    z = np.array(z)
    assert abs(np.std(z) - 1) < 0.1 and abs(np.mean(z)) < 0.15, (np.std(z), np.mean(z))  # honest standard errors


def test_a_small_range_or_few_intervals_leave_the_bias_slopes_undetermined():
    gyro, temp, intervals, _ = _static_session(1, 0.002)
    flat = 25 + (temp - temp.mean()) / np.ptp(temp)  # a 1 °C range
    t = bias_slopes(gyro, flat, intervals)
    assert t["offset_slope"] is None and not t["significant"] and "°C" in t["undetermined"][0]
    t = bias_slopes(gyro, temp, intervals[:4])
    assert t["offset_slope"] is None and "4 static intervals" in t["undetermined"][0]
    quad = bias_slopes(gyro, temp, intervals, "quadratic")
    assert quad["test"]["dof"] == 6 and len(quad["offset_curvature"]) == 3


def test_a_warming_imu_gives_the_gyro_and_accel_slopes_and_a_better_gyro():
    w = warm_imu(simulate_imu(seed=1), 20.0, 45.0, seed=1)
    s = w.session
    cal = fit_imu(s.accel, s.gyro, s.t, temperature=w.temperature)
    g, a = cal.gyro.temperature, cal.accel.temperature
    assert g["significant"] and g["applied"] and not g["undetermined"] and g["test"]["p_value"] < 1e-6
    z = (np.array(g["offset_slope"]) - w.truth["gyro"]["offset_slope"]) / np.array(g["uncertainty"]["offset_slope"])
    assert np.all(np.abs(z) < 4), z
    assert np.all(np.abs(cal.gyro.offset - s.truth["gyro"]["offset"]) < 4 * cal.gyro.uncertainty["offset"])  # b at T0
    assert a["significant"] and a["applied"]
    za = (np.array(a["offset_slope"]) - w.truth["accel"]["offset_slope"]) / np.array(a["uncertainty"]["offset_slope"])
    assert np.all(np.abs(za) < 4), za
    plain = fit_imu(s.accel, s.gyro, s.t)  # the drift left in: the bias is wrong in every motion
    err = np.abs(cal.gyro.scale - s.truth["gyro"]["scale"])
    assert np.max(err) < 4 * np.max(cal.gyro.uncertainty["scale"])  # measured 2e-4 against 5e-3 without slopes
    assert np.max(np.abs(plain.gyro.scale - s.truth["gyro"]["scale"])) > 5 * np.max(err)
    def spread(temperature):  # of the static intervals' calibrated means: 0 for a perfect bias
        means = [cal.gyro.apply(s.gyro[i:j], None if temperature is None else temperature[i:j]).mean(axis=0)
                 for i, j in s.truth["intervals"]]
        return np.max(np.std(means, axis=0))

    assert spread(w.temperature) < 0.2 * spread(None), (spread(w.temperature), spread(None))


def test_a_drift_free_imu_claims_no_gyro_drift():
    w = warm_imu(simulate_imu(seed=2), 20.0, 45.0, accel_slope=0.0, gyro_slope_dps=0.0, seed=2)
    s = w.session
    cal = fit_imu(s.accel, s.gyro, s.t, temperature=w.temperature)
    g = cal.gyro.temperature
    assert not g["significant"] and not g["applied"]
    assert np.all(np.abs(np.array(g["offset_slope"]) / np.array(g["uncertainty"]["offset_slope"])) < 3)
    plain = fit_imu(s.accel, s.gyro, s.t)
    if not cal.accel.temperature["applied"]:  # nothing applied: the calibration is the plain fit's
        np.testing.assert_array_equal(cal.gyro.offset, plain.gyro.offset)


@pytest.mark.parametrize("flag", [[], ["--no-temperature"]])
def test_the_cli_fits_writes_and_applies_the_gyro_slopes(tmp_path, capsys, flag):
    session, path = tmp_path / "imu.csv", tmp_path / "imu.json"
    assert main(["simulate", "--sensor", "imu", "--warm-up", "20:45", "--seed", "4", "--out", str(session)]) == 0
    assert session.read_text().splitlines()[0] == "t,temp_c,ax,ay,az,gx,gy,gz"
    truth = json.loads(session.with_suffix(".truth.json").read_text())
    assert len(truth["gyro"]["offset_slope"]) == 3 and "reference_c" in truth["warm_up"]
    assert main(["fit", str(session), "--sensor", "imu", "--out", str(path)] + flag) == 0
    data = json.loads(path.read_text())
    if flag:
        assert "temperature" not in data["gyro"] and "temperature" not in data["accel"]
        return
    assert "offset slope per °C" in capsys.readouterr().out
    g = data["gyro"]["temperature"]
    assert g["significant"] and g["applied"] and g["test"]["kind"].startswith("likelihood ratio")
    cal = bayescal.load(path)
    assert cal.gyro.temperature == g and cal == bayescal.load(path)
    out = tmp_path / "applied.csv"
    assert main(["apply", str(path), str(session), "--out", str(out)]) == 0
    raw = np.loadtxt(session, delimiter=",", skiprows=1)
    got = np.loadtxt(out, delimiter=",", skiprows=1)
    a, gy = cal.apply(raw[:, 2:5], raw[:, 5:8], temperature=raw[:, 1])
    assert np.allclose(got, np.hstack([a, gy]), rtol=1e-8, atol=1e-12)
    hot = tmp_path / "hot.csv"  # the first rows (about 20 °C) 30 °C warmer: outside the fitted range, said once
    hot.write_text("t,temp_c,ax,ay,az,gx,gy,gz\n" + "".join(
        ",".join(f"{v:.9g}" for v in [r[0], r[1] + 30, *r[2:]]) + "\n" for r in raw[:500]))
    capsys.readouterr()
    assert main(["apply", str(path), str(hot), "--out", str(tmp_path / "hot_cal.csv")]) == 0
    err = capsys.readouterr().err
    assert err.count("reach outside the fitted") == 1 and "bayescal apply: warning:" in err


def test_the_c_header_applies_the_gyro_slopes(tmp_path):
    if shutil.which("gcc") is None:
        pytest.skip("gcc is not installed")
    w = warm_imu(simulate_imu(seed=1), 20.0, 45.0, seed=1)
    s = w.session
    cal = fit_imu(s.accel, s.gyro, s.t, temperature=w.temperature)
    assert cal.gyro.temperature["applied"] and cal.accel.temperature["applied"]
    cal.save(tmp_path / "imu.json")
    assert main(["export", str(tmp_path / "imu.json"), "--format", "c", "--out", str(tmp_path / "cal.h")]) == 0
    (tmp_path / "prog.c").write_text(
        '#include <stdio.h>\n#include "cal.h"\nint main(void){float t,a[3],g[3],ca[3],cg[3];\n'
        'while(scanf("%f %f %f %f %f %f %f",&t,&a[0],&a[1],&a[2],&g[0],&g[1],&g[2])==7){'
        'bayescal_accel_apply(a,t,ca);bayescal_gyro_apply(g,t,cg);'
        'printf("%.9g %.9g %.9g %.9g %.9g %.9g\\n",ca[0],ca[1],ca[2],cg[0],cg[1],cg[2]);}return 0;}\n')
    subprocess.run(["gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-O2", str(tmp_path / "prog.c"), "-o",
                    str(tmp_path / "prog"), "-lm"], check=True, cwd=tmp_path)
    rows = np.column_stack([w.temperature, s.accel, s.gyro])[::50]
    run = subprocess.run([str(tmp_path / "prog")], input="\n".join(" ".join(f"{v:.9g}" for v in r) for r in rows),
                         text=True, capture_output=True, check=True)
    got = np.array([[float(v) for v in line.split()] for line in run.stdout.splitlines()])
    a, g = cal.apply(rows[:, 1:4], rows[:, 4:7], temperature=rows[:, 0])
    assert np.max(np.abs(got[:, :3] - a)) < 1e-5 and np.max(np.abs(got[:, 3:] - g)) < 1e-4  # float against double


@pytest.mark.parametrize("argv, part", [
    (["--sensor", "imu", "--gyro-temp-slope", "0.1"], "--gyro-temp-slope needs --warm-up"),
    (["--sensor", "mag", "--warm-up", "20:45", "--gyro-temp-slope", "0.1"], "--gyro-temp-slope needs --sensor imu"),
    (["--sensor", "imu", "--warm-up", "20-45"], "--warm-up FROM:TO in °C, not '20-45'"),
])
def test_bad_warm_up_options_are_one_line_errors(tmp_path, capsys, argv, part):
    code = main(["simulate", *argv, "--out", str(tmp_path / "x.csv")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and err.startswith("bayescal simulate: error: ")
    assert part in err and "; " in err.split(": error: ", 1)[1], err  # what, and what to do
    assert not (tmp_path / "x.csv").exists()


def test_the_emulator_streams_a_warming_imu_with_its_gyro_slopes(tmp_path, capsys):
    from bayescal.device.emulator import Emulator

    emu = Emulator("imu", 100, "csv", seed=4, warm_up=(20.0, 45.0))
    assert emu.header() == "ax,ay,az,gx,gy,gz,temp_c"
    lines = emu.format_lines(len(emu.imu.t)).replace("\r", "").splitlines()
    path = tmp_path / "warm_imu.csv"  # as bayescal record writes it, with the device's own clock
    path.write_text("t," + emu.header() + "\n" + "".join(f"{t:.4f},{line}\n" for t, line in zip(emu.imu.t, lines)))
    out = tmp_path / "imu.json"
    assert main(["fit", str(path), "--sensor", "imu", "--out", str(out)]) == 0
    capsys.readouterr()
    cal, truth = bayescal.load(out), emu.truth_json()
    assert set(truth["offset_slope"]) == {"accel", "gyro"} and truth["warm_up"]["from_c"] == 20.0
    for part, key in ((cal.gyro, "gyro"), (cal.accel, "accel")):
        t = part.temperature
        assert t["significant"] and t["applied"], key
        z = (np.array(t["offset_slope"]) - truth["offset_slope"][key]) / np.array(t["uncertainty"]["offset_slope"])
        assert np.all(np.abs(z) < 4), (key, z)
    assert np.all(np.abs(cal.gyro.scale - truth["gyro"]["scale"]) < 4 * cal.gyro.uncertainty["scale"] + 2e-4)
    drift_free = Emulator("imu", 100, "csv", seed=4, warm_up=(20.0, 45.0), gyro_temp_slope=0.0)
    assert np.all(np.asarray(drift_free.truth_json()["offset_slope"]["gyro"]) == 0.0)
    assert main(["emulate", "--sensor", "mag", "--gyro-temp-slope", "0.01", "--warm-up", "20:45"]) == 2
    assert "--gyro-temp-slope needs --warm-up FROM:TO and --sensor imu" in capsys.readouterr().err
