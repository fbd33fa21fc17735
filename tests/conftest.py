"""Shared pytest options.

The generated bad-input suite (tests/test_bad_inputs.py) runs a bounded number of cases by
default; a longer soak run raises the budget::

    .venv/bin/pytest -q tests/test_bad_inputs.py --bad-input-cases 60 --bad-input-seed 1000
    ANOMALYNAV_BAD_INPUT_CASES=60 .venv/bin/pytest -q tests/test_bad_inputs.py

and one failing case is re-run alone with ``--bad-input-only ID`` (the id its report
prints, e.g. ``infer:file:7``).
"""

from __future__ import annotations

import os

import pytest

# The thread count moves results, and tests compare numbers across CLI calls: a fixed count,
# not ``auto`` (which follows the machine's load at each start). test_threads.py tests auto.
os.environ.setdefault("ANOMALYNAV_THREADS", "2")


def pytest_addoption(parser: pytest.Parser) -> None:
    """Options of the generated bad-input suite (environment variables as defaults)."""
    group = parser.getgroup("bad inputs", "generated bad-input suite (test_bad_inputs.py)")
    group.addoption("--bad-input-cases", type=int,
                    default=int(os.environ.get("ANOMALYNAV_BAD_INPUT_CASES", "0") or 0),
                    help="generated file-mutation cases per command (default: the bounded "
                         "budget of `make test`; env ANOMALYNAV_BAD_INPUT_CASES)")
    group.addoption("--bad-input-seed", type=int,
                    default=int(os.environ.get("ANOMALYNAV_BAD_INPUT_SEED", "0") or 0),
                    help="first seed of the generated cases (env ANOMALYNAV_BAD_INPUT_SEED)")
    group.addoption("--bad-input-only", default=os.environ.get("ANOMALYNAV_BAD_INPUT_ONLY"),
                    help="run only these case ids (comma-separated, e.g. infer:file:7)")
    group.addoption("--bad-input-jobs", type=int,
                    default=int(os.environ.get("ANOMALYNAV_BAD_INPUT_JOBS", "0") or 0),
                    help="cases run at once (default: min(2, CPUs))")
    group.addoption("--bad-input-report", default=os.environ.get("ANOMALYNAV_BAD_INPUT_REPORT"),
                    help="append one JSON line per case (outcome, violations) to this file")
    group.addoption("--bad-input-all-options", action="store_true",
                    default=bool(os.environ.get("ANOMALYNAV_BAD_INPUT_ALL_OPTIONS")),
                    help="run every bad-option case (default: a seeded sample per command)")
