"""How much of a new person's motion the scene carries: a dedicated regressor on explicit cues.

The MPNN's motion RMSE on a held-out person is 0.59-0.60x hold-position on the OptiTrack folds
and 0.71-0.89x on the ZED ones. This probe asks whether a model that is not a neural network,
fitted on explicit cues, does better, on the same entries and with the same error as the
models' metric (``motion_rmse_m``: the root of the mean squared 3D error in metres over every
(sample, node, prediction step) whose future frame lies inside the take and tracks the node;
the probe also leaves out the few entries whose node is untracked at t). Per (frame t, node n)
of a take's labelled frames it builds:

* the node's object (one-hot) and whether it is each hand, or each hand's current object;
* each hand's current action (one-hot) and the current segment's age;
* the node's displacement over the last 1, 3, S, 2S, 3S, 5S and 9S frames (the models see
  H = 10 steps of S frames), every node's displacement over the last S frames;
* every node's position relative to this one, and this node's own position;
* the relation bits between this node and each hand at t;

and fits one gradient-boosted regressor (scikit-learn's ``HistGradientBoostingRegressor``) per
coordinate of the displacement at each prediction step k (frame t + k * stride, k = 1..P: 3P
regressors) on every ``--every``-th labelled frame of the other people, leave one person out,
with their mirrored copies (as the models fit on them; ``--no-mirror``: without). ``--within``
fits on the same person's other takes instead (leave one take out), an estimate of how much a
person's own habits would add.

It prints hold-position, constant velocity (the last S frames' displacement extrapolated, the
``successor_velocity`` floor) and the probe's RMSE in metres, each with its ratio to hold. With
``--bundle`` (repeatable; the bundles of one fold, ``--subject`` its held-out person) it also
scores their seed ensemble on the same entries, and the mean of the ensemble's and the probe's
displacements: whether the explicit cues hold motion the model misses.

    pip install scikit-learn   # an analysis-only dependency (the `analysis` extra)
    python scripts/motion_probe.py --shards runs/shards/mixed [--within] [--no-mirror]
    python scripts/motion_probe.py --shards S --subject optitrack/subject_0 --bundle RUN/final ...

(docs/training.md, "How much motion the scene carries".)
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from bimacs_pipeline.graphs import read_store
from bimacs_pipeline.vocab import RELATIONS


def cues(store, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One take's (features (M*N, D), displacement targets (M*N, P, 3), mask (M*N, P)) over
    its M labelled frames and N nodes, nodes in object-id order."""
    sp = store.meta.window
    a, b = store.take_offset[k], store.take_offset[k + 1]
    T = b - a
    order = np.argsort(store.object_ids[k])  # nodes by object id: the same columns every take
    obj = store.object_ids[k][order]  # (N,)
    pos = store.pos[a:b][:, order].astype(np.float64)  # (T, N, 3) metres
    edges = store.edges[a:b][:, order][:, :, order]  # (T, N, N)
    names = store.meta.vocabulary["objects"]
    n_obj, A, N = len(names), len(store.meta.vocabulary["actions"]), len(obj)
    hand = [int(np.flatnonzero(obj == names.index(n))[0]) for n in ("left_hand", "right_hand")]
    act = store.action[a:b]  # (T, 2)
    ob = store.object_[a:b]  # (T, 2) object id of each hand's action, -1 none
    t = np.flatnonzero((act >= 0).any(axis=1))  # (M,) labelled frames, as the models' samples
    M = len(t)
    seg = store.segment[a:b][t]  # (M, 2)
    age = t[:, None] - store.seg_start[seg]  # (M, 2) frames
    past = lambda s: pos[np.maximum(t - s, 0)]  # noqa: E731  (M, N, 3) s frames back
    now = pos[t]  # (M, N, 3)
    S = sp.S
    own = [now - past(s) for s in (1, 3, S, 2 * S, 3 * S, 5 * S, 9 * S)]  # 7 x (M, N, 3)
    f = [
        np.broadcast_to(np.eye(n_obj)[obj], (M, N, n_obj)),  # the node's object
        np.broadcast_to(np.eye(N)[hand].T, (M, N, 2)),  # is it hand h
        (obj[None, :, None] == ob[:, None, :]).astype(np.float64),  # (M, N, 2) hand h's object
        np.broadcast_to(np.eye(A)[np.clip(act[t], 0, A - 1)].reshape(M, 1, 2 * A), (M, N, 2 * A)),
        np.broadcast_to(np.log1p(age)[:, None, :], (M, N, 2)),
        *own,
        np.broadcast_to((now - past(S)).reshape(M, 1, N * 3), (M, N, N * 3)),  # every node
        (now[:, None, :, :] - now[:, :, None, :]).reshape(M, N, N * 3),  # (M, N, N*3) m - n
        now,
    ]
    for h in hand:  # relation bits node -> hand h at t: (M, N, R) each
        f.append((edges[t][:, :, h].astype(np.int64)[..., None] >> np.arange(len(RELATIONS))) & 1)
    X = np.concatenate([np.asarray(x, np.float64) for x in f], axis=-1)  # (M, N, D)
    tf = t[:, None] + sp.stride * np.arange(1, sp.P + 1)  # (M, P)
    valid = store.valid[a:b][:, order]  # (T, N)
    fut = np.minimum(tf, T - 1)
    y = pos[fut] - now[:, None]  # (M, P, N, 3) displacement
    y = y.transpose(0, 2, 1, 3)  # (M, P, N, 3) -> (M, N, P, 3)
    # the metric's entries (future frame in the take, node tracked there), and tracked at t
    mask = (tf < T)[:, None, :] & valid[fut].transpose(0, 2, 1) & valid[t][:, :, None]
    cv = (now - past(S))[:, :, None, :] * (np.arange(1, sp.P + 1) * sp.stride / S)[:, None]
    cv = np.where((t >= S)[:, None, None, None], cv, 0.0)  # hold where t - S is before the take
    D = X.shape[-1]
    return (
        X.reshape(M * N, D),
        np.stack([y, cv], 0).reshape(2, M * N, sp.P, 3),  # (target, constant velocity)
        mask.reshape(M * N, sp.P),
    )


def model_displacement(store, paths: list[str], takes: list[int]) -> np.ndarray:
    """(R, P, 3) metres: the seed ensemble of the bundles at ``paths`` on the ``takes``'
    labelled frames, as displacements from the current position, rows as :func:`cues`'."""
    from taskgraph_models.ensemble import load_ensemble

    ensemble, bundles = load_ensemble([Path(p) for p in paths])
    return np.concatenate([_displacement(store, ensemble, bundles[0].standardiser, k)
                           for k in takes])  # fmt: skip


def _displacement(store, ensemble, std, k: int) -> np.ndarray:
    """(M*N, P, 3) metres: ``ensemble``'s displacements on take ``k``'s labelled frames."""
    import torch

    from taskgraph_models.data import GraphWindows

    ds = GraphWindows(store, np.array([k]), std.to_dict())
    with torch.no_grad():
        out = np.concatenate([ensemble(b)["motion"].numpy() for b in ds.iter_batches(512, False)])
    now = store.pos[ds.frames].astype(np.float64)  # (M, N, 3) metres
    disp = std.inverse(out.astype(np.float64)) - now[:, :, None]  # (M, N, P, 3)
    disp = disp[:, np.argsort(store.object_ids[k])]  # nodes by object id, as the cues
    return disp.reshape(-1, *disp.shape[2:])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shards", required=True)
    ap.add_argument("--within", action="store_true",
                    help="fit on the held-out person's other takes")  # fmt: skip
    ap.add_argument("--no-mirror", action="store_true", help="fit without the mirrored copies")
    ap.add_argument("--subject", action="append", help="only these held-out people")
    ap.add_argument("--every", type=int, default=4,
                    help="fit on every n-th labelled frame (neighbours nearly agree)")  # fmt: skip
    ap.add_argument("--bundle", action="append", default=[],
                    help="a bundle of the --subject fold (repeat: an ensemble)")  # fmt: skip
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.bundle and (not args.subject or len(args.subject) != 1 or args.within):
        raise SystemExit("--bundle needs one --subject, the bundles' held-out person, "
                         "and no --within")  # fmt: skip
    from sklearn.ensemble import HistGradientBoostingRegressor

    store = read_store(args.shards)
    ids = {tuple(sorted(store.object_ids[t["take_idx"]])) for t in store.meta.takes}
    if len(ids) != 1:  # the cue columns are per object id: one object set for every take
        raise SystemExit(f"{args.shards}: the takes hold {len(ids)} different object sets; "
                         "the probe needs one (shards of one task)")  # fmt: skip
    P = store.meta.window.P
    # subject -> [(original take index, its cues, its mirrored copies' cues)], one per recording
    per: dict[str, list[tuple[int, tuple, list[tuple]]]] = {}
    by_source = {}
    for t in store.meta.takes:
        by_source.setdefault((t["subject_key"], t["source_take"]), []).append(t)
    for (subj, _), group in sorted(by_source.items()):
        (k,) = [t["take_idx"] for t in group if not t["augmentation"]]
        aug = [cues(store, t["take_idx"]) for t in group if t["augmentation"]]
        per.setdefault(subj, []).append((k, cues(store, k), aug))

    def fit_predict(parts: list[tuple], X: np.ndarray) -> np.ndarray:
        """(len(X), P, 3) displacements by 3P regressors fitted on ``parts``' cue triples."""
        N = store.pos.shape[1]  # nodes per frame (padded)
        # every n-th frame's N rows (a take's rows are frame-major: frame m's nodes together)
        sub = [np.flatnonzero((np.arange(len(p[0])) // N) % args.every == 0) for p in parts]
        Xf = np.concatenate([p[0][i] for p, i in zip(parts, sub)])
        yf = np.concatenate([p[1][0][i] for p, i in zip(parts, sub)])  # (R, P, 3)
        mf = np.concatenate([p[2][i] for p, i in zip(parts, sub)])  # (R, P)
        out = np.zeros((len(X), P, 3))
        for k in range(P):
            for c in range(3):
                reg = HistGradientBoostingRegressor(
                    max_iter=300, learning_rate=0.05, early_stopping=True,
                    random_state=args.seed,
                )  # fmt: skip
                reg.fit(Xf[mf[:, k]], yf[mf[:, k], k, c])
                out[:, k, c] = reg.predict(X)
        return out

    def parts_of(subj: str, skip: int | None = None) -> list[tuple]:
        """The cue triples of a person's takes (but take ``skip``), with their mirrored copies
        unless ``--no-mirror``."""
        out = []
        for i, (_, orig, aug) in enumerate(per[subj]):
            if i != skip:
                out += [orig] + ([] if args.no_mirror else aug)
        return out

    print(f"fit on {'the same person, other takes' if args.within else 'the other people'}"
          f"{'' if args.no_mirror else ', with mirrored copies'}; P = {P}")  # fmt: skip
    head = "| held out | entries | hold (m) | constant velocity (m, x hold) | probe (m, x hold) |"
    if args.bundle:
        head += f" ensemble of {len(args.bundle)} (m, x hold) | mean of both (m, x hold) |"
    print(head)
    print("|---|" + "---:|" * (head.count("|") - 2))
    for s in sorted(per):
        if args.subject and s not in args.subject:
            continue
        tests = [orig for _, orig, _ in per[s]]
        if args.within:  # leave one take out: each take's rows by the other takes' fit
            pr = np.concatenate([fit_predict(parts_of(s, skip=i), x[0])
                                 for i, x in enumerate(tests)])  # fmt: skip
        else:
            train = [p for o in per if o != s for p in parts_of(o)]
            pr = fit_predict(train, np.concatenate([x[0] for x in tests]))
        y = np.concatenate([x[1][0] for x in tests])  # (R, P, 3)
        cv = np.concatenate([x[1][1] for x in tests])
        m = np.concatenate([x[2] for x in tests])  # (R, P)
        preds = [cv, pr]
        if args.bundle:
            ens = model_displacement(store, args.bundle, [k for k, _, _ in per[s]])
            preds += [ens, (ens + pr) / 2]
        hold, *errs = (
            float(np.sqrt((d**2).sum(-1)[m].mean())) for d in [y, *[y - q for q in preds]]
        )
        print(f"| {s} | {int(m.sum()):,} | {hold:.4f} | "
              + " | ".join(f"{e:.4f} ({e / hold:.3f}x)" for e in errs) + " |")  # fmt: skip


if __name__ == "__main__":
    main()
