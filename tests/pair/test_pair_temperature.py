"""An accelerometer and a magnetometer that drift with the temperature (bayescal.pair.temperature), and
``heading`` / ``apply`` using the file's temperature column."""

from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pytest

import bayescal
from bayescal.cli.main import main
from bayescal.pair.joint import fit_pair
from bayescal.pair.temperature import fit_pair_with_temperature
from bayescal.sim.pair import simulate_pair
from bayescal.sim.temperature import warm_pair


def _rms_deg(h, truth):
    d = (np.asarray(h) - truth + 180) % 360 - 180
    return float(np.sqrt(np.mean(d * d)))


@pytest.mark.slow  # statistics of one seed: slope z-scores, the heading's gain (CI runs it: make test-slow)
def test_a_warming_pair_gets_both_sensors_slopes_and_a_better_heading():
    s = simulate_pair(n=3000, seed=2)
    w = warm_pair(s, 20.0, 45.0, 0.002, seed=2)
    a, m = w.session.accel, w.session.mag
    cal = fit_pair_with_temperature(a, m, w.temperature)
    for name in ("accel", "mag"):
        t = getattr(cal, name).temperature
        assert t["significant"] and t["applied"] and not t["undetermined"]
        z = (np.array(t["offset_slope"]) - w.truth[name]["offset_slope"]) / np.array(t["uncertainty"]["offset_slope"])
        assert np.all(np.abs(z) < 4), (name, z)
    truth = s.truth["heading_deg"]
    with_t = _rms_deg(cal.heading(a, m, temperature=w.temperature), truth)
    plain = _rms_deg(fit_pair(a, m).heading(a, m), truth)
    assert with_t < 0.5 * plain, (with_t, plain)  # measured 0.73° against 2.5°
    twin = warm_pair(simulate_pair(n=3000, seed=2), 20.0, 45.0, 0.0, seed=2)
    c0 = fit_pair_with_temperature(twin.session.accel, twin.session.mag, twin.temperature)
    assert not c0.accel.temperature["significant"] and not c0.mag.temperature["significant"]


def test_the_cli_fits_a_warming_pair_and_heading_uses_the_temperature(tmp_path, capsys):
    session, path = tmp_path / "pair.csv", tmp_path / "pair.json"
    assert main(["simulate", "--sensor", "both", "--n", "2000", "--warm-up", "20:45", "--seed", "5",
                 "--out", str(session)]) == 0
    assert session.read_text().splitlines()[0] == "temp_c,ax,ay,az,mx,my,mz"
    assert main(["fit", str(session), "--out", str(path)]) == 0
    data = json.loads(path.read_text())
    assert data["accel"]["temperature"]["applied"] and data["mag"]["temperature"]["applied"]
    cal = bayescal.load(path)
    assert cal.mag.temperature == data["mag"]["temperature"]
    raw = np.loadtxt(session, delimiter=",", skiprows=1)
    out = tmp_path / "heading.csv"
    capsys.readouterr()
    assert main(["heading", str(path), str(session), "--out", str(out)]) == 0
    assert capsys.readouterr().err == ""  # the file's own temperatures: nothing to warn about
    got = np.loadtxt(out, delimiter=",", skiprows=1)
    assert np.allclose(got, cal.heading(raw[:, 1:4], raw[:, 4:7], temperature=raw[:, 0]), atol=1e-4)
    assert _rms_deg(got, cal.heading(raw[:, 1:4], raw[:, 4:7])) > 1.0  # the temperature moved the headings
    bare = tmp_path / "bare.csv"  # no temperature column: taken at T0, said once
    bare.write_text("ax,ay,az,mx,my,mz\n" + "".join(",".join(f"{v:.9g}" for v in r[1:]) + "\n" for r in raw))
    assert main(["heading", str(path), str(bare), "--out", str(tmp_path / "h2.csv")]) == 0
    err = capsys.readouterr().err
    assert err.count("bayescal heading: warning:") == 1 and "no temperature column" in err
    assert main(["apply", str(path), str(session), "--out", str(tmp_path / "applied.csv")]) == 0
    both = np.loadtxt(tmp_path / "applied.csv", delimiter=",", skiprows=1)
    ca, cm = cal.apply(raw[:, 1:4], raw[:, 4:7], temperature=raw[:, 0])
    assert np.allclose(both, np.hstack([ca, cm]), rtol=1e-8, atol=1e-12)


PROGRAM = r"""
#include <stdio.h>
#include "cal.h"
int main(void)
{
    float t, acc[3], mag[3];
    while (scanf("%f %f %f %f %f %f %f", &t, &acc[0], &acc[1], &acc[2], &mag[0], &mag[1], &mag[2]) == 7) {
        printf("%.9g\n", bayescal_heading_deg(acc, mag, t));
    }
    return 0;
}
"""


def test_the_c_header_of_a_warming_pair_takes_the_temperature(tmp_path, capsys):
    if shutil.which("gcc") is None:
        pytest.skip("gcc is not installed")
    s = simulate_pair(n=1500, seed=3)
    w = warm_pair(s, 20.0, 45.0, 0.002, seed=3)
    cal = fit_pair_with_temperature(w.session.accel, w.session.mag, w.temperature)
    assert cal.accel.temperature["applied"] and cal.mag.temperature["applied"]
    cal.save(tmp_path / "cal.json")
    assert main(["export", str(tmp_path / "cal.json"), "--format", "c", "--out", str(tmp_path / "cal.h")]) == 0
    (tmp_path / "prog.c").write_text(PROGRAM)
    subprocess.run(["gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-O2", str(tmp_path / "prog.c"), "-o",
                    str(tmp_path / "prog"), "-lm"], check=True, cwd=tmp_path)
    rows = np.column_stack([w.temperature, w.session.accel, w.session.mag])[:300]
    run = subprocess.run([str(tmp_path / "prog")], input="\n".join(" ".join(f"{v:.9g}" for v in r) for r in rows),
                         text=True, capture_output=True, check=True)
    got = np.array([float(v) for v in run.stdout.split()])
    dh = np.mod(got - cal.heading(rows[:, 1:4], rows[:, 4:7], temperature=rows[:, 0]) + 180, 360) - 180
    assert np.max(np.abs(dh)) < 1e-3  # degrees (float against double)


def test_heading_of_a_warming_sensor_all_session_uses_its_pair_and_the_temperature(tmp_path, capsys):
    session, path = tmp_path / "all.csv", tmp_path / "all.json"
    assert main(["simulate", "--sensor", "all", "--warm-up", "20:45", "--seed", "1", "--out", str(session)]) == 0
    assert main(["fit", str(session), "--sensor", "all", "--out", str(path)]) == 0
    cal = bayescal.load(path)
    assert cal.gyro.temperature["applied"] and cal.pair.accel.temperature["applied"]
    raw = np.loadtxt(session, delimiter=",", skiprows=1)  # t, temp_c, ax..az, gx..gz, mx..mz
    out = tmp_path / "heading.csv"
    assert main(["heading", str(path), str(session), "--out", str(out)]) == 0
    got = np.loadtxt(out, delimiter=",", skiprows=1)[:, 1]
    np.testing.assert_allclose(got, cal.heading(raw[:, 2:5], raw[:, 8:11], temperature=raw[:, 1]), atol=1e-4)
