"""``taskgraph plan-eval``: planner trials in the simulated tabletop (the paper's Table II).

A trial: a fresh randomised scene of the task; the planner observes every simulated frame
(boxes in the canonical format, as from a camera), and whenever an arm is free it is queried
for that hand and the chosen primitive runs along the conditioned ProMP mean (both arms
asynchronously). A trial ends when every sub-task is complete, when a query fails (10
rejections in a row), or after ``max_seconds``. Columns, as in Table II:

* success rate: the fraction of the task's sub-tasks completed (checked from what physically
  happened in the simulation);
* infeasibility rate: top-scored candidates that passed the precondition mask but were rejected
  by the feasibility check, per query;
* motion RMSE (m): the ensembled predicted box centres against the simulated ones, over the
  valid nodes of every frame on the model's S-frame grid.

Every planner query of every trial goes to ``queries.jsonl`` beside ``trials.csv`` (one JSON
object per query: trial, frame, hand, decision, the candidates with probability, motion score
and score, the rejected ones with the reason, conflicts, whether the idle rule's fallback
made the hand wait): what the planner weighed, for finding out why a trial failed
(``docs/planning.md``, items 5 and 6, were found this way).

``policy="expert"`` runs the task's scripted expert instead of the planner: a reference row.
``policy="expert_promp"`` lets the expert choose the primitives but moves along the conditioned
ProMP means (a scripted trajectory where the ProMP mean is infeasible, counted in the
infeasibility rate): it separates *what to do* from *how to move*.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import orjson
import pandas as pd

from bimacs_pipeline.io import atomic_save_figure, atomic_write_bytes
from bimacs_pipeline.vocab import ACTIONS, TASK_ID
from tabletop_sim import TabletopEnv, promp_demos, robot_demonstrations
from taskgraph_models.bundle import Bundle
from taskgraph_models.planning.library import ProMPLibrary
from taskgraph_models.planning.planner import (
    Candidate,
    Planner,
    PlannerConfig,
    QueryResult,
    conditioned_promp,
    primitive_trajectory,
)
from taskgraph_models.planning.scene import Bench, Command

COLUMNS = ("success_rate", "infeasibility_rate", "motion_rmse_m")


def build_library(tasks: Sequence[str], n_demos: int, seed: int = 0,
                  n_weights_per_dim: int = 10,
                  on_demo: Callable[[str], None] | None = None) -> ProMPLibrary:  # fmt: skip
    """One ProMP per action from scripted robot demonstrations of ``tasks`` in the simulation;
    ``on_demo(task)`` is called after each demonstration (progress). The demonstrations are
    drawn one at a time from one generator, which gives what one draw of n would."""

    rng = np.random.default_rng(seed)
    recs = []
    for t in tasks:
        for _ in range(n_demos):
            recs += robot_demonstrations(t, 1, rng)
            if on_demo is not None:
                on_demo(t)
    return ProMPLibrary(n_dims=7, n_weights_per_dim=n_weights_per_dim).fit(promp_demos(recs))


@dataclass
class TrialResult:
    success_rate: float
    queries: int
    infeasible: int
    failed: bool
    sq_err: float
    n_err: int
    frames: int
    timeline: list[tuple[int, int, int, str | None]] = field(default_factory=list)
    trace_t: list[int] = field(default_factory=list)  # grid frames
    trace_pred: list[np.ndarray] = field(default_factory=list)  # (N, 3) predicted centres
    trace_true: list[np.ndarray] = field(default_factory=list)  # (N, 3) simulated centres
    instances: list[str] = field(default_factory=list)
    queries_log: list[dict] = field(default_factory=list)  # one record per planner query

    @property
    def infeasibility_rate(self) -> float:
        return self.infeasible / self.queries if self.queries else 0.0

    @property
    def motion_rmse_m(self) -> float:
        return float(np.sqrt(self.sq_err / self.n_err)) if self.n_err else float("nan")


def _candidate(c: Candidate) -> dict:
    return {"action": ACTIONS[c.action], "target": c.target, "p": c.probability,
            "motion": c.motion_score, "score": c.score}  # fmt: skip


def query_record(q: QueryResult, frame: int) -> dict:
    """One planner query as plain JSON values (a line of ``queries.jsonl``)."""
    d = q.decision
    return {
        "frame": frame,
        "hand": q.hand,
        "decision": None if d is None else {"action": ACTIONS[d.action], "target": d.target},
        "failed": q.failed,
        "fallback_idle": q.fallback_idle,
        "candidates": [_candidate(c) for c in q.candidates],
        "rejected": [{**_candidate(c), "why": why} for c, why in q.rejected],
        "conflicts": [_candidate(c) for c in q.conflicts],
    }


def run_trial(bench: Bench, library: ProMPLibrary, bundle: Bundle | None = None,
              cfg: PlannerConfig = PlannerConfig(), policy: str = "model",
              seed: int | None = None, task_id: int | None = None) -> TrialResult:  # fmt: skip
    """One trial on a fresh scene of ``bench`` (``reset(seed=seed)``; see the module
    docstring). The planner needs the task's vocabulary id ``task_id``."""
    obs, info = bench.reset(seed=seed)
    planner = None
    if policy == "model":
        if bundle is None or task_id is None:
            raise ValueError("policy 'model' needs a bundle and the task id")
        # the simulation emits KIT-style camera boxes: the "kit" profile's relation settings
        rc = bundle.graph_config.relation_settings.engine_config("kit", bench.fps)
        planner = Planner(bundle, library, obs.object_ids, task_id, rc, cfg)
        planner.observe(obs.boxes)
    res = TrialResult(0.0, 0, 0, False, 0.0, 0, 0, instances=list(obs.instances))
    done = [False, False]
    while True:
        free = [h for h in (0, 1) if not obs.busy[h] and not done[h]]
        commands: list[Command] = []
        if planner is None:
            for h in free:
                step = bench.expert_step(h)
                if step is None:
                    done[h] = True
                    continue
                _, action, target, traj = step
                if policy == "expert_promp":
                    scene, name = bench.scene, ACTIONS[action]
                    promp, n = conditioned_promp(library, scene, h, name, target, fps=bench.fps)
                    traj = primitive_trajectory(promp, n)
                    res.queries += 1
                    if not scene.feasible(h, name, target, traj)[0]:
                        res.infeasible += 1
                        traj = None
                commands.append((h, action, target, traj))
        elif free:  # every free hand queried independently, in one batched forward
            for q in planner.query_hands(bench.scene, [(h, obs.hand_nodes[h]) for h in free]):
                res.queries_log.append(query_record(q, obs.frame))
                res.queries += 1
                res.infeasible += len(q.rejected)
                if q.failed or q.decision is None:
                    res.failed = True
                    break
                d = q.decision
                commands.append((q.hand, d.action, d.target, d.trajectory))
        if res.failed or all(done) or not (commands or any(obs.busy)):
            break
        for h, action, target, _ in commands:
            res.timeline.append((h, obs.frame, int(action), target))
            if planner is not None:
                oid = -1 if target is None else int(obs.object_ids[obs.instances.index(target)])
                tnode = -1 if target is None else obs.instances.index(target)
                planner.executed(h, int(action), oid, tnode)
        obs, _, terminated, truncated, info = bench.step(commands)
        for frame_boxes in obs.frames:
            res.frames += 1
            if planner is None:
                continue
            planner.observe(frame_boxes)
            if planner.frame % planner.spec.S == 0:
                pred, ok = planner.predicted_motion(planner.frame)
                true = 0.5 * (frame_boxes[:, 0::2] + frame_boxes[:, 1::2])
                ok = np.asarray(ok, bool) & np.isfinite(pred).all(-1)
                if ok.any():
                    res.sq_err += float(((pred[ok] - true[ok]) ** 2).sum())
                    res.n_err += int(ok.sum())
                    res.trace_t.append(planner.frame)
                    res.trace_pred.append(np.where(ok[:, None], pred, np.nan))
                    res.trace_true.append(true)
        if terminated or truncated:
            break
    res.success_rate = info["success_rate"]
    return res


def plan_eval(task_name: str, trials: int, library: ProMPLibrary, out: Path,
              bundle: Bundle | None = None, label: str | None = None,
              cfg: PlannerConfig = PlannerConfig(), seed: int = 0, policy: str = "model",
              max_seconds: float = 60.0, on_trial: Callable[[int, TrialResult], None] | None = None
              ) -> pd.DataFrame:  # fmt: skip
    """``trials`` trials in the simulated tabletop (one generator of scenes seeded with
    ``seed``); writes ``trials.csv``, ``summary.md`` and ``trial0.png`` to ``out``. The rows
    are labelled ``label``, by default the bundle's model name (the policy for the experts);
    ``on_trial(i, result)`` is called after each trial (progress)."""
    env = TabletopEnv(task_name, max_seconds=max_seconds)
    task, task_id = env.task, TASK_ID[env.task.name]
    if policy != "model":
        label = policy
    elif label is None:
        label = bundle.name if bundle is not None else "model"
    rows, first, log = [], None, []
    for i in range(trials):
        s = seed if i == 0 else None  # later scenes continue the first trial's generator
        r = run_trial(env, library, bundle, cfg, policy, s, task_id)
        first = first or r
        log += [orjson.dumps({"trial": i, **q}) for q in r.queries_log]
        if on_trial is not None:
            on_trial(i, r)
        rows.append({"model": label, "task": task.short, "trial": i,
                     "success_rate": r.success_rate, "infeasibility_rate": r.infeasibility_rate,
                     "motion_rmse_m": r.motion_rmse_m, "queries": r.queries,
                     "failed": r.failed, "seconds": r.frames / 30.0})  # fmt: skip
    df = pd.DataFrame(rows)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "trials.csv", df.to_csv(index=False).encode())
    atomic_write_bytes(out / "summary.md", table_two(df).encode())
    if policy == "model":
        atomic_write_bytes(out / "queries.jsonl", b"".join(x + b"\n" for x in log))
    if first is not None:
        plot_trial(first, out / "trial0.png", f"{label} | {task.short} | trial 0")
    return df


def table_two(df: pd.DataFrame) -> str:
    """Markdown: mean ± std per (model, task) of the Table II columns."""
    lines = [
        "| model | task | success rate | infeasibility rate | motion RMSE (m) | trials |",
        "|---|---|---|---|---|---|",
    ]
    for (model, task), g in df.groupby(["model", "task"], sort=False):
        cells = []
        for c in COLUMNS:
            v = g[c].dropna()
            cells.append(f"{v.mean():.3f} ± {v.std(ddof=0):.3f}" if len(v) else "n/a")
        lines.append(f"| {model} | {task} | " + " | ".join(cells) + f" | {len(g)} |")
    return "\n".join(lines) + "\n"


def plot_trial(r: TrialResult, path: Path, title: str) -> Path:
    """Predicted vs simulated object heights over time, and the action timeline per hand."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(10, 6), height_ratios=[3, 1], sharex=True)
    if r.trace_t:
        t = np.asarray(r.trace_t) / 30.0
        pred, true = np.stack(r.trace_pred), np.stack(r.trace_true)  # (F, N, 3)
        moving = np.flatnonzero(np.nanmax(true[..., 1], 0) - np.nanmin(true[..., 1], 0) > 0.02)
        for n in moving:
            line = ax1.plot(t, true[:, n, 1], label=f"{r.instances[n]} (simulated)")[0]
            ax1.plot(t, pred[:, n, 1], "--", color=line.get_color(), label="predicted")
        ax1.legend(fontsize=7, ncol=3)
    ax1.set_ylabel("height y (m)")
    events = sorted(r.timeline, key=lambda e: (e[0], e[1]))  # (hand, start frame, action, target)
    colours = plt.get_cmap("tab20")
    for i, (h, f0, a, target) in enumerate(events):
        nxt = next((e[1] for e in events[i + 1 :] if e[0] == h), r.frames)
        ax2.broken_barh(
            [(f0 / 30.0, max(nxt - f0, 1) / 30.0)],
            (h - 0.4, 0.8),
            color=colours(a % 20),
            edgecolor="k",
            linewidth=0.3,
        )
        ax2.text(f0 / 30.0, h, f" {ACTIONS[a]} {target or ''}", fontsize=6, va="center")
    ax2.set_yticks([0, 1], ["left", "right"])
    ax2.set_xlabel("time (s)")
    fig.suptitle(title)
    fig.tight_layout()
    return atomic_save_figure(fig, path, dpi=110)
