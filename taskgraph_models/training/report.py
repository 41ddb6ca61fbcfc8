"""Result tables (CSV, JSON, markdown), the Figure-4-like bar chart and training curves (PNG).

Rows whose model name starts with ``floor:`` are the trivial floors (:mod:`.floors`); the
markdown summary lists them first and names every cell where a model is not above the best
floor, so that a model below its floor cannot go unnoticed; given the per-take rows
(``per_take.csv``) it also names every take where a model is under that take's best floor, which
a person's pooled score can hide.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from bimacs_pipeline.io import atomic_save_figure, atomic_write_bytes
from taskgraph_models.training.metrics import ACCURACIES, BALANCED, METRICS

FLOOR_PREFIX = "floor:"

LABELS = {
    "a_next": "a_{t+1}", "a_future": "a_F", "a_horizon": "a_{t+1:t+P}",
    "o_next": "o_{t+1}", "o_future": "o_F", "o_horizon": "o_{t+1:t+P}",
    "motion_rmse_m": "RMSE x (m)",
}  # fmt: skip
LABELS |= {f"{m}_bal": f"{LABELS[m]} bal" for m in ACCURACIES}


def summarise(rows: pd.DataFrame, by: str = "model") -> pd.DataFrame:
    """Mean and std over folds and seeds of every metric, one row per ``by`` value (floors
    first)."""
    cols = [m for m in (*METRICS, *BALANCED) if m in rows]
    order = sorted(rows[by].unique(), key=lambda m: not str(m).startswith(FLOOR_PREFIX))
    rows = rows.set_index(by).loc[order].reset_index()
    g = rows.groupby(by, sort=False)[cols]
    mean, std = g.mean(), g.std(ddof=0)
    out = pd.concat({"mean": mean, "std": std}, axis=1)
    out[("runs", "")] = g.size()
    return out


def below_floor(summary: pd.DataFrame) -> list[str]:
    """``model: metric (model value vs best floor value)`` for every mean not above the floor."""
    floors = [m for m in summary.index if str(m).startswith(FLOOR_PREFIX)]
    if not floors:
        return []
    out = []
    for m in METRICS:
        col = summary[("mean", m)]
        best = col[floors].min() if m == "motion_rmse_m" else col[floors].max()
        for model in summary.index:
            if model in floors:
                continue
            v = col[model]
            if (v >= best) if m == "motion_rmse_m" else (v <= best):
                out.append(f"{model}: {LABELS[m]} {v:.3f} vs floor {best:.3f}")
    return out


def _table(summary: pd.DataFrame, metrics: tuple[str, ...]) -> list[str]:
    metrics = tuple(m for m in metrics if ("mean", m) in summary)
    head = "| model | " + " | ".join(LABELS[m] for m in metrics) + " | runs |"
    sep = "|---" * (len(metrics) + 2) + "|"
    lines = [head, sep]
    for model, row in summary.iterrows():
        cells = []
        for m in metrics:
            mu, sd = row[("mean", m)], row[("std", m)]
            cells.append(
                f"{mu:.3f} ± {sd:.3f}"
                if m == "motion_rmse_m"
                else f"{100 * mu:.1f} ± {100 * sd:.1f}"
            )
        lines.append(f"| {model} | " + " | ".join(cells) + f" | {int(row[('runs', '')])} |")
    return lines


def markdown(summary: pd.DataFrame) -> str:
    note = "(accuracies in %, RMSE in metres; mean ± std over folds and seeds)"
    parts = ["\n".join(_table(summary, METRICS)), note]
    if any(("mean", m) in summary for m in BALANCED):
        parts += ["Balanced (macro) accuracy: the mean per-class recall.",
                  "\n".join(_table(summary, BALANCED))]  # fmt: skip
    below = below_floor(summary)
    if any(str(m).startswith(FLOOR_PREFIX) for m in summary.index):
        parts.append(
            "**Not above the best floor:** " + "; ".join(below)
            if below
            else "Every model is above the best floor on every metric."
        )
    return "\n\n".join(parts) + "\n"


def _fold_cell(m: str, v: float, best: dict[str, float], judged: bool) -> str:
    """A per-fold cell: % or metres, in italics where ``judged`` and not above ``best[m]``."""
    text = f"{v:.3f}" if m == "motion_rmse_m" else f"{100 * v:.1f}"
    above = v < best[m] if m == "motion_rmse_m" else v > best[m]
    return f"_{text}_" if judged and not above else text


def per_fold_markdown(rows: pd.DataFrame) -> str:
    """Per held-out subject (fold): the best floor of each metric (``best floor``) and each
    model row's mean over its seeds (an ensemble row as it is), every cell not above that
    fold's best floor in italics; "" with fewer than two folds or no floor rows."""
    if "subject" not in rows or rows["subject"].nunique() < 2:
        return ""
    metrics = [m for m in METRICS if m in rows]
    is_floor = rows["model"].astype(str).str.startswith(FLOOR_PREFIX)
    if not is_floor.any():
        return ""
    head = "| held out | row | " + " | ".join(LABELS[m] for m in metrics) + " |"
    lines = [head, "|---|---" + "|---:" * len(metrics) + "|"]
    models = list(dict.fromkeys(rows.loc[~is_floor, "model"]))
    for subject, fold in rows.groupby("subject", sort=False):
        fl = fold[fold["model"].astype(str).str.startswith(FLOOR_PREFIX)]
        best = {m: fl[m].min() if m == "motion_rmse_m" else fl[m].max() for m in metrics}

        lines.append(f"| {subject} | best floor | "
                     + " | ".join(_fold_cell(m, best[m], best, False) for m in metrics)
                     + " |")  # fmt: skip
        for model in models:
            mine = fold[fold["model"] == model]
            if mine.empty:
                continue
            mean = mine[metrics].mean()
            n = len(mine)
            name = model if n == 1 else f"{model} (mean of {n} seeds)"
            lines.append(f"| | {name} | "
                         + " | ".join(_fold_cell(m, mean[m], best, True) for m in metrics)
                         + " |")  # fmt: skip
    note = ("(accuracies in %, RMSE in metres; best floor: each metric's best of the fold's "
            "floors; italics: not above it)")  # fmt: skip
    return "**Per held-out person**\n\n" + "\n".join(lines) + "\n\n" + note + "\n"


def bar_chart(summary: pd.DataFrame, path: Path, title: str = "") -> Path:
    """Grouped bars per metric, one bar per model, std as error bars (cf. the paper's Fig. 4)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = list(summary.index)
    acc = [m for m in METRICS if m != "motion_rmse_m"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 3.8), width_ratios=[4, 1])
    width = 0.8 / max(len(models), 1)
    x = np.arange(len(acc))
    for i, model in enumerate(models):
        mu = [100 * summary.loc[model, ("mean", m)] for m in acc]
        sd = [100 * summary.loc[model, ("std", m)] for m in acc]
        ax1.bar(x + i * width, mu, width, yerr=sd, capsize=2, label=model)
        ax2.bar(
            i,
            summary.loc[model, ("mean", "motion_rmse_m")],
            yerr=summary.loc[model, ("std", "motion_rmse_m")],
            capsize=2,
        )
    ax1.set_xticks(x + width * (len(models) - 1) / 2, [f"${LABELS[m]}$" for m in acc])
    ax1.set_ylabel("accuracy (%)")
    ax1.set_ylim(0, 100)
    ax1.legend(fontsize=8, ncol=min(len(models), 5))
    ax2.set_xticks(range(len(models)), models, rotation=45, ha="right", fontsize=8)
    ax2.set_ylabel("motion RMSE (m)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return atomic_save_figure(fig, path)


def curve_plot(history: list[dict], floors: dict[str, dict[str, float]], best_epoch: int | None,
               path: Path, title: str = "") -> Path:  # fmt: skip
    """Loss and the 7 metrics per epoch (train, validation), validation floors as dashed lines,
    the selected epoch marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 4, figsize=(14, 6))
    ep = [h["epoch"] for h in history]
    for ax, key in zip(axes.flat, ("loss", *METRICS)):
        if key == "loss":
            ax.plot(ep, [h["loss"] for h in history], label="train")
            if history and "val" in history[0]:
                ax.plot(ep, [h["val"]["loss"] for h in history], label="validation")
            ax.set_yscale("log")
        else:
            ax.plot(ep, [h["train"][key] for h in history], label="train")
            if history and "val" in history[0]:
                ax.plot(ep, [h["val"][key] for h in history], label="validation")
            for (name, f), style in zip(floors.items(), (":", "--")):
                ax.axhline(f[key], color="grey", ls=style, lw=1, label=f"floor {name}")
        if best_epoch is not None:
            ax.axvline(best_epoch, color="k", lw=0.6)
        ax.set_title(key if key == "loss" else f"${LABELS[key]}$", fontsize=9)
        ax.set_xlabel("epoch", fontsize=8)
    axes.flat[-1].legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return atomic_save_figure(fig, path)


def write_results(
    rows: pd.DataFrame,
    out: Path,
    title: str = "",
    missing: Sequence[str] = (),
    per_take: pd.DataFrame | None = None,
    validation: pd.DataFrame | None = None,
) -> dict[str, Path]:
    """``results.csv`` (one row per run), ``results.json``, ``summary.md``, ``results.png``;
    ``missing`` names runs without a result (a sweep's failed jobs), listed in the summary.
    With ``per_take`` (one row per model row and take) also ``per_take.csv``, ``per_take.md``
    (:func:`per_take_markdown`) and the summary's section on the takes under a floor
    (:func:`takes_under_floor`). With ``validation`` (the runs' validation rows, each run's
    floors on its validation takes: ``cv.validation_rows``) also ``validation.csv`` and
    ``validation.md`` (:func:`validation_markdown`)."""
    out.mkdir(parents=True, exist_ok=True)
    summary = summarise(rows)
    paths = {
        "csv": out / "results.csv",
        "json": out / "results.json",
        "markdown": out / "summary.md",
        "png": out / "results.png",
    }
    atomic_write_bytes(paths["csv"], rows.to_csv(index=False).encode())
    atomic_write_bytes(paths["json"], rows.to_json(orient="records", indent=2).encode())
    md = (f"# {title}\n\n" if title else "") + markdown(summary)
    if fold := per_fold_markdown(rows):
        md += "\n" + fold
    if missing:
        md += (f"\n**Missing ({len(missing)} runs without a result; the means above leave "
               "them out):**\n\n" + "".join(f"- {m}\n" for m in missing))  # fmt: skip
    if per_take is not None and len(per_take):
        md += "\n" + takes_under_floor_markdown(per_take)
        paths["per_take_csv"], paths["per_take_md"] = out / "per_take.csv", out / "per_take.md"
        write_report(per_take, out, "per_take", f"{title}: per take" if title else "Per take",
                     per_take_markdown)  # fmt: skip
    if validation is not None and len(validation):
        paths["validation_csv"] = out / "validation.csv"
        paths["validation_md"] = out / "validation.md"
        write_report(validation, out, "validation",
                     f"{title}: validation" if title else "Validation", validation_markdown)
        md += ("\nChoices of recipe read `validation.md` (each run's validation takes, beside "
               "the floors on them); the tables above are test rows.\n")  # fmt: skip
    atomic_write_bytes(paths["markdown"], md.encode())
    bar_chart(summary, paths["png"], title)
    return paths


def validation_markdown(rows: pd.DataFrame) -> str:
    """The validation rows (``cv.validation_rows``) as the summary's tables: mean ± std over
    folds and seeds of each model's selected epoch and of each floor on the same validation
    takes, and the cells where a model is not above the best floor."""
    note = ("Each run scored on its own validation takes at its selected epoch; the floors "
            "fitted on its fit takes and scored on the same validation takes. A choice of "
            "recipe reads these rows, never the test rows.")  # fmt: skip
    return note + "\n\n" + markdown(summarise(rows))


#: how far (a fraction for accuracies, metres for the RMSE) a model's metric on a take may fall
#: short of that take's best floor before :func:`takes_under_floor` names it
TAKE_MARGIN = 0.01


def _under_floor(per_take: pd.DataFrame, margin: float
                 ) -> tuple[dict[int, dict[str, str]], np.ndarray] | None:
    """For each model row position that is under its take's best floor (accuracies: lower,
    RMSE: higher) by more than ``margin``, its metrics so and ``<metric> v vs floor <kind> f``
    for each; and the positions of all model rows. None without floor rows."""
    if per_take.empty:
        return None
    is_floor = per_take["model"].astype(str).str.startswith(FLOOR_PREFIX).to_numpy()  # (R,)
    if not is_floor.any():
        return None
    key = [c for c in ("subject", "take") if c in per_take]
    group, _ = pd.factorize(pd.MultiIndex.from_frame(per_take[key]))  # (R,) take of each row
    kind, kinds = pd.factorize(per_take["model"].where(is_floor))  # (R,) floor kind, -1: model
    fl, mo = np.flatnonzero(is_floor), np.flatnonzero(~is_floor)
    found: dict[int, dict[str, str]] = {}  # model row position -> metric -> its comparison
    for m in (m for m in METRICS if m in per_take):
        lower = m == "motion_rmse_m"  # lower is better
        v = per_take[m].to_numpy(np.float64)  # (R,)
        table = np.full((group.max() + 1, len(kinds)), np.nan)  # (takes, floor kinds)
        table[group[fl], kind[fl]] = v[fl]
        pick = np.where(np.isnan(table), np.inf if lower else -np.inf, table)
        which = pick.argmin(1) if lower else pick.argmax(1)  # (takes,) best floor kind
        best = table[np.arange(len(table)), which]  # (takes,) NaN where no floor scored it
        gap = v[mo] - best[group[mo]] if lower else best[group[mo]] - v[mo]  # (models,)
        for i in mo[gap > margin]:  # NaN compares False
            g = group[i]
            name = str(kinds[which[g]]).removeprefix(FLOOR_PREFIX)
            found.setdefault(int(i), {})[m] = (
                f"{LABELS[m]} {v[i]:.3f} vs floor {name} {best[g]:.3f}")  # fmt: skip
    return found, mo


def takes_under_floor(per_take: pd.DataFrame, margin: float = TAKE_MARGIN) -> list[str] | None:
    """``<model row>, take T: <metric> v vs floor <kind> f; ...``, one line per (model row,
    take) where the model is under that take's best floor (accuracies: lower, RMSE: higher) by
    more than ``margin`` on one of the 7 metrics, in the rows' order; None without floor rows.
    ``per_take`` holds ``model``, ``seed``, ``take`` (and ``subject``, where several folds share
    the table) and the metrics, floors as ``floor:<kind>`` rows of the same takes."""
    under = _under_floor(per_take, margin)
    if under is None:
        return None
    found, _ = under
    label, take = row_labels(per_take).to_numpy(), per_take["take"].to_numpy()
    return [f"{label[i]}, take {take[i]}: " + "; ".join(found[i].values()) for i in sorted(found)]


def takes_under_floor_counts(per_take: pd.DataFrame, margin: float = TAKE_MARGIN
                             ) -> pd.DataFrame | None:
    """Per model row (``model`` or ``model seed k``), in how many of its takes each metric is
    under that take's best floor by more than ``margin`` (columns: the metrics, and ``takes``,
    the number of takes it was scored on); None without floor rows."""
    under = _under_floor(per_take, margin)
    if under is None:
        return None
    found, mo = under
    metrics = [m for m in METRICS if m in per_take]
    flags = pd.DataFrame(False, index=mo, columns=metrics)  # (model rows, metrics)
    for i, ms in found.items():
        flags.loc[i, list(ms)] = True
    flags["row"] = row_labels(per_take).to_numpy()[mo]
    counts = flags.groupby("row", sort=False)[metrics].sum()
    counts["takes"] = flags.groupby("row", sort=False).size()
    return counts.reset_index()


def takes_under_floor_markdown(per_take: pd.DataFrame, margin: float = TAKE_MARGIN,
                               listed: bool = False) -> str:
    """The section on the takes under a floor: a count per model row and metric (the summary,
    the terminal), or with ``listed`` every such take and metric (``per_take.md``)."""
    counts = takes_under_floor_counts(per_take, margin)
    if counts is None:
        return "No floor rows per take: no take is compared with a floor.\n"
    metrics = [m for m in METRICS if m in counts]
    if not counts[metrics].to_numpy().any():
        return f"Every model is within {margin} of the best floor on every take and metric.\n"
    head = (f"**Takes under a floor** (by more than {margin}, against that take's best floor; "
            "per_take.csv, per_take.md)")  # fmt: skip
    if listed:
        lines = takes_under_floor(per_take, margin) or []
        return head + ":\n\n" + "".join(f"- {line}\n" for line in lines)
    cols = ["row", *metrics, "takes"]
    header = "| model | " + " | ".join(LABELS[m] for m in metrics) + " | takes |"
    rule = "|" + "---|" * len(cols)
    body = ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in counts.to_dict("records")]
    return (head + ", the number of takes per model and metric:\n\n"
            + "\n".join([header, rule, *body]) + "\n")  # fmt: skip


def per_take_markdown(rows: pd.DataFrame) -> str:
    """The per-take rows as a markdown table, one line per (take, model row), each take's
    floors first (accuracies in %, the RMSE in metres; the balanced accuracies are in
    ``per_take.csv``), then :func:`takes_under_floor_markdown`."""
    metrics = tuple(m for m in METRICS if m in rows)
    take_order = {t: i for i, t in enumerate(dict.fromkeys(rows["take"]))}
    is_floor = rows["model"].astype(str).str.startswith(FLOOR_PREFIX)
    rank = rows["take"].map(take_order) * 2 + (~is_floor).astype(int)  # (take, floors first)
    ordered = rows.iloc[np.argsort(rank.to_numpy(), kind="stable")]
    label = row_labels(ordered)
    head = "| take | model | windows | " + " | ".join(LABELS[m] for m in metrics) + " |"
    lines = [head, "|---" * (len(metrics) + 3) + "|"]
    for name, (_, r) in zip(label, ordered.iterrows(), strict=True):
        cells = [f"{r[m]:.3f}" if m == "motion_rmse_m" else f"{100 * r[m]:.1f}" for m in metrics]
        lines.append(f"| {r['take']} | {name} | {int(r['windows'])} | " + " | ".join(cells) + " |")
    note = "(accuracies in %, RMSE in metres; each row scored on that take's test windows alone)"
    return ("\n".join(lines) + "\n\n" + note + "\n\n"
            + takes_under_floor_markdown(rows, listed=True))  # fmt: skip


def row_labels(rows: pd.DataFrame) -> pd.Series:
    """``model`` for the rows without a seed (floors, ensembles), ``model seed k`` for runs."""
    return rows["model"].where(
        rows["seed"] < 0, rows["model"] + " seed " + rows["seed"].astype(str)
    )


#: the columns of the switch table (:mod:`.switches`), with their headers
_SWITCH_COLS = {"switch_rate": "switch rate", "accuracy": "accuracy", "repeat": "repeat",
                "told_when": "told when", "auc": "AUC P(switch)", "switch_recall": "recall",
                "switch_precision": "precision", "best_threshold": "best threshold"}  # fmt: skip


def switch_markdown(rows: pd.DataFrame) -> str:
    """The switch reports (:func:`~.switches.switch_report` rows) as a markdown table, one
    line per model and next-step metric (fractions in %, the AUC as a fraction)."""
    label = row_labels(rows)
    head = "| model | metric | entries | " + " | ".join(_SWITCH_COLS.values()) + " |"
    lines = [head, "|---" * (len(_SWITCH_COLS) + 3) + "|"]
    for name, (_, r) in zip(label, rows.iterrows()):
        cells = [f"{r[c]:.3f}" if c == "auc" else f"{100 * r[c]:.1f}" for c in _SWITCH_COLS]
        lines.append(f"| {name} | {LABELS[r['metric']]} | {int(r['entries'])} | "
                     + " | ".join(cells) + " |")  # fmt: skip
    note = (
        "(told when: the accuracy given where the label changes; best threshold: changing "
        "wherever P(switch) is above the threshold best on these entries, an upper bound of "
        "any rule on that probability; taskgraph_models/training/switches.py)"
    )
    return "\n".join(lines) + "\n\n" + note


def write_report(
    rows: pd.DataFrame, out: Path, stem: str, title: str, to_markdown: Callable[[pd.DataFrame], str]
) -> None:
    """``<stem>.csv`` (every row) and ``<stem>.md`` (``to_markdown``'s table under ``title``) in
    ``out``, atomically: the files of a report such as :func:`switch_markdown`'s."""
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / f"{stem}.csv", rows.to_csv(index=False).encode())
    atomic_write_bytes(out / f"{stem}.md", f"# {title}\n\n{to_markdown(rows)}\n".encode())


#: the columns of the motion table (:mod:`.motion_report`), with their headers
_MOTION_COLS = {"hold_m": "hold (m)", "rmse_m": "RMSE (m)", "x_hold": "x hold", "scale": "scale",
                "length_ratio": "|d| / |y|", "cosine": "cosine",
                "rmse_best_scale_m": "RMSE at best scale (m)"}  # fmt: skip


def motion_markdown(rows: pd.DataFrame) -> str:
    """The motion reports (:func:`~.motion_report.motion_report` rows) as a markdown table:
    per model every entry, the first and the last prediction step, the hands and the objects
    (``motion.csv`` holds every step)."""
    last = int(rows["step"].max()) if len(rows) else 0
    keep = rows[rows["step"].isin([0, 1, last])]
    label = row_labels(keep)
    head = "| model | nodes | step | entries | " + " | ".join(_MOTION_COLS.values()) + " |"
    lines = [head, "|---" * (len(_MOTION_COLS) + 4) + "|"]
    for name, (_, r) in zip(label, keep.iterrows()):
        cells = [f"{r[c]:.4f}" if c.endswith("_m") else f"{r[c]:.3f}" for c in _MOTION_COLS]
        step = "all" if r["step"] == 0 else f"t+{int(r['step'])}"
        lines.append(f"| {name} | {r['group']} | {step} | {int(r['entries'])} | "
                     + " | ".join(cells) + " |")  # fmt: skip
    note = (
        "(displacements from the current position, in metres; scale: the least-squares gain "
        "that fits the predicted displacement d to the true one y, above 1 where the model moves "
        "too little; cosine: how well d points along y; RMSE at best scale: with d times that "
        "gain, chosen on these entries; taskgraph_models/training/motion_report.py)"
    )
    return "\n".join(lines) + "\n\n" + note

