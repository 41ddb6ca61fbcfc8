"""What a command costs before it starts its work: the modules it imports.

Each case runs the real entry point in a fresh interpreter with standalone ``click`` made
unimportable (typer vendors its own copy since 0.26, so a plain install need not have it).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from bimacs_pipeline.synth import SynthConfig, generate

_BLOCK_CLICK = "import sys\nsys.modules['click'] = None  # ImportError on `import click`\n"


def _run(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", _BLOCK_CLICK + code], capture_output=True, text=True, check=False
    )


def test_bimacs_ingest_runs_without_click_pydantic_or_pandas(tmp_path: Path) -> None:
    """An ingest through the command line: done, and neither pydantic (typer 0.29 imports it
    and builds a validator per option, 0.15-0.23 s of every command) nor pandas loaded."""
    generate(tmp_path / "rel", SynthConfig(subjects=1, takes=1, tasks=("task_1_k_cooking",)))
    argv = ["bimacs", "ingest", str(tmp_path / "rel"), "--out", str(tmp_path / "out"), "-q"]
    r = _run(
        f"sys.argv = {argv!r}\n"
        "from bimacs_taskgraph_cli.bimacs import main\n"
        "try:\n    main()\nexcept SystemExit as e:\n    assert not e.code, e.code\n"
        "loaded = {'pydantic', 'pandas', 'torch'} & set(sys.modules)\n"
        "assert not loaded, loaded\n"
    )
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out" / "manifest.json").is_file()


def test_usage_errors_keep_their_exit_code_without_click(tmp_path: Path) -> None:
    """A bad option value is typer's usage error (exit 2, the option named), not an
    'unexpected' error (exit 3): the command wrapper recognises typer's own click classes."""
    r = _run(
        f"sys.argv = ['bimacs', 'ingest', {str(tmp_path)!r}, '--out', {str(tmp_path / 'o')!r},"
        " '-j', 'two']\n"
        "from bimacs_taskgraph_cli.bimacs import main\n"
        "main()\n"
    )
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "unexpected" not in r.stderr + r.stdout
    assert "-j" in r.stderr or "--jobs" in r.stderr, r.stderr
    r = _run(
        f"sys.argv = ['taskgraph', 'train', '--out', {str(tmp_path / 'r')!r}, '--shards', "
        f"{str(tmp_path)!r}, '--epochs', 'many']\n"
        "from bimacs_taskgraph_cli.taskgraph import main\n"
        "main()\n"
    )
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "--epochs" in r.stderr, r.stderr
