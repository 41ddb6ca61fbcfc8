"""What the property suites share: how many examples a test draws, its derandomised settings,
every key path of a JSON tree (the places a mutation may hit) and the time and memory budget of
one example.

The number of examples is a test's own default in the suite (seconds), or
``PROPERTY_EXAMPLES`` for a wider search of the same tests (``PROPERTY_EXAMPLES=3000 pytest
tests/properties tests/models/test_bundle_properties.py``, the nightly form:
``docs/reliability.md``)."""

from __future__ import annotations

import os
import resource
import time
from typing import Any

from hypothesis import HealthCheck, settings


def examples(default: int) -> int:
    """``PROPERTY_EXAMPLES`` where set (a positive integer), else ``default``."""
    raw = os.environ.get("PROPERTY_EXAMPLES", "").strip()
    if not raw:
        return default
    n = int(raw)
    if n < 1:
        raise ValueError(f"PROPERTY_EXAMPLES={raw!r}: a positive number of examples")
    return n


def derandomised(max_examples: int) -> settings:
    """The suites' settings: the same examples on every run (a failure reproduces), no deadline
    (the budget of :func:`within_budget` bounds an example instead), no example database."""
    return settings(max_examples=max_examples, deadline=None, database=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])  # fmt: skip


def key_paths(d: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key path of the JSON tree (lists: their first four items)."""
    out = [prefix] if prefix else []
    if isinstance(d, dict):
        for k, v in d.items():
            out += key_paths(v, (*prefix, k))
    elif isinstance(d, list):
        for i, v in enumerate(d[:4]):
            out += key_paths(v, (*prefix, i))
    return out


def budget_start() -> tuple[int, float]:
    """This process's peak RSS (KiB) and the clock, before an example's work."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, time.perf_counter()


def within_budget(start: tuple[int, float], max_seconds: float, max_rss_growth_kib: int) -> None:
    """Assert that the work since ``start`` (:func:`budget_start`) took under ``max_seconds``
    and grew the peak RSS by under ``max_rss_growth_kib``."""
    rss, t0 = start
    assert time.perf_counter() - t0 < max_seconds
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss < max_rss_growth_kib
