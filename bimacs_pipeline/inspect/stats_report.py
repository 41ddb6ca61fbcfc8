"""``bimacs stats --out DIR``: the report as files, ``stats.md``, ``stats.json`` and ``stats.png``.

The figure has two panels: the segment durations per action (both hands, seconds; one box per
action, the number of segments under its name) and the object presence per take and object
class (the share of frames in which an instance of the class is detected; blank where the take
has no instance of the class). Matplotlib runs headless (Agg); files are written atomically.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from bimacs_pipeline.inspect.stats import Stats, markdown
from bimacs_pipeline.io import atomic_save_figure, atomic_write_bytes, atomic_write_json

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def stats_figure(stats: Stats) -> Figure:
    """Action durations (left) and object presence (right) as one figure."""
    import matplotlib  # imported here: a second of start-up that only plotting pays

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [a for a, d in stats.durations.items() if len(d)]
    K = len(stats.takes)
    fig, (ax_d, ax_p) = plt.subplots(
        1, 2, figsize=(15, max(5.0, 1.5 + 0.22 * K)), gridspec_kw={"width_ratios": [1.3, 1]}
    )
    if names:
        mpl = tuple(int(x) for x in matplotlib.__version__.split(".")[:2])
        horizontal = {"orientation": "horizontal"} if mpl >= (3, 10) else {"vert": False}
        ax_d.boxplot([stats.durations[a] for a in names], showfliers=True, **horizontal)
        ax_d.set_yticks(range(1, len(names) + 1))
        ax_d.set_yticklabels([f"{a} ({len(stats.durations[a])})" for a in names])
        ax_d.invert_yaxis()
    ax_d.set_xlabel("segment duration [s]")
    ax_d.set_title("action segments, both hands (number of segments)")
    ax_d.grid(axis="x", alpha=0.3)

    im = ax_p.imshow(
        np.ma.masked_invalid(stats.presence),
        aspect="auto",
        cmap="viridis",
        vmin=0,
        vmax=1,
        interpolation="nearest",
    )
    if stats.presence.size <= 800:  # dropouts are rare: print the share where it is not 100 %
        for (r, c), x in np.ndenumerate(stats.presence):
            if not np.isnan(x) and x < 1:
                ax_p.text(c, r, f"{100 * x:.1f}%", ha="center", va="center", fontsize=6)
    ax_p.set_xticks(range(len(stats.presence_objects)))
    ax_p.set_xticklabels(stats.presence_objects, rotation=45, ha="right")
    ax_p.set_yticks(range(K))
    ax_p.set_yticklabels(  # shard take ids carry their augmentation (#mirror)
        [t.take_id for t in stats.takes], fontsize=max(4, min(8, 400 // max(K, 1)))
    )
    ax_p.set_title("object presence: share of frames detected")
    fig.colorbar(im, ax=ax_p, fraction=0.04)
    fig.suptitle(f"{stats.root} ({stats.kind}): {K} takes")
    fig.tight_layout()
    return fig


def _json(stats: Stats) -> dict:
    return {
        "root": str(stats.root),
        "kind": stats.kind,
        "takes": [
            {
                **t.__dict__,
                "seconds": t.seconds,
                "segments": list(t.segments),
                "action_counts": t.action_counts.tolist(),
                "action_seconds": t.action_seconds.round(4).tolist(),
            }
            for t in stats.takes
        ],
        "by_subject_task": [
            {
                **g,
                "action_counts": g["action_counts"].tolist(),
                "action_seconds": g["action_seconds"].round(4).tolist(),
            }
            for g in stats.by_subject_task()
        ],
        "actions": {
            a: {"segments": list(stats.action_segments[a]), "durations_s": d.round(4).tolist()}
            for a, d in stats.durations.items()
        },
        "presence": {
            "objects": stats.presence_objects,
            "share": [[None if np.isnan(x) else float(x) for x in row] for row in stats.presence],
        },
        "relations": {
            "counts": stats.relation_counts.tolist(),
            "pair_frames": stats.pair_frames,
        },
    }


def write_stats(stats: Stats, out: str | Path) -> list[Path]:
    """``out/stats.md``, ``out/stats.json`` and ``out/stats.png``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    md, js, png = out / "stats.md", out / "stats.json", out / "stats.png"
    atomic_write_bytes(md, markdown(stats).encode())
    atomic_write_json(js, _json(stats))
    atomic_save_figure(stats_figure(stats), png)
    return [md, js, png]
