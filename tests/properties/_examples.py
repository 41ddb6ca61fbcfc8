"""How many examples a property test draws: its own default in the suite (seconds), or
``PROPERTY_EXAMPLES`` for a wider search of the same tests (``PROPERTY_EXAMPLES=3000 pytest
tests/properties tests/models/test_bundle_properties.py``, the nightly form:
``docs/reliability.md``)."""

from __future__ import annotations

import os


def examples(default: int) -> int:
    """``PROPERTY_EXAMPLES`` where set (a positive integer), else ``default``."""
    raw = os.environ.get("PROPERTY_EXAMPLES", "").strip()
    if not raw:
        return default
    n = int(raw)
    if n < 1:
        raise ValueError(f"PROPERTY_EXAMPLES={raw!r}: a positive number of examples")
    return n
