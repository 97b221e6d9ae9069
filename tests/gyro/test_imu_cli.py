"""bayescal simulate/fit/apply/export with --sensor imu, and the emulator's imu session, end to end."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

import bayescal
from bayescal.cli.main import main
from bayescal.device.emulator import Emulator


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    d = tmp_path_factory.mktemp("imu")
    session, cal = d / "imu.csv", d / "imu.json"
    assert main(["simulate", "--sensor", "imu", "--seed", "3", "--out", str(session)]) == 0
    assert main(["fit", str(session), "--sensor", "imu", "--out", str(cal)]) == 0
    return d, session, cal


def test_fit_writes_the_gyro_section_that_loads_back(fitted, capsys):
    d, session, path = fitted
    data = json.loads(path.read_text())
    assert data["kind"] == "imu" and set(data) >= {"accel", "gyro"}
    g = data["gyro"]
    assert g["unit"] == "deg/s" and set(g["uncertainty"]) == {"offset", "scale", "misalignment", "matrix"}
    for key, shape in (("offset", (3,)), ("scale", (3,)), ("misalignment", (3, 3)), ("matrix", (3, 3))):
        assert np.shape(g[key]) == shape and np.shape(g["uncertainty"][key]) == shape
    q = g["quality"]
    assert q["poses"] == 37 and q["motions"] == 36
    assert q["gravity_miss_deg"]["calibrated"] < 0.1 * q["gravity_miss_deg"]["raw"]
    cal = bayescal.load(path)
    assert cal.kind == "imu" and cal == bayescal.load(path)
    truth = json.loads(session.with_suffix(".truth.json").read_text())["gyro"]
    assert np.all(np.abs(cal.gyro.scale - truth["scale"]) < 4 * cal.gyro.uncertainty["scale"])
    text = cal.summary()
    assert "gravity carried from pose to pose" in text and "bias   b_x" in text


def test_apply_writes_calibrated_accel_and_gyro(fitted, tmp_path):
    d, session, path = fitted
    out = tmp_path / "calibrated.csv"
    assert main(["apply", str(path), str(session), "--out", str(out)]) == 0
    header = out.read_text().splitlines()[0]
    assert header == "ax,ay,az,gx,gy,gz"
    got = np.loadtxt(out, delimiter=",", skiprows=1)
    raw = np.loadtxt(session, delimiter=",", skiprows=1)
    cal = bayescal.load(path)
    a, g = cal.apply(raw[:, 1:4], raw[:, 4:7])
    assert np.allclose(got[:, :3], a, rtol=1e-8) and np.allclose(got[:, 3:], g, rtol=1e-8, atol=1e-9)
    still = slice(0, 4000)  # the initial still period: the calibrated rate is zero up to the noise
    assert np.all(np.abs(got[still, 3:].mean(axis=0)) < 0.01)


@pytest.mark.skipif(shutil.which("gcc") is None, reason="no C compiler")
def test_the_c_header_applies_the_gyro_as_apply_does(fitted, tmp_path):
    d, session, path = fitted
    header = tmp_path / "imu.h"
    assert main(["export", str(path), "--format", "c", "--out", str(header)]) == 0
    text = header.read_text()
    assert "bayescal_gyro_apply" in text and "bayescal_accel_apply" in text
    raw = np.loadtxt(session, delimiter=",", skiprows=1)[::50, 4:7]
    src = tmp_path / "main.c"
    src.write_text('#include <stdio.h>\n#include "imu.h"\nint main(void){float r[3],o[3];\n'
                   'while(scanf("%f %f %f",&r[0],&r[1],&r[2])==3){bayescal_gyro_apply(r,o);'
                   'printf("%.9g %.9g %.9g\\n",o[0],o[1],o[2]);}return 0;}\n')
    exe = tmp_path / "apply"
    subprocess.run(["gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-o", str(exe), str(src)], check=True,
                   cwd=tmp_path)
    run = subprocess.run([str(exe)], input="\n".join(" ".join(f"{v:.9g}" for v in r) for r in raw), text=True,
                         capture_output=True, check=True)
    c = np.array([[float(v) for v in line.split()] for line in run.stdout.splitlines()])
    ref = bayescal.load(path).gyro.apply(raw)
    assert np.max(np.abs(c - ref)) < 1e-4 * max(1.0, np.abs(ref).max())  # float32 in C
    r = subprocess.run([sys.executable, "-m", "bayescal.cli.main", "export", str(path), "--format", "ardupilot"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "exports to --format c or json" in r.stderr


def test_two_axis_motions_warn_that_the_z_scale_is_undetermined(tmp_path, capsys):
    session = tmp_path / "xy.csv"
    assert main(["simulate", "--sensor", "imu", "--axes", "xy", "--seed", "4", "--out", str(session)]) == 0
    capsys.readouterr()
    assert main(["fit", str(session), "--sensor", "imu"]) == 0
    err = capsys.readouterr().err
    assert "warning" in err and "no rotation about z between poses: the z scale is undetermined" in err


def test_the_emulator_streams_an_imu_session_with_its_truth(tmp_path):
    emu = Emulator("imu", 100, "raw", seed=2)
    truth = emu.truth_json()
    assert set(truth) >= {"accel", "gyro"} and truth["gyro"]["unit"] == "deg/s"
    text = emu.format_lines(len(emu.imu.t))
    rows = [line for line in text.splitlines() if line.startswith("Raw:")]
    assert len(rows) == len(emu.imu.t)
    path = tmp_path / "raw.csv"  # what bayescal record writes from these lines, with the device's own clock
    ints = np.array([[int(v) for v in r[4:].split(",")] for r in rows])
    table = np.column_stack([emu.imu.t, ints[:, :3] / 8192, ints[:, 3:6] / 16])
    np.savetxt(path, table, delimiter=",", fmt="%.9g", header="t,ax,ay,az,gx,gy,gz", comments="")
    r = bayescal.read_readings(path)
    from bayescal.gyro.imu import fit_imu

    cal = fit_imu(r.arrays["accel"], r.arrays["gyro"], r.time)
    g, t = cal.gyro, truth["gyro"]
    assert np.all(np.abs(g.scale - t["scale"]) < 4 * g.uncertainty["scale"] + 2e-4)  # + the 1/16 °/s quantisation
    assert np.max(np.abs(g.offset - t["offset"])) < 0.05


def test_samples_give_the_gyro_posterior_beside_the_laplace_errors(fitted, tmp_path, capsys):
    """The command's sampled gyro posterior, in the file beside the Laplace errors; --robust is refused (exit 2).
    Its statistics at 600 steps are the slow test below."""
    d, session, _ = fitted
    out = tmp_path / "post.json"
    assert main(["fit", str(session), "--sensor", "imu", "--samples", "150", "--out", str(out)]) == 0
    assert "posterior (emcee" in capsys.readouterr().out
    g = bayescal.load(out).gyro
    post = g.posterior
    assert post["sampled"] and post["steps"] == 150 and post["walkers"] == 22
    for key in ("mean", "sd", "hdi_low", "hdi_high", "ess_bulk", "r_hat"):
        assert np.shape(post["scale"][key]) == (3,) and np.all(np.isfinite(post["scale"][key])), key
    assert np.shape(g.uncertainty["scale"]) == (3,)
    assert main(["fit", str(session), "--sensor", "imu", "--samples", "150", "--robust"]) == 2


@pytest.mark.slow
def test_the_gyro_posterior_at_600_steps_is_laplace_sized_and_mixed(fitted, tmp_path, capsys):
    d, session, _ = fitted
    out = tmp_path / "post.json"
    assert main(["fit", str(session), "--sensor", "imu", "--samples", "600", "--out", str(out)]) == 0
    g = bayescal.load(out).gyro
    post = g.posterior
    assert post["sampled"] and post["steps"] == 600 and post["walkers"] == 22
    ratio = np.asarray(post["scale"]["sd"]) / g.uncertainty["scale"]
    assert np.all((0.75 < ratio) & (ratio < 1.33)), ratio  # a near-Gaussian posterior: Laplace holds
    assert np.all(np.asarray(post["scale"]["ess_bulk"]) > 200) and np.all(np.asarray(post["scale"]["r_hat"]) < 1.05)
    lo, hi = np.asarray(post["scale"]["hdi_low"]), np.asarray(post["scale"]["hdi_high"])
    assert np.all((lo < g.scale) & (g.scale < hi))


def test_sensor_all_adds_the_magnetometer_through_the_pair_fit(tmp_path, capsys):
    session, path = tmp_path / "all.csv", tmp_path / "all.json"
    assert main(["simulate", "--sensor", "all", "--seed", "5", "--out", str(session)]) == 0
    assert main(["fit", str(session), "--sensor", "all", "--out", str(path)]) == 0
    assert "alignment magnetometer -> accelerometer" in capsys.readouterr().out
    cal = bayescal.load(path)
    truth = json.loads(session.with_suffix(".truth.json").read_text())
    assert cal.kind == "imu" and cal.pair is not None and cal == bayescal.load(path)
    assert abs(cal.pair.alignment.angle_deg - 3.0) < 0.1 and abs(cal.pair.alignment.dip_deg - 60.0) < 0.1
    assert np.all(np.abs(cal.gyro.scale - truth["gyro"]["scale"]) < 4 * cal.gyro.uncertainty["scale"])
    out = tmp_path / "calibrated.csv"
    assert main(["apply", str(path), str(session), "--out", str(out)]) == 0
    assert out.read_text().splitlines()[0] == "ax,ay,az,gx,gy,gz,mx,my,mz"
    got = np.loadtxt(out, delimiter=",", skiprows=1)
    static = slice(*truth["intervals"][0])
    a, m = got[static, :3].mean(axis=0), got[static, 6:].mean(axis=0)
    dip = np.degrees(np.arcsin(-(a @ m) / (np.linalg.norm(a) * np.linalg.norm(m))))
    assert abs(dip - 60.0) < 0.5  # the magnetometer in the accelerometer frame: the dip is right
    header = tmp_path / "all.h"
    assert main(["export", str(path), "--format", "c", "--out", str(header)]) == 0
    text = header.read_text()
    assert all(f"bayescal_{s}_apply" in text for s in ("accel", "gyro", "mag")) and "bayescal_heading_deg" in text
    if shutil.which("gcc"):
        src = tmp_path / "use.c"
        src.write_text('#include "all.h"\nint main(void){float r[3]={0,0,1},o[3];bayescal_gyro_apply(r,o);'
                       'return bayescal_heading_deg(r,r) > 0.0f ? 0 : 0;}\n')
        subprocess.run(["gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-fsyntax-only", str(src)], check=True,
                       cwd=tmp_path)
