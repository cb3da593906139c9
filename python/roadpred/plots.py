"""The PNG figures of the demo and the experiments (matplotlib, Agg backend).

* :func:`plot_convergence` — validation AMR and training loss per epoch (the paper's fig:7);
* :func:`plot_dimension` — AMR, DE and seconds per epoch against the feature dimension (fig:com);
* :func:`plot_lengths` — AMR over the L_in x L_out grid (Table VI);
* :func:`plot_predictions` — history, truth and prediction of a few windows on the map
  (fig:roadPred).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from roadpred._io import atomic_path
from roadpred.report import MODEL_LABELS

if TYPE_CHECKING:
    from roadpred.network import RoadNetwork

__all__ = ["plot_convergence", "plot_dimension", "plot_lengths", "plot_predictions"]


def _save_fig(fig: Any, path: Path) -> None:
    import matplotlib.pyplot as plt

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png", bbox_inches="tight")
    plt.close(fig)


def plot_convergence(runs: Sequence[Any], path: str | Path, *, title: str = "") -> None:
    """Validation AMR and training loss per epoch of each neural model (like the paper's fig:7)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    for run in runs:
        if run.model == "markov":  # counted, not trained: one validation value
            if run.history:
                ax1.axhline(run.history[-1]["val_amr"], color="0.4", ls="--", label="Markov chain")
            continue
        ep = [h["epoch"] for h in run.history]
        name = MODEL_LABELS.get(run.model, run.model)
        ax1.plot(ep, [h["val_amr"] for h in run.history], marker="o", ms=3, label=name)
        ax2.plot(ep, [h["loss"] for h in run.history], marker="o", ms=3, label=name)
    ax1.set(xlabel="epoch", ylabel="validation AMR (%)", title="validation AMR")
    ax2.set(xlabel="epoch", ylabel="training loss (cross-entropy)", title="training loss")
    from matplotlib.ticker import MaxNLocator

    for ax in (ax1, ax2):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # epochs, not 1.2, 1.4, ...
        ax.grid(alpha=0.3)
        ax.legend()
    if title:
        fig.suptitle(title)
    _save_fig(fig, Path(path))


def plot_dimension(rows: Sequence[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullLocator

    dims = [r["d_model"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, key, ylabel in zip(
        axes,
        ("amr", "de", "seconds_per_epoch"),
        ("AMR (%)", "DE (%)", "training seconds per epoch"),
        strict=True,
    ):
        ax.plot(dims, [r[key] for r in rows], marker="o")
        ax.set(xlabel="feature dimension M", ylabel=ylabel, xscale="log", xticks=dims)
        ax.set_xticklabels([str(d) for d in dims])
        ax.xaxis.set_minor_locator(NullLocator())  # log-axis minor labels (3x10^1) over 32
        ax.grid(alpha=0.3)
    fig.suptitle("STATVTPred against the feature dimension (like the paper's fig:com)")
    _save_fig(fig, path)


def plot_lengths(rows: Sequence[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lins = sorted({r["l_in"] for r in rows})
    louts = sorted({r["l_out"] for r in rows})
    grid = np.full((len(lins), len(louts)), np.nan)
    for r in rows:
        grid[lins.index(r["l_in"]), louts.index(r["l_out"])] = r["amr"]
    fig, ax = plt.subplots(figsize=(5, 4))
    im = ax.imshow(grid, cmap="viridis", origin="lower")
    ax.set(
        xticks=range(len(louts)),
        xticklabels=[str(v) for v in louts],
        yticks=range(len(lins)),
        yticklabels=[str(v) for v in lins],
        xlabel="L_out",
        ylabel="L_in",
        title="STATVTPred AMR (%) by input / output length",
    )
    for i in range(len(lins)):
        for j in range(len(louts)):
            if not math.isnan(grid[i, j]):
                ax.text(j, i, f"{grid[i, j]:.1f}", ha="center", va="center", color="w")
    fig.colorbar(im, ax=ax)
    _save_fig(fig, path)


def plot_predictions(
    net: RoadNetwork,
    src: np.ndarray,
    tgt: np.ndarray,
    pred: np.ndarray,
    path: Path,
    *,
    title: str,
) -> None:
    """History (purple), truth (green) and prediction (red) of a few windows on the network,
    one panel each (like the paper's fig:roadPred). Segment indices are dense network indices."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    go = np.asarray(net.geom_offsets, dtype=np.int64)
    xy = np.asarray(net.xy)
    lines = [xy[go[i] : go[i + 1]] for i in range(net.n_segments)]
    n = len(src)
    cols = min(n, 2) or 1
    nrows = max(1, math.ceil(n / cols))
    fig, axes = plt.subplots(nrows, cols, figsize=(6 * cols, 5 * nrows), squeeze=False)
    for k in range(nrows * cols):
        ax = axes[k // cols][k % cols]
        if k >= n:
            ax.axis("off")
            continue
        segs = np.concatenate([src[k], tgt[k], pred[k]])
        pts = np.concatenate([lines[s] for s in segs])
        (x0, y0), (x1, y1) = pts.min(0), pts.max(0)
        pad = max(x1 - x0, y1 - y0) * 0.25 + 100.0
        ax.add_collection(LineCollection(lines, colors="0.8", linewidths=0.6))
        for seq, color, lw, ls, name in (
            (src[k], "purple", 4.0, "-", "history"),
            (tgt[k], "green", 4.0, "-", "truth"),
            (pred[k], "red", 2.0, "--", "prediction"),
        ):
            for j, s in enumerate(seq):
                ax.plot(*lines[s].T, color=color, lw=lw, ls=ls, label=name if j == 0 else None)
        hits = int((pred[k] == tgt[k]).sum())
        ax.set(
            xlim=(x0 - pad, x1 + pad),
            ylim=(y0 - pad, y1 + pad),
            aspect="equal",
            title=f"test window {k + 1}: {hits}/{len(tgt[k])} segments right",
        )
        ax.set_xticks([])
        ax.set_yticks([])
        ax.legend(loc="lower right", fontsize=8)
    fig.suptitle(title)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png", bbox_inches="tight")
    plt.close(fig)
