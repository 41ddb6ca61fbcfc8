"""``bimacs validate``: every problem of an ingested dataset or a shard folder, by file.

The folder kind is told by its metadata file (:func:`~bimacs_pipeline.inspect.source.
folder_kind`); the checks are :mod:`.validate_dataset` and :mod:`.validate_shards`. A folder
that is neither is one problem, not an exception, so the command's exit code stays the
contract: 0 when clean, 1 with the problems listed.
"""

from __future__ import annotations

from pathlib import Path

from bimacs_pipeline.errors import BimacsError
from bimacs_pipeline.inspect.problems import Problem, Validation
from bimacs_pipeline.inspect.source import folder_kind
from bimacs_pipeline.inspect.validate_dataset import validate_dataset
from bimacs_pipeline.inspect.validate_shards import validate_shards

__all__ = ["Problem", "Validation", "validate"]


def validate(folder: str | Path) -> Validation:
    """Validate ``folder`` as what its metadata file says it is."""
    folder = Path(folder)
    try:
        kind = folder_kind(folder)
    except BimacsError as e:
        v = Validation(folder, "unknown")
        v.add(".", str(e).split(": ", 1)[-1])
        return v
    return validate_dataset(folder) if kind == "dataset" else validate_shards(folder)
