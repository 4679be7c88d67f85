"""Suite-wide settings. Hypothesis draws the same examples on every run (profile "ci",
the default: derandomized, seeded from each test's own code), so that the suite passes
or fails as it did last time on the same code; ``HYPOTHESIS_PROFILE=explore make test``
draws new examples on each run, to look for what the fixed draw misses."""

from __future__ import annotations

import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, database=None)
settings.register_profile("explore")
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
