"""Issue 11 diagnosis: how far can counts go on test inputs that occur verbatim in training?

For every test window whose whole input (``l_in`` segments) occurs in the training windows, predict
the most frequent training continuation of that exact input (ties: any one of them) and report its
AMR and per-position accuracy, and the share of those inputs whose training windows all continue
the same way. A model that conditions on the input path only cannot beat the best fixed answer
per input by much; what it does beyond this number on seen inputs comes from pooling similar
inputs::

    .venv/bin/python benchmarks/tdrive_seen_majority.py runs/tdrive/data_trip
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

from roadpred.dataset import dataset_load


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    args = ap.parse_args()
    d = dataset_load(args.data)
    src, tgt = d.part("train")
    ts, tt = d.part("test")
    cols = [f"s{i}" for i in range(src.shape[1])]
    tc = [f"t{i}" for i in range(tgt.shape[1])]
    train = pd.DataFrame(np.concatenate([src, tgt], 1), columns=cols + tc)
    cont = train.groupby(cols + tc).size().rename("n").reset_index()
    top = cont.sort_values("n", ascending=False).drop_duplicates(cols)
    distinct = cont.groupby(cols).size().rename("distinct").reset_index()
    test = pd.DataFrame(np.concatenate([ts, tt], 1), columns=cols + tc)
    m = test.merge(top, on=cols, how="left", suffixes=("", "_p")).merge(
        distinct, on=cols, how="left"
    )
    seen = m["n"].notna().to_numpy()
    pred = m[[c + "_p" for c in tc]].to_numpy()[seen].astype(np.int64)
    acc = 100.0 * (pred == tt[seen]).mean(axis=0)
    print(
        f"test windows {len(ts)}, input seen in training {seen.sum()} ({100 * seen.mean():.2f} %)"
    )
    print(f"majority continuation on seen inputs: AMR {acc.mean():.2f}, per position "
          + "/".join(f"{a:.2f}" for a in acc))  # fmt: skip
    one = (m["distinct"].to_numpy()[seen] == 1).mean()
    print(f"seen inputs whose training windows all continue the same way: {100 * one:.2f} %")


if __name__ == "__main__":
    main()
