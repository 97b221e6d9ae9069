"""``fit-many --pool`` (bayescal.fleet.pool): a population prior learned from a simulated lot.

The lot (bayescal.sim.lot, seed 0): 28 accelerometers turned fully, 12 only through a cap (z > 0.3) and
one defective board (x offset 12 offset sd from the lot mean); offset sd 60 counts, scale sd 0.4 %,
misalignment sd 0.003 rad, 500 readings each with 0.5 % noise.
"""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from bayescal import fit
from bayescal.cli.main import main
from bayescal.fleet.pool import MIN_BOARDS, fit_pooled, load_population
from bayescal.fleet.table_columns import POOL_COLUMNS
from bayescal.fleet.tray import fit_many, table
from bayescal.sim.lot import simulate_lot
from bayescal.sim.sensor import simulate

AXES = "xyz"


@pytest.fixture(scope="module")
def lot():
    boards = simulate_lot(seed=0)
    rows, pops = fit_pooled([b.readings for b in boards], sensor="accel", ids=[b.id for b in boards])
    plain = table(fit_many([b.readings for b in boards], sensor="accel"))
    return boards, rows, pops, plain


def _vec(row, prefix):
    return np.array([row[f"{prefix}{a}"] for a in AXES], dtype=float)


def test_pooling_cuts_the_cap_boards_offset_error_and_their_intervals_still_cover(lot):
    boards, rows, _, plain = lot
    caps = [(b, r, p) for b, r, p in zip(boards, rows, plain) if b.coverage == "cap"]
    assert len(caps) == 12
    err = {k: [] for k in ("pooled", "alone", "plain")}
    covered = []
    for b, r, p in caps:
        err["pooled"].append(_vec(r, "offset_") - b.truth["offset"])
        err["alone"].append(_vec(r, "unpooled_offset_") - b.truth["offset"])
        err["plain"].append(_vec(p, "offset_") - b.truth["offset"])
        # 95 % intervals of every free parameter: offsets, scales and the three misalignment angles
        covered += list(np.abs(err["pooled"][-1]) <= 1.96 * _vec(r, "sd_offset_"))
        covered += list(np.abs(_vec(r, "scale_") - b.truth["scale"]) <= 1.96 * _vec(r, "sd_scale_"))
        for i, j in ((1, 0), (2, 0), (2, 1)):
            name = f"{AXES[i]}{AXES[j]}"
            covered.append(abs(r[f"misalignment_{name}"] - b.truth["misalignment"][i, j])
                           <= 1.96 * r[f"sd_misalignment_{name}"])
    rmse = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in err.items()}
    assert rmse["pooled"] <= 0.7 * rmse["plain"], rmse  # the figure: against plain fit-many
    assert rmse["pooled"] <= 0.7 * rmse["alone"], rmse  # and against bayescal.fit's default, board alone
    assert np.mean(covered) >= 0.90, np.mean(covered)  # 108 intervals


def test_the_population_spread_is_the_lots(lot):
    _, _, pops, _ = lot
    assert len(pops) == 1
    pop = pops[0]
    sd = np.array(pop["offset"]["sd"])
    assert np.all(np.abs(sd / 60.0 - 1) < 0.3), sd
    assert np.all(np.abs(np.array(pop["scale"]["sd"]) / (16384 * 0.004) - 1) < 0.4), pop["scale"]["sd"]
    assert pop["boards"] == 40 and len(pop["ids"]) == 40 and pop["excluded"] == ["b040"]
    assert np.shape(pop["misalignment"]["mean"]) == (3, 3) and np.all(np.array(pop["offset"]["uncertainty"]["sd"]) > 0)
    cov = np.array(pop["coordinates"]["cov"])
    assert cov.shape == (9, 9) and np.all(np.linalg.eigvalsh(cov) > 0)


def test_the_defective_board_is_the_only_outlier_and_keeps_its_own_fit(lot):
    boards, rows, _, _ = lot
    flagged = [r["id"] for r in rows if r["outlier"]]
    assert flagged == [b.id for b in boards if b.defective] == ["b040"]
    bad = rows[-1]
    assert "x-offset" in bad["outlier_reason"] and "population sd from the lot mean" in bad["outlier_reason"]
    assert bad["offset_x"] == bad["unpooled_offset_x"] and bad["shrinkage"] == 0.0
    full = [r["shrinkage"] for b, r in zip(boards, rows) if b.coverage == "full" and not b.defective]
    cap = [r["shrinkage"] for b, r in zip(boards, rows) if b.coverage == "cap"]
    assert max(full) < min(cap)  # the cap boards borrow more from the lot


@pytest.mark.slow  # a statistic: the new cap boards' offset errors with and without the lot's prior (CI runs it: make test-slow)
def test_prior_from_helps_new_cap_boards_of_the_same_lot(lot, tmp_path):
    _, _, pops, _ = lot
    path = tmp_path / "pop.json"
    path.write_text(json.dumps(pops[0]))
    pop = load_population(path, "accel", None, 1.0)
    from bayescal.fleet.pool import prior_of

    new = simulate_lot(seed=0, full=0, cap=6, defective=0, first=100)
    alone, pooled = [], []
    for b in new:
        alone.append(fit(b.readings).offset - b.truth["offset"])
        cal = fit(b.readings, prior=prior_of(pop))
        pooled.append(cal.offset - b.truth["offset"])
        assert cal.objective["prior"]["population"]["boards"] == 40
    assert np.sqrt(np.mean(np.square(pooled))) < 0.7 * np.sqrt(np.mean(np.square(alone)))
    # the posterior samples the same prior (and its diagonal comparison model takes the population's marginal)
    sampled = fit(new[0].readings, prior=prior_of(pop), samples=400)
    assert sampled.posterior["prior"]["population"]["boards"] == 40
    assert "the population of 40 boards" in sampled.summary()
    assert np.all(np.abs(np.asarray(sampled.posterior["offset"]["mean"]) - new[0].truth["offset"])
                  < 4 * np.asarray(sampled.posterior["offset"]["sd"]))


def _write_tray(folder, boards):
    folder.mkdir()
    for b in boards:
        np.savetxt(folder / f"{b.id}.csv", b.readings, delimiter=",", header="ax,ay,az", comments="", fmt="%.3f")


def _read(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def small_tray(tmp_path_factory):
    root = tmp_path_factory.mktemp("pool")
    _write_tray(root / "tray", simulate_lot(seed=3, full=8, cap=3, defective=1))
    return root


def test_the_command_pools_and_writes_the_population_and_prior_from_uses_it(small_tray, tmp_path, capsys):
    out, pop = tmp_path / "t.csv", tmp_path / "pop.json"
    code = main(["fit-many", str(small_tray / "tray"), "--pool", "--population", str(pop), "--out", str(out),
                 "--workers", "1", "--no-progress"])
    assert code == 0
    err = capsys.readouterr().err
    assert "12 files" in err and "11 pooled" in err and "1 outlier" in err and "b011" in err
    rows = _read(out)
    assert list(rows[0]) == list(POOL_COLUMNS)
    assert [r["outlier"] for r in rows].count("True") == 1 and rows[-1]["outlier"] == "True"
    data = json.loads(pop.read_text())
    assert data["format"] == "bayescal.population" and data["boards"] == 11 and data["date"]
    # a new cap board of the same lot, through the command
    new = simulate_lot(seed=3, full=0, cap=1, defective=0, first=100)[0]
    board = tmp_path / "new.csv"
    np.savetxt(board, new.readings, delimiter=",", header="ax,ay,az", comments="", fmt="%.3f")
    cal_path = tmp_path / "new.json"
    assert main(["fit", str(board), "--prior-from", str(pop), "--out", str(cal_path)]) == 0
    assert "under the population prior of 11 boards" in capsys.readouterr().out
    saved = json.loads(cal_path.read_text())
    assert saved["objective"]["prior"]["population"]["source"] == str(pop)
    assert saved["objective"]["prior"]["population"]["boards"] == 11
    # fit-many does not take its own pooled table for a session when run again in the folder
    out.rename(small_tray / "tray" / "results.csv")
    assert main(["fit-many", str(small_tray / "tray"), "--pool", "--out", str(tmp_path / "again.csv"),
                 "--workers", "1", "--no-progress"]) == 0
    assert "12 files" in capsys.readouterr().err
    (small_tray / "tray" / "results.csv").unlink()


def test_pool_through_a_local_dask_cluster_gives_the_same_table(small_tray, tmp_path, capsys):
    distributed = pytest.importorskip("distributed")
    here, there = tmp_path / "here.csv", tmp_path / "dask.csv"
    assert main(["fit-many", str(small_tray / "tray"), "--pool", "--out", str(here), "--workers", "1",
                 "--no-progress"]) == 0
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, protocol="tcp",
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        code = main(["fit-many", str(small_tray / "tray"), "--pool", "--out", str(there), "--scheduler",
                     cluster.scheduler_address, "--batch-files", "5", "--no-progress"])
    assert code == 0
    capsys.readouterr()
    a, b = _read(here), _read(there)
    assert [r["id"] for r in a] == [r["id"] for r in b]
    for ra, rb in zip(a, b):
        for key in POOL_COLUMNS:
            va, vb = ra[key], rb[key]
            try:
                assert math.isclose(float(va), float(vb), rel_tol=1e-9, abs_tol=1e-12), (ra["id"], key, va, vb)
            except ValueError:
                assert va == vb, (ra["id"], key)


def test_too_few_boards_refuse_to_pool(tmp_path, capsys):
    _write_tray(tmp_path / "tray", simulate_lot(seed=1, full=MIN_BOARDS - 3, cap=2, defective=0))
    out = tmp_path / "t.csv"
    code = main(["fit-many", str(tmp_path / "tray"), "--pool", "--out", str(out), "--workers", "1", "--no-progress"])
    assert code == 2 and not out.exists()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) <= 2 and "too few boards to pool: 7 accel (triangular)" in err[0] and "at least 8" in err[0]


def test_mixed_sensors_are_pooled_separately(small_tray, tmp_path, capsys):
    tray = tmp_path / "mixed"
    tray.mkdir()
    for f in (small_tray / "tray").iterdir():
        (tray / f.name).write_bytes(f.read_bytes())
    for k in range(3):
        s = simulate("mag", n=400, seed=k)
        np.savetxt(tray / f"mag{k}.csv", s.readings, delimiter=",", header="mx,my,mz", comments="", fmt="%.3f")
    out = tmp_path / "t.csv"
    assert main(["fit-many", str(tray), "--pool", "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    rows = {r["id"].rsplit("/", 1)[-1]: r for r in _read(out)}
    for k in range(3):
        r = rows[f"mag{k}.csv"]
        assert r["sensor"] == "mag" and r["outlier"] == "False"
        assert r["outlier_reason"] == f"not pooled: fewer than {MIN_BOARDS} mag boards in the symmetric gauge"
        assert r["offset_x"] == r["unpooled_offset_x"]
    assert "11 pooled" in capsys.readouterr().err


@pytest.fixture(scope="module")
def small_population(small_tray):
    pop = small_tray / "pop.json"
    assert main(["fit-many", str(small_tray / "tray"), "--pool", "--population", str(pop), "--out",
                 str(small_tray / "t.csv"), "--workers", "1", "--no-progress"]) == 0
    return small_tray, pop


@pytest.mark.parametrize("args, message", [
    (["--sensor", "mag"], "the population file holds accel (triangular), not mag"),
    (["--field", "9.81"], "the population was learned with field 1, not 9.81"),
    (["--prior", "PRIOR"], "give --prior or --prior-from, not both"),
])
def test_prior_from_says_what_does_not_match(small_population, tmp_path, capsys, args, message):
    small_tray, pop = small_population
    prior = tmp_path / "p.toml"
    prior.write_text("scale_sd = 0.1\n")
    board = small_tray / "tray" / "b000.csv"
    out = tmp_path / "c.json"
    args = [str(prior) if a == "PRIOR" else a for a in args]
    capsys.readouterr()
    assert main(["fit", str(board), "--prior-from", str(pop), "--out", str(out), *args]) == 2
    assert message in capsys.readouterr().err and not out.exists()


def test_population_needs_pool(small_tray, tmp_path, capsys):
    assert main(["fit-many", str(small_tray / "tray"), "--population", str(tmp_path / "p.json")]) == 2
    assert "--population needs --pool" in capsys.readouterr().err and not (tmp_path / "p.json").exists()


def test_not_a_population_file(tmp_path, capsys):
    bad = tmp_path / "pop.json"
    bad.write_text('{"format": "bayescal.calibration"}')
    board = tmp_path / "b.csv"
    np.savetxt(board, simulate("accel", n=300).readings, delimiter=",", header="ax,ay,az", comments="")
    assert main(["fit", str(board), "--prior-from", str(bad)]) == 2
    assert "not a population file" in capsys.readouterr().err
