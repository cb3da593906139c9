"""The baselines table of issue 5: Markov, LSTM-ED (+Filter), Transformer (+Filter), on the
paper's random split and on the trip-disjoint split, AMR and DE (paper IV-C, %).

Input: matched paths (the matcher's Parquet: ``trip_id``, ``cpath``[, ``vehicle_id``]) and the
network directory they were matched on. For T-Drive (``../shared/data``), the sequence is::

    roadpred network build <Beijing edges> -o runs/beijing           # (docs/results.md: options)
    roadpred gps import <T-Drive .tar.gz> -o runs/raw.parquet
    roadpred gps clean runs/raw.parquet -o runs/trips.parquet --bbox tdrive
    roadpred match runs/beijing runs/trips.parquet -o runs/matched.parquet --delta-m 5000
    nice .venv/bin/python benchmarks/tdrive_table.py runs/matched.parquet \\
        --network runs/beijing -o runs/table --epochs 40

Without ``matched`` paths at hand, ``--demo`` runs the same table on random walks over
the built-in Helsinki network, which only shows that the pipeline works (random walks are not
predictable beyond the network's structure).

The Filter is a decoding-time mask (paper III-C); with the paper's full-softmax loss it does
not change training, so each model is trained once per split (early stopping on the val AMR of
the filtered decoder when ``--filter-train``, else unfiltered) and evaluated with and without the
Filter. Writes ``table.md`` and ``table.json`` into ``-o`` and prints the Markdown table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def demo_input(out: Path) -> tuple[Path, Path]:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from roadpred.network import default_network
    from synth import random_walks  # type: ignore[import-not-found]

    net = default_network()
    net.save(out / "network")
    df = random_walks(net, n_trips=400, length=40, seed=0, n_vehicles=60)
    df.to_parquet(out / "matched.parquet", index=False)
    return out / "matched.parquet", out / "network"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("matched", nargs="?", type=Path)
    ap.add_argument("--network", type=Path)
    ap.add_argument("-o", "--out", type=Path, required=True)
    ap.add_argument("--demo", action="store_true", help="random walks over Helsinki")
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--max-train-windows", type=int, default=0)
    ap.add_argument("--max-val-windows", type=int, default=5000)
    ap.add_argument("--max-test-windows", type=int, default=0)
    ap.add_argument("--splits", default="random,trip")
    ap.add_argument("--models", default="markov,lstm,transformer")
    ap.add_argument("--loss", default="full", choices=["full", "restricted"])
    ap.add_argument("--d-model", type=int, default=256)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--filter-train", action="store_true")
    args = ap.parse_args()

    from roadpred.dataset import DatasetConfig, dataset_build, load_network_graph
    from roadpred.experiments import train_and_evaluate
    from roadpred.models.config import ModelConfig
    from roadpred.train import TrainConfig

    args.out.mkdir(parents=True, exist_ok=True)
    if args.demo:
        matched, network = demo_input(args.out)
    else:
        if args.matched is None or args.network is None:
            ap.error("give matched paths and --network, or --demo")
        matched, network = args.matched, args.network
    graph = load_network_graph(network)

    rows: list[dict[str, Any]] = []
    for split in args.splits.split(","):
        data_dir = args.out / f"data_{split}"
        ds = dataset_build(matched, graph, out_dir=data_dir, config=DatasetConfig(split=split))
        for model in args.models.split(","):
            run = args.out / f"run_{split}_{model}"
            cfg = TrainConfig(
                filter=args.filter_train,
                loss=args.loss,
                epochs=args.epochs,
                max_train_windows=args.max_train_windows,
                max_val_windows=args.max_val_windows,
                threads=args.threads,
                device=args.device,
            )
            # train once (resumed if the run exists), evaluate without and with the Filter
            mrun = train_and_evaluate(
                data_dir,
                run,
                train_config=cfg,
                model_config=ModelConfig(kind=model, d_model=args.d_model),
                filters=(False, True),
                max_test_windows=args.max_test_windows,
            )
            for ev in mrun.results:
                rows.append(
                    {
                        "split": split,
                        "model": model,
                        "filter": ev["filter"],
                        "amr": ev["amr"],
                        "de": ev["de"],
                        "connected_pct": ev["connected_pct"],
                        "test_windows": ev["test_windows"],
                        "train_windows": ds.sizes()["train"]
                        if not args.max_train_windows
                        else min(args.max_train_windows, ds.sizes()["train"]),
                        "epochs": ev["epochs"],
                        "best_epoch": ev["best_epoch"],
                        "train_wall_s": round(ev["train_s"], 1),
                        "test_overlap_pct": ds.manifest["overlap_with_train_pct"]["test"],
                    }
                )

    lines = [
        "| split | model | Filter | AMR % | DE % | connected % | train / test windows | "
        "epochs (best) | train wall s | test windows also in train % |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['split']} | {r['model']} | {'yes' if r['filter'] else 'no'} | {r['amr']:.2f} | "
            f"{r['de']:.2f} | {r['connected_pct']:.1f} | {r['train_windows']:,} / "
            f"{r['test_windows']:,} | {r['epochs']} ({r['best_epoch']}) | {r['train_wall_s']} | "
            f"{r['test_overlap_pct']:.1f} |"
        )
    table = "\n".join(lines)
    (args.out / "table.md").write_text(table + "\n")
    (args.out / "table.json").write_text(json.dumps(rows, indent=2) + "\n")
    print(table)


if __name__ == "__main__":
    main()
