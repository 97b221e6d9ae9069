"""The 10 000-row ``bayescal fit`` command's start-up measures, one at a time (issue 16, round 19).

Each variant is the command as it ships less one measure, timed in turns with the command itself and with the
``python -c "import jax, optimistix"`` floor, in fresh processes sharing one filled cache folder:

- ``no exit freeze``: ``main()`` through ``python -c``, not the script's ``entry`` (``gc.freeze`` before the exit);
- ``no paused collector``: ``entry`` with :func:`bayescal.cli.startup.collector_paused` made a no-op;
- ``no preload``: the script with the cache's manifests removed before each run (:func:`bayescal.runtime.preload`
  then finds none; the run writes its own again).

Printed: each variant's median and best, and the median of its paired differences from the command::

    .venv/bin/python -m benchmarks.startup [--pairs 15]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .speed import _cli

FLOOR = [sys.executable, "-c", "import jax, optimistix"]
NO_FREEZE = [sys.executable, "-c", "import sys; from bayescal.cli.main import main; sys.exit(main())"]
NO_PAUSE = [sys.executable, "-c", "import contextlib, bayescal.cli.startup as s; s.collector_paused = "
            "contextlib.nullcontext; from bayescal.cli.main import entry; entry()"]


def _seconds(cmd, env, before=None) -> float:
    if before is not None:
        before()
    t = time.perf_counter()
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    seconds = time.perf_counter() - t
    if out.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)[:100]} exited {out.returncode}: {out.stderr.strip()[-300:]}")
    return seconds


def run(pairs: int) -> dict:
    from bayescal.sim import sensor as simulate

    with tempfile.TemporaryDirectory(prefix="bayescal-startup-") as tmp:
        tmp = Path(tmp)
        data = simulate.simulate("accel", n=10_000, noise=0.01, seed=5).to_csv(tmp / "acc.csv")
        env = {**os.environ, "BAYESCAL_CACHE_DIR": str(tmp / "cache")}
        args = ["fit", str(data), "--out", str(tmp / "cal.json")]
        shipped = _cli() + args
        manifests = tmp / "cache" / "traced" / "manifests"

        def drop_manifests():
            shutil.rmtree(manifests, ignore_errors=True)

        variants = {"floor": (FLOOR, None), "command": (shipped, None), "no exit freeze": (NO_FREEZE + args, None),
                    "no paused collector": (NO_PAUSE + args, None), "no preload": (shipped, drop_manifests)}
        _seconds(shipped, env)  # compiles and saves, writes the manifest
        times = {name: [] for name in variants}
        for _ in range(max(pairs, 1)):
            for name, (cmd, before) in variants.items():
                times[name].append(_seconds(cmd, env, before))
    command = times["command"]
    return {name: {"median": statistics.median(ts), "best": min(ts),
                   "paired_minus_command": statistics.median(t - c for t, c in zip(ts, command))}
            for name, ts in times.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.startup", description=__doc__.splitlines()[0])
    p.add_argument("--pairs", type=int, default=15, help="turns of every variant (default 15)")
    out = run(p.parse_args(argv).pairs)
    for name, f in out.items():
        print(f"{name:22s} median {f['median']:.3f} s  best {f['best']:.3f} s  "
              f"paired median minus the command {f['paired_minus_command']:+.3f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
