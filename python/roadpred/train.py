"""The training loop, separate from the models (every registered model trains here).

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

import csv
import dataclasses
import inspect
import io
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from roadpred._errors import ConfigError, DatasetError
from roadpred._io import atomic_path, read_versioned, write_json
from roadpred.config import check, option
from roadpred.dataset import WindowDataset, dataset_load
from roadpred.evaluate import amr, de, predict
from roadpred.models.config import ModelConfig

# torch is imported inside the functions: this module's configs build CLI options, and the CLI
# should not pay torch's import time for commands that do not train
if TYPE_CHECKING:
    import torch
    from torch import nn

    from roadpred.nn.filter import SuccessorFilter

CHECKPOINT_FORMAT = 1


@dataclass
class TrainConfig:
    """Training options; defaults are the paper's preset (Table I) with a usable LR schedule."""

    model: str = option("transformer", "model name: markov | lstm | transformer | statvtpred")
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
        from roadpred.models.base import model_names

        names = model_names()
        check(self.model in names, "model", self.model, f"must be one of {names}")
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
    model: nn.Module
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
        raise ConfigError(f"device = {name!r} is invalid: {e}") from e
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device = {name!r} is invalid: CUDA is not available here")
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

    state: dict[str, Any] = read_versioned(
        path,
        want={"format": CHECKPOINT_FORMAT},
        error=ConfigError,
        missing=f"{path}: no checkpoint here (train a run with `roadpred train` first)",
        rebuild="train the run again with `roadpred train`",
        read=lambda p: torch.load(p, map_location=device, weights_only=True),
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


def _check_resumable(path: Path, old: dict[str, Any], new: dict[str, Any]) -> None:
    def strip(cfg: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in cfg.items() if k not in _RESUME_FREE}

    pairs = {
        "train_config": (strip(old["train_config"]), strip(new["train_config"])),
        "model_config": (old["model_config"], new["model_config"]),
        "dataset_key": (old.get("dataset_key"), new.get("dataset_key")),
    }
    for key, (a, b) in pairs.items():
        if a != b:
            raise ConfigError(f"{path}: cannot resume, {key} differs from the run's ({a} != {b})")


def _validate_split(
    model: nn.Module,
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
    pred, _ = predict(
        model,  # type: ignore[arg-type]
        src,
        l_out=data.l_out,
        filt=filt,
        batch_size=config.eval_batch_size,
        device=device,
    )
    return amr(pred, tgt), de(pred, tgt)


def train(
    dataset: str | Path,
    *,
    out_dir: str | Path,
    config: TrainConfig | None = None,
    model_config: ModelConfig | None = None,
    resume: bool = False,
    on_epoch_end: Callable[[int, dict[str, Any]], None] | None = None,
) -> TrainResult:
    """Train ``config.model`` on the dataset directory ``dataset``; the run goes to ``out_dir``.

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
        Called with ``(epoch, log_row)`` after each epoch's checkpoint is written.
    """
    import torch
    import torch.nn.functional as F
    from torch import nn

    from roadpred.models.base import build_model
    from roadpred.nn.filter import SuccessorFilter, restricted_loss

    config = config or TrainConfig()
    config.validate()
    model_config = model_config or ModelConfig()
    model_config.validate()
    data_dir = Path(dataset).resolve()
    data = dataset_load(data_dir)
    run_dir = Path(out_dir)
    mcfg = model_config.resolved(n_segments=data.n_segments, l_in=data.l_in, l_out=data.l_out)
    device = resolve_device(config.device)
    if config.threads:
        torch.set_num_threads(config.threads)

    last_path, best_path = run_dir / "last.pt", run_dir / "best.pt"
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
    model = build_model(config.model, mcfg, data.graph).to(device)
    filt = SuccessorFilter(data.graph).to(device)
    dec_filter = filt if config.filter else None
    src_all, tgt_all = data.part("train")
    if config.max_train_windows:
        src_all, tgt_all = src_all[: config.max_train_windows], tgt_all[: config.max_train_windows]
    if len(src_all) == 0:
        raise DatasetError(f"{data_dir}: the training split holds no windows")
    n_train = len(src_all)
    steps_per_epoch = math.ceil(n_train / config.batch_size)
    total_steps = steps_per_epoch * config.epochs
    warmup = _warmup(config, total_steps)
    trainable = bool(getattr(model, "trainable", True))

    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = make_optimizer(params, config) if trainable and params else None
    scheduler = (
        torch.optim.lr_scheduler.LambdaLR(
            optimizer,
            lambda s: lr_lambda(
                s, total_steps=total_steps, warmup=warmup, schedule=config.schedule
            ),
        )
        if optimizer is not None
        else None
    )

    history: list[dict[str, Any]] = []
    start_epoch, best_amr, best_epoch, bad_epochs = 0, -1.0, -1, 0
    if resume and last_path.exists():
        state = _load_checkpoint(last_path, device)
        _check_resumable(last_path, state["meta"], run_meta)
        model.load_state_dict(state["model"])
        if optimizer is not None and scheduler is not None:
            optimizer.load_state_dict(state["optimizer"])
            scheduler.load_state_dict(state["scheduler"])
        _set_rng_state(state["rng"], device)
        history = list(state["history"])
        start_epoch = int(state["epoch"]) + 1
        best_amr, best_epoch = float(state["best_val_amr"]), int(state["best_epoch"])
        bad_epochs = int(state["bad_epochs"])
        if state.get("finished"):
            return TrainResult(run_dir, history, best_epoch, best_amr, bool(state["stopped"]))
    write_json(run_dir / "config.json", run_meta)

    writer = None
    if config.tensorboard:
        try:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(run_dir / "tb"))
        except ImportError:
            writer = None

    from tqdm.auto import tqdm

    def checkpoint(epoch: int, finished: bool, stopped: bool) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT,
            "meta": run_meta,
            "epoch": epoch,
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict() if optimizer is not None else None,
            "scheduler": scheduler.state_dict() if scheduler is not None else None,
            "rng": _rng_state(device),
            "history": history,
            "best_val_amr": best_amr,
            "best_epoch": best_epoch,
            "bad_epochs": bad_epochs,
            "finished": finished,
            "stopped": stopped,
            "edge_id": torch.from_numpy(data.graph.edge_id),
            "network_fingerprint": data.graph.fingerprint,
        }

    stopped = False
    last_epochs = 1 if not trainable else config.epochs
    for epoch in range(start_epoch, last_epochs):
        t0 = time.perf_counter()
        n_skipped = 0
        if not trainable:
            fit_kw = {}
            if "groups" in inspect.signature(model.fit).parameters:  # type: ignore[operator]
                # out-of-fold statistics by trip (the successor model's count features)
                fit_kw["groups"] = data.trip[data.split == 0][:n_train]
            model.fit(src_all, tgt_all, **fit_kw)  # type: ignore[operator]
            mean_loss = float("nan")
        else:
            model.train()
            gen = torch.Generator().manual_seed(config.seed * 1_000_003 + epoch)
            perm = torch.randperm(n_train, generator=gen).numpy()
            total_loss, n_batches = 0.0, 0
            bar = tqdm(
                range(steps_per_epoch),
                desc=f"epoch {epoch + 1}/{config.epochs}",
                disable=None if config.progress else True,  # None: off when not a TTY
                leave=False,
            )
            assert optimizer is not None and scheduler is not None
            for b in bar:
                idx = perm[b * config.batch_size : (b + 1) * config.batch_size]
                src = torch.as_tensor(src_all[idx], device=device)
                tgt = torch.as_tensor(tgt_all[idx], device=device)
                hidden = model(src, tgt)
                if config.loss == "full":
                    logits = model.project(hidden)  # type: ignore[operator]
                    loss = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), tgt.reshape(-1))
                else:
                    prev = torch.cat([src[:, -1:], tgt[:, :-1]], dim=1)
                    loss, skipped = restricted_loss(hidden, model.head, prev, tgt, filt)  # type: ignore[arg-type]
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
            mean_loss = total_loss / max(n_batches, 1)
        train_seconds = time.perf_counter() - t0
        val_amr, val_de = _validate_split(model, data, config, dec_filter, device)
        seconds = time.perf_counter() - t0
        row = {
            "epoch": epoch + 1,
            "loss": mean_loss,
            "val_amr": val_amr,
            "val_de": val_de,
            "lr": scheduler.get_last_lr()[0] if scheduler is not None else float("nan"),
            "train_seconds": round(train_seconds, 3),
            "seconds": round(seconds, 3),
            "windows_per_s": round(n_train / train_seconds, 1) if train_seconds > 0 else 0.0,
            "loss_skipped_positions": n_skipped,
        }
        history.append(row)
        improved = not math.isnan(val_amr) and val_amr > best_amr
        if improved or best_epoch < 0:
            best_amr = val_amr if not math.isnan(val_amr) else best_amr
            best_epoch, bad_epochs = epoch + 1, 0
            _save_checkpoint(best_path, {**checkpoint(epoch, False, False), "optimizer": None})
        else:
            bad_epochs += 1
        stopped = bool(config.patience) and bad_epochs >= config.patience
        finished = stopped or epoch + 1 == last_epochs
        _save_checkpoint(last_path, checkpoint(epoch, finished, stopped))
        _write_logs(run_dir, history)
        if writer is not None:
            for k in ("loss", "val_amr", "val_de", "lr"):
                writer.add_scalar(k, row[k], epoch + 1)
        if config.progress:
            print(
                f"epoch {epoch + 1}: loss {mean_loss:.4f}  val AMR {val_amr:.2f} %  "
                f"DE {val_de:.2f} %  ({seconds:.1f} s)",
                flush=True,
            )
        if on_epoch_end is not None:
            on_epoch_end(epoch + 1, row)
        if stopped:
            break
    if writer is not None:
        writer.close()
    return TrainResult(run_dir, history, best_epoch, best_amr, stopped)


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
    tcfg = TrainConfig(**meta["train_config"])
    mcfg = ModelConfig(**meta["model_config"])
    data_dir = Path(meta["dataset_dir"])
    data = dataset_load(data_dir)
    if data.graph.fingerprint != state["network_fingerprint"]:
        raise DatasetError(
            f"{data_dir}: network fingerprint {data.graph.fingerprint[:12]} differs from the "
            f"checkpoint's {state['network_fingerprint'][:12]}; the dataset was rebuilt on another "
            "network"
        )
    if not np.array_equal(data.graph.edge_id, state["edge_id"].cpu().numpy()):
        raise DatasetError(f"{data_dir}: segment mapping differs from the checkpoint's")
    model = build_model(tcfg.model, mcfg, data.graph).to(device)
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
