"""The interface every sequence model implements, so that the Filter, greedy and beam decoding,
training and evaluation are written once for all of them.

A model maps ``L_in`` input segments to scores over the next segment, one output position at a
time (autoregressive, as the paper's Transformer decoder).

Shapes: ``src`` is ``[B, L_in]`` (dense segment indices, ``int64``), ``prefix`` is ``[B, t]``
(the already decoded outputs, ``t = 0 .. L_out - 1``), logits are over all ``V = n_segments``.

Three layers of the interface, from the loosest to the most convenient:

* :class:`SequenceModel` — the protocol decoding needs (``encode`` / ``decode_step`` /
  ``select``). Anything that implements it can be decoded greedily or by beam search, with or
  without the Filter (:mod:`roadpred.decode`).
* :class:`PredictionModel` — the ``nn.Module`` base of every built-in model: the protocol plus
  the two hooks the training loop calls, :meth:`~PredictionModel.fit` (closed-form fitting; the
  Markov chain counts here and has ``trainable = False``) and
  :meth:`~PredictionModel.training_loss` (one batch, for gradient training).
* :class:`Seq2SeqModel` — the base class of the neural models. A subclass writes
  ``encode(src)`` and ``decode_hidden(memory, src, prefix) -> [B, t + 1, d_model]`` and keeps
  its output layer in ``self.head`` (``nn.Linear(d_model, n_segments)``); the base class gives
  ``decode_step``, ``select``, ``project`` and the teacher-forcing ``forward`` the training loop
  calls. Having the hidden states and ``self.head`` apart is what lets the successor-restricted
  loss (:func:`roadpred.nn.filter.restricted_loss`) compute logits only over successors.
* :class:`ModelConfig` + :func:`register_model` / :func:`build_model` — one typed config shared
  by every model (a model ignores the fields it has no use for; ``kind`` names the model) and a
  registry, so that ``roadpred train --kind NAME`` works for every registered model.

To add a model (STATVTPred does it this way)::

    @register_model("statvtpred")
    class STATVTPred(Seq2SeqModel):
        def __init__(self, config: ModelConfig, graph: SegmentGraph) -> None:
            super().__init__(config)
            ...                                   # graph.succ / graph.pred: CSR neighbours
            self.head = nn.Linear(config.d_model, config.n_segments)

        def encode(self, src): ...                # memory, batch dimension first
        def decode_hidden(self, memory, src, prefix): ...   # [B, t + 1, d_model]

The decoder's first input is the last input segment ``src[:, -1]`` (there is no separate BOS
token): position ``j`` of ``decode_hidden`` predicts output ``j`` from ``src`` and
``prefix[:, :j]``. Extra hyperparameters go into :class:`ModelConfig` as new fields with
defaults (they become ``roadpred train`` options automatically).
"""

from __future__ import annotations

import contextlib
import importlib
import math
from collections.abc import Callable
from contextlib import AbstractContextManager
from typing import Any, ClassVar, Protocol, TypeVar, runtime_checkable

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F
from torch import nn

from roadpred._errors import ConfigError
from roadpred.models.config import ModelConfig
from roadpred.nn.filter import SuccessorFilter, restricted_loss
from roadpred.segment_graph import SegmentGraph

__all__ = [
    "ModelConfig",
    "PredictionModel",
    "SegmentGraph",
    "Seq2SeqModel",
    "SequenceModel",
    "build_model",
    "model_names",
    "model_trainable",
    "register_model",
    "select_batch",
]


@runtime_checkable
class SequenceModel(Protocol):
    """What the decoding and training code needs from a model."""

    def encode(self, src: torch.Tensor) -> Any:
        """Encode ``src [B, L_in]`` into whatever state ``decode_step`` needs (the "memory")."""
        ...

    def decode_step(self, memory: Any, src: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        """Logits ``[B, V]`` of the next output position given ``prefix [B, t]``."""
        ...

    def select(self, memory: Any, index: torch.Tensor) -> Any:
        """Reorder / repeat the batch dimension of ``memory`` (used by beam search)."""
        ...


# --------------------------------------------------------------------------- registry


M = TypeVar("M", bound=type)
_REGISTRY: dict[str, type] = {}


def register_model(name: str) -> Callable[[M], M]:
    """Class decorator: make a model buildable by name (``ModelConfig.kind``).

    The class is called as ``cls(config: ModelConfig, graph: SegmentGraph)``.
    """

    def deco(cls: M) -> M:
        _REGISTRY[name] = cls
        return cls

    return deco


#: modules of roadpred.models imported (and so registered) before a model is looked up by name
BUILTIN_MODELS = ("markov", "lstm", "transformer", "statvtpred", "successor")


def model_names() -> list[str]:
    """Names of the registered models (imports the built-in model modules first)."""
    for mod in BUILTIN_MODELS:
        importlib.import_module(f"roadpred.models.{mod}")
    return sorted(_REGISTRY)


def model_trainable(kind: str) -> bool:
    """Whether the model ``kind`` learns by gradient epochs (``False``: fitted in one pass, as
    the count models are; training runs one epoch for them)."""
    model_names()
    return bool(getattr(_REGISTRY[kind], "trainable", True))


def build_model(config: ModelConfig, graph: SegmentGraph) -> PredictionModel:
    """Build the model ``config.kind`` from a resolved ``config`` over ``graph``."""
    config.validate()
    if config.n_segments != graph.n_segments:
        raise ConfigError(
            f"n_segments = {config.n_segments} does not match the graph's {graph.n_segments}"
        )
    if config.l_in <= 0 or config.l_out <= 0:
        raise ConfigError("l_in and l_out must be resolved (> 0) before building a model")
    model: PredictionModel = _REGISTRY[config.kind](config, graph)
    return model


# --------------------------------------------------------------------------- the neural base class


def _any_training(module: nn.Module) -> bool:
    """Whether ``module`` or a submodule is in training mode (a walk of the submodules' dict:
    5x cheaper than ``modules()``, whose generator builds every submodule's name)."""
    if module.training:
        return True
    return any(m is not None and _any_training(m) for m in module._modules.values())


def eval_mode(module: nn.Module) -> None:
    """``module.eval()`` unless it and every submodule already are: ``eval()`` sets the flag on
    every submodule anew (~0.1 ms for the successor model), a cost on every served request."""
    if _any_training(module):
        module.eval()


def sequential_forward(module: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``module(x)``, for an :class:`torch.nn.Sequential` in eval mode of ``Linear`` / ``ReLU`` /
    ``Dropout`` layers without the module calls (the same functions, so the same values; a
    request's few rows pay the calls' overhead, not the arithmetic); any other module, or one in
    training mode, is called as usual."""
    if module.training or not isinstance(module, nn.Sequential):
        return module(x)
    for layer in module:
        if type(layer) is nn.Linear:
            x = F.linear(x, layer.weight, layer.bias)
        elif type(layer) is nn.ReLU and not layer.inplace:
            x = F.relu(x)
        elif type(layer) is nn.Dropout and not layer.training:
            continue
        else:
            x = layer(x)
    return x


def select_batch(memory: Any, index: torch.Tensor) -> Any:
    """``index_select`` along dim 0 of every tensor in a (nested) tuple / list / dict (a plain
    number or string in it has no batch dimension and is kept)."""
    if isinstance(memory, torch.Tensor):
        if memory.dim() > 2 and memory.is_contiguous():
            # as rows of a 2-d view: the same copy, faster than the n-d index_select (beam
            # search reorders the Transformers' [B, H, T, d / H] caches so at every step)
            rows = memory.view(memory.shape[0], math.prod(memory.shape[1:]))
            return rows.index_select(0, index).view(len(index), *memory.shape[1:])
        return memory.index_select(0, index)
    if isinstance(memory, int | float | str):
        return memory
    if isinstance(memory, tuple | list):
        return type(memory)(select_batch(m, index) for m in memory)
    if isinstance(memory, dict):
        return {k: select_batch(v, index) for k, v in memory.items()}
    if memory is None:
        return None
    raise TypeError(f"cannot select the batch of a {type(memory).__name__} memory")


class PredictionModel(nn.Module):
    """Base class of every model: the :class:`SequenceModel` protocol and the training hooks.

    ``roadpred.train`` calls :meth:`fit` once on the training windows when the model is not
    ``trainable``, and otherwise :meth:`training_loss` on every batch for gradient descent.
    """

    #: trained by gradient descent through :meth:`training_loss` (False: :meth:`fit` only)
    trainable: ClassVar[bool] = True

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config

    def fit(self, src: npt.NDArray[np.int64], tgt: npt.NDArray[np.int64]) -> None:
        """Fit in closed form on the training windows ``src [N, L_in]``, ``tgt [N, L_out]``."""
        raise NotImplementedError(f"{type(self).__name__} is trained by gradient descent")

    def training_loss(
        self, src: torch.Tensor, tgt: torch.Tensor, *, loss: str, filt: SuccessorFilter
    ) -> tuple[torch.Tensor, int]:
        """The loss of one batch (teacher forcing) and how many positions it left out."""
        raise NotImplementedError(f"{type(self).__name__} is not trained by gradient descent")

    def encode(self, src: torch.Tensor) -> Any:
        """Encode ``src [B, L_in]`` into the state ``decode_step`` needs (the "memory")."""
        raise NotImplementedError

    def decode_step(self, memory: Any, src: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        """Logits ``[B, V]`` of the next output position given ``prefix [B, t]``."""
        raise NotImplementedError

    def select(self, memory: Any, index: torch.Tensor) -> Any:
        """Reorder / repeat the batch dimension of ``memory`` (beam search)."""
        return select_batch(memory, index)

    def decoding(self, src: torch.Tensor) -> AbstractContextManager[None]:
        """A context in which the model decodes the windows ``src [N, L_in]`` (all of one
        evaluation): a model computes there, once, what does not depend on the window
        (STATVTPred: the spatial features of every input segment). Nothing by default."""
        return contextlib.nullcontext()


class Seq2SeqModel(PredictionModel):
    """Base class of the neural encoder–decoder models (see the module docstring).

    Subclasses set ``self.head = nn.Linear(d_model, n_segments)`` and implement
    :meth:`encode` and :meth:`decode_hidden`. ``memory`` must hold its batch dimension first
    (so the default :meth:`select` works); override :meth:`select` otherwise.
    """

    head: nn.Linear

    def decode_hidden(self, memory: Any, src: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        """Hidden states ``[B, t + 1, d_model]``; position ``j`` predicts output ``j``."""
        raise NotImplementedError

    def project(self, hidden: torch.Tensor) -> torch.Tensor:
        """Logits over every segment: ``[..., d_model] -> [..., V]``."""
        return self.head(hidden)

    def decode_step(self, memory: Any, src: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        return self.project(self.decode_hidden(memory, src, prefix)[:, -1])

    def decoder_start(self, memory: Any, src: torch.Tensor) -> Any:
        """The decoder state before the first step of incremental decoding
        (:meth:`decoder_step`); batch first in every tensor, so :meth:`select` reorders it."""
        return (memory, src, src[:, :0])

    def decoder_step(self, state: Any, token: torch.Tensor) -> tuple[torch.Tensor, Any]:
        """Feed the next decoder input ``token [B]`` (the last input segment at the first step,
        then each decoded segment): the hidden state ``[B, d_model]`` that predicts the next
        output, and the new state.

        This default runs :meth:`decode_hidden` over the whole prefix again at every step (the
        reference); the built-in models override it with a cached step that gives the same
        hidden states (tested).
        """
        memory, src, fed = state
        fed = torch.cat([fed, token.unsqueeze(1)], dim=1)
        return self.decode_hidden(memory, src, fed[:, 1:])[:, -1], (memory, src, fed)

    def forward(self, src: torch.Tensor, tgt: torch.Tensor) -> torch.Tensor:
        """Teacher forcing: hidden states ``[B, L_out, d_model]`` for targets ``tgt [B, L_out]``."""
        return self.decode_hidden(self.encode(src), src, tgt[:, :-1])

    def training_loss(
        self, src: torch.Tensor, tgt: torch.Tensor, *, loss: str, filt: SuccessorFilter
    ) -> tuple[torch.Tensor, int]:
        """``full``: softmax cross-entropy over every segment (the paper); ``restricted``: over
        the successors of the previous true segment only
        (:func:`roadpred.nn.filter.restricted_loss`)."""
        hidden = self(src, tgt)
        if loss == "full":
            logits = self.project(hidden)
            return F.cross_entropy(logits.reshape(-1, logits.shape[-1]), tgt.reshape(-1)), 0
        prev = torch.cat([src[:, -1:], tgt[:, :-1]], dim=1)
        return restricted_loss(hidden, self.head, prev, tgt, filt)

    def extra_repr(self) -> str:
        c = self.config
        return f"n_segments={c.n_segments}, d_model={c.d_model}, l_in={c.l_in}, l_out={c.l_out}"
