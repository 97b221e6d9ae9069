"""The cyclic collector paused over a block (bayescal.collector), and fit_many's use of it."""

from __future__ import annotations

import gc
import threading

import numpy as np
import pytest

from bayescal import collector, fit_many
from bayescal.sim import sensor as sim


@pytest.fixture(autouse=True)
def _collector_on():
    was = gc.isenabled()
    gc.enable()
    yield
    (gc.enable if was else gc.disable)()


def test_paused_turns_it_off_inside_and_back_after_even_where_the_block_raises():
    with collector.paused():
        assert not gc.isenabled()
    assert gc.isenabled()
    with pytest.raises(ValueError):
        with collector.paused():
            raise ValueError("inside")
    assert gc.isenabled()
    gc.disable()
    with collector.paused():
        pass
    assert not gc.isenabled()  # it was off: it stays off


def test_blocks_on_two_threads_keep_it_off_until_the_last_one_ends():
    a_in, b_in, a_out = threading.Event(), threading.Event(), threading.Event()
    seen = {}

    def a():
        with collector.paused():
            a_in.set()
            b_in.wait(5)
        a_out.set()

    def b():
        a_in.wait(5)
        with collector.paused():
            b_in.set()
            a_out.wait(5)
            seen["after a ended"] = gc.isenabled()

    threads = [threading.Thread(target=a), threading.Thread(target=b)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert seen == {"after a ended": False}
    assert gc.isenabled()


class _Probe:
    """An (n, 3) session that records whether the collector was on when fit_many read it."""

    def __init__(self, r):
        self.r, self.seen = r, []

    def __array__(self, dtype=None, copy=None):
        self.seen.append(gc.isenabled())
        return np.asarray(self.r, dtype=dtype)


def _sessions(k=6):
    return [sim.simulate("accel", n=250, noise=0.01, seed=500 + i, noise_in="raw").readings for i in range(k)]


def test_fit_many_runs_with_the_collector_off_and_a_tray_leaves_nothing_for_it():
    """fit_many reads its sessions with the collector off, and leaves it on after. Pausing holds no memory back:
    the tray's objects are freed by reference counting. A session that fails to clean kept its exception, whose
    traceback kept the frames (the pipeline's prepared sessions among their locals) in a cycle: 10 788 objects for
    the collector after a tray of 1 000 with two bad sessions."""
    good = _sessions()
    short, still = good[0][:5], np.random.default_rng(0).normal(size=(250, 3)) * 0.01 + [0, 0, 1]
    sessions = good[:3] + [short, "no such file.csv", np.full((250, 3), np.nan), still] + good[3:]
    probe = _Probe(good[0])
    first = fit_many([probe] + sessions, sensor="accel")  # compiled: what jax makes on its first calls is not the tray's
    assert probe.seen and not any(probe.seen) and gc.isenabled() and first[0].error is None
    del first
    gc.collect()
    gc.disable()  # the garbage stays for the count below
    rows = fit_many([probe] + sessions, sensor="accel")
    errors = [r.error for r in rows[1:]]
    del rows
    assert gc.collect() == 0
    assert errors[3].startswith("4: only 5 usable readings") and errors[4].startswith("no such file.csv")
    assert "NaN" in errors[5]
