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

import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from roadpred._errors import ConfigError
from roadpred._io import atomic_path, mark_dir, write_json
from roadpred.config import check, from_dict, option, share_fields, stage
from roadpred.dataset import DatasetConfig, dataset_build, dataset_load, load_build_network
from roadpred.evaluate import EvalConfig, evaluate_run
from roadpred.models.config import ModelConfig
from roadpred.plots import plot_convergence, plot_dimension, plot_lengths
from roadpred.report import MODEL_LABELS, experiment_report, label, write_csv
from roadpred.train import RunMismatchError, TrainConfig, epoch_summary, train

__all__ = [
    "KINDS",
    "PAPER",
    "ExperimentConfig",
    "ModelRun",
    "load_experiment_config",
    "run_experiment",
    "train_and_evaluate",
]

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
    train_config: TrainConfig,
    model_config: ModelConfig,
    filters: Sequence[bool] = (False,),
    eval_split: str = "test",
    max_test_windows: int = 0,
    on_epoch_end: Callable[[int, dict[str, Any]], None] | None = None,
) -> ModelRun:
    """Train the model ``model_config.kind`` on the dataset ``data_dir`` once, then evaluate it
    under each Filter setting.

    Parameters
    ----------
    data_dir
        A dataset directory (:func:`roadpred.dataset.dataset_build`).
    run_dir
        Where the run goes; an existing finished run there is resumed (returns at once), so an
        interrupted experiment continues where it stopped.
    train_config, model_config
        Training and model options (``model_config.kind``: ``markov``, ``lstm``, ``transformer``,
        ``statvtpred``). ``train_config.filter`` decides whether validation (early stopping,
        the convergence curves) decodes with the Filter.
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
    model = model_config.kind
    run_dir = Path(run_dir)
    t0 = time.perf_counter()
    try:
        res = train(
            data_dir,
            out_dir=run_dir,
            config=train_config,
            model_config=model_config,
            resume=(run_dir / "last.pt").exists(),
            on_epoch_end=on_epoch_end,
        )
    except RunMismatchError as e:  # a run of an earlier experiment (or demo) is in its place
        what = (
            "another dataset (the windows were cut again: the input or [dataset] changed)"
            if not e.options
            else ", ".join(
                f"[{t}] {k} = {new!r} (the run's: {old!r})" for t, k, new, old in e.options
            )
        )
        raise ConfigError(
            f"{run_dir} holds a run trained with {what}; write the experiment into another "
            f"directory (-o) or delete {run_dir} to train it again"
        ) from None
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
                device=train_config.device,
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


# --------------------------------------------------------------------------- experiment config


@dataclass
class ExperimentConfig:
    """One experiment of the paper's section IV (a TOML / JSON file; paths relative to it).

    A preset: the experiment's own options at the top level and the stage configs as tables
    (``[dataset]``, ``[model]``, ``[train]``), with the values that differ from each stage's
    defaults set here once. ``seed`` goes to every stage that has one.
    """

    #: set by the experiment itself (it trains the models of its plan)
    fixed: ClassVar[tuple[str, ...]] = ("model.kind",)

    kind: str = option("compare", f"which experiment: {' | '.join(KINDS)}")
    matched: str = option("", "matched paths (Parquet with trip_id, cpath); needs `network`")
    network: str = option("", "network directory the paths were matched on")
    dataset_dir: str = option("", "an existing dataset directory (instead of matched + network)")
    grid_l_in: list[int] = option([2, 4, 6, 8], "lengths: L_in values (paper: 2, 4, 6, 8)")
    grid_l_out: list[int] = option([1, 2, 3, 4], "lengths: L_out values (paper: 1 .. 4)")
    dims: list[int] = option([32, 64, 128, 256], "dimension: feature dimensions M to sweep")
    models: list[str] = option([], "models to train (empty: the experiment's default set)")
    max_test_windows: int = option(0, "evaluate on at most this many test windows (0: all)")
    seed: int = option(0, "seed of the split, initialisation and shuffling")
    # when windows are cut here: trip-disjoint, the random split leaks near copies into training
    dataset: DatasetConfig = stage(
        lambda: DatasetConfig(split="trip"), "windows and split, when cut from `matched`"
    )
    # M = 128 (paper: 256) and d_ff = 4 M, 4 heads: every experiment runs on a CPU in hours
    model: ModelConfig = stage(
        lambda: ModelConfig(d_model=128, n_heads=4, d_ff=512), "model hyperparameters"
    )
    # 10 epochs (paper: 40) with early stopping; validation with the Filter, as the full model
    train: TrainConfig = stage(
        lambda: TrainConfig(filter=True, epochs=10, max_val_windows=2000, progress=False),
        "training",
    )

    def __post_init__(self) -> None:
        share_fields(self)

    def validate(self) -> None:
        check(self.kind in KINDS, "kind", self.kind, f"one of {list(KINDS)}")
        check(
            bool(self.dataset_dir) or (bool(self.matched) and bool(self.network)),
            "dataset_dir",
            self.dataset_dir,
            "give `dataset_dir` (a dataset directory) or both `matched` and `network`",
        )
        check(
            self.kind != "lengths" or (bool(self.matched) and bool(self.network)),
            "matched",
            self.matched,
            "the lengths experiment cuts windows for each L_in, L_out: give matched + network",
        )
        for name in ("grid_l_in", "grid_l_out", "dims"):
            vals = getattr(self, name)
            check(bool(vals) and min(vals) >= 1, name, vals, "a non-empty list of values >= 1")
        for m in self.models:
            check(m in MODEL_LABELS, "models", m, f"models from {list(MODEL_LABELS)}")
        for d in self.dims:
            check(
                d % self.model.n_heads == 0,
                "dims",
                d,
                f"each must be divisible by n_heads = {self.model.n_heads}",
            )
        self.dataset.validate()
        self.model.validate()
        self.train.validate()

    def plan(self) -> list[tuple[str, tuple[bool, ...]]]:
        """The models to train and the Filter settings each is evaluated with."""
        default = KINDS[self.kind][1]
        if not self.models:
            return default
        known = dict(default)
        return [(m, known.get(m, (False, True))) for m in self.models]


def load_experiment_config(path: str | Path) -> ExperimentConfig:
    """Read an experiment config (``.toml`` or ``.json``); relative paths are taken from its folder.

    A TOML file may hold the options at the top level or in an ``[experiment]`` table; the
    stage options are tables (``[model] d_model = 64``).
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
    for key in ("matched", "network", "dataset_dir"):
        if data.get(key):
            p = Path(data[key]).expanduser()
            data[key] = str(p if p.is_absolute() else (path.parent / p).resolve())
    return from_dict(ExperimentConfig, data, where=str(path))


# --------------------------------------------------------------------------- running


def _inputs(cfg: ExperimentConfig) -> Any:
    """Check the experiment's inputs before anything is written: the network to cut windows on
    (None when an existing dataset directory is used)."""
    if cfg.dataset_dir and cfg.kind != "lengths":
        dataset_load(cfg.dataset_dir)  # fails early with a clear error when it is not a dataset
        return None
    if not Path(cfg.matched).is_file():
        raise ConfigError(
            f"matched = {cfg.matched!r}: no such file (the Parquet `roadpred match` writes; "
            "a relative path is taken from the config file's folder)"
        )
    return load_build_network(cfg.network)


def _prepare(cfg: ExperimentConfig, network: Any, out: Path, *, l_in: int, l_out: int) -> Path:
    """The dataset directory to train on (built and cached under ``out`` when needed)."""
    if network is None:
        return Path(cfg.dataset_dir)
    data_dir = out / f"data_{cfg.dataset.split}_{l_in}x{l_out}"
    dataset_build(
        cfg.matched,
        network,
        out_dir=data_dir,
        config=dataclasses.replace(cfg.dataset, l_in=l_in, l_out=l_out),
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
    from roadpred.models.base import model_trainable

    config.validate()
    network = _inputs(config)
    out = Path(out)
    mark_dir(out)
    paper_key = KINDS[config.kind][0]
    rows: list[dict[str, Any]] = []
    runs: list[ModelRun] = []
    t_start = time.perf_counter()

    def progress(name: str, model: str) -> Callable[[int, dict[str, Any]], None]:
        epochs = config.train.epochs if model_trainable(model) else 1

        def cb(epoch: int, row: dict[str, Any]) -> None:
            log(f"  {name} epoch {epoch}/{epochs}: {epoch_summary(row)}  ({row['seconds']:.1f} s)")

        return cb

    # One loop over (input/output lengths) x (feature dimension) x (model): the grid experiments
    # vary the first two, the others use the config's single values.
    if config.kind == "lengths":
        shapes = [(li, lo) for li in config.grid_l_in for lo in config.grid_l_out]
    else:
        shapes = [(config.dataset.l_in, config.dataset.l_out)]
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
                    data_dirs[(li, lo)] = _prepare(config, network, out, l_in=li, l_out=lo)
                log(msg)
                sizes: dict[str, Any] = {} if d is None else {"d_model": d, "d_ff": 4 * d}
                run = train_and_evaluate(
                    data_dirs[(li, lo)],
                    out / name,
                    train_config=config.train,
                    model_config=dataclasses.replace(config.model, kind=model, **sizes),
                    filters=filters,
                    max_test_windows=config.max_test_windows,
                    on_epoch_end=progress(tag, model),
                )
                runs.append(run)
                rows += run.results

    split = rows[0]["split"] if rows else config.dataset.split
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
        tmp.write_text(experiment_report(result, plots))
    return result


def _plots(
    config: ExperimentConfig, runs: list[ModelRun], rows: list[dict[str, Any]], out: Path
) -> list[str]:
    names: list[str] = []
    if config.kind == "lengths":
        plot_lengths(rows, out / "lengths.png")
        names.append("lengths.png")
    elif config.kind == "dimension":
        plot_dimension(rows, out / "dimension.png")
        names.append("dimension.png")
    if any(r.model != "markov" for r in runs) and config.kind != "lengths":
        plot_convergence(runs, out / "convergence.png", title=f"experiment: {config.kind}")
        names.append("convergence.png")
    return names
