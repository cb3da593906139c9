"""The paper's experiments (section IV) reproduced by one command: ``roadpred experiments CONFIG``.

One config file (TOML or JSON) per experiment, parsed into :class:`ExperimentConfig`:

========================  =====================================================================
``kind``                  what it runs (paper reference)
========================  =====================================================================
``compare``               LSTM-ED, Transformer, STATVTPred; AMR and DE (Table IV, ``tab:ana``)
``methods``               Markov chain against the same neural models (Table V, ``tab:com``)
``lengths``               STATVTPred on L_in x L_out grids (Table VI, ``tab:tab22``)
``ablation``              LSTM-ED, LSTM-ED+Filter, Transformer, STATVTPred-Filter, STATVTPred
                          (Table VII, ``tab:duibi``)
``dimension``             STATVTPred against the feature dimension M: AMR, DE, s/epoch (fig:com)
``convergence``           validation AMR and training loss per epoch of every model (fig:7)
========================  =====================================================================

Every experiment runs on any prepared input: matched paths (``matched`` Parquet + ``network``
directory; windows are cut here, cached) or an existing dataset directory (``dataset``). It
writes ``results.md`` (our table beside the paper's, the paper's labelled as such), ``results.csv``,
``results.json``, ``paper.csv`` and PNG plots into the output directory, and states the split kind
and the share of test windows that also occur in training.

:func:`train_and_evaluate` is the one training + evaluation function; ``roadpred demo``
(:mod:`roadpred.demo`) uses it as well. The Filter is a decoding option (paper III-C): a model is
trained once and evaluated with and without it.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from roadpred._errors import ConfigError
from roadpred._io import atomic_path, write_json
from roadpred.config import check, from_dict, option
from roadpred.dataset import DatasetConfig, dataset_build, dataset_load, load_network_graph
from roadpred.evaluate import EvalConfig, evaluate_run
from roadpred.models.config import ModelConfig
from roadpred.train import TrainConfig, train

__all__ = [
    "KINDS",
    "PAPER",
    "ExperimentConfig",
    "ModelRun",
    "label",
    "load_experiment_config",
    "plot_convergence",
    "run_experiment",
    "train_and_evaluate",
]

#: Display names, as the paper writes them.
MODEL_LABELS = {
    "markov": "Markov chain",
    "lstm": "LSTM-ED",
    "transformer": "Transformer",
    "statvtpred": "STATVTPred",
}


def label(model: str, use_filter: bool) -> str:
    """The paper's name of a model variant: ``LSTM-ED+Filter``, ``STATVTPred-Filter`` ...

    STATVTPred includes the Filter (the paper's full model), so its unfiltered variant is
    ``STATVTPred-Filter``; every other model is named bare without the Filter and ``+Filter``
    with it.
    """
    name = MODEL_LABELS.get(model, model)
    if model == "statvtpred":
        return name if use_filter else f"{name}-Filter"
    return f"{name}+Filter" if use_filter else name


# --------------------------------------------------------------------------- the paper's numbers
# Copied from shared/paper/statvtpred.tex (section IV); DE and AMR in percent.

PAPER: dict[str, dict[str, Any]] = {
    "tab:ana": {
        "caption": "Table IV: comparison with conventional models (Beijing = T-Drive, Chengdu)",
        "rows": [
            {"method": "LSTM-ED", "dataset": "Beijing", "de": 63.81, "amr": 35.62},
            {"method": "Transformer", "dataset": "Beijing", "de": 33.27, "amr": 66.69},
            {"method": "STATVTPred", "dataset": "Beijing", "de": 26.93, "amr": 73.07},
            {"method": "LSTM-ED", "dataset": "Chengdu", "de": 56.32, "amr": 42.87},
            {"method": "Transformer", "dataset": "Chengdu", "de": 31.52, "amr": 68.38},
            {"method": "STATVTPred", "dataset": "Chengdu", "de": 20.95, "amr": 78.93},
        ],
    },
    "tab:com": {
        "caption": "Table V: comparison with other methods (Beijing)",
        "rows": [
            {"method": "Markov chain", "de": 34.1, "amr": 65.8},
            {"method": "Convolutional Sequence Embedding", "de": 31.4, "amr": 68.5},
            {"method": "Attentional LSTM Encoder-Decoder", "de": 31.7, "amr": 68.1},
            {"method": "Attentional Spatiotemporal LSTM", "de": 32.8, "amr": 67.0},
            {"method": "Self-Attention Based Sequential Model", "de": 31.5, "amr": 68.4},
            {"method": "Geography-Aware Self-Attention Network", "de": 33.0, "amr": 66.9},
            {"method": "Transformer", "de": 33.3, "amr": 66.7},
            {"method": "NetTraj", "de": 30.1, "amr": 69.7},
            {"method": "STATVTPred", "de": 26.9, "amr": 73.1},
        ],
    },
    "tab:tab22": {
        "caption": "Table VI: STATVTPred by input / output length (Beijing)",
        "rows": [
            {"l_in": li, "l_out": lo, "de": d, "amr": a}
            for li, vals in (
                (2, ((14.64, 85.36), (20.56, 79.44), (25.86, 74.14), (30.85, 69.13))),
                (4, ((13.41, 86.59), (19.05, 80.95), (24.10, 75.90), (28.61, 71.37))),
                (6, ((13.06, 86.94), (18.47, 81.33), (23.35, 76.34), (27.75, 72.24))),
                (8, ((12.56, 87.44), (17.89, 82.11), (22.67, 77.33), (26.93, 73.07))),
            )
            for lo, (d, a) in zip((1, 2, 3, 4), vals, strict=True)
        ],
    },
    "tab:duibi": {
        "caption": "Table VII: ablation (Beijing)",
        "rows": [
            {"method": "LSTM-ED", "de": 63.81, "amr": 35.62},
            {"method": "LSTM-ED+Filter", "de": 35.84, "amr": 64.16},
            {"method": "Transformer", "de": 33.27, "amr": 66.69},
            {"method": "STATVTPred-Filter", "de": 29.08, "amr": 70.89},
            {"method": "STATVTPred", "de": 26.93, "amr": 73.07},
        ],
    },
    # fig:com and fig:7 are figures without numbers in the .tex source (empty \includegraphics);
    # the text says only that AMR/DE improve with M, the paper picks M = 256, and the models
    # "stabilize after 40 epochs" with LSTM-ED converging fastest.
    "fig:com": {"caption": "fig:com: no numbers in the paper's source; M = 256 chosen"},
    "fig:7": {"caption": "fig:7: no numbers in the paper's source; stable after 40 epochs"},
}

#: kind -> (paper key, models and filter variants it trains by default)
KINDS: dict[str, tuple[str, list[tuple[str, tuple[bool, ...]]]]] = {
    "compare": (
        "tab:ana",
        [("lstm", (False,)), ("transformer", (False,)), ("statvtpred", (True,))],
    ),
    "methods": (
        "tab:com",
        [
            ("markov", (False,)),
            ("lstm", (False,)),
            ("transformer", (False,)),
            ("statvtpred", (True,)),
        ],
    ),
    "lengths": ("tab:tab22", [("statvtpred", (True,))]),
    "ablation": (
        "tab:duibi",
        [("lstm", (False, True)), ("transformer", (False,)), ("statvtpred", (False, True))],
    ),
    "dimension": ("fig:com", [("statvtpred", (True,))]),
    "convergence": (
        "fig:7",
        [("lstm", (False, True)), ("transformer", (False, True)), ("statvtpred", (False, True))],
    ),
}


# --------------------------------------------------------------------------- train + evaluate


@dataclass
class ModelRun:
    """One model trained once and evaluated with each Filter setting."""

    model: str
    run_dir: Path
    history: list[dict[str, Any]]
    results: list[dict[str, Any]]  # one per Filter setting: label, amr, de, ...
    train_s: float
    epochs: int
    best_epoch: int

    @property
    def seconds_per_epoch(self) -> float:
        secs = [float(h["train_seconds"]) for h in self.history]
        return sum(secs) / len(secs) if secs else float("nan")


def train_and_evaluate(
    data_dir: str | Path,
    run_dir: str | Path,
    *,
    model: str,
    train_config: TrainConfig,
    model_config: ModelConfig,
    filters: Sequence[bool] = (False,),
    eval_split: str = "test",
    max_test_windows: int = 0,
    on_epoch_end: Callable[[int, dict[str, Any]], None] | None = None,
) -> ModelRun:
    """Train ``model`` on the dataset ``data_dir`` once, then evaluate it under each Filter setting.

    Parameters
    ----------
    data_dir
        A dataset directory (:func:`roadpred.dataset.dataset_build`).
    run_dir
        Where the run goes; an existing finished run there is resumed (returns at once), so an
        interrupted experiment continues where it stopped.
    model
        Registered model name (``markov``, ``lstm``, ``transformer``, ``statvtpred``).
    train_config, model_config
        Training and model options; ``train_config.model`` is replaced by ``model``.
        ``train_config.filter`` decides whether validation (early stopping, the convergence
        curves) decodes with the Filter.
    filters
        Filter settings to evaluate (``False``: plain greedy decoding, ``True``: with the Filter).
    eval_split, max_test_windows
        Which split to evaluate and at most how many of its windows (0: all).

    Returns
    -------
    ModelRun
        History, one result dict per Filter setting (``label``, ``model``, ``filter``, ``amr``,
        ``de``, ``split``, ``epochs``, ``train_s`` ...), training time.
    """
    cfg = dataclasses.replace(train_config, model=model)
    run_dir = Path(run_dir)
    t0 = time.perf_counter()
    res = train(
        data_dir,
        out_dir=run_dir,
        config=cfg,
        model_config=model_config,
        resume=(run_dir / "last.pt").exists(),
        on_epoch_end=on_epoch_end,
    )
    wall = time.perf_counter() - t0
    train_s = sum(float(h["seconds"]) for h in res.history) or wall
    results = []
    for f in filters:
        ev = evaluate_run(
            run_dir,
            config=EvalConfig(
                split=eval_split,
                filter="on" if f else "off",
                max_windows=max_test_windows,
                device=cfg.device,
            ),
        )
        results.append(
            {
                "label": label(model, f),
                "model": model,
                "filter": bool(f),
                "amr": ev["amr"],
                "de": ev["de"],
                "connected_pct": ev.get("connected_pct"),
                "per_position_accuracy": ev.get("per_position_accuracy"),
                "first_step_topk_accuracy": ev.get("first_step_topk_accuracy"),
                "split": ev["split_kind"],
                "eval_split": ev["split"],
                "test_windows": ev["n_windows"],
                "overlap_with_train_pct": ev["overlap_with_train_pct"],
                "seen_input_pct": ev["by_context"]["seen"]["share_pct"],
                "amr_seen_input": ev["by_context"]["seen"]["amr"],
                "amr_unseen_input": ev["by_context"]["unseen"]["amr"],
                "l_in": ev["l_in"],
                "l_out": ev["l_out"],
                "d_model": model_config.d_model,
                "epochs": len(res.history),
                "best_epoch": res.best_epoch,
                "train_s": round(train_s, 2),
                "decode_s": ev["decode_seconds"],
            }
        )
    run = ModelRun(
        model=model,
        run_dir=run_dir,
        history=res.history,
        results=results,
        train_s=round(train_s, 2),
        epochs=len(res.history),
        best_epoch=res.best_epoch,
    )
    for r in results:
        r["seconds_per_epoch"] = round(run.seconds_per_epoch, 3)
    return run


# --------------------------------------------------------------------------- tables and plots


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "–" if math.isnan(v) else f"{v:.2f}"
    return "–" if v is None else str(v)


def markdown_table(rows: Sequence[dict[str, Any]], columns: Sequence[tuple[str, str]]) -> str:
    """A Markdown table of ``rows`` with ``columns`` = ``[(key, header), ...]``."""
    head = "| " + " | ".join(h for _, h in columns) + " |"
    rule = "|" + "|".join("---" if i == 0 else "---:" for i in range(len(columns))) + "|"
    body = ["| " + " | ".join(_fmt(r.get(k)) for k, _ in columns) + " |" for r in rows]
    return "\n".join([head, rule, *body])


def write_csv(path: str | Path, rows: Sequence[dict[str, Any]]) -> None:
    """Write ``rows`` (scalar columns only) as CSV, atomically."""
    keys: list[str] = []
    for r in rows:
        keys += [k for k, v in r.items() if k not in keys and not isinstance(v, list | dict)]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys, extrasaction="ignore")
    w.writeheader()
    w.writerows(rows)
    with atomic_path(path) as tmp:
        tmp.write_text(buf.getvalue())


def _save_fig(fig: Any, path: Path) -> None:
    import matplotlib.pyplot as plt

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png", bbox_inches="tight")
    plt.close(fig)


def plot_convergence(runs: Sequence[ModelRun], path: str | Path, *, title: str = "") -> None:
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
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend()
    if title:
        fig.suptitle(title)
    _save_fig(fig, Path(path))


def _plot_dimension(rows: Sequence[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
        ax.grid(alpha=0.3)
    fig.suptitle("STATVTPred against the feature dimension (like the paper's fig:com)")
    _save_fig(fig, path)


def _plot_lengths(rows: Sequence[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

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


# --------------------------------------------------------------------------- experiment config


@dataclass
class ExperimentConfig:
    """One experiment of the paper's section IV (a TOML / JSON file; paths relative to it)."""

    kind: str = option("compare", f"which experiment: {' | '.join(KINDS)}")
    matched: str = option("", "matched paths (Parquet with trip_id, cpath); needs `network`")
    network: str = option("", "network directory the paths were matched on")
    dataset: str = option("", "an existing dataset directory (instead of matched + network)")
    split: str = option("trip", "random (paper) | trip | vehicle, when windows are cut here")
    l_in: int = option(8, "input length L_in, when windows are cut here (paper: 8)")
    l_out: int = option(4, "output length L_out, when windows are cut here (paper: 4)")
    grid_l_in: list[int] = option([2, 4, 6, 8], "lengths: L_in values (paper: 2, 4, 6, 8)")
    grid_l_out: list[int] = option([1, 2, 3, 4], "lengths: L_out values (paper: 1 .. 4)")
    dims: list[int] = option([32, 64, 128, 256], "dimension: feature dimensions M to sweep")
    models: list[str] = option([], "models to train (empty: the experiment's default set)")
    epochs: int = option(10, "maximum training epochs per model (paper: 40)")
    patience: int = option(5, "early-stopping patience on validation AMR (0: never)")
    batch_size: int = option(100, "windows per batch (paper: 100)")
    lr: float = option(1e-3, "peak learning rate (AdamW, warm-up then cosine decay)")
    d_model: int = option(128, "feature dimension M (paper: 256)")
    n_heads: int = option(4, "attention heads")
    n_layers: int = option(2, "encoder / decoder layers")
    d_ff: int = option(512, "feed-forward width")
    dropout: float = option(0.1, "dropout (paper: 0.1)")
    markov_order: int = option(3, "order of the Markov chain")
    val_filter: bool = option(True, "decode validation with the Filter (early stopping, curves)")
    max_train_windows: int = option(0, "train on at most this many windows (0: all)")
    max_val_windows: int = option(2000, "validate on at most this many windows (0: all)")
    max_test_windows: int = option(0, "evaluate on at most this many test windows (0: all)")
    seed: int = option(0, "seed of the split, initialisation and shuffling")
    threads: int = option(0, "torch CPU threads (0: torch's default)")
    device: str = option("auto", "auto | cpu | cuda")

    def validate(self) -> None:
        check(self.kind in KINDS, "kind", self.kind, f"one of {list(KINDS)}")
        check(
            bool(self.dataset) or (bool(self.matched) and bool(self.network)),
            "dataset",
            self.dataset,
            "give `dataset` (a dataset directory) or both `matched` and `network`",
        )
        check(
            self.kind != "lengths" or (bool(self.matched) and bool(self.network)),
            "matched",
            self.matched,
            "the lengths experiment cuts windows for each L_in, L_out: give matched + network",
        )
        check(
            self.split in ("random", "trip", "vehicle"), "split", self.split, "random|trip|vehicle"
        )
        for name in ("grid_l_in", "grid_l_out", "dims"):
            vals = getattr(self, name)
            check(bool(vals) and min(vals) >= 1, name, vals, "a non-empty list of values >= 1")
        for m in self.models:
            check(m in MODEL_LABELS, "models", m, f"models from {list(MODEL_LABELS)}")
        check(self.epochs >= 1, "epochs", self.epochs, ">= 1")
        for d in self.dims:
            check(
                d % self.n_heads == 0,
                "dims",
                d,
                f"each must be divisible by n_heads = {self.n_heads}",
            )
        self.train_config().validate()
        self.model_config().validate()

    def train_config(self) -> TrainConfig:
        return TrainConfig(
            filter=self.val_filter,
            epochs=self.epochs,
            patience=self.patience,
            batch_size=self.batch_size,
            lr=self.lr,
            seed=self.seed,
            threads=self.threads,
            device=self.device,
            max_train_windows=self.max_train_windows,
            max_val_windows=self.max_val_windows,
            progress=False,
        )

    def model_config(self, **over: Any) -> ModelConfig:
        base = ModelConfig(
            d_model=self.d_model,
            n_heads=self.n_heads,
            n_layers=self.n_layers,
            d_ff=self.d_ff,
            dropout=self.dropout,
            markov_order=self.markov_order,
        )
        return dataclasses.replace(base, **over)

    def plan(self) -> list[tuple[str, tuple[bool, ...]]]:
        """The models to train and the Filter settings each is evaluated with."""
        default = KINDS[self.kind][1]
        if not self.models:
            return default
        known = dict(default)
        return [(m, known.get(m, (False, True))) for m in self.models]


def load_experiment_config(path: str | Path) -> ExperimentConfig:
    """Read an experiment config (``.toml`` or ``.json``); relative paths are taken from its folder.

    A TOML file may hold the options at the top level or in an ``[experiment]`` table.
    """
    import tomllib

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such experiment config (see experiments/*.toml)")
    try:
        if path.suffix == ".json":
            data = json.loads(path.read_text())
        else:
            data = tomllib.loads(path.read_text())
    except (ValueError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"{path}: not valid {path.suffix[1:].upper() or 'TOML'}: {e}") from e
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a table of options at the top level")
    if "experiment" in data and isinstance(data["experiment"], dict):
        data = data["experiment"]
    for key in ("matched", "network", "dataset"):
        if data.get(key):
            p = Path(data[key]).expanduser()
            data[key] = str(p if p.is_absolute() else (path.parent / p).resolve())
    return from_dict(ExperimentConfig, data, where=str(path))


# --------------------------------------------------------------------------- running


def _prepare(cfg: ExperimentConfig, out: Path, *, l_in: int, l_out: int) -> Path:
    """The dataset directory to train on (built and cached under ``out`` when needed)."""
    if cfg.dataset and cfg.kind != "lengths":
        dataset_load(cfg.dataset)  # fails early with a clear error when it is not a dataset
        return Path(cfg.dataset)
    data_dir = out / f"data_{cfg.split}_{l_in}x{l_out}"
    dataset_build(
        cfg.matched,
        load_network_graph(cfg.network),
        out_dir=data_dir,
        config=DatasetConfig(l_in=l_in, l_out=l_out, split=cfg.split, seed=cfg.seed),
    )
    return data_dir


def run_experiment(
    config: ExperimentConfig,
    out: str | Path,
    *,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run one experiment and write its tables and plots into ``out``.

    Returns
    -------
    dict
        ``{"kind", "rows", "paper", "split", "overlap_with_train_pct", ...}`` (also written as
        ``results.json``).
    """
    config.validate()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paper_key = KINDS[config.kind][0]
    tcfg = config.train_config()
    rows: list[dict[str, Any]] = []
    runs: list[ModelRun] = []
    t_start = time.perf_counter()

    def progress(name: str) -> Callable[[int, dict[str, Any]], None]:
        def cb(epoch: int, row: dict[str, Any]) -> None:
            log(
                f"  {name} epoch {epoch}/{config.epochs}: loss {row['loss']:.4f}  "
                f"val AMR {row['val_amr']:.2f} %  ({row['seconds']:.1f} s)"
            )

        return cb

    # One loop over (input/output lengths) x (feature dimension) x (model): the grid experiments
    # vary the first two, the others use the config's single values.
    if config.kind == "lengths":
        shapes = [(li, lo) for li in config.grid_l_in for lo in config.grid_l_out]
    else:
        shapes = [(config.l_in, config.l_out)]
    dims: list[int | None] = list(config.dims) if config.kind == "dimension" else [None]
    data_dirs: dict[tuple[int, int], Path] = {}
    for li, lo in shapes:
        for d in dims:
            for model, filters in config.plan():
                if config.kind == "lengths":
                    name, msg, tag = (
                        f"run_{model}_{li}x{lo}",
                        f"{label(model, True)}  L_in {li}, L_out {lo}",
                        model,
                    )
                elif d is not None:
                    name, msg, tag = (
                        f"run_{model}_d{d}",
                        f"{label(model, True)}  M = {d}",
                        f"{model} M={d}",
                    )
                else:
                    name, msg, tag = f"run_{model}", MODEL_LABELS[model], model
                if (li, lo) not in data_dirs:
                    data_dirs[(li, lo)] = _prepare(config, out, l_in=li, l_out=lo)
                log(msg)
                run = train_and_evaluate(
                    data_dirs[(li, lo)],
                    out / name,
                    model=model,
                    train_config=tcfg,
                    model_config=(
                        config.model_config()
                        if d is None
                        else config.model_config(d_model=d, d_ff=4 * d)
                    ),
                    filters=filters,
                    max_test_windows=config.max_test_windows,
                    on_epoch_end=progress(tag),
                )
                runs.append(run)
                rows += run.results

    split = rows[0]["split"] if rows else config.split
    overlap = rows[0]["overlap_with_train_pct"] if rows else None
    result = {
        "kind": config.kind,
        "paper_ref": paper_key,
        "config": dataclasses.asdict(config),
        "split": split,
        "overlap_with_train_pct": overlap,
        "rows": rows,
        "paper": PAPER[paper_key],
        "wall_s": round(time.perf_counter() - t_start, 1),
        "convergence": {r.model + f"_{i}": r.history for i, r in enumerate(runs)},
    }
    write_json(out / "results.json", result)
    write_csv(out / "results.csv", rows)
    if "rows" in PAPER[paper_key]:
        write_csv(out / "paper.csv", PAPER[paper_key]["rows"])
    plots = _plots(config, runs, rows, out)
    with atomic_path(out / "results.md") as tmp:
        tmp.write_text(_markdown(config, result, plots))
    return result


def _plots(
    config: ExperimentConfig, runs: list[ModelRun], rows: list[dict[str, Any]], out: Path
) -> list[str]:
    names: list[str] = []
    if config.kind == "lengths":
        _plot_lengths(rows, out / "lengths.png")
        names.append("lengths.png")
    elif config.kind == "dimension":
        _plot_dimension(rows, out / "dimension.png")
        names.append("dimension.png")
    if any(r.model != "markov" for r in runs) and config.kind != "lengths":
        plot_convergence(runs, out / "convergence.png", title=f"experiment: {config.kind}")
        names.append("convergence.png")
    return names


def _markdown(config: ExperimentConfig, result: dict[str, Any], plots: list[str]) -> str:
    rows = result["rows"]
    paper = result["paper"]
    cols: list[tuple[str, str]]
    if config.kind == "lengths":
        cols = [
            ("l_in", "L_in"),
            ("l_out", "L_out"),
            ("de", "DE %"),
            ("amr", "AMR %"),
            ("seen_input_pct", "test inputs seen in training %"),
        ]
    elif config.kind == "dimension":
        cols = [
            ("d_model", "M"),
            ("de", "DE %"),
            ("amr", "AMR %"),
            ("seconds_per_epoch", "s / epoch"),
        ]
    else:
        cols = [("label", "method"), ("de", "DE %"), ("amr", "AMR %")]
    cols += [
        ("amr_seen_input", "AMR % input seen"),
        ("amr_unseen_input", "AMR % input unseen"),
        ("connected_pct", "connected %"),
        ("epochs", "epochs"),
        ("train_s", "train s"),
    ]
    overlap = result["overlap_with_train_pct"]
    seen = rows[0]["seen_input_pct"] if rows else None
    lines = [
        f"# Experiment `{config.kind}` ({paper['caption'].split(':')[0]})",
        "",
        f"Split: **{result['split']}**"
        + (
            " (the paper's protocol, over windows)"
            if result["split"] == "random"
            else " (disjoint)"
        )
        + f"; test windows whose whole sequence also occurs in training: "
        f"**{_fmt(overlap)} %**; test windows whose input sequence the model saw in training "
        f"(the AMR of both parts is in the table): **{_fmt(seen)} %**"
        + (" (for the first row; every row in the table)" if config.kind == "lengths" else "")
        + ". "
        f"L_in {config.l_in}, L_out {config.l_out} (unless varied), "
        f"M {config.d_model}, up to {config.epochs} epochs (patience {config.patience}), "
        f"validation {'with' if config.val_filter else 'without'} the Filter. "
        f"Wall time {result['wall_s']} s.",
        "",
        "## Ours",
        "",
        markdown_table(rows, cols),
        "",
    ]
    if "rows" in paper:
        pcols = [
            (k, {"method": "method", "de": "DE %", "amr": "AMR %"}.get(k, k))
            for k in paper["rows"][0]
        ]
        lines += [
            f"## The paper's numbers ({paper['caption']})",
            "",
            "Copied from the paper for comparison; measured on T-Drive / Chengdu with the "
            "paper's random split, not on this input.",
            "",
            markdown_table(paper["rows"], pcols),
            "",
        ]
    else:
        lines += [f"The paper: {paper['caption']}.", ""]
    for p in plots:
        lines += [f"![{p}]({p})", ""]
    return "\n".join(lines)
