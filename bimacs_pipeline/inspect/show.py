"""``bimacs show``: one take at one frame as a PNG: the scene, its relations and the labels.

Panels, all at the chosen frame ``f``:

* **top view** (x right, z towards the camera; looking down) and **side view** (z, y up): each
  instance's box outline where the folder has boxes (an ingested dataset), or its centre where
  it has only node positions (a shard folder: what the model sees, after preprocessing; an
  augmented copy such as ``#mirror`` shows the mirrored scene). The left hand is blue, the right
  hand red, every object its own colour; a faint trail is each centre's path over the frame
  range (``--frames A:B``) or over the second before ``f``. Instances not detected at ``f`` are
  drawn dashed at their last valid place;
* **relations at f**: the relation graph as its adjacency matrix, row = subject, column =
  object, each cell the abbreviations of the relations that hold (legend underneath); the cell
  colour is the number of relations;
* **timelines**: per hand its (action, object) segments over the whole take, coloured by
  action and labelled where wide enough; a black line marks ``f`` and a band the frame range;
* on shards, **the model's window at f**: the H history frames (every S-th, clamped at the
  take's start) as triangles above the timelines and hollow circles in the scene, the P target
  frames (every future stride, those before the end) as triangles below and crosses.

With ``--frames A:B`` the scene is drawn at ``f = B - 1`` (the end of the range).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from bimacs_pipeline.errors import BimacsError
from bimacs_pipeline.inspect.source import TakeView, open_folder
from bimacs_pipeline.io import atomic_save_figure
from bimacs_pipeline.runs import runs
from bimacs_pipeline.vocab import ACTIONS, OBJECT_ID, OBJECTS, RELATIONS

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

HAND_COLOURS = {OBJECT_ID["left_hand"]: "tab:blue", OBJECT_ID["right_hand"]: "tab:red"}
#: object colours: tab10 without its blue and red, which mean the hands
OBJECT_COLOURS = (
    "tab:green",
    "tab:orange",
    "tab:purple",
    "tab:brown",
    "tab:olive",
    "tab:cyan",
    "tab:pink",
    "tab:gray",
    "gold",
    "black",
)
ABBREV = {
    "contact": "C",
    "above": "ab",
    "below": "be",
    "left of": "L",
    "right of": "R",
    "behind of": "bh",
    "in front of": "fr",
    "inside": "in",
    "surround": "su",
    "moving together": "mt",
    "halting together": "ht",
    "fixed moving together": "fmt",
    "getting close": "gc",
    "moving apart": "ma",
    "stable": "st",
    "temporal": "t",
}


def parse_frames(
    frame: int | None, frames: str | None, n_frames: int, fps: float = 30.0
) -> tuple[int, int, int]:
    """(frame shown, range start, range end exclusive) from ``--frame N`` / ``--frames A:B``.

    Neither: the middle frame, with the second before it as the range. Negative indices count
    from the end, as in Python. Out of range is an error naming the take's frames."""
    if frame is not None and frames is not None:
        raise BimacsError("give --frame or --frames, not both")
    last = n_frames - 1

    def idx(i: int) -> int:
        j = i + n_frames if i < 0 else i
        if not 0 <= j <= last:
            raise BimacsError(f"frame {i} is outside the take's frames 0..{last}")
        return j

    if frames is not None:
        try:
            a_s, b_s = frames.split(":")
            a = idx(int(a_s)) if a_s else 0
            end = int(b_s) if b_s else n_frames
        except ValueError:
            raise BimacsError(f"--frames {frames!r}: expected A:B, e.g. 100:200") from None
        if end > n_frames:
            raise BimacsError(f"--frames {frames!r}: the take has frames 0..{last} only")
        b = idx(end - 1) + 1 if end > 0 else end + n_frames
        if b <= a:
            raise BimacsError(f"--frames {frames!r}: empty range")
        return b - 1, a, b
    f = idx(frame) if frame is not None else n_frames // 2
    return f, max(0, f - round(fps)), f + 1


def instance_colours(view: TakeView) -> list[str]:
    """A colour per instance: the hands' fixed colours, objects in turn."""
    out, k = [], 0
    for oid in view.object_ids:
        if int(oid) in HAND_COLOURS:
            out.append(HAND_COLOURS[int(oid)])
        else:
            out.append(OBJECT_COLOURS[k % len(OBJECT_COLOURS)])
            k += 1
    return out


def _last_valid(view: TakeView, f: int) -> np.ndarray:
    """(N,) the last frame <= f at which each instance is valid, -1 if none."""
    frames = np.where(view.valid[: f + 1], np.arange(f + 1)[:, None], -1)  # (f+1, N)
    return frames.max(axis=0)


def window_frames(view: TakeView, f: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Shards only: the history frames the model reads at f (clamped at the take's start, as
    the windows are) and the target frames it predicts (those before the take's end)."""
    if view.history_offsets is None or view.future_offsets is None:
        return None
    future = f + view.future_offsets
    return np.maximum(f + view.history_offsets, 0), future[future < view.n_frames]


def _scene(ax: Axes, view: TakeView, f: int, a: int, b: int, axes: tuple[int, int]) -> None:
    """One projection of the scene at frame f (axes: which two of x, y, z)."""
    from matplotlib.patches import Rectangle

    i, j = axes
    colours = instance_colours(view)
    at = _last_valid(view, f)
    window = window_frames(view, f)
    for n, name in enumerate(view.instances):
        c = colours[n]
        trail = view.centres[a:b, n]  # (L, 3) NaN where invalid
        ax.plot(trail[:, i], trail[:, j], "-", color=c, alpha=0.35, lw=1)
        if window is not None:  # the model's input (hollow) and targets (crosses) at f
            hist, fut = view.centres[window[0], n], view.centres[window[1], n]
            ax.plot(hist[:, i], hist[:, j], "o", mfc="none", color=c, ms=4, alpha=0.8)
            ax.plot(fut[:, i], fut[:, j], "x", color=c, ms=4, alpha=0.8)
        if at[n] < 0:
            continue
        dashed = at[n] != f
        style = {"ls": "--" if dashed else "-", "alpha": 0.5 if dashed else 1.0}
        if view.boxes is not None:
            box = view.boxes[at[n], n]
            lo, hi = box[2 * i], box[2 * i + 1]
            lo2, hi2 = box[2 * j], box[2 * j + 1]
            ax.add_patch(
                Rectangle((lo, lo2), hi - lo, hi2 - lo2, fill=False, color=c, lw=1.8, **style)
            )
        p = view.centres[at[n], n]
        ax.plot(p[i], p[j], "o", color=c, ms=6, alpha=style["alpha"])
        ax.annotate(
            name + (f" (last seen {at[n]})" if dashed else ""),
            (p[i], p[j]),
            xytext=(4, 4),
            textcoords="offset points",
            fontsize=7,
            color=c,
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.grid(alpha=0.3)


def _relation_matrix(ax: Axes, view: TakeView, f: int) -> None:
    masks = view.relations[f].astype(np.int64)  # (N, N)
    bits = (masks[..., None] >> np.arange(len(RELATIONS))) & 1  # (N, N, R)
    counts = bits.sum(-1)
    N = view.n_nodes
    ax.imshow(counts, cmap="Greys", vmin=0, vmax=max(int(counts.max()), 1) * 2.5)
    ax.set_xticks(range(N))
    ax.set_yticks(range(N))
    colours = instance_colours(view)
    ax.set_xticklabels(view.instances, rotation=45, ha="right", fontsize=7)
    ax.set_yticklabels(view.instances, fontsize=7)
    for tick, c in zip(ax.get_xticklabels(), colours):
        tick.set_color(c)
    for tick, c in zip(ax.get_yticklabels(), colours):
        tick.set_color(c)
    abbrev = [ABBREV[r] for r in RELATIONS]
    for s, o in zip(*np.nonzero(counts)):
        text = ",".join(abbrev[r] for r in np.flatnonzero(bits[s, o]))
        ax.text(o, s, text, ha="center", va="center", fontsize=6)
    ax.set_xlabel("object", fontsize=8)
    ax.set_ylabel("subject", fontsize=8)
    legend = "  ".join(f"{ABBREV[r]}={r}" for r in RELATIONS)
    ax.set_title(f"relations at frame {f} (subject row, object column)", fontsize=9)
    ax.text(
        0.5, -0.32, legend, transform=ax.transAxes, ha="center", va="top", fontsize=6, wrap=True
    )


def _timelines(ax: Axes, view: TakeView, f: int, a: int, b: int) -> None:
    import matplotlib.pyplot as plt

    # pale colours per action (tab20's light half, then tab20b), so that no action reads as
    # the saturated blue and red of the hands in the scene panels
    pale = [*plt.get_cmap("tab20").colors[1::2], *plt.get_cmap("tab20b").colors[2::4]]
    for h in range(2):
        act, obj = view.action[:, h], view.object_[:, h]
        starts, ends, _ = runs(np.stack([act, obj], 1))
        y = 1 - h
        for s, e in zip(starts, ends):
            aid, oid = int(act[s]), int(obj[s])
            colour = pale[aid % len(pale)] if aid >= 0 else "white"
            ax.broken_barh(
                [(s, e - s)],
                (y - 0.4, 0.8),
                facecolors=colour,
                edgecolor="k",
                lw=0.5,
                hatch=None if aid >= 0 else "//",
            )
            label = ACTIONS[aid] if aid >= 0 else "unlabelled"
            if oid >= 0 and oid < len(OBJECTS):
                label += "\n" + OBJECTS[oid]
            if (e - s) > 0.035 * view.n_frames:
                ax.text((s + e) / 2, y, label, ha="center", va="center", fontsize=6.5)
    ax.axvspan(a - 0.5, b - 0.5, color="gold", alpha=0.25)
    ax.axvline(f, color="k", lw=1.5)
    if (window := window_frames(view, f)) is not None:
        ax.plot(
            window[0],
            np.full(len(window[0]), 1.5),
            "v",
            color="k",
            ms=4,
            label=f"history read at {f} (H={len(window[0])})",
        )
        ax.plot(
            window[1],
            np.full(len(window[1]), -0.5),
            "^",
            color="tab:purple",
            ms=4,
            label=f"targets predicted at {f} (P={len(window[1])})",
        )
        ax.legend(loc="upper right", fontsize=7, ncol=2, framealpha=0.8)
    cur = []
    for h in range(2):
        aid, oid = int(view.action[f, h]), int(view.object_[f, h])
        cur.append(
            (ACTIONS[aid] if aid >= 0 else "unlabelled")
            + (f" {OBJECTS[oid]}" if 0 <= oid < len(OBJECTS) else "")
        )
    ax.set_yticks([1, 0])
    ax.set_yticklabels(["left hand", "right hand"])
    ax.set_xlim(0, view.n_frames)
    ax.set_ylim(-0.7, 1.7)
    ax.set_xlabel(f"frame ({view.fps:g} fps; the take lasts {view.n_frames / view.fps:.1f} s)")
    ax.set_title(
        f"frame {f} = {f / view.fps:.2f} s: left hand {cur[0]}, right hand {cur[1]}", fontsize=9
    )


def show_figure(view: TakeView, f: int, a: int, b: int) -> Figure:
    """The figure of ``view`` at frame ``f`` with the range [a, b) (see the module docstring)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(17, 10))
    gs = fig.add_gridspec(2, 3, height_ratios=[2.4, 1], width_ratios=[1, 1, 1.15])
    top, side = fig.add_subplot(gs[0, 0]), fig.add_subplot(gs[0, 1])
    _scene(top, view, f, a, b, (0, 2))
    top.set_xlabel("x [m] (camera right)")
    top.set_ylabel("z [m] (towards the camera)")
    top.set_title("top view", fontsize=9)
    _scene(side, view, f, a, b, (2, 1))
    side.set_xlabel("z [m] (towards the camera)")
    side.set_ylabel("y [m] (up)")
    side.set_title("side view", fontsize=9)
    _relation_matrix(fig.add_subplot(gs[0, 2]), view, f)
    _timelines(fig.add_subplot(gs[1, :]), view, f, a, b)
    what = "boxes as ingested" if view.boxes is not None else "node positions from the shards"
    fig.suptitle(f"{view.take_id}: frame {f} of {view.n_frames} ({what})")
    fig.tight_layout()
    return fig


def show_take(
    folder: str | Path,
    take: str,
    out: str | Path,
    frame: int | None = None,
    frames: str | None = None,
) -> tuple[Path, TakeView, int]:
    """Write the PNG of ``take`` of a dataset or shard folder; returns (path, view, frame)."""
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise BimacsError(f"{out}: only PNG is written; give a .png file")
    view = open_folder(folder).load(take)
    if view.n_frames == 0:
        raise BimacsError(f"{view.take_id} has no frames")
    f, a, b = parse_frames(frame, frames, view.n_frames, view.fps)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_save_figure(show_figure(view, f, a, b), out, dpi=110)
    return out, view, f
