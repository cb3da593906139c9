"""Training-step time of the demo's models by torch thread count and feature dimension.

Usage: ``python benchmarks/bench_demo_threads.py DATASET_DIR THREADS D_MODEL MODELS`` with the
demo's dataset (``demo-out/data``), e.g. ``... demo-out/data 1 64 lstm,transformer,statvtpred``.
Median of 10 training steps (after 2 warm-up steps), batch 64, full softmax, fused AdamW; run it
with 1 and 2 threads (and M = 64 / 256) in the same session and compare the ratios
(docs/benchmarks.md, "The demo's wall time").
"""

from __future__ import annotations

import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

from roadpred.dataset import dataset_load
from roadpred.models.base import build_model
from roadpred.models.config import ModelConfig
from roadpred.train import TrainConfig, make_optimizer


def main() -> None:
    data, threads, d_model, models = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    torch.set_num_threads(threads)
    ds = dataset_load(data)
    src, tgt = ds.part("train")
    for name in models.split(","):
        mc = ModelConfig(kind=name, d_model=d_model, n_heads=4, d_ff=4 * d_model).resolved(
            n_segments=ds.n_segments, l_in=ds.l_in, l_out=ds.l_out
        )
        torch.manual_seed(0)
        m = build_model(mc, ds.graph)
        opt = make_optimizer(list(m.parameters()), TrainConfig())
        m.train()
        times = []
        for b in range(12):
            s = torch.as_tensor(src[b * 64 : (b + 1) * 64])
            t = torch.as_tensor(tgt[b * 64 : (b + 1) * 64])
            t0 = time.perf_counter()
            logits = m.project(m(s, t))
            loss = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), t.reshape(-1))
            opt.zero_grad()
            loss.backward()
            opt.step()
            times.append(time.perf_counter() - t0)
        step = float(np.median(times[2:]))
        print(
            f"{name} threads={threads} M={d_model}: {step:.4f} s/step, {64 / step:,.0f} windows/s"
        )


if __name__ == "__main__":
    main()
