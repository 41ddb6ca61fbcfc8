"""Property-based tests: real frames (``../shared/data/real``) and synthetic ones, mutated in
structure, types, numbers and names, either ingest into a dataset that validates or fail their
take with a clear :class:`BimacsError` naming the file; never a traceback of another type, a
partial file, a merge, or a write outside ``--out``.

Every case that once failed stays as an ``@example``.
"""

from __future__ import annotations

import json
import math
import tarfile
import tempfile
import zipfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from bimacs_pipeline.ingest.manifest import read_manifest
from bimacs_pipeline.ingest.run import ingest
from bimacs_pipeline.inspect.validate import validate
from bimacs_pipeline.synth import SynthConfig, generate
from tests.conftest import ZED_TAR

FUZZ = settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    derandomize=True,  # the same examples on every run: a failure is reproducible
)
N_FRAMES = 4


def _real_frames() -> list[list[dict]] | None:
    """The first frames of the first ZED take, as written (metres, ZED axes and names)."""
    if not ZED_TAR.exists():
        return None
    want = {f"3d_objects/frame_{i}.json": i for i in range(N_FRAMES)}
    frames: dict[int, list[dict]] = {}
    with tarfile.open(ZED_TAR) as tar:
        for m in tar:
            if "subject_2/task_1_k_cooking/take_0/" in m.name:
                key = m.name.split("take_0/", 1)[1]
                if key in want:
                    frames[want[key]] = json.load(tar.extractfile(m))
            if len(frames) == N_FRAMES:
                break
    return [frames[i] for i in range(N_FRAMES)]


def _synth_frames() -> list[list[dict]]:
    """The first frames of a synthetic take (KIT millimetres and names)."""
    with tempfile.TemporaryDirectory() as d:
        generate(Path(d), SynthConfig(subjects=1, takes=1, tasks=("task_1_k_cooking",)))
        with zipfile.ZipFile(Path(d) / "bimacs_derived_data_3d_objects.zip") as z:
            names = {n.rsplit("/", 1)[-1]: n for n in z.namelist() if "/3d_objects/" in n}
            return [json.loads(z.read(names[f"frame_{i}.json"])) for i in range(N_FRAMES)]


BASES: dict[str, tuple[str, list[list[dict]] | None]] = {
    "real_zed": ("zed", _real_frames()),
    "synth_kit": ("kit", _synth_frames()),
}

JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3)
    ),
    max_leaves=6,
)
NUMBERS = (
    st.floats(allow_nan=True, allow_infinity=True)
    | st.integers(min_value=-(10**30), max_value=10**30)
    | st.sampled_from([1e308, -1e308, 0.0, -0.0, 5e-324, "1.5", True, None])
)
NAMES = st.text(max_size=80) | st.sampled_from(["../x", "/abs", "a\0b", "x" * 300, "", "bowl_-1"])
FIELDS = ["instance_name", "class_name", "bounding_box", "past_bounding_box", "certainty",
          "class_index", "colour"]  # fmt: skip
BOX = ["x0", "x1", "y0", "y1", "z0", "z1"]

#: (frame, entry, how, field, value): one mutation of one frame's document
MUTATION = st.tuples(
    st.integers(0, N_FRAMES - 1),
    st.integers(0, 7),
    st.sampled_from(["value", "box", "delete", "entry", "document", "name", "duplicate"]),
    st.sampled_from(FIELDS),
    st.sampled_from(BOX),
    JSON | NUMBERS,
    NAMES,
)


def _mutate(frames: list[list[dict]], mutation: tuple) -> list:
    t, i, how, field, coord, value, name = mutation
    docs: list = json.loads(json.dumps(frames))
    doc = docs[t]
    e = doc[i % len(doc)] if doc else {}
    if how == "value":
        e[field] = value
    elif how == "box" and isinstance(e.get("bounding_box"), dict):
        e["bounding_box"][coord] = value
    elif how == "delete":
        e.pop(field, None)
    elif how == "entry" and doc:
        doc[i % len(doc)] = value
    elif how == "document":
        docs[t] = value
    elif how == "name":
        e["instance_name" if i % 2 else "class_name"] = name
    elif how == "duplicate" and doc:
        doc.append(json.loads(json.dumps(e)))
    return docs


def _dumps(doc: object) -> bytes:
    return json.dumps(doc, allow_nan=True).encode()  # NaN/Infinity literals, as Python writes


def _write(root: Path, frames: list, gt_objects: bool, task: str = "task_1_k_cooking",
           take: str = "take_0") -> Path:  # fmt: skip
    base = root / "derived" / "subject_2" / task / take
    for kind in ("3d_objects", "spatial_relations"):
        (base / kind).mkdir(parents=True, exist_ok=True)
    for t, doc in enumerate(frames):
        (base / "3d_objects" / f"frame_{t}.json").write_bytes(_dumps(doc))
        (base / "spatial_relations" / f"frame_{t}.json").write_bytes(b"[]")
    lab = [0, None, None] if gt_objects else 0
    gt = {"right_hand": [0, lab, N_FRAMES - 1], "left_hand": [0, lab, N_FRAMES - 1]}
    gt_path = root / "gt" / "subject_2" / task / f"{take}.json"
    gt_path.parent.mkdir(parents=True, exist_ok=True)
    gt_path.write_bytes(_dumps(gt))
    return base


def _files(root: Path) -> set[str]:
    return {p.relative_to(root).as_posix() for p in root.rglob("*")}


def _check_run(box: Path, src: Path, out: Path, profile: str) -> list:
    """Ingest ``src``; assert the invariants of the module docstring; return the results."""
    before = _files(box)
    res = ingest([src], out, source=profile, jobs=1).results
    after = _files(box)
    assert {p for p in after - before if not p.startswith("out")} == set()  # nothing outside
    assert not [p for p in after if ".tmp-" in p or ".building-" in p]  # no partial file
    m = read_manifest(out)  # always written, always readable
    for r in res:
        if r.status == "failed":
            assert "Traceback" not in r.error, r.error  # an IngestError, not a caught bug
            assert str(src) in r.error or r.take_id in r.error  # names the file or take
        else:
            assert r.n_frames == N_FRAMES  # never a merge
    listed = {t["take_id"] for t in m.takes}
    assert listed == {r.take_id for r in res if r.status == "ingested"}
    if listed:
        v = validate(out)
        assert v.ok, [(p.path, p.problem) for p in v.problems]
    return res


@pytest.mark.parametrize("base", sorted(BASES))
@FUZZ
@given(mutation=MUTATION)
@example(mutation=(0, 0, "box", "", "x0", 1e308, ""))  # passed unnoticed once (review)
@example(mutation=(0, 1, "box", "", "y1", "1.5", ""))  # a number given as a string
@example(mutation=(1, 0, "box", "", "x1", -1e308, ""))  # inverted and huge
@example(mutation=(0, 0, "value", "class_index", "x0", 10**30, ""))  # once an OverflowError
@example(mutation=(2, 0, "value", "colour", "x0", [1, 2], ""))  # once misaligned silently
@example(mutation=(0, 0, "name", "", "x0", None, "a\0b"))
@example(mutation=(0, 0, "document", "", "x0", {"a": [1]}, ""))
@example(mutation=(3, 2, "value", "certainty", "x0", True, ""))
def test_mutated_frames_ingest_or_fail_clearly(base, mutation):
    profile, frames = BASES[base]
    if frames is None:
        pytest.skip(f"real recordings not found at {ZED_TAR}")
    with tempfile.TemporaryDirectory() as d:
        box = Path(d)
        src = box / "src"
        _write(src, _mutate(frames, mutation), gt_objects=profile != "kit")
        _check_run(box, src, box / "out", profile)


@pytest.mark.filterwarnings("ignore:Duplicate name:UserWarning")  # two hostile names may agree
@FUZZ
@given(task=NAMES, take=NAMES, frame=NAMES, where=st.sampled_from(["task", "take", "frame"]))
@example(task="..", take="take_0", frame="frame_0.json", where="task")
@example(task="task_1_k_cooking", take="take_00", frame="frame_0.json", where="take")
@example(task="task_1_k_cooking", take="take_0", frame="frame_01.json", where="frame")
@example(task="/abs", take="take_0", frame="frame_0.json", where="task")
def test_hostile_member_names_never_escape_or_merge(task, take, frame, where):
    """A second take written with a hostile task, take or frame file name, as zip member names
    (which may hold anything: ``..``, absolute paths, NUL)."""
    _, frames = BASES["synth_kit"]
    assert frames is not None
    with tempfile.TemporaryDirectory() as d:
        box = Path(d)
        plain = box / "plain"
        _write(plain, frames, gt_objects=False)
        z = box / "bimacs_release.zip"
        with zipfile.ZipFile(z, "w") as zf:
            for p in sorted(plain.rglob("*.json")):
                zf.write(p, "bimacs_release/" + p.relative_to(plain).as_posix())
            prefix = "bimacs_release/derived/subject_2/"
            t, k = (task if where == "task" else "task_1_k_cooking",
                    take if where == "take" else "take_1")  # fmt: skip
            for i, doc in enumerate(frames):
                f = frame if where == "frame" and i == 0 else f"frame_{i}.json"
                zf.writestr(f"{prefix}{t}/{k}/3d_objects/{f}", _dumps(doc))
            lab = {"right_hand": [0, 0, N_FRAMES - 1], "left_hand": [0, 0, N_FRAMES - 1]}
            zf.writestr(f"bimacs_release/gt/subject_2/{t}/{k}.json", _dumps(lab))
        res = _check_run(box, z, box / "out", "kit")
        assert "kit/subject_2/task_1_k_cooking/take_0" in {r.take_id for r in res}
        assert math.isfinite(sum(r.fps for r in res))
