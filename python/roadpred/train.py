"""The training loop, separate from the models (every registered model trains here through
the hooks of :class:`roadpred.models.base.PredictionModel`).

Paper preset (Table I): AdamW, weight decay 0.01, batch 100, dropout 0.1, ReLU, 40 epochs,
feature dimension 256, ``L_in = 8``, ``L_out = 4`` — the defaults of :class:`TrainConfig` and
:class:`roadpred.models.base.ModelConfig`.

Learning rate. Table I gives "learning rate 0.5", which as a plain Adam rate makes the updates
of every weight ~0.5 per step and training diverges at once. 0.5 is the base rate of the Annotated
Transformer's example (``Adam(lr=0.5)`` times the "Noam" schedule
``d_model^-0.5 * min(step^-0.5, step * warmup^-1.5)``), whose peak for ``d_model = 256`` and
400 warm-up steps is ``0.5 / sqrt(256 * 400) ≈ 1.6e-3``. We therefore give the *peak* rate
directly (default 1e-3) after a linear warm-up and decay it: ``cosine`` (default; to 0 at the
last step), ``inverse_sqrt`` (the Noam shape: ``peak * sqrt(warmup / step)``; with
``--lr 1.5625e-3 --warmup-steps 400`` it is the paper's likely schedule exactly) or ``constant``.

Teacher forcing (the decoder sees the true previous segments), full softmax cross-entropy by
default or the successor-restricted loss (``--loss restricted``, logits only over successors of
the previous true segment). Validation AMR/DE after every epoch (greedy, with the Filter when
``--filter``); early stopping on validation AMR; ``best.pt`` keeps the best weights.

Checkpoints (``last.pt``, every epoch, atomically) hold the configs, weights, optimizer,
scheduler, RNG states, early-stopping state, history, segment mapping and network fingerprint.
Each epoch's shuffle comes from a generator seeded by ``(seed, epoch)`` and dropout's global RNG
state is restored, so ``resume=True`` continues a killed run to exactly the result of an
uninterrupted one on CPU (tested).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import inspect
import io
import math
import os
import pickle
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from roadpred import ddp
from roadpred._errors import ConfigError, DatasetError
from roadpred._io import atomic_path, dir_lock, mark_dir, read_versioned, write_json
from roadpred.config import check, option
from roadpred.dataset import WindowDataset, dataset_load
from roadpred.metrics import amr, de
from roadpred.models.config import ModelConfig

# torch is imported inside the functions: this module's configs build CLI options, and the CLI
# should not pay torch's import time for commands that do not train
if TYPE_CHECKING:
    import torch
    from torch import nn

    from roadpred.models.base import PredictionModel
    from roadpred.nn.filter import SuccessorFilter

CHECKPOINT_FORMAT = 1


@dataclass
class TrainConfig:
    """Training options; defaults are the paper's preset (Table I) with a usable LR schedule."""

    filter: bool = option(False, "use the connectivity Filter when decoding (val and evaluation)")
    loss: str = option(
        "full", "full (softmax over all segments, paper) | restricted (over successors only)"
    )
    epochs: int = option(40, "maximum epochs (paper: 40)")
    batch_size: int = option(100, "windows per batch (paper: 100)")
    lr: float = option(1e-3, "peak learning rate of AdamW, reached after the warm-up")
    schedule: str = option("cosine", "after linear warm-up: cosine | inverse_sqrt | constant")
    warmup_steps: int = option(-1, "linear warm-up steps (-1: 5% of all steps, at most 1000)")
    weight_decay: float = option(0.01, "AdamW weight decay (paper: 0.01)")
    grad_clip: float = option(1.0, "clip the gradient norm to this (0: off)")
    patience: int = option(5, "stop after this many epochs without a better val AMR (0: never)")
    seed: int = option(0, "seed of initialisation, shuffling and dropout")
    device: str = option("auto", "auto | cpu | cuda | cuda:N")
    threads: int = option(0, "torch CPU threads (0: leave torch's default)")
    eval_batch_size: int = option(500, "windows per validation decoding batch")
    max_train_windows: int = option(0, "train on at most this many windows (0: all)")
    max_val_windows: int = option(0, "validate on at most this many windows (0: all)")
    tensorboard: bool = option(False, "also log to TensorBoard under run/tb (if installed)")
    progress: bool = option(True, "show progress bars")

    def validate(self) -> None:
        check(self.loss in ("full", "restricted"), "loss", self.loss, "full | restricted")
        check(self.epochs >= 1, "epochs", self.epochs, "must be >= 1")
        check(self.batch_size >= 1, "batch_size", self.batch_size, "must be >= 1")
        check(self.lr > 0, "lr", self.lr, "must be > 0")
        check(
            self.schedule in ("cosine", "inverse_sqrt", "constant"),
            "schedule",
            self.schedule,
            "cosine | inverse_sqrt | constant",
        )
        check(self.warmup_steps >= -1, "warmup_steps", self.warmup_steps, "must be >= -1")
        check(self.weight_decay >= 0, "weight_decay", self.weight_decay, "must be >= 0")
        check(self.grad_clip >= 0, "grad_clip", self.grad_clip, "must be >= 0")
        check(self.patience >= 0, "patience", self.patience, "must be >= 0")
        check(self.threads >= 0, "threads", self.threads, "must be >= 0")
        check(self.eval_batch_size >= 1, "eval_batch_size", self.eval_batch_size, ">= 1")
        check(self.max_train_windows >= 0, "max_train_windows", self.max_train_windows, ">= 0")
        check(self.max_val_windows >= 0, "max_val_windows", self.max_val_windows, ">= 0")


@dataclass
class TrainResult:
    """What :func:`train` returns."""

    run_dir: Path
    history: list[dict[str, Any]]
    best_epoch: int
    best_val_amr: float
    stopped_early: bool = False


@dataclass
class LoadedRun:
    """A trained run, ready to decode (:func:`load_run`)."""

    run_dir: Path
    model: PredictionModel
    train_config: TrainConfig
    model_config: ModelConfig
    dataset: WindowDataset
    dataset_dir: Path
    device: torch.device
    epochs_trained: int
    best_epoch: int
    train_seconds: float
    history: list[dict[str, Any]] = field(default_factory=list)


def resolve_device(name: str) -> torch.device:
    """``auto`` -> CUDA when available, else CPU; other names checked."""
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError as e:
        raise ConfigError.invalid("device", name, str(e)) from e
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError.invalid("device", name, "CUDA is not available here")
    return dev


def make_optimizer(params: list[nn.Parameter], config: TrainConfig) -> torch.optim.Optimizer:
    """AdamW, fused where torch has the kernel: on CPU its step over the ``V x d`` embedding and
    output layer (most of the parameters) is ~5x faster than the default (docs/benchmarks.md)."""
    import torch

    try:
        return torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay, fused=True)
    except (RuntimeError, TypeError):  # a device / dtype without a fused kernel
        return torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)


def lr_lambda(step: int, *, total_steps: int, warmup: int, schedule: str) -> float:
    """Multiplier of the peak rate at optimizer step ``step`` (0-based)."""
    s = step + 1
    if warmup > 0 and s <= warmup:
        return s / warmup
    if schedule == "constant":
        return 1.0
    if schedule == "inverse_sqrt":
        return math.sqrt(max(warmup, 1) / s)
    span = max(total_steps - warmup, 1)
    return 0.5 * (1.0 + math.cos(math.pi * min(s - warmup, span) / span))


def _warmup(config: TrainConfig, total_steps: int) -> int:
    if config.warmup_steps >= 0:
        return config.warmup_steps
    return min(1000, max(1, total_steps // 20))


def _save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    import torch

    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def _load_checkpoint(path: Path, device: torch.device) -> dict[str, Any]:
    import torch

    def read(p: Path) -> Any:
        try:
            return torch.load(p, map_location=device, weights_only=True)
        except (RuntimeError, EOFError, pickle.UnpicklingError) as e:
            first = (str(e).splitlines() or [type(e).__name__])[0][:120]
            raise ValueError(f"a truncated or damaged checkpoint: {first}") from None

    state: dict[str, Any] = read_versioned(
        path,
        want={"format": CHECKPOINT_FORMAT},
        error=ConfigError,
        missing=f"{path}: no checkpoint here (train a run with `roadpred train` first)",
        rebuild="train the run again with `roadpred train`",
        read=read,
    )
    return state


def _write_logs(run_dir: Path, history: list[dict[str, Any]]) -> None:
    write_json(run_dir / "log.json", history)
    buf = io.StringIO()
    if history:
        writer = csv.DictWriter(buf, fieldnames=list(history[0]))
        writer.writeheader()
        writer.writerows(history)
    with atomic_path(run_dir / "log.csv") as tmp:
        tmp.write_text(buf.getvalue())


def _rng_state(device: torch.device) -> dict[str, Any]:
    import torch

    st: dict[str, Any] = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def _set_rng_state(st: dict[str, Any], device: torch.device) -> None:
    import torch

    torch.set_rng_state(st["torch"].cpu())
    if device.type == "cuda" and "cuda" in st:
        torch.cuda.set_rng_state_all([s.cpu() for s in st["cuda"]])


# options that may change between a run and its resumption (they do not change the result)
_RESUME_FREE = ("progress", "tensorboard", "device", "threads", "eval_batch_size")


class RunMismatchError(ConfigError):
    """A run cannot be resumed with what it is given: its dataset was rebuilt since
    (``options`` empty) or options differ (``options``: ``(table, key, given, the run's)``,
    table ``train`` or ``model``), for callers that name them their own way (experiments)."""

    def __init__(self, message: str, *, options: Sequence[tuple[str, str, Any, Any]] = ()) -> None:
        super().__init__(message)
        self.options = list(options)


def _check_resumable(path: Path, old: dict[str, Any], new: dict[str, Any]) -> None:
    def strip(cfg: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in cfg.items() if k not in _RESUME_FREE}

    if old.get("dataset_key") != new.get("dataset_key"):
        raise RunMismatchError(
            f"{path}: cannot resume, the dataset_key differs from the run's "
            f"({str(old.get('dataset_key'))[:12]} != {str(new.get('dataset_key'))[:12]}): the "
            "dataset was rebuilt since; rebuild it as it was or train a new run"
        )
    pairs = {
        "train": (strip(old["train_config"]), strip(new["train_config"])),
        "model": (old["model_config"], new["model_config"]),
    }
    for table, (a, b) in pairs.items():
        diff = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))
        if diff:
            what = ", ".join(
                f"--{k.replace('_', '-')} {b.get(k)!r} (the run's: {a.get(k)!r})" for k in diff
            )
            raise RunMismatchError(
                f"{path}: cannot resume with other options: {what}; resume with the run's "
                "values, or train a new run into another directory",
                options=[(table, k, b.get(k), a.get(k)) for k in diff],
            )


def _validate_split(
    model: PredictionModel,
    data: WindowDataset,
    config: TrainConfig,
    filt: SuccessorFilter | None,
    device: torch.device,
) -> tuple[float, float]:
    src, tgt = data.part("val")
    if config.max_val_windows:
        src, tgt = src[: config.max_val_windows], tgt[: config.max_val_windows]
    if len(src) == 0:
        return float("nan"), float("nan")
    from roadpred.decode import predict

    pred, _ = predict(
        model,
        src,
        l_out=data.l_out,
        filt=filt,
        batch_size=config.eval_batch_size,
        device=device,
    )
    return amr(pred, tgt), de(pred, tgt)


@dataclass
class _Progress:
    """What a checkpoint carries besides the weights: the log and the early-stopping state."""

    history: list[dict[str, Any]] = field(default_factory=list)
    next_epoch: int = 0
    best_val_amr: float = -1.0
    best_epoch: int = -1
    bad_epochs: int = 0
    finished: bool = False
    stopped: bool = False


def _training_windows(
    data: WindowDataset, config: TrainConfig, data_dir: Path
) -> tuple[np.ndarray, np.ndarray]:
    src, tgt = data.part("train")
    if config.max_train_windows:
        src, tgt = src[: config.max_train_windows], tgt[: config.max_train_windows]
    if len(src) == 0:
        raise DatasetError(f"{data_dir}: the training split holds no windows")
    return src, tgt


def _optimizer(
    model: PredictionModel, config: TrainConfig, total_steps: int
) -> tuple[torch.optim.Optimizer | None, torch.optim.lr_scheduler.LRScheduler | None]:
    """AdamW and its warm-up + decay schedule (``None, None`` for a model without gradients)."""
    import torch

    params = [p for p in model.parameters() if p.requires_grad]
    if not (model.trainable and params):
        return None, None
    optimizer = make_optimizer(params, config)
    warmup = _warmup(config, total_steps)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer,
        lambda s: lr_lambda(s, total_steps=total_steps, warmup=warmup, schedule=config.schedule),
    )
    return optimizer, scheduler


def _gradient_epoch(
    model: PredictionModel,
    src_all: np.ndarray,
    tgt_all: np.ndarray,
    *,
    epoch: int,
    config: TrainConfig,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    filt: SuccessorFilter,
    device: torch.device,
    dist: ddp.DistContext,
    step: Callable[[Any, Any], tuple[torch.Tensor, int]],
) -> tuple[float, int]:
    """One epoch of AdamW over a ``(seed, epoch)``-seeded shuffle: ``(mean loss, skipped)``.

    Under torchrun each rank takes its ``DistributedSampler`` share of the shuffle and of every
    batch (``step`` then averages the gradients); with one process the share is all of it."""
    import torch
    from torch import nn
    from tqdm.auto import tqdm

    model.train()
    batch = dist.local_batch(config.batch_size)
    perm = dist.epoch_indices(len(src_all), seed=config.seed * 1_000_003, epoch=epoch)
    steps = math.ceil(len(perm) / batch)
    params = [p for p in model.parameters() if p.requires_grad]
    total_loss, n_batches, n_skipped = 0.0, 0, 0
    bar = tqdm(
        range(steps),
        desc=f"epoch {epoch + 1}/{config.epochs}",
        disable=None if config.progress else True,  # None: off when not a TTY
        leave=False,
    )
    for b in bar:
        idx = perm[b * batch : (b + 1) * batch]
        src = torch.as_tensor(src_all[idx], device=device)
        tgt = torch.as_tensor(tgt_all[idx], device=device)
        loss, skipped = step(src, tgt)
        n_skipped += skipped
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if config.grad_clip:
            nn.utils.clip_grad_norm_(params, config.grad_clip)
        optimizer.step()
        scheduler.step()
        total_loss += float(loss.detach())
        n_batches += 1
        if n_batches % 20 == 0:
            bar.set_postfix(loss=f"{total_loss / n_batches:.4f}")
    return dist.mean(total_loss / max(n_batches, 1), device), n_skipped


def _tensorboard(config: TrainConfig, run_dir: Path) -> Any:
    if not config.tensorboard:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(run_dir / "tb"))


@dataclass
class _Run:
    """Everything one training run holds while it trains (what a checkpoint is made of)."""

    run_dir: Path
    meta: dict[str, Any]
    data: WindowDataset
    model: PredictionModel
    optimizer: torch.optim.Optimizer | None
    scheduler: torch.optim.lr_scheduler.LRScheduler | None
    device: torch.device
    prog: _Progress
    dist: ddp.DistContext = field(default_factory=ddp.DistContext)
    # every rank's RNG state at the last record(), so a resumed torchrun job continues exactly
    rng_ranks: list[dict[str, Any]] | None = None

    def checkpoint(self, epoch: int) -> dict[str, Any]:
        import torch

        p = self.prog
        return {
            "format": CHECKPOINT_FORMAT,
            "meta": self.meta,
            "epoch": epoch,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict() if self.optimizer is not None else None,
            "scheduler": self.scheduler.state_dict() if self.scheduler is not None else None,
            "rng": _rng_state(self.device),
            "rng_ranks": self.rng_ranks,
            "history": p.history,
            "best_val_amr": p.best_val_amr,
            "best_epoch": p.best_epoch,
            "bad_epochs": p.bad_epochs,
            "finished": p.finished,
            "stopped": p.stopped,
            "edge_id": torch.from_numpy(self.data.graph.edge_id),
            "network_fingerprint": self.data.graph.fingerprint,
        }

    def resume(self, path: Path) -> None:
        """Load weights, optimizer, schedule, RNG and progress from the checkpoint ``path``."""
        state = _load_checkpoint(path, self.device)
        _check_resumable(path, state["meta"], self.meta)
        self.model.load_state_dict(state["model"])
        if self.optimizer is not None and self.scheduler is not None:
            self.optimizer.load_state_dict(state["optimizer"])
            self.scheduler.load_state_dict(state["scheduler"])
        ranks = state.get("rng_ranks")  # every rank's, when the run was a torchrun job
        if ranks is not None and len(ranks) == self.dist.world_size:
            _set_rng_state(ranks[self.dist.rank], self.device)
        else:
            _set_rng_state(state["rng"], self.device)
        self.prog = _Progress(
            history=list(state["history"]),
            next_epoch=int(state["epoch"]) + 1,
            best_val_amr=float(state["best_val_amr"]),
            best_epoch=int(state["best_epoch"]),
            bad_epochs=int(state["bad_epochs"]),
            finished=bool(state.get("finished")),
            stopped=bool(state["stopped"]),
        )

    def record(self, epoch: int, row: dict[str, Any], *, config: TrainConfig, last: int) -> None:
        """Log the epoch, update early stopping, write ``best.pt`` / ``last.pt`` and the logs.

        Every rank keeps the same progress (for early stopping); rank 0 alone writes."""
        p, run_dir, main = self.prog, self.run_dir, self.dist.main
        if self.dist.distributed:
            self.rng_ranks = self.dist.gather(_rng_state(self.device))
        p.history.append(row)
        val_amr = row["val_amr"]
        if (not math.isnan(val_amr) and val_amr > p.best_val_amr) or p.best_epoch < 0:
            p.best_val_amr = val_amr if not math.isnan(val_amr) else p.best_val_amr
            p.best_epoch, p.bad_epochs = epoch + 1, 0
            if main:
                best = {**self.checkpoint(epoch), "optimizer": None}
                _save_checkpoint(run_dir / "best.pt", best)
        else:
            p.bad_epochs += 1
        p.stopped = bool(config.patience) and p.bad_epochs >= config.patience
        p.finished = p.stopped or epoch + 1 == last
        if main:
            _save_checkpoint(run_dir / "last.pt", self.checkpoint(epoch))
            _write_logs(run_dir, p.history)


def _epoch(
    run: _Run,
    epoch: int,
    src_all: np.ndarray,
    tgt_all: np.ndarray,
    *,
    config: TrainConfig,
    filt: SuccessorFilter,
    step: Callable[[Any, Any], tuple[torch.Tensor, int]] | None = None,
) -> dict[str, Any]:
    """Train (or fit) one epoch, validate (rank 0, sent to the others), return its log row."""
    t0 = time.perf_counter()
    if run.optimizer is not None and run.scheduler is not None and step is not None:
        mean_loss, n_skipped = _gradient_epoch(
            run.model,
            src_all,
            tgt_all,
            epoch=epoch,
            config=config,
            optimizer=run.optimizer,
            scheduler=run.scheduler,
            filt=filt,
            device=run.device,
            dist=run.dist,
            step=step,
        )
    else:
        fit_kw: dict[str, Any] = {}
        params = inspect.signature(run.model.fit).parameters
        train_rows = run.data.split == 0
        if "groups" in params:
            # out-of-fold statistics by trip (the successor model's count features)
            fit_kw["groups"] = run.data.trip[train_rows][: len(src_all)]
        for name in ("vehicle", "time", "fix", "prefix"):  # beside the path (successor model)
            if name in params:
                fit_kw[name] = getattr(run.data, name)[train_rows][: len(src_all)]
        run.model.fit(src_all, tgt_all, **fit_kw)
        mean_loss, n_skipped = float("nan"), 0
    train_seconds = time.perf_counter() - t0
    dec_filter = filt if config.filter else None
    val = (
        _validate_split(run.model, run.data, config, dec_filter, run.device)
        if run.dist.main
        else (float("nan"), float("nan"))
    )
    val_amr, val_de = run.dist.from_main(val)
    seconds = time.perf_counter() - t0
    return {
        "epoch": epoch + 1,
        "loss": mean_loss,
        "val_amr": val_amr,
        "val_de": val_de,
        "lr": run.scheduler.get_last_lr()[0] if run.scheduler is not None else float("nan"),
        "train_seconds": round(train_seconds, 3),
        "seconds": round(seconds, 3),
        "windows_per_s": round(len(src_all) / train_seconds, 1) if train_seconds > 0 else 0.0,
        "loss_skipped_positions": n_skipped,
    }


def epoch_summary(row: dict[str, Any]) -> str:
    """One epoch's log row as the progress lines show it: ``loss 1.2345  val AMR 61.20 %  DE
    38.80 %``; no loss for a model fitted without gradient steps (its loss is NaN: nothing was
    minimised, so there is nothing true to show)."""
    loss = row.get("loss")
    head = f"loss {loss:.4f}  " if isinstance(loss, float) and math.isfinite(loss) else ""
    return f"{head}val AMR {row['val_amr']:.2f} %  DE {row['val_de']:.2f} %"


def train(
    dataset: str | Path,
    *,
    out_dir: str | Path,
    config: TrainConfig | None = None,
    model_config: ModelConfig | None = None,
    resume: bool = False,
    on_epoch_end: Callable[[int, dict[str, Any]], None] | None = None,
) -> TrainResult:
    """Train the model ``model_config.kind`` on the dataset directory ``dataset``; the run goes
    to ``out_dir``.

    Parameters
    ----------
    dataset
        A directory written by :func:`roadpred.dataset.dataset_build`.
    out_dir
        Run directory: ``config.json``, ``last.pt``, ``best.pt``, ``log.csv``, ``log.json``.
    config, model_config
        Training and model options (defaults: the paper preset).
    resume
        Continue the run in ``out_dir`` from its ``last.pt`` (same configs required).
    on_epoch_end
        Called with ``(epoch, log_row)`` after each epoch's checkpoint is written (on every
        rank under torchrun).

    Under ``torchrun`` (``WORLD_SIZE`` > 1) the processes train data-parallel
    (:mod:`roadpred.ddp`); rank 0 validates, writes the run and holds its lock.

    Raises
    ------
    OutputError
        Another process is training into ``out_dir`` (the directory is locked while training).
    """
    # the ranks of a torchrun job train into one directory: rank 0 holds its lock for them all
    main = os.environ.get("RANK", "0") == "0"
    with dir_lock(out_dir, what="`roadpred train`") if main else contextlib.nullcontext():
        return _train(
            dataset,
            out_dir=out_dir,
            config=config,
            model_config=model_config,
            resume=resume,
            on_epoch_end=on_epoch_end,
        )


def _train(
    dataset: str | Path,
    *,
    out_dir: str | Path,
    config: TrainConfig | None,
    model_config: ModelConfig | None,
    resume: bool,
    on_epoch_end: Callable[[int, dict[str, Any]], None] | None,
) -> TrainResult:
    """:func:`train` with the run directory locked."""
    import torch

    from roadpred.models.base import build_model
    from roadpred.nn.filter import SuccessorFilter

    config = config or TrainConfig()
    config.validate()
    model_config = model_config or ModelConfig()
    model_config.validate()
    data_dir = Path(dataset).resolve()
    data = dataset_load(data_dir)
    run_dir = Path(out_dir)
    mcfg = model_config.resolved(n_segments=data.n_segments, l_in=data.l_in, l_out=data.l_out)
    dist, device = ddp.setup(resolve_device(config.device))
    if config.threads:
        torch.set_num_threads(config.threads)

    last_path = run_dir / "last.pt"
    if last_path.exists() and not resume:
        raise ConfigError(
            f"{run_dir} already holds a run (last.pt); pass --resume to continue it or choose "
            "another output directory"
        )
    run_meta = {
        "train_config": dataclasses.asdict(config),
        "model_config": dataclasses.asdict(mcfg),
        "dataset_dir": str(data_dir),
        "dataset_key": data.manifest.get("key"),
        "network_fingerprint": data.graph.fingerprint,
    }

    torch.manual_seed(config.seed)
    model = build_model(mcfg, data.graph).to(device)
    if dist.rank:  # the same initial weights everywhere, then each rank its own dropout masks
        torch.manual_seed(config.seed * 1_000_003 + dist.rank)
    filt = SuccessorFilter(data.graph).to(device)
    src_all, tgt_all = _training_windows(data, config, data_dir)
    total_steps = math.ceil(len(src_all) / config.batch_size) * config.epochs
    optimizer, scheduler = _optimizer(model, config, total_steps)
    run = _Run(run_dir, run_meta, data, model, optimizer, scheduler, device, _Progress(), dist)
    if resume and last_path.exists():
        run.resume(last_path)
        if run.prog.finished:
            p = run.prog
            dist.close()
            best = p.best_val_amr if p.best_val_amr >= 0 else math.nan
            return TrainResult(run_dir, p.history, p.best_epoch, best, p.stopped)
    step = None
    if optimizer is not None:
        step = dist.loss_step(
            model, lambda m, s, t: m.training_loss(s, t, loss=config.loss, filt=filt), device
        )
    if dist.main:
        mark_dir(run_dir)
        write_json(run_dir / "config.json", run_meta)
    writer = _tensorboard(config, run_dir) if dist.main else None

    last_epochs = config.epochs if model.trainable else 1
    for epoch in range(run.prog.next_epoch, last_epochs):
        row = _epoch(run, epoch, src_all, tgt_all, config=config, filt=filt, step=step)
        run.record(epoch, row, config=config, last=last_epochs)
        if writer is not None:
            for k in ("loss", "val_amr", "val_de", "lr"):
                writer.add_scalar(k, row[k], epoch + 1)
        if config.progress and dist.main:
            print(f"epoch {epoch + 1}: {epoch_summary(row)}  ({row['seconds']:.1f} s)", flush=True)
        if on_epoch_end is not None:
            on_epoch_end(epoch + 1, row)
        if run.prog.stopped:
            break
    if writer is not None:
        writer.close()
    dist.close()
    p = run.prog
    # no validation window ever scored: NaN (the CLI warns), never -1
    best = p.best_val_amr if p.best_val_amr >= 0 else math.nan
    return TrainResult(run_dir, p.history, p.best_epoch, best, p.stopped)


def load_run(
    run_dir: str | Path, *, checkpoint: str = "best", device: torch.device | None = None
) -> LoadedRun:
    """Load a run's model (``best.pt`` or ``last.pt``), configs and dataset."""
    import torch

    from roadpred.models.base import build_model

    run_dir = Path(run_dir)
    device = device or torch.device("cpu")
    meta_path = run_dir / "config.json"
    if not meta_path.exists():
        raise ConfigError(f"{run_dir}: not a run directory (no config.json); see `roadpred train`")
    path = run_dir / ("best.pt" if checkpoint == "best" else "last.pt")
    if not path.exists():
        path = run_dir / "last.pt"
    state = _load_checkpoint(path, device)
    meta = state["meta"]
    train_meta, model_meta = dict(meta["train_config"]), dict(meta["model_config"])
    if "model" in train_meta:  # a run written before the model kind moved into ModelConfig
        model_meta.setdefault("kind", train_meta.pop("model"))
    tcfg = TrainConfig(**train_meta)
    mcfg = ModelConfig(**model_meta)
    data_dir = Path(meta["dataset_dir"])
    data = dataset_load(data_dir)
    key = data.manifest.get("key")
    if meta.get("dataset_key") is not None and key != meta["dataset_key"]:
        raise DatasetError(
            f"{run_dir}: trained on the dataset in {data_dir} with key "
            f"{str(meta['dataset_key'])[:12]}, but that directory now holds another dataset "
            f"(key {str(key)[:12]}: other input, split or L_in/L_out); rebuild the dataset as it "
            "was, or train a new run on the new one"
        )
    if data.graph.fingerprint != state["network_fingerprint"]:
        raise DatasetError(
            f"{data_dir}: network fingerprint {data.graph.fingerprint[:12]} differs from the "
            f"checkpoint's {state['network_fingerprint'][:12]}; the dataset was rebuilt on another "
            "network"
        )
    if not np.array_equal(data.graph.edge_id, state["edge_id"].cpu().numpy()):
        raise DatasetError(f"{data_dir}: segment mapping differs from the checkpoint's")
    model = build_model(mcfg, data.graph).to(device)
    model.load_state_dict(state["model"])
    model.eval()
    last = _load_checkpoint(run_dir / "last.pt", device) if path.name != "last.pt" else state
    hist = list(last["history"])
    return LoadedRun(
        run_dir=run_dir,
        model=model,
        train_config=tcfg,
        model_config=mcfg,
        dataset=data,
        dataset_dir=data_dir,
        device=device,
        epochs_trained=len(hist),
        best_epoch=int(last["best_epoch"]),
        train_seconds=round(sum(float(h["seconds"]) for h in hist), 3),
        history=hist,
    )
