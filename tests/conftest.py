import signal

import jax

# A test run started as a shell's background job (`make test &`, nohup) inherits SIGINT ignored, and so would
# every `bayescal record/emulate/view` the tests start and stop with SIGINT, as a user does with Ctrl-C.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

# Hypothesis: with CI=true every run draws the same examples (derandomised); locally a fresh draw each run.
try:
    import os

    from hypothesis import settings

    settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
    if os.environ.get("CI", "").lower() == "true":
        settings.load_profile("ci")
except ImportError:  # pragma: no cover - hypothesis comes with the test extra
    pass
