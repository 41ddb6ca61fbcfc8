"""How much of a_{t+1}'s timing the scene carries: a dedicated switch classifier on explicit cues.

The switch report (``taskgraph evaluate --switches``) shows every model gets *what* comes next
and misses *when*. This probe asks whether the recordings hold a sharper timing signal than the
models extract. Per (frame t, hand) of a person's original takes it builds explicit cues:

* the current action (one-hot) and the current segment's age, and the other hand's;
* the hand's speed over the last 1, 3 and 10 frames (``--fine``) or over the model's history
  step S only (``--coarse``: what the models see, t and t - S);
* per object node: the distance to the hand at t and its change over the same spans, and the
  hand-object relation bits at t;

and fits a gradient-boosted classifier (scikit-learn's ``HistGradientBoostingClassifier``) for
"the hand's label at t + stride differs from a_t" on the other people, leave one person out. It
prints the AUC on the held-out person and the *oracle* accuracy of the best threshold: a switch
counted right wherever the probability is above the threshold (the next label given), chosen on
the test entries, so an upper bound of a_{t+1} for any model that uses these cues with a perfect
label head. Repeat-current is the accuracy with no switch predicted.

    pip install scikit-learn   # an analysis-only dependency (the `analysis` extra)
    python scripts/switch_probe.py --shards runs/shards/mixed [--coarse] [--object]

(docs/training.md, "How much timing the scene carries".)
"""

from __future__ import annotations

import argparse

import numpy as np

from bimacs_pipeline.graphs import read_store
from bimacs_pipeline.vocab import RELATIONS
from taskgraph_models.training.switches import auc, best_threshold


def cues(store, k: int, fine: bool, target: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One take's (features (T*2, D), switch (T*2,) bool, labelled (T*2,) bool)."""
    sp = store.meta.window
    a, b = store.take_offset[k], store.take_offset[k + 1]
    T = b - a
    pos = store.pos[a:b].astype(np.float64)  # (T, N, 3)
    valid = store.valid[a:b]  # (T, N)
    obj = store.object_ids[k]  # (N,)
    names = store.meta.vocabulary["objects"]
    A = len(store.meta.vocabulary["actions"])
    label = store.action[a:b] if target == "action" else store.object_[a:b]  # (T, 2)
    t = np.arange(T)
    nxt = np.minimum(t + sp.stride, T - 1)
    switch = label[nxt] != label  # (T, 2)
    labelled = (
        (store.action[a:b] >= 0) & (store.action[a:b][nxt] >= 0) & (t + sp.stride < T)[:, None]
    )
    seg = store.segment[a:b]  # (T, 2) global segment
    age = t[:, None] - store.seg_start[seg]  # (T, 2) frames since the segment began
    spans = (1, 3, sp.S) if fine else (sp.S,)
    # hands: node of left_hand / right_hand (hand 0 / 1); objects: every other real node
    hand_node = [int(np.flatnonzero(obj == names.index(n))[0]) for n in ("left_hand", "right_hand")]
    others = [n for n in range(len(obj)) if obj[n] >= 0 and n not in hand_node]
    rows = []
    for h in range(2):  # two hands: a loop of two, the frames are vectorised
        hn = hand_node[h]
        act = np.clip(store.action[a:b, h], 0, A - 1)
        f = [
            np.eye(A)[act],
            np.log1p(age[:, h])[:, None],
            np.eye(A)[np.clip(store.action[a:b, 1 - h], 0, A - 1)],
            np.log1p(age[:, 1 - h])[:, None],
        ]
        for s in spans:
            back = np.maximum(t - s, 0)
            f.append(np.linalg.norm(pos[:, hn] - pos[back, hn], axis=1)[:, None] / s)
        for n in sorted(others, key=lambda n: obj[n]):  # fixed order by object id
            d = np.linalg.norm(pos[:, hn] - pos[:, n], axis=1)  # (T,)
            d = np.where(valid[:, hn] & valid[:, n], d, np.nan)
            f.append(d[:, None])
            for s in spans:
                f.append((d - d[np.maximum(t - s, 0)])[:, None] / s)
            bits = store.edges[a:b, hn, n].astype(np.int64)[:, None] >> np.arange(len(RELATIONS))
            f.append(bits & 1)  # (T, R) relation bits hand -> object at t
        rows.append(np.concatenate(f, axis=1))
    X = np.concatenate(rows, axis=0)  # (2T, D): hand 0's frames, then hand 1's
    return X, switch.T.reshape(-1), labelled.T.reshape(-1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shards", required=True)
    ap.add_argument("--coarse", action="store_true", help="only the model's history step S")
    ap.add_argument("--object", action="store_true", help="o_{t+1}'s switches, not a_{t+1}'s")
    ap.add_argument(
        "--within",
        action="store_true",
        help="fit on the held-out person's other takes instead (leave one take out)",
    )
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    from sklearn.ensemble import HistGradientBoostingClassifier

    store = read_store(args.shards)
    target = "object" if args.object else "action"
    takes = [t for t in store.meta.takes if not t["augmentation"]]
    ids = [store.object_ids[t["take_idx"]] for t in takes]
    kinds = {tuple(sorted(i[i >= 0])) for i in ids}
    if len(kinds) != 1:  # the cue columns are per object id: one object set for every take
        raise SystemExit(f"{args.shards}: the takes hold {len(kinds)} different object sets; "
                         "the probe needs one (shards of one task)")  # fmt: skip
    per = {}
    for t in takes:
        X, y, m = cues(store, t["take_idx"], not args.coarse, target)
        per.setdefault(t["subject_key"], []).append((X[m], y[m]))
    data = {s: (np.concatenate([x for x, _ in v]), np.concatenate([y for _, y in v]))
            for s, v in per.items()}  # fmt: skip
    clf_args = dict(max_iter=300, learning_rate=0.05, early_stopping=True, random_state=args.seed)
    print(
        f"cues: {'coarse (S only)' if args.coarse else 'fine (1, 3, S frames)'}; "
        f"target: {target} at t + stride; {data[next(iter(data))][0].shape[1]} features; "
        f"fit on {'the same person, other takes' if args.within else 'the other people'}"
    )
    print("| held out | entries | switch rate | repeat | AUC | best threshold (oracle label) |")
    print("|---|---:|---:|---:|---:|---:|")

    def fit_predict(parts: list[tuple[np.ndarray, np.ndarray]], X: np.ndarray) -> np.ndarray:
        """P(switch) of the entries ``X`` by a classifier fitted on ``parts``' (X, y) pairs."""
        clf = HistGradientBoostingClassifier(**clf_args)
        clf.fit(np.concatenate([x for x, _ in parts]), np.concatenate([y for _, y in parts]))
        return clf.predict_proba(X)[:, 1]

    for s in sorted(data):
        yte = data[s][1]  # the person's takes in order, as per[s]
        if args.within:  # leave one take out within the person: the scores of every take
            takes_s = per[s]
            p = np.concatenate([fit_predict(takes_s[:i] + takes_s[i + 1 :], x)
                                for i, (x, _) in enumerate(takes_s)])  # fmt: skip
        else:  # leave one person out
            p = fit_predict([data[o] for o in data if o != s], data[s][0])
        print(
            f"| {s} | {len(yte):,} | {yte.mean() * 100:.1f} | {(1 - yte.mean()) * 100:.1f} | "
            f"{auc(yte, p):.3f} | {best_threshold(yte, yte, p) * 100:.1f} |"
        )


if __name__ == "__main__":
    main()
