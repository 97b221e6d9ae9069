"""The C header compiles (gcc -std=c99 and g++ -std=c++11, -Wall -Werror) and reproduces ``bayescal apply``."""

from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pytest

import bayescal
from bayescal.cli.main import main
from bayescal.sim.sensor import simulate

PROGRAM = r"""
#include <stdio.h>
#include "cal.h"
int main(void)
{
    float raw[3], out[3];
    while (scanf("%f %f %f", &raw[0], &raw[1], &raw[2]) == 3) {
        bayescal_%NAME%_apply(raw, out);
        printf("%.9g %.9g %.9g\n", out[0], out[1], out[2]);
    }
    return 0;
}
"""

PAIR_PROGRAM = r"""
#include <stdio.h>
#include "cal.h"
int main(void)
{
    float acc[3], mag[3], a[3], m[3];
    while (scanf("%f %f %f %f %f %f", &acc[0], &acc[1], &acc[2], &mag[0], &mag[1], &mag[2]) == 6) {
        bayescal_accel_apply(acc, a);
        bayescal_mag_apply(mag, m);
        printf("%.9g %.9g %.9g %.9g %.9g %.9g %.9g\n", a[0], a[1], a[2], m[0], m[1], m[2],
               bayescal_heading_deg(acc, mag));
    }
    return 0;
}
"""

COMPILERS = [("gcc", ["-std=c99"], "prog.c"), ("g++", ["-std=c++11", "-x", "c++"], "prog.cpp")]


def _compile(tmp_path, header, program, compiler, flags, name):
    if shutil.which(compiler) is None:
        pytest.skip(f"{compiler} is not installed")
    (tmp_path / "cal.h").write_text(header)
    src = tmp_path / name
    src.write_text(program)
    exe = tmp_path / f"prog-{compiler}"
    out = subprocess.run([compiler, *flags, "-Wall", "-Wextra", "-Werror", "-O2", str(src), "-o", str(exe), "-lm"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return exe


def _run(exe, rows) -> np.ndarray:
    text = "\n".join(" ".join(f"{v:.9g}" for v in row) for row in rows) + "\n"
    out = subprocess.run([str(exe)], input=text, capture_output=True, text=True, check=True)
    return np.loadtxt(out.stdout.splitlines())


def _export(cal_path, capsys, *extra) -> str:
    assert main(["export", str(cal_path), "--format", "c", *extra]) == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("sensor", ["accel", "mag"])
@pytest.mark.parametrize("compiler,flags,name", COMPILERS)
def test_header_reproduces_apply(sensor, compiler, flags, name, tmp_path, capsys):
    s = simulate(sensor, n=1500, noise=0.01, seed=3)
    cal = bayescal.fit(s.readings, sensor=sensor)
    cal.save(tmp_path / "cal.json")
    header = _export(tmp_path / "cal.json", capsys)
    assert f"bayescal_{sensor}_apply" in header and f"BAYESCAL_{sensor.upper()}_MATRIX[3][3]" in header
    assert "verdict: " in header and "+-" in header  # the verdict and the standard errors are recorded
    exe = _compile(tmp_path, header, PROGRAM.replace("%NAME%", sensor), compiler, flags, name)
    rows = s.readings[:300]
    np.testing.assert_allclose(_run(exe, rows), cal.apply(rows), atol=1e-5 * cal.field, rtol=0)


def test_name_option_and_a_bad_name(tmp_path, capsys):
    s = simulate("mag", n=800, noise=0.01, seed=1)
    bayescal.fit(s.readings, sensor="mag").save(tmp_path / "cal.json")
    assert "bayescal_compass0_apply" in _export(tmp_path / "cal.json", capsys, "--name", "compass0")
    assert main(["export", str(tmp_path / "cal.json"), "--format", "c", "--name", "9 bad"]) == 2
    err = capsys.readouterr().err
    assert "not a C identifier" in err and len(err.strip().splitlines()) == 1
    assert main(["export", str(tmp_path / "cal.json"), "--format", "ardupilot-2"]) == 2
    assert "is not one of" in capsys.readouterr().err


@pytest.mark.parametrize("compiler,flags,name", COMPILERS)
def test_pair_header_gives_the_heading_of_bayescal_heading(compiler, flags, name, tmp_path, capsys):
    from bayescal.sim.pair import simulate_pair

    s = simulate_pair(n=1500, seed=2)
    cal = bayescal.fit_pair(s.accel, s.mag)
    cal.save(tmp_path / "cal.json")
    header = _export(tmp_path / "cal.json", capsys)
    exe = _compile(tmp_path, header, PAIR_PROGRAM, compiler, flags, name)
    got = _run(exe, np.column_stack([s.accel[:200], s.mag[:200]]))
    a, m = cal.apply(s.accel[:200], s.mag[:200])
    np.testing.assert_allclose(got[:, :3], a, atol=1e-5 * cal.accel.field, rtol=0)
    np.testing.assert_allclose(got[:, 3:6], m, atol=1e-5 * cal.mag.field, rtol=0)
    dh = np.mod(got[:, 6] - cal.heading(s.accel[:200], s.mag[:200]) + 180, 360) - 180
    assert np.max(np.abs(dh)) < 1e-3  # degrees (float against double)


def test_magneto_and_json_formats(tmp_path, capsys):
    s = simulate("mag", n=800, noise=0.01, seed=1)
    cal = bayescal.fit(s.readings, sensor="mag")
    cal.save(tmp_path / "cal.json")
    assert main(["export", str(tmp_path / "cal.json"), "--format", "magneto"]) == 0
    lines = capsys.readouterr().out.splitlines()
    b = np.array(lines[1].split(), dtype=float)
    a = np.array([row.split() for row in lines[4:7]], dtype=float)
    np.testing.assert_allclose(b, cal.offset, atol=1e-6)
    np.testing.assert_allclose(a, cal.matrix, atol=1e-6)
    assert main(["export", str(tmp_path / "cal.json"), "--format", "json", "--out", str(tmp_path / "copy.json")]) == 0
    assert json.loads((tmp_path / "copy.json").read_text()) == json.loads((tmp_path / "cal.json").read_text())
