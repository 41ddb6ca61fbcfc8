"""Helpers of the reliability tests: a small synthetic release, byte flips, dead process ids."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from bimacs_pipeline.ingest.manifest import read_manifest
from bimacs_pipeline.synth import SynthConfig, generate

BIMACS = [sys.executable, "-m", "bimacs_taskgraph_cli.bimacs"]


def small_release(root: Path) -> Path:
    """Two subjects x two cooking takes at 30 fps (about 600 frames each)."""
    cfg = SynthConfig(subjects=2, takes=2, tasks=("task_1_k_cooking",), fps_15_fraction=0.0)
    generate(root, cfg)
    return root


def flip_byte(path: Path, at: float = 0.5) -> None:
    """Flip one bit of the byte at the fraction ``at`` of the file."""
    data = bytearray(path.read_bytes())
    i = int(len(data) * at)
    data[i] ^= 0x01
    path.write_bytes(bytes(data))


def table_digests(dataset: Path) -> dict[str, dict[str, str]]:
    """take id -> table -> sha256, as the manifest records them."""
    return {
        t["take_id"]: {k: f["sha256"] for k, f in t["files"].items()}
        for t in read_manifest(dataset).takes
    }


def dead_pid() -> int:
    """The id of a process that has exited (and been reaped)."""
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid
