"""How much of a person's motion targets no model can predict: short spikes of the box centres.

For every person in a shard folder, over their original takes (no augmented copies): each
valid box centre's deviation from a running median of its own track (``--window`` frames,
valid frames only). A spike shorter than half the window that falls on a target frame starts
after the model's last frame (the first target is ``stride`` frames ahead), so no model can
predict it; its RMS is a lower bound of the motion RMSE on that person (longer artefacts, which
the median follows, are not counted). Printed per person: the RMS deviation, the share of
entries more than 5 and 10 cm off, and the share of the mean square that those 5 cm ones hold.

    python scripts/target_spikes.py --shards runs/shards/mixed [--window 11]

(docs/training.md, "Where a_{t+1} is lost", last paragraph.)
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.ndimage import median_filter

from bimacs_pipeline.graphs import read_store


def deviations(store, takes: list[int], window: int) -> np.ndarray:
    """(E,) metres: every valid box centre's distance to its track's running median."""
    out = []
    for k in takes:
        a, b = store.take_offset[k], store.take_offset[k + 1]
        pos, valid = store.pos[a:b].astype(np.float64), store.valid[a:b]  # (T, N, 3), (T, N)
        for n in range(store.n_nodes[k]):  # a loop over tracks; each is filtered whole
            track = pos[valid[:, n], n]  # (T_n, 3) valid frames, in order
            if len(track) < window:
                continue
            smooth = median_filter(track, size=(window, 1), mode="nearest")
            out.append(np.linalg.norm(track - smooth, axis=1))
    return np.concatenate(out) if out else np.zeros(0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shards", required=True)
    ap.add_argument("--window", type=int, default=11, help="running-median window (frames)")
    args = ap.parse_args()
    store = read_store(args.shards)
    people = sorted({(t["dataset"], t["subject"]) for t in store.meta.takes})
    for dataset, subject in people:
        mine = [t for t in store.meta.takes if (t["dataset"], t["subject"]) == (dataset, subject)]
        takes = [t["take_idx"] for t in mine if not t["augmentation"]]  # the original takes
        d = deviations(store, takes, args.window)
        if not len(d):
            print(f"{dataset}/{subject}: no track of {args.window} valid frames")
            continue
        sq = d**2
        print(f"{dataset}/{subject}: {len(takes)} takes, {len(d):,} entries; RMS deviation "
              f"{np.sqrt(sq.mean()) * 1000:.1f} mm; > 5 cm {np.mean(d > 0.05) * 100:.2f} %, "
              f"> 10 cm {np.mean(d > 0.1) * 100:.2f} %; the > 5 cm entries hold "
              f"{sq[d > 0.05].sum() / sq.sum() * 100:.0f} % of the mean square")  # fmt: skip


if __name__ == "__main__":
    main()
