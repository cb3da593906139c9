"""Training throughput (windows/s) per model, full-softmax vs successor-restricted loss.

Run: ``nice .venv/bin/python benchmarks/bench_train.py [--threads 2] [--reps 8]``
(Markdown table on stdout). The vocabulary is the real Beijing network of ``../shared/data``
(every segment is a class, as in the paper), or the built-in Helsinki network when the shared
data is absent. Windows are random walks over that network (8 -> 4, the paper's lengths); the
cost of a training step does not depend on where the windows come from. Each neural row times
the training step of :mod:`roadpred.train` (forward, loss, backward, AdamW; paper preset:
d_model 256, batch 100), the variants of one model interleaved step by step; the baseline of
every ratio is the full-softmax variant of the same model in the same run.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
BEIJING = SHARED / "beijing_sparsetaxi_mapmatching_groundtruth" / "derived_lonlat" / "edges.csv.gz"


def load_network() -> tuple[object, str]:
    from roadpred.network import TableConfig, default_network, network_from_table

    if BEIJING.exists():
        table = TableConfig(id="edge_id", source="src_node_id", target="dst_node_id")
        return network_from_table(BEIJING, table=table), "Beijing"
    return default_network(), "Helsinki (shared data absent)"


def random_walk_paths(net: object, *, n: int, length: int, seed: int = 0) -> pd.DataFrame:
    """``n`` walks of ``length`` segments (uniform successor choice) as matcher output."""
    off = np.asarray(net.succ_offsets, dtype=np.int64)  # type: ignore[attr-defined]
    succ = np.asarray(net.succ, dtype=np.int64)  # type: ignore[attr-defined]
    deg = np.diff(off)
    rng = np.random.default_rng(seed)
    cur = rng.choice(np.nonzero(deg > 0)[0], size=n)
    walk = [cur]
    for _ in range(length - 1):
        d = np.maximum(deg[cur], 1)
        nxt = succ[np.minimum(off[cur] + rng.integers(0, 1 << 30, size=n) % d, len(succ) - 1)]
        cur = np.where(deg[cur] > 0, nxt, cur)
        walk.append(cur)
    idx = np.stack(walk, axis=1)
    eid = np.asarray(net.edge_id)  # type: ignore[attr-defined]
    return pd.DataFrame({"trip_id": np.arange(n), "cpath": [eid[r].tolist() for r in idx]})


def step_times(
    model_name: str, graph: object, windows: np.ndarray, *, reps: int, batch: int
) -> dict[str, float]:
    """Median seconds of one training step per variant, variants interleaved step by step so
    that load from other processes hits them alike."""
    import torch.nn.functional as F

    from roadpred.models.base import build_model
    from roadpred.models.config import ModelConfig
    from roadpred.nn.filter import SuccessorFilter, restricted_loss
    from roadpred.train import TrainConfig, make_optimizer

    cfg = ModelConfig(kind=model_name, n_segments=graph.n_segments, l_in=8, l_out=4)  # type: ignore[attr-defined]
    filt = SuccessorFilter(graph)  # type: ignore[arg-type]
    variants = {
        "full": ("full", True),
        "restricted": ("restricted", True),
        "full, unfused AdamW": ("full", False),
    }
    state = {}
    for key, (_, fused) in variants.items():
        torch.manual_seed(0)
        m = build_model(cfg, graph)  # type: ignore[arg-type]
        params = list(m.parameters())
        opt = (
            make_optimizer(params, TrainConfig())
            if fused
            else torch.optim.AdamW(params, lr=1e-3, weight_decay=0.01)
        )
        state[key] = (m.train(), opt)
    rng = np.random.default_rng(0)
    times: dict[str, list[float]] = {k: [] for k in variants}
    for r in range(reps + 2):
        idx = rng.integers(0, len(windows), size=batch)
        src = torch.as_tensor(windows[idx, :8])
        tgt = torch.as_tensor(windows[idx, 8:])
        for key, (loss_kind, _) in variants.items():
            m, opt = state[key]
            t = time.perf_counter()
            hidden = m(src, tgt)
            if loss_kind == "full":
                logits = m.project(hidden)
                loss = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), tgt.reshape(-1))
            else:
                prev = torch.cat([src[:, -1:], tgt[:, :-1]], dim=1)
                loss, _ = restricted_loss(hidden, m.head, prev, tgt, filt)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if r >= 2:  # two warm-up steps
                times[key].append(time.perf_counter() - t)
    return {k: float(np.median(v)) for k, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=8, help="timed steps per variant")
    ap.add_argument("--batch", type=int, default=100)
    args = ap.parse_args()

    from roadpred.dataset import DatasetConfig, dataset_build
    from roadpred.models.base import build_model
    from roadpred.models.config import ModelConfig

    torch.set_num_threads(args.threads)
    net, name = load_network()
    tmp = Path(tempfile.mkdtemp(prefix="bench_train_"))
    random_walk_paths(net, n=2000, length=20).to_parquet(tmp / "m.parquet", index=False)
    ds = dataset_build(tmp / "m.parquet", net, out_dir=tmp / "data", config=DatasetConfig())
    windows = ds.windows
    graph = ds.graph

    rows = []
    t = time.perf_counter()
    mk = build_model(
        ModelConfig(kind="markov", n_segments=graph.n_segments, l_in=8, l_out=4), graph
    )
    mk.fit(windows[:, :8], windows[:, 8:])
    dt = time.perf_counter() - t
    rows.append(("markov", "counts (fit)", len(windows) / dt, 1.0))
    for model in ("lstm", "transformer"):
        med = step_times(model, graph, windows, reps=args.reps, batch=args.batch)
        for key, sec in med.items():
            rows.append((model, key, args.batch / sec, med["full"] / sec))

    print(
        f"network: {name}, {graph.n_segments:,} segments (= classes), max out-degree "
        f"{int(graph.out_degree().max())}; d_model 256, batch {args.batch}, 8 -> 4; "
        f"torch {torch.__version__}, {args.threads} threads, median of {args.reps} steps"
    )
    print()
    print("| model | loss / variant | windows/s | vs full softmax |")
    print("|---|---|---:|---:|")
    for model, key, wps, ratio in rows:
        print(f"| {model} | {key} | {wps:,.0f} | {ratio:.2f}x |")


if __name__ == "__main__":
    main()
