"""Next-segment prediction models: STATVTPred and the paper's baselines.

The built-in models (``markov``, ``lstm``, ``transformer`` and ``statvtpred`` when present) are
registered with :func:`roadpred.models.base.build_model` the first time a model is looked up by
name; this package itself imports nothing heavy (no torch), so configs load fast.
"""
