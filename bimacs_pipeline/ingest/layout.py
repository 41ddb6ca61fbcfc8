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
from itertools import groupby, repeat
from operator import itemgetter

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


#: every name of a source, each followed by a NUL, matched once each: (folder, frame) for a
#: frame file ``<folder>/frame_<n>.json``, ("", "") for any other name (see :func:`_frame_runs`)
_FRAME_NAMES = re.compile(r"([^\0]*)/frame_(0|[1-9][0-9]*)\.json\0|[^\0]*\0")


def _frame_runs(names: list[str]) -> list[tuple[str, list[str], int]] | None:
    """``names`` cut into runs of consecutive names: (folder, frame numbers, run length) for a
    run of frame files of one folder, ("", [], length) for a run of other names; in one regular
    expression pass over the joined names rather than one match per name. None where that
    pass cannot tell the names apart (a name holding a NUL or a newline: ``$`` and ``.``
    treat a newline apart, which the per-name reading handles)."""
    joined = "\0".join(names) + "\0"
    if "\n" in joined or joined.count("\0") != len(names):
        return None
    hits = _FRAME_NAMES.findall(joined)  # one per name: every name ends at its NUL
    runs: list[tuple[str, list[str], int]] = []
    for folder, run in groupby(hits, itemgetter(0)):
        frames = list(map(itemgetter(1), run))
        runs.append((folder, frames if folder else [], len(frames)))
    return runs


class _Filing:
    """Members of one source being filed into the takes of all sources (:func:`discover`)."""

    def __init__(self, layout: Layout, folders: dict, si: int, prof: SourceProfile,
                 dataset: str, twice: set[str]) -> None:  # fmt: skip
        self.layout, self.folders, self.si = layout, folders, si
        self.prof, self.dataset, self.twice = prof, dataset, twice
        self.seen: dict[str, tuple[_Folder, str] | None] = {}  # folder -> (its take, take key)
        self.frame_folders: dict[str, tuple[TakeFiles, dict[int, Member]]] = {}

    def where_of(self, folder: str) -> tuple[_Folder, str] | None:
        """The take ``folder`` lies in and its key (:func:`_folder`, once per folder)."""
        if folder not in self.seen:
            w = _folder(folder)
            self.seen[folder] = None if w is None else (w, _key(w, self.prof, self.dataset))
        return self.seen[folder]

    def take_of(self, where: _Folder, key: str) -> TakeFiles:
        tf = self.layout.takes.get(key)
        if tf is None:
            prof = self.prof
            subject, take = prof.folder_name(where.subject), prof.folder_name(where.take)
            tf = self.layout.takes[key] = TakeFiles(self.dataset, prof, subject, where.task, take)
            if (problem := _task_problem(where.task)) is not None:
                tf.problems.append(problem)
        return tf

    def one(self, name: str) -> None:
        """One member, filed by its folder (read once) or by its own name."""
        si = self.si
        folder, _, file = name.rpartition("/")
        hot = self.frame_folders.get(folder)
        if hot is not None and (f := _FRAME_FILE.match(file)) and "\n" not in file:
            # the common case, a frame file in a frame folder seen before: as below
            if name in self.twice:
                hot[0].problems.append(f"{name}: the member name occurs twice in its source")
            hot[1][int(f["frame"])] = (si, name)
            return
        # ``$`` and ``.`` treat a newline apart: the whole name decides
        hit = None if "\n" in file else self.where_of(folder)
        if hit is not None:
            where, key = hit
            gt, rest = False, where.rest + file
        else:  # a ground-truth file names its take itself, or nothing does
            m = _MEMBER.search(name)
            if m is None:
                if _CAM_NORM.search(name):
                    self.layout.cam_norm.append((si, name))
                else:
                    self.layout.ignored += 1
                return
            gt, rest = m["gt"] is not None, m["rest"] or ""
            where = _Folder(m["subject"], m["task"], m["take"], name[: m.end("take")], rest)
            key = _key(where, self.prof, self.dataset)
        fk = None if gt else _FRAME_KIND.match(rest)
        if not (gt or fk or _META.match(rest)):
            self.layout.ignored += 1  # another file inside the take folder
            return
        tf = self.take_of(where, key)
        if name in self.twice:
            tf.problems.append(f"{name}: the member name occurs twice in its source")
        kind = "gt" if gt else fk["kind"] if fk else "metadata"
        if kind != "gt":
            self.folders.setdefault((key, kind), set()).add((si, where.prefix))
        if fk:
            f = _FRAME_FILE.match(fk["file"])
            if f is None:
                tf.problems.append(
                    f"{name}: unexpected file name in {fk['kind']}/ (expected frame_<n>.json, "
                    "n without leading zeros)"
                )
                return
            frames = tf.objects if fk["kind"] == "3d_objects" else tf.relations
            frames[int(f["frame"])] = (si, name)
            if hit is not None:
                self.frame_folders[folder] = (tf, frames)
        elif gt:
            tf.ground_truth.append((si, name))
        else:
            if tf.metadata is not None:
                tf.problems.append(f"two metadata.csv: {tf.metadata[1]} and {name}")
            tf.metadata = (si, name)

    def frame_run(self, folder: str, frame_numbers: list[str], run: list[str]) -> None:
        """Consecutive frame files ``run`` of one ``folder``: what :meth:`one` does for each,
        in one step where the folder is a take's ``3d_objects/`` or ``spatial_relations/``."""
        hit = self.where_of(folder)
        kind = None if hit is None else _FRAME_KIND.match(hit[0].rest + "frame_0.json")
        if hit is None or kind is None:  # not a take's frame folder: one by one
            for name in run:
                self.one(name)
            return
        where, key = hit
        tf = self.take_of(where, key)
        if self.twice:
            tf.problems.extend(
                f"{n}: the member name occurs twice in its source" for n in run if n in self.twice
            )
        self.folders.setdefault((key, kind["kind"]), set()).add((self.si, where.prefix))
        frames = tf.objects if kind["kind"] == "3d_objects" else tf.relations
        frames.update(zip(map(int, frame_numbers), zip(repeat(self.si), run)))
        self.frame_folders[folder] = (tf, frames)


def discover(
    names_per_source: list[list[str]], profiles: list[SourceProfile], datasets: list[str]
) -> Layout:
    """Group the members of all sources into takes keyed by ``dataset/subject/task/take``.

    A folder is read once (:func:`_folder`), not once per member: the KIT release has hundreds
    of thousands of frame files in a few thousand folders. A run of frame files of one frame
    folder is filed in one step (:func:`_frame_runs`, :meth:`_Filing.frame_run`); every other
    name one by one (:meth:`_Filing.one`), as the module docstring says."""
    layout = Layout({}, [], 0)
    # (take key, kind) -> the folders that hold that kind: (source, path up to the take folder)
    folders: dict[tuple[str, str], set[tuple[int, str]]] = {}
    for si, names in enumerate(names_per_source):
        counts = Counter(names)
        uniq = list(counts)  # each distinct name once, in order
        twice = {n for n, c in counts.items() if c > 1} if len(uniq) < len(names) else set()
        filing = _Filing(layout, folders, si, profiles[si], datasets[si], twice)
        runs = _frame_runs(uniq)
        if runs is None:
            for name in uniq:
                filing.one(name)
            continue
        i = 0
        for folder, frame_numbers, k in runs:
            if folder:
                filing.frame_run(folder, frame_numbers, uniq[i : i + k])
            else:
                for name in uniq[i : i + k]:
                    filing.one(name)
            i += k
    for (key, kind), where in folders.items():
        if len(where) > 1:
            a, b = sorted(where)[:2]
            layout.takes[key].problems.append(
                f"{kind} files of one take from two folders: {a[1]} (source {a[0]}) and "
                f"{b[1]} (source {b[0]}); two recordings would be merged"
            )
    layout.takes = dict(sorted(layout.takes.items()))
    return layout
