"""How the v1 golden files were written: run with bayescal 0.1.0 (commit 6589d1a, before the layout change); kept for the record, not run by the tests."""
import json
import pathlib
import tempfile

import numpy as np
from bayescal.simulate import simulate
from bayescal.simulate_pair import simulate_pair

from bayescal.calibration import Calibration
from bayescal.cli import main

G = pathlib.Path("tests/golden"); tmp = pathlib.Path(tempfile.mkdtemp())
expected = {}
probe = np.random.default_rng(7).normal(size=(16, 3)) * 0.8 + 0.3
s = simulate(n=600, sensor="accel", seed=3); s.to_csv(tmp / "a.csv") if hasattr(s, "to_csv") else np.savetxt(tmp/"a.csv", s.readings, delimiter=",", header="x,y,z", comments="")
assert main(["fit", str(tmp / "a.csv"), "--sensor", "accel", "--out", str(G / "v1_accel.json")]) == 0
m = simulate(n=800, sensor="mag", seed=4); np.savetxt(tmp/"m.csv", m.readings, delimiter=",", header="x,y,z", comments="")
assert main(["fit", str(tmp / "m.csv"), "--sensor", "mag", "--model", "symmetric", "--samples", "400", "--out", str(G / "v1_mag_posterior.json")]) == 0
p = simulate_pair(seed=31, pauses=12, rotation_deg=2.0); p.to_csv(tmp / "pair.csv")
assert main(["fit", str(tmp / "pair.csv"), "--sensor", "both", "--lat", "48.1", "--lon", "11.6", "--alt", "520", "--date", "2026-03-01", "--out", str(G / "v1_pair.json")]) == 0
for name in ("v1_accel", "v1_mag_posterior", "v1_pair"):
    cal = Calibration.load(G / f"{name}.json")
    e = {"apply": cal.apply(probe * cal.field + cal.offset).tolist()}
    if name == "v1_pair":
        acc = p.accel[:50]; mag = p.mag[:50]
        e["heading"] = cal.heading(acc, mag).tolist()
        e["heading_magnetic"] = cal.heading(acc, mag, declination_deg=0.0).tolist()
        np.savetxt(G / "v1_pair_probe.csv", np.column_stack([acc, mag]), delimiter=",", header="ax,ay,az,mx,my,mz", comments="")
    expected[name] = e
json.dump({"probe": probe.tolist(), "expected": expected}, open(G / "v1_expected.json", "w"), indent=1)
print("ok")
