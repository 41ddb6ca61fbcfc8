"""Every ``taskgraph`` command given a missing or corrupt input: exit code 2, one line on the
output naming the file, no traceback; ``--debug`` raises the error instead."""

from __future__ import annotations

import shutil
from pathlib import Path

import orjson
import pytest
from typer.testing import CliRunner

from bimacs_pipeline.graphs import read_store
from bimacs_taskgraph_cli.progress import PLAIN_LINE
from bimacs_taskgraph_cli.taskgraph import app
from taskgraph_models.bundle import BundleError
from tests._tiny_bundle import tiny_run


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("cli_err")
    shards, run = tiny_run(root, "decoder_only")
    bad = root / "bad"
    bad.mkdir()
    # a bundle whose config says H = 1e7 (it would allocate gigabytes if built)
    huge = shutil.copytree(run / "final", bad / "huge_window")
    d = orjson.loads((huge / "config.json").read_bytes())
    d["model_config"]["window"]["H"] = 10**7
    (huge / "config.json").write_bytes(orjson.dumps(d))
    # a bundle with a bit-flipped weight file
    flipped = shutil.copytree(run / "final", bad / "flipped")
    w = bytearray((flipped / "model.safetensors").read_bytes())
    w[len(w) // 2] ^= 1
    (flipped / "model.safetensors").write_bytes(bytes(w))
    # a run folder of the same job (trained by the command itself, so its job.json matches),
    # unfinished, whose last/ checkpoint has a truncated config.json
    resume = bad / "resume"
    r = CliRunner().invoke(app, ["train", "--shards", str(shards), "--out", str(resume),
                                 "--model", "decoder_only", "--epochs", "1", "--max-steps", "1",
                                 "--quiet"])  # fmt: skip
    assert r.exit_code == 0, r.output
    shutil.rmtree(resume / "final")
    (resume / "metrics.json").unlink()
    raw = (resume / "last" / "config.json").read_bytes()
    (resume / "last" / "config.json").write_bytes(raw[: len(raw) // 3])
    # shards whose metadata is truncated
    trunc = shutil.copytree(shards, bad / "shards")
    (trunc / "shards.json").write_bytes((trunc / "shards.json").read_bytes()[:50])
    (bad / "library.json").write_text('{"format": "promp_library", "format_version": 1')
    (bad / "library_keys.json").write_text('{"format": "promp_library", "format_version": 1}')
    (bad / "eval" / "a").mkdir(parents=True)
    (bad / "eval" / "a" / "trials.csv").write_bytes(b"\xff\xfe\x00garbage\x00")
    (bad / "a_file").write_text("not a folder")
    # a cross-validation folder whose first run finished (by the command) but has damaged
    # metrics
    subject = read_store(shards).meta.split["subjects"][0]
    r = CliRunner().invoke(app, ["cv", "--shards", str(shards), "--out", str(bad / "cv"),
                                 "--model", "decoder_only", "--seeds", "1", "--subject", subject,
                                 "--epochs", "1", "--max-steps", "1", "--quiet"])  # fmt: skip
    assert r.exit_code == 0, r.output
    seed0 = bad / "cv" / "decoder_only" / subject.replace("/", "_") / "seed0"
    (seed0 / "metrics.json").write_text('{"test": {"a_next": 0.5')
    return {"shards": shards, "run": run, "bad": bad, "missing": root / "nowhere"}


def _cases(i: dict[str, Path], out: Path) -> dict[str, tuple[list[str], Path]]:
    """command line -> the file the one error line must name."""
    s, bad, missing = str(i["shards"]), i["bad"], i["missing"]
    final = str(i["run"] / "final")
    o = ["--out", str(out)]
    return {
        "train: no shards": (["train", "--shards", str(missing), *o], missing / "shards.json"),
        "train: corrupt checkpoint to resume": (
            ["train", "--shards", s, "--out", str(bad / "resume"), "--model", "decoder_only",
             "--epochs", "1", "--max-steps", "1"],
            bad / "resume" / "last" / "config.json",
        ),
        "cv: no shards": (["cv", "--shards", str(missing), *o], missing / "shards.json"),
        "cv: damaged metrics of a finished run": (
            ["cv", "--shards", s, "--out", str(bad / "cv"), "--model", "decoder_only",
             "--seeds", "1", "--epochs", "1", "--max-steps", "1"],
            bad / "cv" / "decoder_only",
        ),
        "baselines: no shards": (["baselines", "--shards", str(missing)], missing / "shards.json"),
        "finetune: no checkpoint": (
            ["finetune", "--checkpoint", str(missing), "--shards", s, *o],
            missing / "config.json",
        ),
        "finetune: flipped weights": (
            ["finetune", "--checkpoint", str(bad / "flipped"), "--shards", s, *o, "--epochs", "1",
             "--max-steps", "1", "--no-protocol"],
            bad / "flipped" / "model.safetensors",
        ),
        "finetune: no shards": (
            ["finetune", "--checkpoint", final, "--shards", str(missing), *o],
            missing / "shards.json",
        ),
        "export: no checkpoint": (
            ["export", "--checkpoint", str(missing), *o], missing / "config.json"
        ),
        "export: window H 1e7": (
            ["export", "--checkpoint", str(bad / "huge_window"), *o],
            bad / "huge_window" / "config.json",
        ),
        "export: flipped weights": (
            ["export", "--checkpoint", str(bad / "flipped"), *o],
            bad / "flipped" / "model.safetensors",
        ),
        "plan-eval: corrupt checkpoint": (
            ["plan-eval", "--checkpoint", str(bad / "huge_window"), "--library",
             str(bad / "library.json"), *o],
            bad / "library.json",  # the library is read first
        ),
        "plan-eval: library not JSON": (
            ["plan-eval", "--policy", "expert", "--library", str(bad / "library.json"), *o],
            bad / "library.json",
        ),
        "plan-eval: library lacks keys": (
            ["plan-eval", "--policy", "expert", "--library", str(bad / "library_keys.json"), *o],
            bad / "library_keys.json",
        ),
        "plan-eval: no library": (
            ["plan-eval", "--policy", "expert", "--library", str(missing / "l.json"), *o],
            missing / "l.json",
        ),
        "collect-eval: nothing below": (["collect-eval", str(missing)], missing),
        "collect-eval: corrupt trials.csv": (
            ["collect-eval", str(bad / "eval")], bad / "eval" / "a" / "trials.csv"
        ),
        "promps: out below a file": (
            ["promps", "--out", str(bad / "a_file" / "lib"), "--demos", "1", "--task", "cooking"],
            bad / "a_file",
        ),
        "robot-demos: out below a file": (
            ["robot-demos", "--out", str(bad / "a_file" / "demos"), "--n", "1", "--task",
             "cooking"],
            bad / "a_file",
        ),
    }  # fmt: skip


CASES = list(_cases({k: Path(k) for k in ("shards", "run", "bad", "missing")}, Path("o")))


@pytest.mark.parametrize("case", CASES)
def test_a_bad_input_is_one_line_naming_the_file(inputs, tmp_path, case):
    args, named = _cases(inputs, tmp_path / "out")[case]
    r = CliRunner().invoke(app, args)
    # progress before the error is allowed: CliRunner's stderr is no terminal, so plain lines
    lines = [x for x in r.output.splitlines() if x.strip() and not PLAIN_LINE.match(x)]
    assert r.exit_code == 2, r.output
    assert len(lines) == 1 and lines[0].startswith("error: "), r.output
    assert str(named) in lines[0], r.output
    assert "Traceback" not in r.output and isinstance(r.exception, SystemExit)


def test_corrupt_shard_metadata_is_one_line(inputs, tmp_path):
    """Naming shards.json there is the pipeline's part (``read_store``); the CLI's part is
    the one line and the exit code."""
    r = CliRunner().invoke(app, ["baselines", "--shards", str(inputs["bad"] / "shards")])
    lines = [line for line in r.output.splitlines() if line.strip()]
    assert r.exit_code == 2 and len(lines) == 1 and "Traceback" not in r.output, r.output


def test_debug_shows_the_error_itself(inputs, tmp_path):
    args = ["--debug", "export", "--checkpoint", str(inputs["bad"] / "huge_window"),
            "--out", str(tmp_path / "o")]  # fmt: skip
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 1 and isinstance(r.exception, BundleError)
    assert "model_config.window" in str(r.exception)


def test_training_divergence_exits_non_zero(inputs, tmp_path):
    r = CliRunner().invoke(app, ["train", "--shards", str(inputs["shards"]), "--out",
                                 str(tmp_path / "r"), "--model", "decoder_only", "--epochs", "1",
                                 "--max-steps", "3", "--beta-mse", "1e300"])  # fmt: skip
    # progress before the error is allowed: CliRunner's stderr is no terminal, so plain lines
    lines = [x for x in r.output.splitlines() if x.strip() and not PLAIN_LINE.match(x)]
    assert r.exit_code == 2, r.output
    assert "at epoch 0 step" in lines[-1] and "Traceback" not in r.output, r.output
    assert not (tmp_path / "r" / "final").exists()


def test_export_replaces_a_bundle_but_never_a_foreign_folder(inputs, tmp_path):
    """`export --out` into a folder holding anything a bundle does not write is refused, the
    folder untouched; into an earlier bundle (a rerun) or an empty folder it writes."""
    run = inputs["run"]
    runner = CliRunner()
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    (foreign / "config.json").write_text("{}")
    r = runner.invoke(app, ["export", "--checkpoint", str(run / "final"), "--out", str(foreign)])
    assert r.exit_code == 2, r.output
    assert "notes.txt" in r.output and "not replaced" in r.output
    assert sorted(p.name for p in foreign.iterdir()) == ["config.json", "notes.txt"]
    assert (foreign / "notes.txt").read_text() == "keep me"
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    r = runner.invoke(app, ["export", "--checkpoint", str(run / "final"), "--out", str(a_file)])
    assert r.exit_code == 2 and a_file.read_text() == "x", r.output
    empty, bundle = tmp_path / "empty", tmp_path / "bundle"
    empty.mkdir()
    for out in (empty, bundle, bundle):  # the second into `bundle` replaces the first
        r = runner.invoke(app, ["export", "--checkpoint", str(run / "final"), "--out", str(out)])
        assert r.exit_code == 0, r.output
        assert (out / "config.json").exists() and (out / "model.safetensors").exists()
