"""Result tables (CSV, JSON, markdown) and the Figure-4-like bar chart (PNG)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from bimacs_pipeline.io import atomic_save_figure, atomic_write_bytes
from taskgraph_models.training.metrics import METRICS

LABELS = {
    "a_next": "a_{t+1}", "a_future": "a_F", "a_horizon": "a_{t+1:t+P}",
    "o_next": "o_{t+1}", "o_future": "o_F", "o_horizon": "o_{t+1:t+P}",
    "motion_rmse_m": "RMSE x (m)",
}  # fmt: skip


def summarise(rows: pd.DataFrame, by: str = "model") -> pd.DataFrame:
    """Mean and std over folds and seeds of every metric, one row per ``by`` value."""
    g = rows.groupby(by, sort=False)[list(METRICS)]
    mean, std = g.mean(), g.std(ddof=0)
    out = pd.concat({"mean": mean, "std": std}, axis=1)
    out[("runs", "")] = g.size()
    return out


def markdown(summary: pd.DataFrame) -> str:
    head = "| model | " + " | ".join(LABELS[m] for m in METRICS) + " | runs |"
    sep = "|---" * (len(METRICS) + 2) + "|"
    lines = [head, sep]
    for model, row in summary.iterrows():
        cells = []
        for m in METRICS:
            mu, sd = row[("mean", m)], row[("std", m)]
            cells.append(
                f"{mu:.3f} ± {sd:.3f}"
                if m == "motion_rmse_m"
                else f"{100 * mu:.1f} ± {100 * sd:.1f}"
            )
        lines.append(f"| {model} | " + " | ".join(cells) + f" | {int(row[('runs', '')])} |")
    note = "(accuracies in %, RMSE in metres; mean ± std over folds and seeds)"
    return "\n".join(lines) + f"\n\n{note}\n"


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


def write_results(rows: pd.DataFrame, out: Path, title: str = "") -> dict[str, Path]:
    """``results.csv`` (one row per run), ``results.json``, ``summary.md``, ``results.png``."""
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
    atomic_write_bytes(
        paths["markdown"], ((f"# {title}\n\n" if title else "") + markdown(summary)).encode()
    )
    bar_chart(summary, paths["png"], title)
    return paths
