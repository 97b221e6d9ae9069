"""Offsets that follow the temperature (bayescal.fitting.temperature), on simulated warming sessions."""

from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pytest

import bayescal
from bayescal.cli.main import main
from bayescal.fitting.entry import fit_with_temperature
from bayescal.sim.sensor import simulate
from bayescal.sim.temperature import warm


def _session(sensor, seed, slope, lo=20.0, hi=45.0, n=3000):
    return warm(simulate(sensor, n=n, noise=0.01, seed=seed), lo, hi, slope, seed=seed)


@pytest.mark.parametrize("sensor, seed", [("accel", 1), ("mag", 2)])
def test_a_warming_session_gives_its_slopes_and_calls_the_drift_significant(sensor, seed):
    w = _session(sensor, seed, 0.002)
    cal = fit_with_temperature(w.readings, w.temperature, sensor=sensor)
    t = cal.temperature
    assert t["significant"] and t["applied"] and not t["undetermined"] and t["test"]["p_value"] < 1e-6
    z = (np.array(t["offset_slope"]) - w.truth["offset_slope"]) / np.array(t["uncertainty"]["offset_slope"])
    assert np.all(np.abs(z) < 4), z
    assert abs(t["reference_c"] - w.truth["reference_c"]) < 1e-9
    assert np.all(np.abs(cal.offset - w.truth["offset"]) < 4 * cal.uncertainty["offset"])  # the offset at T0
    norm = lambda c: np.linalg.norm(c, axis=1)  # noqa: E731
    with_t, without = norm(cal.apply(w.readings, temperature=w.temperature)), norm(cal.apply(w.readings))
    assert np.std(with_t) < 0.8 * np.std(without), (np.std(with_t), np.std(without))


def test_a_drift_free_twin_claims_no_drift():
    w = _session("mag", 3, 0.0)
    cal = fit_with_temperature(w.readings, w.temperature, sensor="mag")
    t = cal.temperature
    assert not t["significant"] and not t["applied"]
    assert np.all(np.abs(np.array(t["offset_slope"]) / np.array(t["uncertainty"]["offset_slope"])) < 3)
    plain = bayescal.fit(w.readings, sensor="mag")
    assert np.array_equal(cal.offset, plain.offset)  # not applied: the calibration is the plain fit's


def test_a_one_degree_range_names_the_slopes_undetermined():
    w = _session("accel", 4, 0.002, lo=24.5, hi=25.5)
    t = fit_with_temperature(w.readings, w.temperature, sensor="accel").temperature
    assert t["offset_slope"] is None and not t["significant"]
    assert any("undetermined" in u and "°C" in u for u in t["undetermined"])


@pytest.mark.slow
def test_the_false_positive_rate_is_near_the_nominal_level():
    called = [fit_with_temperature(w.readings, w.temperature, sensor="accel").temperature["significant"]
              for w in (_session("accel", 100 + s, 0.0) for s in range(30))]
    assert sum(called) <= 3, sum(called)  # nominal 1 %: 0.3 of 30; 3 or more has probability 0.4 %


def test_the_cli_reads_the_column_writes_the_section_and_applies_and_exports_it(tmp_path, capsys):
    session, path = tmp_path / "warm.csv", tmp_path / "warm.json"
    assert main(["simulate", "--sensor", "accel", "--n", "3000", "--warm-up", "20:45", "--seed", "5",
                 "--out", str(session)]) == 0
    assert main(["fit", str(session), "--out", str(path)]) == 0
    assert "the drift is significant" in capsys.readouterr().out
    data = json.loads(path.read_text())
    t = data["temperature"]
    assert t["significant"] and t["applied"] and len(t["offset_slope"]) == 3 and len(t["uncertainty"]["offset_slope"]) == 3
    assert t["test"]["kind"].startswith("likelihood ratio") and t["range_c"][0] < 21 and t["range_c"][1] > 40
    cal = bayescal.load(path)
    assert cal.temperature == t and cal == bayescal.load(path)
    out = tmp_path / "applied.csv"
    assert main(["apply", str(path), str(session), "--out", str(out)]) == 0
    raw = np.loadtxt(session, delimiter=",", skiprows=1)
    got = np.loadtxt(out, delimiter=",", skiprows=1)
    assert np.allclose(got, cal.apply(raw[:, 1:], temperature=raw[:, 0]), rtol=1e-8)
    kelvin = tmp_path / "kelvin.csv"  # the same session logged in K: read as such, the same numbers
    kelvin.write_text("temp_k,ax,ay,az\n" + "".join(f"{r[0] + 273.15:.6f},{r[1]},{r[2]},{r[3]}\n" for r in raw))
    out_k = tmp_path / "applied_k.csv"
    assert main(["apply", str(path), str(kelvin), "--out", str(out_k)]) == 0
    assert np.allclose(np.loadtxt(out_k, delimiter=",", skiprows=1), got, rtol=1e-6)
    capsys.readouterr()
    assert main(["fit", str(session), "--no-temperature", "--json"]) == 0
    assert "temperature" not in json.loads(capsys.readouterr().out)
    if shutil.which("gcc"):
        header = tmp_path / "warm.h"
        assert main(["export", str(path), "--format", "c", "--out", str(header)]) == 0
        src = tmp_path / "main.c"
        src.write_text('#include <stdio.h>\n#include "warm.h"\nint main(void){float t,r[3],o[3];\n'
                       'while(scanf("%f %f %f %f",&t,&r[0],&r[1],&r[2])==4){bayescal_accel_apply(r,t,o);'
                       'printf("%.9g %.9g %.9g\\n",o[0],o[1],o[2]);}return 0;}\n')
        subprocess.run(["gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-o", str(tmp_path / "a"), str(src)],
                       check=True, cwd=tmp_path)
        rows = raw[::100]
        run = subprocess.run([str(tmp_path / "a")], input="\n".join(" ".join(f"{v:.9g}" for v in r) for r in rows),
                             text=True, capture_output=True, check=True)
        c = np.array([[float(v) for v in line.split()] for line in run.stdout.splitlines()])
        assert np.max(np.abs(c - got[::100])) < 1e-5


def test_the_emulator_streams_a_warming_board_with_its_slopes(tmp_path):
    from bayescal.device.emulator import Emulator

    emu = Emulator("mag", 100, "csv", seed=3, warm_up=(20.0, 45.0))
    assert emu.header() == "mx,my,mz,temp_c"
    path = tmp_path / "warm.csv"
    path.write_text(emu.header() + "\n" + emu.format_lines(6000).replace("\r", ""))  # a minute at 100 Hz
    r = bayescal.read_readings(path)
    assert r.temperature is not None and r.temperature[0] < 21 and r.temperature[-1] > 34
    cal = fit_with_temperature(r.data("mag"), r.temperature, sensor="mag")
    t, truth = cal.temperature, emu.truth_json()
    assert t["significant"] and truth["warm_up"]["from_c"] == 20.0
    z = (np.array(t["offset_slope"]) - truth["offset_slope"]["mag"]) / np.array(t["uncertainty"]["offset_slope"])
    assert np.all(np.abs(z) < 4), z
    with pytest.raises(ValueError, match="needs --format csv"):
        Emulator("mag", 100, "raw", seed=3, warm_up=(20.0, 45.0))
