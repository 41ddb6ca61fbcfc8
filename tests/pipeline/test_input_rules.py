"""The validation layer (``input_rules``): each rule breaks its take alone, with one error naming
the file, the field and the rule; names are identities; hostile names never leave ``--out``;
resource caps are checked before a member is read."""

from __future__ import annotations

import json
import zipfile

import pytest

from bimacs_pipeline import input_rules
from bimacs_pipeline.errors import BimacsError
from bimacs_pipeline.ingest.manifest import read_manifest
from bimacs_pipeline.ingest.run import ingest
from tests._mini import obj, scene, write_take

TAKE = "bimacs_derived_data/subject_1/task_1_k_cooking"


def _meta(fps: str) -> bytes:
    return f"name,type,value\nfps,int,{fps}\nframeCount,int,6\n".encode()


def _frame0(mutate) -> bytes:
    frame = scene(1)[0]
    mutate(frame)
    return json.dumps(frame).encode()


def _set(path: tuple, value: object):
    def mutate(frame: list) -> None:
        target = frame
        for p in path[:-1]:
            target = target[p]
        target[path[-1]] = value

    return mutate


#: case -> (raw files of take_1, what the error says)
RULES = {
    "fps_zero": ({"metadata.csv": _meta("0")}, "fps = 0.0 breaks fps in [1, 1000]"),
    "fps_negative": ({"metadata.csv": _meta("-30")}, "fps = -30.0 breaks fps in [1, 1000]"),
    "fps_huge": ({"metadata.csv": _meta("1e6")}, "breaks fps in [1, 1000]"),
    "fps_nan": ({"metadata.csv": _meta("nan")}, "fps = nan breaks"),
    "fps_inf": ({"metadata.csv": _meta("inf")}, "fps = inf breaks"),
    "fps_text": ({"metadata.csv": _meta("fast")}, "fps = 'fast' is not a number"),
    "csv_binary": ({"metadata.csv": b"\xff\xfe\x00"}, "not a readable CSV"),
    "box_inverted": (
        {"3d_objects/frame_0.json": _frame0(_set((0, "bounding_box", "x0"), 99.0))},
        "entry 0: bounding_box.x0 = 99.0 breaks min <= max",
    ),
    "box_huge": (
        {"3d_objects/frame_0.json": _frame0(_set((1, "bounding_box", "y1"), 1e308))},
        "entry 1: bounding_box.y1 = 1e+308 breaks |v| <= 1e+06",
    ),
    "box_minus_huge": (
        {"3d_objects/frame_0.json": _frame0(_set((1, "past_bounding_box", "z0"), -1e308))},
        "past_bounding_box.z0",
    ),
    "box_string": (
        {"3d_objects/frame_0.json": _frame0(_set((2, "bounding_box", "x1"), "450"))},
        "entry 2: bounding_box.x1 = '450' is not a number",
    ),
    "box_bool": (
        {"3d_objects/frame_0.json": _frame0(_set((2, "bounding_box", "x1"), True))},
        "bounding_box.x1 = True is not a number",
    ),
    "certainty": (
        {"3d_objects/frame_0.json": _frame0(_set((0, "certainty"), 7.5))},
        "certainty = 7.5 breaks certainty in [0, 1]",
    ),
    "class_index_huge": (
        {"3d_objects/frame_0.json": _frame0(_set((0, "class_index"), 10**30))},
        "class_index",
    ),
    "colour_short": (
        {"3d_objects/frame_0.json": _frame0(_set((0, "colour"), [1, 2]))},
        "colour must be a list of 3 integers",
    ),
    "colour_range": (
        {"3d_objects/frame_0.json": _frame0(_set((0, "colour"), [1, 2, 999]))},
        "colour = 999 breaks colour in [0, 255]",
    ),
    "name_too_long": (
        {"3d_objects/frame_0.json": _frame0(_set((0, "instance_name"), "bowl_" + "1" * 99))},
        "instance_name must have 1 to 64 characters",
    ),
    "too_many_entries": (
        {"3d_objects/frame_0.json": json.dumps([obj("bowl_1", "bowl", 0.0)] * 101).encode()},
        "101 entries, more than 100 per frame",
    ),
    "relation_float_index": (
        {
            "spatial_relations/frame_0.json": json.dumps(
                [{"object_index": 1.5, "relation_name": "left of", "subject_index": 0}]
            ).encode()
        },
        "subject_index/object_index must be integers",
    ),
    "relation_huge_index": (
        {
            "spatial_relations/frame_0.json": json.dumps(
                [{"object_index": 10**30, "relation_name": "left of", "subject_index": 0}]
            ).encode()
        },
        "subject_index/object_index must be integers",
    ),
    "relation_name_list": (
        {
            "spatial_relations/frame_0.json": json.dumps(
                [{"object_index": 1, "relation_name": ["left of"], "subject_index": 0}]
            ).encode()
        },
        "unknown relation name ['left of']",
    ),
    "gt_key_huge": (
        {"gt": json.dumps({"right_hand": [0, 1, 10**30], "left_hand": [0, 1, 5]}).encode()},
        "right_hand: key frame",
    ),
    "gt_action_bool": (
        {"gt": json.dumps({"right_hand": [0, True, 5], "left_hand": [0, 1, 5]}).encode()},
        "label True is neither",
    ),
    "gt_instance_dict": (
        {
            "gt": json.dumps(
                {"right_hand": [0, [1, 0, {"a": 1}], 5], "left_hand": [0, 1, 5]}
            ).encode()
        },
        "instance {'a': 1} is not a name",
    ),
}


@pytest.mark.parametrize("case", sorted(RULES))
def test_a_broken_rule_fails_its_take_alone_naming_file_field_rule(tmp_path, case):
    src = tmp_path / "src"
    write_take(src, take="take_0")
    write_take(src, take="take_1", raw=RULES[case][0])
    out = tmp_path / "out"
    res = {r.take_id.rsplit("/", 1)[1]: r for r in ingest([src], out, jobs=1).results}
    assert res["take_0"].status == "ingested"
    assert res["take_1"].status == "failed"
    err = res["take_1"].error
    assert RULES[case][1] in err, err
    assert "Traceback" not in err, err  # an IngestError, not a caught bug
    assert "take_1" in err  # the file (or take) is named
    m = read_manifest(out)  # the manifest is always written, with the good take
    assert [t["take"] for t in m.takes] == ["take_0"]


def test_names_are_identities_and_never_merge(tmp_path):
    src = tmp_path / "src"
    for subject, take in (("subject_1", "take_0"), ("subject_01", "take_0"),
                          ("subject_1", "take_00")):  # fmt: skip
        write_take(src, subject=subject, take=take)
    res = ingest([src], tmp_path / "out", jobs=1)
    assert sorted(r.take_id for r in res.results) == [
        "kit/subject_01/task_1_k_cooking/take_0",
        "kit/subject_1/task_1_k_cooking/take_0",
        "kit/subject_1/task_1_k_cooking/take_00",
    ]
    assert [r.status for r in res.results] == ["ingested"] * 3


def test_a_declared_alias_that_would_merge_two_folders_is_an_error_naming_both(tmp_path):
    src = tmp_path / "src"
    write_take(src, subject="subject_3")
    write_take(src, subject="subject3")  # the declared alias: the same take twice in one tree
    (r,) = ingest([src], tmp_path / "out", jobs=1).results
    assert r.status == "failed"
    assert "subject_3/task_1_k_cooking/take_0" in r.error
    assert "subject3/task_1_k_cooking/take_0" in r.error
    assert "two folders" in r.error


@pytest.mark.parametrize("name", ["frame_01.json", "frame_-1.json", "frame_abc.json", "notes.json"])
def test_unexpected_frame_file_names_are_reported(tmp_path, name):
    src = tmp_path / "src"
    base = write_take(src)
    (base / "3d_objects" / name).write_text(json.dumps(scene(1)[0]))
    (r,) = ingest([src], tmp_path / "out", jobs=1).results
    assert r.status == "failed"
    assert f"3d_objects/{name}: unexpected file name" in r.error


def test_duplicate_zip_member_names_are_an_error(tmp_path):
    src = tmp_path / "src"
    write_take(src)
    write_take(src, take="take_1")
    z = tmp_path / "bimacs_derived_data.zip"
    with zipfile.ZipFile(z, "w") as zf, pytest.warns(UserWarning, match="Duplicate name"):
        for p in sorted(src.rglob("*.json")):
            zf.write(p, p.relative_to(src).as_posix())
        zf.writestr(f"{TAKE}/take_1/3d_objects/frame_2.json", json.dumps(scene(1)[0]))
    res = {r.take_id[-6:]: r for r in ingest([z], tmp_path / "out", jobs=1).results}
    assert res["take_0"].status == "ingested"
    assert "frame_2.json: the member name occurs twice" in res["take_1"].error


def test_task_folders_outside_the_vocabulary_fail(tmp_path):
    src = tmp_path / "src"
    write_take(src, task="task_99_x_juggling")
    (r,) = ingest([src], tmp_path / "out", jobs=1).results
    assert r.status == "failed" and "not a task of the vocabulary" in r.error


@pytest.mark.parametrize("name", ["../x", "../../escaped", "/abs", "a\0b", "x" * 300, ".", ""])
def test_hostile_dataset_names_are_refused_and_nothing_is_written(tmp_path, name):
    src = tmp_path / "src"
    write_take(src)
    box = tmp_path / "box"
    out = box / "out"
    out.mkdir(parents=True)
    with pytest.raises(BimacsError, match="--name"):
        ingest([src], out, name=name, jobs=1)
    assert [p for p in box.rglob("*")] == [out] and not list(tmp_path.glob("escaped*"))


def test_member_size_and_expansion_are_checked_before_reading(tmp_path, monkeypatch):
    monkeypatch.setattr(input_rules, "MAX_MEMBER_BYTES", 1 << 20)
    src = tmp_path / "src"
    write_take(src)
    write_take(src, take="take_1")
    z = tmp_path / "bimacs_derived_data.zip"
    with zipfile.ZipFile(z, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(src.rglob("*.json")):
            data = p.read_bytes()
            if p.match("take_1/3d_objects/frame_3.json"):
                data = data + b" " * (2 << 20)  # a whitespace bomb: 2 MiB over the 1 MiB cap
            zf.writestr(p.relative_to(src).as_posix(), data)
    res = {r.take_id[-6:]: r for r in ingest([z], tmp_path / "out", jobs=1).results}
    assert res["take_0"].status == "ingested"
    err = res["take_1"].error
    assert "take_1/3d_objects/frame_3.json" in err and "above the limit" in err
    monkeypatch.setattr(input_rules, "MAX_MEMBER_BYTES", 64 << 20)
    res = {r.take_id[-6:]: r for r in ingest([z], tmp_path / "out2", jobs=1).results}
    assert "frame_3.json: member expands" in res["take_1"].error  # 2 MiB of spaces: ~1000x


def test_jobs_are_capped_at_the_cores_with_a_warning(tmp_path):
    src = tmp_path / "src"
    write_take(src)
    res = ingest([src], tmp_path / "out", jobs=64)
    assert any("-j 64 capped" in w for w in res.warnings)
    assert [r.status for r in res.results] == ["ingested"]


def test_paths_from_a_manifest_stay_inside_the_dataset(tmp_path):
    src = tmp_path / "src"
    write_take(src)
    out = tmp_path / "out"
    ingest([src], out, jobs=1)
    m = read_manifest(out)
    take = dict(m.takes[0], path="../../etc")
    with pytest.raises(BimacsError, match="outside"):
        m.take_path(take, "objects")


def test_optional_fields_may_be_absent(tmp_path):
    """The general path (no colour, certainty, class_index or past box somewhere) checks the
    same rules and accepts a valid take."""
    frames = scene(6)
    for key in ("colour", "certainty", "class_index", "past_bounding_box"):
        del frames[2][1][key]
    src = tmp_path / "src"
    write_take(src, frames=frames)
    (r,) = ingest([src], tmp_path / "out", jobs=1).results
    assert r.status == "ingested", r.error
    frames[3][0]["bounding_box"]["x0"] = "0"  # and still refuses a string there
    write_take(src, take="take_1", frames=frames)
    res = {x.take_id[-6:]: x for x in ingest([src], tmp_path / "out", jobs=1).results}
    assert "bounding_box.x0 = '0' is not a number" in res["take_1"].error
