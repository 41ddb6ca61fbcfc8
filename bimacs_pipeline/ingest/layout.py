"""Finding takes in sources by folder names, never by fixed root paths.

The ``<subject>/<task>/<take>`` levels are recognised wherever they sit inside a source, so the
unverified root folder of each KIT zip and the ZED ``zed_data/zed_derived_data/`` prefix resolve
to the same take key. Names are identities: a take is keyed by its exact folder names, and the
only aliases are those a source profile declares (``SourceProfile.folder_aliases``: ``subject0``
for ``subject_0``, which the OptiTrack variant writes for one subject). What cannot be filed
under a take without guessing becomes a problem of that take, which then fails with it:

* a file in ``3d_objects/`` or ``spatial_relations/`` that is not ``frame_<n>.json`` (``n``
  without leading zeros: ``frame_01.json`` beside ``frame_1.json`` would be one frame twice);
* one kind of file from two folders (two spellings of a subject inside one tree, or one take in
  two sources): two recordings would be merged into one take;
* a member name that occurs twice in one archive (which copy is meant is unknowable);
* a task folder that is not a task of the vocabulary (or not a plain name).
"""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass, field

from bimacs_pipeline.ingest.profiles import SourceProfile
from bimacs_pipeline.vocab import TASK_ID

#: <subject>/<task>/<take>, then the take's ground truth or a path inside its folder
_MEMBER = re.compile(
    r"(?:^|/)(?P<subject>subject_?\d+)/(?P<task>[^/]+)/(?P<take>take_?\d+)"
    r"(?:(?P<gt>\.json)|/(?P<rest>.+))$"
)
_FRAME_KIND = re.compile(r"^(?P<kind>3d_objects|spatial_relations)/(?P<file>[^/]*)$")
_FRAME_FILE = re.compile(r"^frame_(?P<frame>0|[1-9][0-9]*)\.json$")
_META = re.compile(r"^(?:rgb/)?metadata\.csv$")
_CAM_NORM = re.compile(r"(?:^|/)[^/]*cam_norm[^/]*\.json$")

Member = tuple[int, str]  # (source index, member name)


@dataclass
class TakeFiles:
    """Every input member of one take, across all sources."""

    dataset: str
    profile: SourceProfile
    subject: str
    task: str
    take: str
    objects: dict[int, Member] = field(default_factory=dict)
    relations: dict[int, Member] = field(default_factory=dict)
    ground_truth: list[Member] = field(default_factory=list)
    metadata: Member | None = None
    #: why this take cannot be read as one recording (module docstring); it fails with these
    problems: list[str] = field(default_factory=list)

    @property
    def take_id(self) -> str:
        return f"{self.dataset}/{self.subject}/{self.task}/{self.take}"

    def members(self) -> list[Member]:
        out = sorted(self.objects.values()) + sorted(self.relations.values())
        out += sorted(self.ground_truth)
        if self.metadata is not None:
            out.append(self.metadata)
        return out


@dataclass
class Layout:
    takes: dict[str, TakeFiles]
    cam_norm: list[Member]
    ignored: int  # JSON/CSV members that are not part of any take


def _task_problem(task: str) -> str | None:
    if task in TASK_ID:
        return None
    return f"task folder {task[:80]!r} is not a task of the vocabulary (vocab.TASKS)"


@dataclass(frozen=True)
class _Folder:
    """What a member's folder says about it (see :func:`_folder`): the take it lies in and the
    path from the take folder to the member's own folder."""

    subject: str
    task: str
    take: str
    prefix: str  # name[: end of the take folder]
    rest: str  # the folders between the take folder and the member, each followed by "/"


def _folder(folder: str) -> _Folder | None:
    """The take a member in ``folder`` belongs to, whatever the member's file name, or None
    when the file name decides (a ground-truth ``<take>.json``) or no take is named.

    ``_MEMBER`` reads ``subject/task/take`` followed by ``/`` and anything: with a
    placeholder file name the match, if any, is the one of every file in the folder (its
    leftmost start lies inside the folder, before any match that could use the file name; a
    file name with a newline is read whole instead, as ``.`` and ``$`` treat it apart)."""
    m = _MEMBER.search(f"{folder}/\x00")
    if m is None:
        return None
    return _Folder(m["subject"], m["task"], m["take"], m.string[: m.end("take")], m["rest"][:-1])


def _key(where: _Folder, profile: SourceProfile, dataset: str) -> str:
    subject, take = profile.folder_name(where.subject), profile.folder_name(where.take)
    return f"{dataset}/{subject}/{where.task}/{take}"


def discover(
    names_per_source: list[list[str]], profiles: list[SourceProfile], datasets: list[str]
) -> Layout:
    """Group the members of all sources into takes keyed by ``dataset/subject/task/take``.

    A folder is read once (:func:`_folder`), not once per member: the KIT release has hundreds
    of thousands of frame files in a few thousand folders."""
    takes: dict[str, TakeFiles] = {}
    cam_norm: list[Member] = []
    ignored = 0
    # (take key, kind) -> the folders that hold that kind: (source, path up to the take folder)
    folders: dict[tuple[str, str], set[tuple[int, str]]] = {}
    for si, names in enumerate(names_per_source):
        prof = profiles[si]
        twice = {n for n, c in Counter(names).items() if c > 1}
        seen: dict[str, tuple[_Folder, str] | None] = {}  # folder -> (its take, take key)
        frame_folders: dict[str, tuple[TakeFiles, dict[int, Member]]] = {}
        for name in dict.fromkeys(names):  # each distinct name once, in order
            folder, _, file = name.rpartition("/")
            hot = frame_folders.get(folder)
            if hot is not None and (f := _FRAME_FILE.match(file)) and "\n" not in file:
                # the common case, a frame file in a frame folder seen before: as below
                if twice and name in twice:
                    hot[0].problems.append(f"{name}: the member name occurs twice in its source")
                hot[1][int(f["frame"])] = (si, name)
                continue
            if "\n" in file:  # ``$`` and ``.`` treat a newline apart: the whole name decides
                hit = None
            elif folder in seen:
                hit = seen[folder]
            else:
                w = _folder(folder)
                hit = seen[folder] = None if w is None else (w, _key(w, prof, datasets[si]))
            if hit is not None:
                where, key = hit
                gt, rest = False, where.rest + file
            else:  # a ground-truth file names its take itself, or nothing does
                m = _MEMBER.search(name)
                if m is None:
                    if _CAM_NORM.search(name):
                        cam_norm.append((si, name))
                    else:
                        ignored += 1
                    continue
                gt, rest = m["gt"] is not None, m["rest"] or ""
                where = _Folder(m["subject"], m["task"], m["take"], name[: m.end("take")], rest)
                key = _key(where, prof, datasets[si])
            fk = None if gt else _FRAME_KIND.match(rest)
            if not (gt or fk or _META.match(rest)):
                ignored += 1  # another file inside the take folder
                continue
            tf = takes.get(key)
            if tf is None:
                subject, take = prof.folder_name(where.subject), prof.folder_name(where.take)
                tf = takes[key] = TakeFiles(datasets[si], prof, subject, where.task, take)
                if (problem := _task_problem(where.task)) is not None:
                    tf.problems.append(problem)
            if name in twice:
                tf.problems.append(f"{name}: the member name occurs twice in its source")
            kind = "gt" if gt else fk["kind"] if fk else "metadata"
            if kind != "gt":
                folders.setdefault((key, kind), set()).add((si, where.prefix))
            if fk:
                f = _FRAME_FILE.match(fk["file"])
                if f is None:
                    tf.problems.append(
                        f"{name}: unexpected file name in {fk['kind']}/ (expected frame_<n>.json, "
                        "n without leading zeros)"
                    )
                    continue
                frames = tf.objects if fk["kind"] == "3d_objects" else tf.relations
                frames[int(f["frame"])] = (si, name)
                if hit is not None:
                    frame_folders[folder] = (tf, frames)
            elif gt:
                tf.ground_truth.append((si, name))
            else:
                if tf.metadata is not None:
                    tf.problems.append(f"two metadata.csv: {tf.metadata[1]} and {name}")
                tf.metadata = (si, name)
    for (key, kind), where_ in folders.items():
        if len(where_) > 1:
            a, b = sorted(where_)[:2]
            takes[key].problems.append(
                f"{kind} files of one take from two folders: {a[1]} (source {a[0]}) and "
                f"{b[1]} (source {b[0]}); two recordings would be merged"
            )
    return Layout(dict(sorted(takes.items())), cam_norm, ignored)
