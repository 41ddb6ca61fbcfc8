"""Why a_{t+1} sits at repeat-current: the switches each finished run predicts for t + stride.

For every finished run below a ``taskgraph cv`` (or sweep experiment) folder, on its own test
takes (``metrics.json``'s ``test_takes``): how often the action changes between t and
t + stride, and for repeat-current, the stage-1 classifier (``next_action``) and the first
horizon step (``horizon_action[:, :, 0]``, the same target, read by the decoder that sees the
segment history): accuracy, the switches predicted, how many of them are right (their
precision; a right switch is a caught true switch, so right / true is the recall) and how many
are said where the action stays. A predictor's a_{t+1} is repeat-current's plus its right
switches minus those said where the action stays, so it beats the floor exactly when the first
outnumber the second.

    python scripts/next_step_switches.py --shards runs/shards/mixed --runs runs/cv_mixed/mpnn
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from bimacs_pipeline.graphs import read_store
from bimacs_pipeline.graphs.store import GraphStore
from taskgraph_models.bundle import Bundle
from taskgraph_models.data import GraphWindows


@torch.no_grad()
def switch_counts(store: GraphStore, run: Path) -> dict[str, dict[str, float]]:
    """Per predictor (repeat, stage1, horizon1): accuracy, predicted switches, the right ones,
    those said where the action stays, and the true switches, over the hand-samples the a_{t+1}
    metric scores (next label set)."""
    b = Bundle.from_pretrained(run / "final")
    ids = set(json.loads((run / "metrics.json").read_text())["test_takes"])
    takes = np.array([k for k, t in enumerate(store.meta.takes) if t["take_id"] in ids])
    ds = GraphWindows(store, takes, b.standardiser.to_dict())
    model = b.model.eval()
    cur, y, s1, h1 = [], [], [], []
    for batch in ds.iter_batches(256, shuffle=False):
        out = model(batch)
        cur.append(batch["action"].reshape(-1))  # (B, 2) -> (2B,)
        y.append(batch["next_action"].reshape(-1))
        s1.append(out["next_action"].argmax(-1).reshape(-1))
        h1.append(out["horizon_action"][:, :, 0].argmax(-1).reshape(-1))  # step 1 = t + stride
    cur_, y_ = torch.cat(cur).numpy(), torch.cat(y).numpy()
    keep = y_ >= 0  # as the metric: a sample whose current hand is unlabelled counts too
    cur_, y_ = cur_[keep], y_[keep]
    true_switch = y_ != cur_
    rows: dict[str, dict[str, float]] = {}
    for name, pred in (("repeat", cur_), ("stage1", torch.cat(s1).numpy()[keep]),
                       ("horizon1", torch.cat(h1).numpy()[keep])):  # fmt: skip
        said = pred != cur_
        right = said & (pred == y_)
        rows[name] = {"acc": float(np.mean(pred == y_)), "switches": int(said.sum()),
                      "right": int(right.sum()), "on_stay": int((said & ~true_switch).sum()),
                      "true": int(true_switch.sum()), "n": len(y_)}  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shards", type=Path, required=True)
    ap.add_argument("--runs", type=Path, required=True, help="folder holding run folders")
    args = ap.parse_args()
    torch.set_num_threads(1)
    store = read_store(args.shards)
    table = Table("run", "switch rate", "predictor", "a_{t+1}", "switches said", "right",
                  "precision", "right / true", "said on a stay")  # fmt: skip
    for run in sorted(p.parent for p in args.runs.rglob("metrics.json")):
        rows = switch_counts(store, run)
        for i, (name, r) in enumerate(rows.items()):
            prec = f"{r['right'] / r['switches']:.2f}" if r["switches"] else "-"
            table.add_row(str(run.relative_to(args.runs)) if i == 0 else "",
                          f"{r['true'] / r['n']:.3f}" if i == 0 else "", name,
                          f"{100 * r['acc']:.1f}", str(r["switches"]), str(r["right"]), prec,
                          f"{r['right']} / {r['true']}", str(r["on_stay"]))  # fmt: skip
    Console().print(table)


if __name__ == "__main__":
    main()
