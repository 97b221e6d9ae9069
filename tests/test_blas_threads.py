"""One BLAS thread inside a fit, the user's thread count back after it, with nested and overlapping fits."""

import threading

import numpy as np
import pytest

threadpoolctl = pytest.importorskip("threadpoolctl")

from bayescal.blas_threads import FROM_ROWS, one_blas_thread, with_one_blas_thread  # noqa: E402


def _blas_threads() -> set:
    return {d["num_threads"] for d in threadpoolctl.threadpool_info() if d["user_api"] == "blas"}


@pytest.fixture
def three_threads():
    """numpy's BLAS at three threads (whatever the machine's default), so that putting it back is seen."""
    if not _blas_threads():
        pytest.skip("numpy has no BLAS that threadpoolctl controls")
    before = max(_blas_threads())
    _set_in_a_passing_thread(3)
    assert _blas_threads() == {3}
    yield
    _set_in_a_passing_thread(before)


def _set_in_a_passing_thread(n: int) -> None:
    """The count set by a thread that then ends: threadpoolctl (3.8) gives OpenBLAS's control to the thread that
    sets it until that thread's limits end or it does; set from this test's thread, the fits' limits would do
    nothing."""
    t = threading.Thread(target=lambda: threadpoolctl.threadpool_limits(limits=n, user_api="blas"))
    t.start()
    t.join()


def test_nested_uses_keep_one_thread_until_the_outer_one_ends(three_threads):
    with one_blas_thread():
        assert _blas_threads() == {1}
        with one_blas_thread():
            assert _blas_threads() == {1}
        assert _blas_threads() == {1}
    assert _blas_threads() == {3}


def test_a_fit_on_another_thread_leaves_the_count_alone(three_threads):
    # another thread's fit starts inside the main thread's and ends after it: the count ends as it began (two
    # limits put back out of order would leave it at one)
    inside, main_done = threading.Event(), threading.Event()
    seen = {}

    def other():
        with one_blas_thread():
            inside.set()
            main_done.wait(5)
            seen["other thread, main done"] = _blas_threads()

    t = threading.Thread(target=other)
    with one_blas_thread():
        t.start()
        inside.wait(5)
        seen["main, other inside"] = _blas_threads()
    main_done.set()
    t.join(10)
    assert seen == {"main, other inside": {1}, "other thread, main done": {3}}
    assert _blas_threads() == {3}


def test_an_exception_inside_restores_the_count(three_threads):
    @with_one_blas_thread
    def fails(readings):
        assert _blas_threads() == {1}
        raise ValueError("inside")

    with pytest.raises(ValueError, match="inside"):
        fails(np.zeros((FROM_ROWS, 3)))  # as many readings as limit
    assert _blas_threads() == {3}


def test_fit_runs_on_one_thread_and_gives_it_back(three_threads, monkeypatch):
    """``sensor.fit`` (which bayescal.fit, the CLI and the pair, pooled and live fits call) limits from FROM_ROWS
    readings on, and leaves a smaller session's threads alone."""
    import bayescal
    from bayescal import blas_threads
    from bayescal.fitting import sensor

    seen, real = [], sensor.clean

    def recorded(*args, **kwargs):  # the real cleaning, with the thread count the fit ran under kept
        seen.append(_blas_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(sensor, "clean", recorded)
    r = bayescal.simulate.simulate("accel", n=400, noise=0.01, seed=2).readings
    bayescal.fit(r, sensor="accel")  # 400 < FROM_ROWS: not limited
    monkeypatch.setattr(blas_threads, "FROM_ROWS", 100)
    cal = bayescal.fit(r, sensor="accel")
    assert seen == [{3}, {1}]
    assert np.all(np.isfinite(cal.offset))
    assert _blas_threads() == {3}
