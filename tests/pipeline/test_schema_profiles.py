"""Published schemas in sync with the code; profiles, vocabulary and label spreading."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from bimacs_pipeline.ingest.canonical import instance_of
from bimacs_pipeline.ingest.labels import frame_labels, parse_ground_truth
from bimacs_pipeline.ingest.profiles import KIT, OPTITRACK, PROFILES, ZED, canonical_subject
from bimacs_pipeline.schema import TABLES, schema_json
from bimacs_pipeline.vocab import OBJECTS, RELATION_ID, canonical_object, resolve_task
from tests.conftest import REPO


@pytest.mark.parametrize("name", sorted(TABLES))
def test_published_schema_matches_code(name):
    published = json.loads((REPO / "schemas" / f"ingest_{name}.schema.json").read_text())
    assert published == schema_json(TABLES[name]), "run `make schemas` and commit schemas/"


@pytest.mark.parametrize("name", ["takes", "frames", "nodes", "edges", "segments"])
def test_published_graph_schema_matches_code(name, tmp_path):
    from bimacs_pipeline.graphs.format import write_schema_files

    (fresh,) = [p for p in write_schema_files(tmp_path) if p.name == f"graphs_{name}.schema.json"]
    published = REPO / "schemas" / fresh.name
    assert json.loads(published.read_text()) == json.loads(fresh.read_text()), "make schemas"


def test_written_tables_carry_the_schema(real_dataset):
    take = next((real_dataset / "takes").glob("zed/*/*/*"))
    for name, schema in TABLES.items():
        assert (
            pq.read_schema(take / f"{name}.parquet")
            .remove_metadata()
            .equals(schema.remove_metadata())
        )


@pytest.mark.parametrize("profile", list(PROFILES.values()), ids=list(PROFILES))
def test_box_conversion_round_trip_and_order(profile):
    rng = np.random.default_rng(0)
    lo = rng.normal(size=(20, 3)) * 500
    boxes = np.stack([lo[:, 0], lo[:, 0] + 10, lo[:, 1], lo[:, 1] + 20, lo[:, 2], lo[:, 2] + 30], 1)
    c = profile.boxes_to_canonical(boxes)
    assert np.all(c[:, 0::2] <= c[:, 1::2])  # min <= max after axis flips
    np.testing.assert_allclose(profile.boxes_from_canonical(c), boxes, rtol=1e-12)
    r = profile.axes_matrix()
    assert np.isclose(np.linalg.det(r), 1.0)  # a proper rotation: handedness kept
    centre = (boxes[:, 0::2] + boxes[:, 1::2]) / 2
    np.testing.assert_allclose((c[:, 0::2] + c[:, 1::2]) / 2, profile.scale_to_m * centre @ r.T)


def test_relation_map_follows_negated_axes():
    assert list(KIT.relation_map()) == list(range(16))
    z = ZED.relation_map()
    assert z[RELATION_ID["below"]] == RELATION_ID["above"]
    assert z[RELATION_ID["behind of"]] == RELATION_ID["in front of"]
    assert z[RELATION_ID["left of"]] == RELATION_ID["left of"]
    o = OPTITRACK.relation_map()
    assert o[RELATION_ID["left of"]] == RELATION_ID["right of"]
    assert o[RELATION_ID["above"]] == RELATION_ID["above"]
    for prof in PROFILES.values():
        m = prof.relation_map()
        assert list(m[m]) == list(range(16))  # an involution


@pytest.mark.parametrize(
    "raw,canon",
    [("bottel", "bottle"), ("left hand", "left_hand"), ("LeftHand", "left_hand"),
     ("cuttingboard", "cutting_board"), ("woodenwedge", "wood"), ("harddrive", "hard_drive"),
     ("RightHand", "right_hand"), ("box", "box"), ("spoon", None)],
)  # fmt: skip
def test_class_aliases(raw, canon):
    assert canonical_object(raw) == canon


def test_instances_subjects_tasks():
    assert instance_of("right hand_1", ZED) == "right_hand_1"
    assert instance_of("RightHand_4", OPTITRACK) == "right_hand_4"
    assert instance_of("bottel_1", ZED) == "bottle_1"
    assert instance_of("spoon_1", KIT) is None
    assert canonical_subject("subject0") == canonical_subject("subject_0") == "subject_0"
    assert resolve_task("cooking") == "task_1_k_cooking"
    assert resolve_task("clear_up") == "task_10_s_clear_up"
    assert OBJECTS.index("left_hand") == 14 and OBJECTS.index("right_hand") == 15


def test_segments_spread_over_frames():
    gt = parse_ground_truth(
        {"right_hand": [0, [1, 4, "whisk_1"], 3, [0, None, None], 6],
         "left_hand": [0, 5, 2, None, 4, 7, 6]},
        "gt.json",
        lambda s: s,
    )  # fmt: skip
    fl = frame_labels(gt, 6)  # end 6 = frame count
    right, left = fl.action[1], fl.action[0]
    assert right.tolist() == [1, 1, 1, 0, 0, 0]
    assert left.tolist() == [5, 5, -1, -1, 7, 7]
    assert fl.object_id[1].tolist() == [4, 4, 4, -1, -1, -1]
    assert [fl.target_names[i] if i >= 0 else None for i in fl.target[1]] == ["whisk_1"] * 3 + [
        None
    ] * 3
    assert fl.segment_start[0].tolist() == [0, 0, 2, 2, 4, 4]
    assert fl.segment_end[0].tolist() == [2, 2, 4, 4, 6, 6]
    assert gt.has_objects
