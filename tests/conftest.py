"""Test settings: the hypothesis profile of the fuzz suite (tests/test_fuzz.py).

``DDN_RL_FUZZ_EXAMPLES`` sets the number of generated cases per fuzz test (default 300: the whole fuzz
suite then runs in about a minute on the shared 2-core machine); ``DDN_RL_FUZZ_EXAMPLES=2000`` for a long
run. ``DDN_RL_FUZZ_SEED`` fixes hypothesis's seed (otherwise each run explores new cases; a failure
prints the seed and the shrunk case). No example database is written.
"""

from __future__ import annotations

import os

try:
    from hypothesis import HealthCheck, settings
except ImportError:  # the fuzz suite skips itself without hypothesis (pip install -e .[test])
    settings = None

#: generated cases per fuzz test
FUZZ_EXAMPLES = int(os.environ.get("DDN_RL_FUZZ_EXAMPLES", "300"))

if settings is not None:
    settings.register_profile(
        "ddn_rl",
        max_examples=FUZZ_EXAMPLES,
        deadline=None,  # a loaded 2-core machine makes timings noisy; hangs are caught by the suite's own watchdog
        database=None,
        derandomize=False,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.function_scoped_fixture],
    )
    settings.load_profile("ddn_rl")
