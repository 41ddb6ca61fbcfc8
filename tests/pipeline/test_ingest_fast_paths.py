"""Each fast path of ingest against the plain way it replaces, on hostile input too.

* the one-parse decoding of NaN / Infinity files against ``json.loads``;
* the zip reader (one central-directory pass, members inflated from a mapping) against
  :mod:`zipfile`;
* ``discover`` (each folder read once) against a literal per-member reading;
* the compiled relation kernel against the numpy engine.
"""

from __future__ import annotations

import json
import math
import re
import zipfile
from pathlib import Path

import numpy as np
import orjson
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from bimacs_pipeline.errors import IngestError
from bimacs_pipeline.ingest import layout as layout_mod
from bimacs_pipeline.ingest import parse
from bimacs_pipeline.ingest.layout import TakeFiles, discover
from bimacs_pipeline.ingest.profiles import KIT, OPTITRACK
from bimacs_pipeline.ingest.sources import ZipSource
from bimacs_pipeline.relations import RelationConfig, _numba_kernel, compute_relations

FUZZ = settings(
    max_examples=150,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


# --- NaN / Infinity: one orjson pass, equal to the standard library -----------------------


def _same(a: object, b: object) -> bool:
    """Equality with NaN equal to NaN, and types compared (1 is not 1.0, nor True)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, float):
        return (math.isnan(a) and math.isnan(b)) or a == b  # type: ignore[arg-type]
    if isinstance(a, list):
        return len(a) == len(b) and all(map(_same, a, b))  # type: ignore[arg-type]
    if isinstance(a, dict):
        return list(a) == list(b) and all(_same(a[k], b[k]) for k in a)  # type: ignore[index]
    return a == b


TRICKY_TEXT = st.sampled_from(
    ["NaN", "Infinity", "-Infinity", "null", "true", "a: NaN, ", '", NaN, "', "NaNaN", ""]
)
LEAVES = (
    st.floats(allow_nan=True, allow_infinity=True)
    | st.integers(min_value=-(10**25), max_value=10**25)
    | st.booleans()
    | st.none()
    | st.text(max_size=6)
    | TRICKY_TEXT
)
DOCS = st.recursive(
    LEAVES,
    lambda inner: st.lists(inner, max_size=4)
    | st.dictionaries(st.text(max_size=4) | TRICKY_TEXT, inner, max_size=4),
    max_leaves=12,
)


def _loads_before(data: bytes) -> object:
    """What ingest's ``loads`` did before: orjson, then the standard library for what orjson
    refuses (the NaN / Infinity literals, among others)."""
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        return json.loads(data)


@FUZZ
@given(doc=DOCS, indent=st.sampled_from([None, 2]))
@example(doc={"bounding_box": {"x0": math.nan, "x1": math.inf}, "name": "NaN"}, indent=2)
@example(doc=[math.nan, "NaN", -math.inf, 10**20], indent=None)
def test_nonfinite_files_decode_as_before(doc: object, indent: int | None) -> None:
    """As before the one-parse path (json.dumps writes NaN and Infinity literals)."""
    data = json.dumps(doc, indent=indent).encode()
    assert _same(parse.loads(data, "x"), _loads_before(data))


@pytest.mark.parametrize(
    "data",
    [b"[-NaN]", b"[NaN1]", b"[1NaN]", b"[Infinity2]", b'["\\ud800", NaN]', b"\xef\xbb\xbf[NaN]",
     b"[1e400, NaN]", b"[NaN, null]", b"NaN", b"[NaN] x", b"", b"[NaN"],
)  # fmt: skip
def test_odd_nonfinite_files_behave_as_before(data: bytes) -> None:
    """What the standard library refuses stays an error naming the file; what it reads, the
    one-parse path reads the same (or hands back to it)."""
    try:
        want = _loads_before(data)
    except (json.JSONDecodeError, UnicodeDecodeError):
        with pytest.raises(IngestError, match=r"^x: "):
            parse.loads(data, "x")
    else:
        assert _same(parse.loads(data, "x"), want)


def test_a_nan_frame_file_is_parsed_once(monkeypatch: pytest.MonkeyPatch) -> None:
    entry = {
        "bounding_box": dict(x0=math.nan, x1=math.nan, y0=0.0, y1=1.0, z0=0.0, z1=1.0),
        "past_bounding_box": dict(x0=0.0, x1=1.0, y0=0.0, y1=1.0, z0=-math.inf, z1=0.0),
        "certainty": 0.5, "class_index": 1, "class_name": "bowl", "colour": [1, 2, 3],
        "instance_name": "bowl_1",
    }  # fmt: skip
    blobs = [json.dumps([entry], indent=2).encode() for _ in range(3)]
    calls = {"orjson": 0, "json": 0}
    real_orjson, real_json = orjson.loads, json.loads

    def counting(name, fn):
        def wrapped(*a, **k):
            calls[name] += 1
            return fn(*a, **k)

        return wrapped

    monkeypatch.setattr(parse.orjson, "loads", counting("orjson", real_orjson))
    monkeypatch.setattr(parse.json, "loads", counting("json", real_json))
    raw = parse.parse_objects(blobs, lambda t: f"frame_{t}.json")
    assert calls == {"orjson": 3, "json": 0}
    assert np.isnan(raw.box[:, :2]).all() and np.isneginf(raw.past[:, 4]).all()


# --- the zip reader ------------------------------------------------------------------------


def _zip(path: Path, members: list[tuple[str, bytes, int]]) -> Path:
    with zipfile.ZipFile(path, "w") as z:
        for name, data, method in members:
            z.writestr(zipfile.ZipInfo(name), data, compress_type=method)
    return path


@pytest.mark.filterwarnings("ignore:Duplicate name:UserWarning")
def test_zip_reader_reads_what_zipfile_reads(tmp_path: Path) -> None:
    payload = json.dumps([{"a": i} for i in range(200)]).encode()
    z = _zip(
        tmp_path / "a.zip",
        [
            ("r/stored.json", payload, zipfile.ZIP_STORED),
            ("r/deflated.json", payload, zipfile.ZIP_DEFLATED),
            ("r/bzip2.json", payload, zipfile.ZIP_BZIP2),  # through zipfile
            ("r/lzma.json", b"[1]", zipfile.ZIP_LZMA),
            ("r/ünïcode.json", b"[2]", zipfile.ZIP_DEFLATED),
            ("r/empty.json", b"", zipfile.ZIP_DEFLATED),
            ("r/twice.json", b"[3]", zipfile.ZIP_DEFLATED),
            ("r/twice.json", b"[4]", zipfile.ZIP_DEFLATED),
            ("r/other.txt", b"x", zipfile.ZIP_DEFLATED),
        ],
    )
    src = ZipSource(z)
    with zipfile.ZipFile(z) as ref:
        assert src.names() == [n for n in ref.namelist() if n.endswith((".json", ".csv"))]
        for name in set(src.names()):
            assert src.read(name) == ref.read(name), name
            info = ref.getinfo(name)
            assert src.digest_hint(name) == f"crc32:{info.CRC:08x}:{info.file_size}"
    worker = src.for_worker()  # the directory travels, the mapping does not
    assert worker._dir is not None and worker._map is None
    assert worker.read("r/deflated.json") == payload


def test_a_corrupt_member_fails_naming_it(tmp_path: Path) -> None:
    payload = json.dumps(list(range(500))).encode()
    z = _zip(tmp_path / "a.zip", [("r/a.json", payload, zipfile.ZIP_DEFLATED),
                                  ("r/b.json", payload, zipfile.ZIP_STORED)])  # fmt: skip
    raw = bytearray(z.read_bytes())
    with zipfile.ZipFile(z) as ref:
        for name in ("r/a.json", "r/b.json"):
            info = ref.getinfo(name)
            raw[info.header_offset + 30 + len(name) + 40] ^= 0xFF  # inside the data
    z.write_bytes(bytes(raw))
    src = ZipSource(z)
    for name in ("r/a.json", "r/b.json"):
        with pytest.raises(IngestError, match=re.escape(f"a.zip:{name}: cannot read member")):
            src.read(name)


def test_a_truncated_zip_is_not_a_readable_archive(tmp_path: Path) -> None:
    z = _zip(tmp_path / "a.zip", [("r/a.json", b"[1]" * 1000, zipfile.ZIP_DEFLATED)])
    z.write_bytes(z.read_bytes()[:-30])
    with pytest.raises(IngestError, match="not a readable zip archive"):
        ZipSource(z).names()


# --- discover: one reading per folder --------------------------------------------------------


def _discover_per_member(names, profile, dataset):
    """The per-member reading that ``discover`` replaces (one source), literally."""
    takes: dict[str, TakeFiles] = {}
    folders: dict[tuple[str, str], set[str]] = {}
    cam_norm, ignored = [], 0
    twice = {n for n in names if names.count(n) > 1}
    for name in dict.fromkeys(names):
        m = layout_mod._MEMBER.search(name)
        if m is None:
            if layout_mod._CAM_NORM.search(name):
                cam_norm.append((0, name))
            else:
                ignored += 1
            continue
        rest = m["rest"] or ""
        fk, meta = layout_mod._FRAME_KIND.match(rest), layout_mod._META.match(rest)
        if not (m["gt"] or fk or meta):
            ignored += 1
            continue
        subject, take = profile.folder_name(m["subject"]), profile.folder_name(m["take"])
        key = f"{dataset}/{subject}/{m['task']}/{take}"
        tf = takes.get(key)
        if tf is None:
            tf = takes[key] = TakeFiles(dataset, profile, subject, m["task"], take)
            if (problem := layout_mod._task_problem(m["task"])) is not None:
                tf.problems.append(problem)
        if name in twice:
            tf.problems.append(f"{name}: the member name occurs twice in its source")
        kind = "gt" if m["gt"] else fk["kind"] if fk else "metadata"
        if kind != "gt":
            folders.setdefault((key, kind), set()).add(name[: m.end("take")])
        if fk:
            f = layout_mod._FRAME_FILE.match(fk["file"])
            if f is None:
                tf.problems.append(
                    f"{name}: unexpected file name in {fk['kind']}/ (expected frame_<n>.json, "
                    "n without leading zeros)"
                )
                continue
            frames = tf.objects if fk["kind"] == "3d_objects" else tf.relations
            frames[int(f["frame"])] = (0, name)
        elif m["gt"]:
            tf.ground_truth.append((0, name))
        else:
            if tf.metadata is not None:
                tf.problems.append(f"two metadata.csv: {tf.metadata[1]} and {name}")
            tf.metadata = (0, name)
    for (key, kind), where in folders.items():
        if len(where) > 1:
            a, b = sorted(where)[:2]
            takes[key].problems.append(
                f"{kind} files of one take from two folders: {a} (source 0) and "
                f"{b} (source 0); two recordings would be merged"
            )
    return dict(sorted(takes.items())), cam_norm, ignored


PARTS = st.sampled_from(
    ["subject_1", "subject0", "subject_01", "task_1_k_cooking", "task_x", "take_0", "take_00",
     "take_1", "3d_objects", "spatial_relations", "rgb", "metadata.csv", "frame_0.json",
     "frame_01.json", "frame_1.json", "take_1.json", "take_0.json", "x", "", "a\nb",
     "frame_2.json\n", "take_3.json\n", "metadata.csv\n", "cam_norm.json", "..", "\x00"]
)  # fmt: skip
NAMES = st.lists(
    st.lists(PARTS, min_size=1, max_size=7).map("/".join), min_size=1, max_size=14
).map(lambda ns: ns + ns[:2])


@FUZZ
@given(names=NAMES)
@example(names=["subject_1/task_1_k_cooking/take_0/3d_objects/frame_0.json",
                "subject_1/task_1_k_cooking/take_0/3d_objects/frame_1.json\n",
                "subject_1/task_1_k_cooking/take_0.json"])  # fmt: skip
def test_discover_reads_folders_as_each_member_would(names: list[str]) -> None:
    got = discover([names], [OPTITRACK], ["opt"])
    takes, cam_norm, ignored = _discover_per_member(names, OPTITRACK, "opt")
    assert {k: vars(v) for k, v in got.takes.items()} == {k: vars(v) for k, v in takes.items()}
    assert (got.cam_norm, got.ignored) == (cam_norm, ignored)


def test_discover_on_a_kit_layout() -> None:
    names = [
        f"bimacs_derived_data/subject_{s}/task_1_k_cooking/take_{k}/{kind}/frame_{t}.json"
        for s in (1, 2) for k in range(3) for kind in ("3d_objects", "spatial_relations")
        for t in range(40)
    ] + [f"gt/subject_{s}/task_1_k_cooking/take_{k}.json" for s in (1, 2) for k in range(3)]
    got = discover([names], [KIT], ["kit"])
    takes, _, ignored = _discover_per_member(names, KIT, "kit")
    assert {k: vars(v) for k, v in got.takes.items()} == {k: vars(v) for k, v in takes.items()}
    assert len(got.takes) == 6 and got.ignored == ignored == 0


# --- the compiled relation kernel ------------------------------------------------------------


@pytest.mark.skipif(_numba_kernel() is None, reason="numba is not installed")
@pytest.mark.parametrize(
    "config",
    [RelationConfig(), RelationConfig(mode="corrected", zeta=0.25), RelationConfig(past_offset=2)],
)
def test_the_kernel_gives_the_numpy_engines_masks(config: RelationConfig) -> None:
    rng = np.random.default_rng(0)
    for _ in range(60):
        T, N = int(rng.integers(1, 12)), int(rng.integers(0, 8))
        lo = rng.integers(-3, 3, (T, N, 3)) * rng.choice([1.0, 0.5, 0.25])  # ties on purpose
        b = np.empty((T, N, 6))
        b[..., 0::2], b[..., 1::2] = lo, lo + rng.integers(0, 3, (T, N, 3))
        pb = b + rng.integers(-1, 2, (T, N, 6)) * 0.25
        pb[..., 1::2] = np.maximum(pb[..., 1::2], pb[..., 0::2])
        b[rng.random((T, N)) < 0.1, 0] = np.nan
        pb[rng.random((T, N)) < 0.1, 3] = np.inf
        valid, past_valid = rng.random((T, N)) < 0.85, rng.random((T, N)) < 0.9
        args = (b, pb, valid, config)
        want = compute_relations(*args, past_valid=past_valid, engine="numpy")
        got = compute_relations(*args, past_valid=past_valid, engine="numba")
        np.testing.assert_array_equal(got, want)
