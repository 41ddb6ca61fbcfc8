"""docs/architecture.md names every module folder and every command-line module.

A folder is named when the page holds its path from the repository root in backticks, with a
trailing slash (`` `bimacs_pipeline/ingest/` ``); a file when it holds its path in backticks
(`` `cli/bimacs.py` ``). A path inside a longer one (`` `bimacs_pipeline/ingest/run.py` ``)
does not name the folder.
"""

from __future__ import annotations

from pathlib import Path

from tests.conftest import REPO

DOC = REPO / "docs" / "architecture.md"
#: the packages whose every folder with Python code the page names
PACKAGES = ("bimacs_pipeline", "taskgraph_models")


def _folders(root: Path, top: str, pattern: str) -> list[str]:
    """``top/`` and every folder below it that holds a file matching ``pattern``, as
    ``top/sub/`` (caches left out)."""
    found = {
        f.parent.relative_to(root).as_posix() + "/"
        for f in (root / top).rglob(pattern)
        if f.is_file() and "__pycache__" not in f.parts
    }
    return sorted(found)


def module_folders(root: Path = REPO) -> list[str]:
    """Every folder of :data:`PACKAGES` (the packages themselves too) that holds a ``.py``."""
    return [d for pkg in PACKAGES for d in _folders(root, pkg, "*.py")]


def cli_modules(root: Path = REPO) -> list[str]:
    """Every module of ``cli/`` (the package ``bimacs_taskgraph_cli``), as ``cli/x.py``."""
    return sorted(f.relative_to(root).as_posix() for f in (root / "cli").glob("*.py"))


def other_folders(root: Path = REPO) -> list[str]:
    """The simulator, the test folders, the configs and the benchmarks."""
    return [
        "tabletop_sim/",
        *_folders(root, "tests", "*.py"),
        *_folders(root, "configs", "*"),
        *_folders(root, "benchmarks", "*.py"),
    ]


def missing(doc: str, names: list[str]) -> list[str]:
    """The names that ``doc`` does not hold in backticks."""
    return [n for n in names if f"`{n}`" not in doc]


def test_every_module_folder_of_the_packages_is_named() -> None:
    names = module_folders()
    assert {"bimacs_pipeline/", "bimacs_pipeline/ingest/", "taskgraph_models/sweep/"} <= set(names)
    gone = missing(DOC.read_text(), names)
    assert not gone, f"docs/architecture.md does not name these module folders: {gone}"


def test_every_cli_module_is_named() -> None:
    names = cli_modules()
    assert {"cli/bimacs.py", "cli/taskgraph.py", "cli/__init__.py"} <= set(names)
    gone = missing(DOC.read_text(), names)
    assert not gone, f"docs/architecture.md does not name these cli modules: {gone}"


def test_the_simulator_test_folders_configs_and_benchmarks_are_named() -> None:
    names = other_folders()
    assert {"tests/pipeline/", "configs/reproduce/", "benchmarks/"} <= set(names)
    gone = missing(DOC.read_text(), names)
    assert not gone, f"docs/architecture.md does not name these folders: {gone}"


def test_a_folder_or_module_the_page_leaves_out_is_found(tmp_path: Path) -> None:
    for path in ("bimacs_pipeline/__init__.py", "bimacs_pipeline/newpart/x.py",
                 "bimacs_pipeline/newpart/__pycache__/x.py", "bimacs_pipeline/data/x.json",
                 "taskgraph_models/__init__.py", "cli/bimacs.py", "cli/new.py"):  # fmt: skip
        (tmp_path / path).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / path).write_text("")
    names = module_folders(tmp_path) + cli_modules(tmp_path)
    assert names == ["bimacs_pipeline/", "bimacs_pipeline/newpart/", "taskgraph_models/",
                     "cli/bimacs.py", "cli/new.py"]  # fmt: skip
    doc = "`bimacs_pipeline/` `taskgraph_models/` `cli/bimacs.py` `bimacs_pipeline/newpart/x.py`"
    assert missing(doc, names) == ["bimacs_pipeline/newpart/", "cli/new.py"]
