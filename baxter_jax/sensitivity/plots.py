"""PNG plots of sensitivity results (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

from baxter_jax.sensitivity.gradient import GradientResult
from baxter_jax.sensitivity.sobol import SobolResult
from baxter_jax.util.io import write_figure_atomic

__all__ = ["plot_gradient_sensitivity", "plot_sobol"]


def _save(fig: plt.Figure, path: str | Path) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_figure_atomic(fig, out, dpi=150, bbox_inches="tight")
    plt.close(fig)
    return out


def plot_sobol(
    result: SobolResult,
    path: str | Path,
    *,
    title: str | None = None,
    ylabel: str = "Sobol' index",
) -> Path:
    """Bar chart of first-order S_i and total S_Ti per variable, with CI error bars.

    Args:
        result: a :class:`SobolResult`.
        path: output PNG path (parent folders are created).
        title: optional figure title.
        ylabel: y-axis label.

    Returns:
        The written path.
    """
    d = len(result.names)
    pos = np.arange(d)
    width = 0.4
    fig, ax = plt.subplots(figsize=(max(4.0, 0.6 * d + 2.0), 3.5))
    pct = round(100 * result.confidence)
    ax.bar(
        pos - width / 2,
        result.first_order,
        width,
        yerr=result.first_order_conf,
        capsize=3,
        label=f"first order $S_i$ ({pct} % CI)",
    )
    ax.bar(
        pos + width / 2,
        result.total,
        width,
        yerr=result.total_conf,
        capsize=3,
        label=f"total $S_{{Ti}}$ ({pct} % CI)",
    )
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xticks(pos, result.names, rotation=45 if d > 8 else 0)
    ax.set_ylabel(ylabel)
    ax.set_title(title or f"Sobol' indices (N = {result.n_base}, {result.n_evaluations} evals)")
    ax.legend(frameon=False)
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, path)


def plot_gradient_sensitivity(
    result: GradientResult,
    path: str | Path,
    *,
    panels: Sequence[Sequence[int]] | None = None,
    panel_titles: Sequence[str] | None = None,
    ylabels: Sequence[str] | str = "df/dx_i",
    scaled: bool = False,
    kind: str = "box",
    title: str | None = None,
) -> Path:
    """Distribution of df/dx_i per variable, in one or more side-by-side panels.

    For the Baxter study (Figs. 7-8): ``panels=[range(7), range(7, 14)]`` with
    ``ylabels=['dE/dB_i (J per unit)', 'dE/dC_i (J per unit)']`` puts the B's and the C's side by
    side, each panel on its own scale.

    Args:
        result: a :class:`GradientResult`.
        path: output PNG path (parent folders are created).
        panels: variable indices shown in each panel (default: one panel with all variables).
        panel_titles: one title per panel (optional).
        ylabels: one y-axis label (with units) per panel, or one for all.
        scaled: plot the derivatives with respect to the scaled variables (needs ``scale``).
        kind: ``'box'`` (median, 25-75 % box, 5-95 % whiskers, mean marked; needs those
            quantile levels) or ``'bar'`` (mean |df/dx_i| with the std as error bar).
        title: optional figure title.

    Returns:
        The written path.
    """
    stats = result.scaled if scaled else result.raw
    if stats is None:
        raise ValueError("scaled=True needs a result computed with a `scale`")
    d = len(result.names)
    groups = [list(range(d))] if panels is None else [list(p) for p in panels]
    if not groups or any(not g for g in groups):
        raise ValueError(f"panels must be non-empty lists of variable indices; got {panels!r}")
    for g in groups:
        bad = [i for i in g if not 0 <= i < d]
        if bad:
            raise ValueError(f"panel indices {bad} out of range for {d} variables")
    labels = [ylabels] * len(groups) if isinstance(ylabels, str) else list(ylabels)
    if len(labels) != len(groups):
        raise ValueError(f"need {len(groups)} ylabels (one per panel); got {len(labels)}")
    titles = list(panel_titles) if panel_titles is not None else [None] * len(groups)
    if len(titles) != len(groups):
        raise ValueError(f"need {len(groups)} panel titles; got {len(titles)}")
    if kind not in ("box", "bar"):
        raise ValueError(f"kind must be 'box' or 'bar'; got {kind!r}")
    if kind == "box":
        q = {lv: stats.quantile(lv) for lv in (0.05, 0.25, 0.5, 0.75, 0.95)}

    width = max(4.0, sum(0.55 * len(g) + 1.5 for g in groups))
    fig, axes = plt.subplots(1, len(groups), figsize=(width, 3.8), squeeze=False)
    for ax, g, label, ptitle in zip(axes[0], groups, labels, titles, strict=True):
        names = [result.names[i] for i in g]
        pos = np.arange(len(g))
        if kind == "box":
            boxes = [
                {
                    "med": q[0.5][i],
                    "q1": q[0.25][i],
                    "q3": q[0.75][i],
                    "whislo": q[0.05][i],
                    "whishi": q[0.95][i],
                    "mean": stats.mean[i],
                    "fliers": [],
                    "label": result.names[i],
                }
                for i in g
            ]
            ax.bxp(boxes, positions=pos, showmeans=True, showfliers=False)
            ax.set_xticks(pos, names)
        else:
            ax.bar(pos, stats.mean_abs[g], yerr=stats.std[g], capsize=3)
            ax.set_xticks(pos, names)
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_ylabel(label)
        if ptitle:
            ax.set_title(ptitle)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(title or f"Gradient sensitivity (N = {result.n_samples}, {result.method})")
    fig.tight_layout()
    return _save(fig, path)
