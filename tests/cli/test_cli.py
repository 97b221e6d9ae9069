"""The fit / apply / simulate command line through main([...])."""

import json

import numpy as np
import pytest

from bayescal.cli.main import main
from bayescal.sim.sensor import simulate


@pytest.fixture(scope="module")
def accel_csv(tmp_path_factory):
    p = tmp_path_factory.mktemp("s") / "accel.csv"
    simulate("accel", n=600, noise=0.01, seed=21).to_csv(p)
    return p


def test_fit_prints_table_and_writes_calibration(accel_csv, tmp_path, capsys):
    out = tmp_path / "cal.json"
    assert main(["fit", str(accel_csv), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    for word in ("offset b_x", "scale  k_z", "misalign M_zy", "residual", "converged: yes"):
        assert word in text
    cal = json.loads(out.read_text())
    assert cal["format"] == "bayescal.calibration" and cal["version"] == 2 and cal["kind"] == "sensor"
    assert cal["sensor"] == "accel" and cal["model"] == "triangular"
    assert cal["field"]["magnitude"] == 1.0
    assert np.shape(cal["uncertainty"]["offset"]) == (3,)
    assert np.shape(cal["uncertainty"]["misalignment"]) == (3, 3)
    assert cal["uncertainty"]["misalignment"][0][1] == 0
    assert cal["quality"]["residual_percent"] < cal["quality"]["residual_percent_raw"]
    truth = json.loads(accel_csv.with_suffix(".truth.json").read_text())
    assert np.allclose(cal["offset"], truth["offset"], atol=4 * np.max(cal["uncertainty"]["offset"]))


def test_fit_json_to_stdout(accel_csv, capsys):
    assert main(["fit", str(accel_csv), "--json", "--model", "diagonal", "--field", "9.81"]) == 0
    cal = json.loads(capsys.readouterr().out)
    assert cal["model"] == "diagonal" and cal["field"]["magnitude"] == 9.81
    assert cal["misalignment"] == [[1, 0, 0], [0, 1, 0], [0, 0, 1]]


def test_apply_round_trip(accel_csv, tmp_path, capsys):
    cal = tmp_path / "cal.json"
    assert main(["fit", str(accel_csv), "--out", str(cal)]) == 0
    out = tmp_path / "calibrated.csv"
    assert main(["apply", str(cal), str(accel_csv), "--out", str(out)]) == 0
    lines = out.read_text().splitlines()
    assert lines[0] == "ax,ay,az"
    c = np.loadtxt(out, delimiter=",", skiprows=1)
    assert c.shape == (600, 3)
    assert abs(np.mean(np.linalg.norm(c, axis=1)) - 1) < 0.002


def test_simulate_command(tmp_path, capsys):
    out = tmp_path / "m.csv"
    assert main(["simulate", "--sensor", "mag", "--n", "300", "--coverage", "band", "--out", str(out)]) == 0
    assert out.with_suffix(".truth.json").exists()
    assert np.loadtxt(out, delimiter=",", skiprows=1).shape == (300, 3)


def test_cap_session_does_not_converge_and_names_parameters(tmp_path, capsys):
    p = tmp_path / "cap.csv"
    simulate("mag", n=1000, coverage="cap", seed=3).to_csv(p)
    assert main(["fit", str(p), "--residual", "radial"]) == 1  # the radial least squares runs off
    captured = capsys.readouterr()
    assert "did not converge" in captured.err and "z-offset" in captured.err
    assert main(["fit", str(p)]) == 0  # the default holds what the cap leaves open with the prior, and says so
    captured = capsys.readouterr()
    assert captured.out.startswith("verdict: limited") and "coverage" in captured.out
    assert "Traceback" not in captured.err


@pytest.mark.parametrize("argv,message", [
    (["fit", "missing.csv"], "missing.csv: no such file"),
    (["fit", "{accel}", "--sensor", "gyro"], "unknown --sensor 'gyro'"),
    (["fit", "{accel}", "--model", "cubic"], "unknown --model 'cubic'"),
    (["fit", "{accel}", "--columns", "0,1"], "--columns needs three columns"),
    (["fit", "{accel}", "--field", "-1"], "field must be a positive number"),
    (["fit", "{accel}", "--out", "/no/such/folder/cal.json"], "output folder does not exist"),
    (["apply", "{accel}", "{accel}"], "not valid JSON"),
])
def test_bad_input_exit_2_one_line(argv, message, accel_csv, capsys):
    argv = [a.replace("{accel}", str(accel_csv)) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err


def test_short_file_plane_and_stuck(tmp_path, capsys):
    short = tmp_path / "short.csv"
    short.write_text("x,y,z\n" + "1,2,3\n4,5,7\n" * 3)
    assert main(["fit", str(short)]) == 2
    assert "at least 10" in capsys.readouterr().err
    flat = tmp_path / "flat.csv"
    t = np.linspace(0, 2 * np.pi, 200)
    np.savetxt(flat, np.c_[np.cos(t), np.sin(t), np.zeros_like(t)], delimiter=",", header="x,y,z", comments="")
    assert main(["fit", str(flat)]) == 2
    assert "rotate the sensor about a second axis" in capsys.readouterr().err
    stuck = tmp_path / "stuck.csv"
    np.savetxt(stuck, np.ones((50, 3)), delimiter=",", header="x,y,z", comments="")
    assert main(["fit", str(stuck)]) == 1  # no calibration can be made: exit 1
    assert "stuck" in capsys.readouterr().err


def test_usage_error_exit_2(capsys):
    with pytest.raises(SystemExit) as e:
        main(["fit"])
    assert e.value.code == 2


def test_simulate_paired_session(tmp_path, capsys):
    out = tmp_path / "pair.csv"
    assert main(["simulate", "--sensor", "both", "--n", "200", "--out", str(out)]) == 0
    assert out.read_text().splitlines()[0] == "ax,ay,az,mx,my,mz"
    timed = tmp_path / "timed.csv"
    assert main(["simulate", "--sensor", "both", "--pauses", "12", "--out", str(timed)]) == 0
    assert timed.read_text().splitlines()[0] == "t,ax,ay,az,mx,my,mz"
    assert main(["simulate", "--sensor", "mag", "--pauses", "12", "--out", str(timed)]) == 2
    assert "--pauses needs --sensor both" in capsys.readouterr().err


def test_the_command_exits_with_mains_code_after_freezing_the_heap(accel_csv, tmp_path, monkeypatch, capsys):
    """``bayescal`` (the script, ``python -m bayescal.cli.main``) is ``entry``: main's exit code, and ``gc.freeze`` first,
    so that the interpreter's exit skips collecting what the imports made; an exit of argparse's own is left as it is."""
    import gc
    import tomllib
    from pathlib import Path

    from bayescal.cli import main as cli_main

    scripts = tomllib.loads((Path(__file__).parents[2] / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["bayescal"] == "bayescal.cli.main:entry"
    frozen = []
    monkeypatch.setattr(gc, "freeze", lambda: frozen.append(True))
    out = tmp_path / "cal.json"
    for argv, code in ((["fit", str(accel_csv), "--out", str(out)], 0), (["fit", str(tmp_path / "missing.csv")], 2)):
        with pytest.raises(SystemExit) as e:
            cli_main.entry(argv)
        assert e.value.code == code
    assert len(frozen) == 2 and json.loads(out.read_text())["format"] == "bayescal.calibration"
    with pytest.raises(SystemExit) as e:
        cli_main.entry(["--help"])
    assert e.value.code == 0 and len(frozen) == 2
    capsys.readouterr()


def test_the_fits_imports_run_without_the_collector_and_leave_it_as_it_was(accel_csv, capsys):
    """``collector_paused`` turns the cyclic collector off inside (even where it raises) and back to what it was
    after; a fit through ``main`` leaves it on."""
    import gc

    from bayescal.cli.startup import collector_paused

    assert gc.isenabled()
    with collector_paused():
        assert not gc.isenabled()
    assert gc.isenabled()
    with pytest.raises(ValueError):
        with collector_paused():
            raise ValueError("inside")
    assert gc.isenabled()
    gc.disable()
    try:
        with collector_paused():
            pass
        assert not gc.isenabled()  # it was off: it stays off
    finally:
        gc.enable()
    assert main(["fit", str(accel_csv), "--json"]) == 0 and gc.isenabled()
    capsys.readouterr()


_IMPORT_PROBE = """
import gc, importlib.abc, os, sys

class Probe(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "jax":  # the first heavy import: say whether the collector runs, and stop there
            sys.stdout.write("collector enabled: %s\\n" % gc.isenabled())
            sys.stdout.flush()
            os._exit(0)
        return None

sys.meta_path.insert(0, Probe())
from bayescal.cli.main import main
main(sys.argv[1:])
"""


@pytest.mark.parametrize("sensor", ["accel", "both", "imu"])
def test_every_fit_command_imports_jax_with_the_collector_paused(sensor, tmp_path):
    """The single sensor's, the pair's and the IMU's fit each import jax (and what follows it) with the cyclic
    collector off (:func:`bayescal.cli.startup.collector_paused`): a fresh process, stopped at that import."""
    import subprocess
    import sys

    session = tmp_path / "s.csv"
    assert main(["simulate", "--sensor", sensor, "--seed", "2", "--out", str(session)]) == 0
    done = subprocess.run([sys.executable, "-c", _IMPORT_PROBE, "fit", str(session), "--sensor", sensor],
                          capture_output=True, text=True, timeout=120)
    assert done.stdout.strip() == "collector enabled: False", done.stdout + done.stderr
