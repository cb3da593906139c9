"""Decoding throughput (windows/s) of every model, as ``roadpred evaluate`` decodes (issue 11).

Run: ``nice .venv/bin/python benchmarks/bench_decode.py WORK [--threads 1,2]
[--baseline-windows 3000]`` (Markdown table on stdout, ``WORK/bench_decode.json``).

``WORK`` holds ``beijing/`` (``roadpred network build`` of the Beijing edges of
``../shared/data``, ~50k segments) and ``data/`` (the T-Drive subset dataset, 8 -> 4, see
docs/benchmarks.md for the commands). Each model missing under ``WORK/run_<kind>`` is trained
briefly first (``--max-train-windows``, 1 epoch, d_model 128 / d_ff 512 as docs/results.md; how
fast decoding is does not depend on how well the model is trained).

Every row times :func:`roadpred.decode.predict` on the loaded run over the test split (what
``evaluate_run`` times as ``decode_seconds``), per decoder, with the Filter on and off and at
each ``--threads``. The baseline is the decoding before the fast path
(``tests/decode_reference.py``: the full prefix re-run and a masked ``[B, V]`` softmax at every
step) on the first ``--baseline-windows`` test windows, in the same run at 1 thread; ``same %``
is the share of those windows whose predicted sequence is identical on both paths. The
successor model's baseline is its decoding before the third session's speed-ups
(``tests/successor_reference.py``). The Markov chain's candidate path with the Filter was
already the fast path before (no baseline row). ``--process-time`` times CPU seconds of this
process instead of wall seconds (on a machine shared with other jobs, wall time mostly measures
the load; the ratio to the baseline is then less noisy), with the CPU of the forked decoding
processes of ``--workers N`` (:func:`roadpred.decode.predict`'s ``workers``; each gets
``threads // N`` torch threads, at least one) counted in.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

MODELS = ("markov", "successor", "lstm", "transformer", "statvtpred")


def train_missing(work: Path, kinds: list[str], max_train: int, threads: int) -> None:
    """Train each model of ``kinds`` that has no run under ``work/run_<kind>`` yet."""
    from roadpred.models.config import ModelConfig
    from roadpred.train import TrainConfig, train

    for kind in kinds:
        out = work / f"run_{kind}"
        if (out / "best.pt").exists():
            continue
        mc = ModelConfig(kind=kind, d_model=128, d_ff=512)
        if kind == "markov":
            mc.markov_order = 2
        if kind == "successor":
            mc.succ_network = str(work / "beijing")
            mc.succ_epochs = 1
        tc = TrainConfig(
            epochs=1, max_train_windows=max_train, max_val_windows=1000, batch_size=250,
            loss="restricted" if kind in ("transformer", "statvtpred", "lstm") else "full",
            threads=threads, progress=False, filter=True,
        )  # fmt: skip
        t0 = time.perf_counter()
        train(work / "data", out_dir=out, config=tc, model_config=mc)
        print(f"trained {kind} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)


def cpu_seconds() -> float:
    """CPU seconds of this process and of its children that have ended (the decoding workers)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


CLOCK = time.perf_counter  # or cpu_seconds (--process-time)


def timed(fn: Any, *args: Any, **kwargs: Any) -> tuple[Any, float]:
    t0 = CLOCK()
    out = fn(*args, **kwargs)
    return out, CLOCK() - t0


def bench_model(
    work: Path, kind: str, threads: list[int], n_base: int, max_windows: int, workers: int = 1
) -> list[dict[str, Any]]:
    import decode_reference as ref
    import successor_reference as succ_ref
    from roadpred.decode import predict
    from roadpred.evaluate import EvalConfig, decode_batch_size
    from roadpred.nn.filter import SuccessorFilter
    from roadpred.train import load_run

    run = load_run(work / f"run_{kind}", device=torch.device("cpu"))
    src, _ = run.dataset.part("test")
    if max_windows:
        src = src[:max_windows]
    l_out, mc = run.dataset.l_out, run.model_config
    filt = SuccessorFilter(run.dataset.graph)
    shape = dict(
        vocab=run.dataset.n_segments, l_in=run.dataset.l_in, l_out=l_out,
        d_model=mc.d_model, d_ff=mc.d_ff, n_layers=mc.n_layers,
    )  # fmt: skip
    rows: list[dict[str, Any]] = []
    if kind == "successor":
        variants = [(d, True, 1) for d in ("greedy", "beam", "mbr")]
    else:
        variants = [("greedy", f, 1) for f in (True, False)] + [("beam 8", f, 8) for f in (True,)]
    for name, use_filter, beam in variants:
        f = filt if use_filter else None
        bs = decode_batch_size(EvalConfig(beam=beam), **shape)
        if kind == "successor":

            def fast(s: np.ndarray, name: str = name) -> Any:
                return run.model.predict_fast(s, l_out=l_out, decoder=name)  # type: ignore[operator]

        else:

            def fast(s: np.ndarray, f: Any = f, beam: int = beam, bs: int = bs) -> Any:
                return predict(
                    run.model, s, l_out=l_out, filt=f, beam=beam, batch_size=bs, workers=workers
                )

        row: dict[str, Any] = {"model": kind, "decoder": name, "filter": use_filter}
        row["windows"] = len(src)
        row["workers"] = workers
        for t in threads:
            torch.set_num_threads(t)
            _, sec = timed(fast, src)
            row[f"fast_{t}t"] = len(src) / sec
        old_path = not (kind == "markov" and use_filter)
        if n_base and old_path:
            torch.set_num_threads(1)
            sub = src[:n_base]
            if kind == "successor":  # main's predict_fast (tests/successor_reference.py)
                (want, _), sec = timed(
                    succ_ref.reference_predict_fast, run.model, sub, l_out=l_out, decoder=name
                )
            else:
                (want, _), sec = timed(
                    ref.reference_predict,
                    run.model, sub, l_out=l_out, filt=f, beam=beam, batch_size=min(bs, 500),
                )  # fmt: skip
            row["base_windows"] = len(sub)
            row["base_1t"] = len(sub) / sec
            got, _ = fast(sub)
            row["same_pct"] = 100.0 * float((got == want).all(axis=1).mean())
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    return rows


def table(rows: list[dict[str, Any]], threads: list[int]) -> str:
    head = "| model | decoder | Filter | windows | " + " | ".join(
        f"windows/s, {t} thread{'s' * (t > 1)}" for t in threads
    )
    head += " | baseline windows/s (1 thread, first N) | speed-up (1 thread) | same % |"
    lines = [head, "|" + "---|" * (4 + len(threads)) + "---:|---:|---:|"]
    for r in rows:
        cells = [r["model"], r["decoder"], "on" if r["filter"] else "off", f"{r['windows']:,}"]
        cells += [f"{r[f'fast_{t}t']:,.0f}" for t in threads]
        if "base_1t" in r:
            cells += [
                f"{r['base_1t']:,.0f} (N = {r['base_windows']:,})",
                f"{r[f'fast_{threads[0]}t'] / r['base_1t']:.1f}x" if threads[0] == 1 else "",
                f"{r['same_pct']:.2f}",
            ]
        elif r["model"] == "markov" and r["filter"]:
            cells += ["(already the candidate path)", "", ""]
        else:
            cells += ["(not measured)", "", ""]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("work", type=Path)
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--threads", default="1,2", help="torch threads to time the fast path at")
    ap.add_argument("--baseline-windows", type=int, default=3000)
    ap.add_argument("--max-windows", type=int, default=0, help="test windows (0: all)")
    ap.add_argument("--max-train-windows", type=int, default=20000)
    ap.add_argument("--process-time", action="store_true", help="time CPU, not wall, seconds")
    ap.add_argument(
        "--workers", type=int, default=1, help="decoding processes of the neural models (predict)"
    )
    args = ap.parse_args()
    global CLOCK
    if args.process_time:
        CLOCK = cpu_seconds
    kinds = [k for k in args.models.split(",") if k]
    threads = [int(t) for t in args.threads.split(",")]
    train_missing(args.work, kinds, args.max_train_windows, threads[0])
    load0 = os.getloadavg()
    rows = []
    for kind in kinds:
        rows += bench_model(
            args.work, kind, threads, args.baseline_windows, args.max_windows, args.workers
        )
    load1 = os.getloadavg()
    out = {
        "rows": rows, "load_before": load0, "load_after": load1, "torch": torch.__version__,
        "clock": "process_time" if args.process_time else "wall", "workers": args.workers,
    }  # fmt: skip
    (args.work / "bench_decode.json").write_text(json.dumps(out, indent=1))
    print(table(rows, threads))
    print(f"\nload average before {load0[0]:.1f}, after {load1[0]:.1f}; --workers {args.workers}")


if __name__ == "__main__":
    main()
