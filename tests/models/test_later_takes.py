"""The later-takes protocol: fold key ``later:N`` tests every person's last N recordings of
each task and fits on their earlier ones (``taskgraph cv --later-takes N``), on the real
recordings and through the whole cv on a synthetic set."""

from __future__ import annotations

import numpy as np
import orjson
import pandas as pd
import pytest
from typer.testing import CliRunner

from bimacs_pipeline.errors import InputError
from bimacs_pipeline.graphs import read_store
from bimacs_taskgraph_cli.taskgraph import app
from taskgraph_models.data import (
    fit_normalisation,
    fold_normalisation,
    fold_split,
    later_count,
    later_fold,
    later_takes,
    loso_takes,
    recording_order,
    validation_takes,
)
from tests._synth import synth_shards


def _ids(store, takes: np.ndarray) -> list[str]:
    return [store.meta.takes[k]["take_id"] for k in takes]


def test_recording_order_compares_numbers_as_numbers():
    ids = ["s/take_10", "s/take_2", "s/take_1", "s/take_0"]
    assert sorted(ids, key=recording_order) == ["s/take_0", "s/take_1", "s/take_2", "s/take_10"]
    assert sorted(ids) != sorted(ids, key=recording_order)


def test_later_fold_keys():
    assert later_fold(3) == "later:3" and later_count("later:3") == 3
    assert later_count("zed/subject_3") is None and later_count(None) is None
    for bad in ("later:0", "later:x", "later:"):
        with pytest.raises(InputError, match=f"fold '{bad}'"):
            later_count(bad)


def test_later_takes_on_the_real_recordings(real_store):
    """Seven recordings per person: ``later:3`` tests takes 4-6 of every person (unaugmented),
    and fits on takes 0-3 and their mirrored copies; no recording is on both sides."""
    train, test = later_takes(real_store, 3)
    takes = real_store.meta.takes
    subjects = sorted({t["subject_key"] for t in takes})
    assert len(subjects) == 4
    test_ids = _ids(real_store, test)
    assert sorted(test_ids) == sorted(f"{s}/task_1_k_cooking/take_{i}" for s in subjects
                                      for i in (4, 5, 6))  # fmt: skip
    assert not any(takes[k]["augmentation"] for k in test)
    fit_sources = {takes[k]["source_take"] for k in train}
    assert fit_sources == {f"{s}/task_1_k_cooking/take_{i}" for s in subjects for i in range(4)}
    assert len(train) == 2 * len(fit_sources)  # each recording and its mirrored copy
    assert not fit_sources & set(test_ids)
    np.testing.assert_array_equal(fold_split(real_store, "later:3")[1], test)
    # auto validation: the same people are tested, so each one's last earlier take validates
    fit, val, how = validation_takes(real_store, train, "auto", test_takes=test)
    assert sorted(_ids(real_store, val)) == sorted(f"{s}/task_1_k_cooking/take_3"
                                                   for s in subjects)  # fmt: skip
    assert how.startswith("validation takes ") and len(fit) == len(train) - 2 * len(val)
    # a LOSO fold of the same store still validates on a person
    loso_train, loso_test = loso_takes(real_store, subjects[0])
    _, _, how = validation_takes(real_store, loso_train, "auto", test_takes=loso_test)
    assert how.startswith("validation subject ")
    with pytest.raises(InputError, match=r"later:7: .*subject_\d has 7 recording\(s\) of "
                                         r"task_1_k_cooking; the split needs more than 7"):
        later_takes(real_store, 7)


def test_a_later_fold_is_standardised_on_its_training_takes(real_store):
    """:func:`fit_normalisation` on a LOSO fold's training takes is what build-graphs stored
    for that fold; a later fold's statistics are fitted the same way on its own training
    takes, not taken from the test takes."""
    for subject in real_store.meta.split["subjects"]:
        train, _ = loso_takes(real_store, subject)
        got = fit_normalisation(real_store, train)
        want = real_store.meta.normalisation["folds"][subject]
        np.testing.assert_allclose(got["mean"], want["mean"], atol=1e-5)
        np.testing.assert_allclose(got["std"], want["std"], rtol=1e-5)
        assert fold_normalisation(real_store, subject, train) == want
    train, test = later_takes(real_store, 3)
    mine = fold_normalisation(real_store, "later:3", train)
    assert mine == fit_normalisation(real_store, train)
    assert mine != fit_normalisation(real_store, test)


def test_cv_later_takes_end_to_end(tmp_path):
    """`taskgraph cv --later-takes 1`: one fold, its test the last take of each person, its
    validation each person's last earlier take; floors, runs and per-take rows on those takes."""
    shards = synth_shards(tmp_path, 2, 3, 7)
    out = tmp_path / "cv"
    args = ["cv", "--shards", str(shards), "--out", str(out), "--model", "decoder_only",
            "--later-takes", "1", "--seeds", "1", "--epochs", "1", "--max-steps", "2",
            "--batch-size", "16", "--device", "cpu", "--set", "model.d_mp=16"]  # fmt: skip
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    rows = pd.read_csv(out / "results.csv")
    assert set(rows["subject"]) == {"later:1"}
    assert {"floor:repeat_hold", "floor:successor_velocity", "floor:timing_hold",
            "decoder_only"} == set(rows["model"])  # fmt: skip
    run = out / "decoder_only" / "later_1" / "seed0"
    metrics = orjson.loads((run / "metrics.json").read_bytes())
    subjects = read_store(shards).meta.split["subjects"]
    assert len(subjects) == 2
    assert sorted(metrics["test_takes"]) == [f"{s}/task_1_k_cooking/take_2" for s in subjects]
    assert metrics["validation"].startswith("validation takes ")
    assert "take_1" in metrics["validation"] and "take_2" not in metrics["validation"]
    per_take = pd.read_csv(out / "per_take.csv")
    assert set(per_take["take"]) == set(metrics["test_takes"])
    assert (out / "summary.md").read_text().startswith("# Later takes (each person's last 1")
    both = CliRunner().invoke(app, [*args, "--subject", subjects[0]])
    assert both.exit_code == 2 and "--later-takes" in both.stderr and "--subject" in both.stderr
