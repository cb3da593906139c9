"""Next-segment prediction models: STATVTPred and the paper's baselines.

Importing this package registers the built-in models with
:func:`roadpred.models.base.build_model` (``markov``, ``lstm``, ``transformer``, ``statvtpred``).
"""

from roadpred.models import lstm, markov, statvtpred, transformer
from roadpred.models.base import (
    ModelConfig,
    SegmentGraph,
    Seq2SeqModel,
    SequenceModel,
    build_model,
    model_names,
    register_model,
)

__all__ = [
    "ModelConfig",
    "SegmentGraph",
    "Seq2SeqModel",
    "SequenceModel",
    "build_model",
    "lstm",
    "markov",
    "model_names",
    "register_model",
    "statvtpred",
    "transformer",
]
