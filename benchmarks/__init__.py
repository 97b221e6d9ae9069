"""bayescal benchmarks: accuracy against the truth and the Cramér–Rao bound, interval coverage, speed, real data.

``python -m benchmarks.run [--quick]`` (``make bench`` / ``make bench-quick``) runs them all and
rewrites ``benchmarks/RESULTS.md`` and the figures beside it. Each module has ``run(config)``
returning plain data and ``markdown(result)`` rendering it, so the test suite can run the same
code on a tiny grid (``tests/test_benchmarks.py``).
"""
