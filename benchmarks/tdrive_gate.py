"""A confidence gate between a saved successor model and the order-2 chain (issue 11, pred9).

Per window, take the chain's prediction instead of the model's when a rule says the chain is
the better bet: ``margin``, ``log P_chain(chain's path) - log P_model(model's greedy path) >
t``; ``box``, the chain's above ``a`` and the model's below ``b``; ``margin by seen input``,
the margin with one ``t`` for the windows whose input occurs in training and one for the
others; ``logistic``, a logistic regression fitted on the validation windows whose two paths
differ (:func:`gate_features`), P(chain better) above a threshold. Each log-probability is of
its own greedy path over the successors at every step (the chain's: its back-off scores
normalised over the successors, as its Filter decodes). The parameters are chosen on the
**validation** split (the AMR-best of a grid) and applied unchanged to the test split; the
model's output is its greedy or its MBR decoding (the gate's confidence is the greedy path's
either way). Also printed: the oracle that knows per test window which of the two is better
(the headroom of any per-window gate)::

    nice -n 10 .venv/bin/python benchmarks/tdrive_gate.py $R/data5_trip $R/succ_trip_s0/model.pt
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

LOGP = [round(float(x), 2) for x in np.arange(-6.0, 0.01, 0.2)]
# the rules and their parameter grids: "margin" t, chain taken where chain - model > t; "box"
# (a, b), chain taken where the chain's log-probability > a and the model's < b; "margin by
# seen input" (t_seen, t_unseen), the margin rule with its own t where the window's input occurs
# in training and where it does not; "logistic" p, chain taken where a logistic regression
# fitted on the validation windows whose two paths differ gives P(chain better) > p
MARGINS = [round(float(t), 2) for t in np.arange(-3.0, 3.01, 0.1)]
RULES: dict[str, list[Any]] = {
    "margin": MARGINS,
    "box": [(a, b) for a in LOGP for b in LOGP],
    "margin by seen input": [(a, b) for a in MARGINS for b in MARGINS],
    "logistic": [round(float(t), 2) for t in np.arange(0.3, 0.951, 0.05)],
}


def use_chain(rule: str, p: Any, part: dict[str, Any]) -> npt.NDArray[np.bool_]:
    """Where the gate takes the chain's prediction, for rule ``rule`` with parameters ``p``."""
    c, m = part["chain_score"], part["model_score"]
    if rule == "margin":
        return np.asarray(c - m > p)
    if rule == "logistic":
        return np.asarray(part["gate_p"] > p)
    if rule == "margin by seen input":
        return np.asarray(c - m > np.where(part["seen"], p[0], p[1]))
    return np.asarray((c > p[0]) & (m < p[1]))


def gate_features(part: dict[str, Any], dec: str, deg: npt.NDArray[np.int64]) -> Any:
    """Per window: 1, both log-probabilities and their difference, input seen in training, log
    out-degree of the last input segment, first steps equal, positions where the paths differ."""
    c, m = part["chain_score"], part["model_score"]
    pm, pc = part[dec], part["chain"]
    return np.stack(
        [
            np.ones(len(c)), c, m, c - m, part["seen"].astype(float),
            np.log(deg[part["src"][:, -1]]), (pm[:, 0] == pc[:, 0]).astype(float),
            (pm != pc).sum(axis=1).astype(float),
        ],
        axis=1,
    )  # fmt: skip


def fit_logistic(x: Any, y: Any, ridge: float = 1e-3, steps: int = 25) -> Any:
    """``P(y = 1 | x)`` of a logistic regression fitted by Newton's method (standardised x)."""
    mu, sd = x.mean(axis=0), x.std(axis=0)
    mu[0], sd[0] = 0.0, 1.0
    sd[sd == 0] = 1.0
    z = (x - mu) / sd
    w = np.zeros(x.shape[1])
    for _ in range(steps):
        p = 1.0 / (1.0 + np.exp(-z @ w))
        grad = z.T @ (p - y) + ridge * w
        hess = (z * (p * (1 - p))[:, None]).T @ z + ridge * np.eye(len(w))
        w -= np.linalg.solve(hess, grad)
    return lambda xs: 1.0 / (1.0 + np.exp(-((xs - mu) / sd) @ w))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("model", type=Path, help="model.pt of tdrive_successor.py")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--decoders", default="greedy,mbr")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    from roadpred.candidates import candidate_table
    from roadpred.dataset import dataset_load, rows_in
    from roadpred.metrics import adjacent_in
    from roadpred.models.base import ModelConfig, build_model
    from roadpred.models.markov import MarkovChain

    d = dataset_load(args.data)
    tr_src, tr_tgt = d.part("train")
    mc = MarkovChain(
        ModelConfig(markov_order=2).resolved(n_segments=d.n_segments, l_in=d.l_in, l_out=d.l_out)
    )
    mc.fit(tr_src, tr_tgt)
    saved = torch.load(args.model, weights_only=True)
    model = build_model(ModelConfig(**saved["model_config"]), d.graph)
    model.load_state_dict(saved["state"])
    decoders = [x for x in args.decoders.split(",") if x]
    deg = candidate_table(d.graph)[1]

    def decode(part: str) -> dict[str, Any]:
        src, tgt = d.part(part)
        rows = d.split == ("train", "val", "test").index(part)
        side = {"vehicle": d.vehicle[rows], "time": d.time[rows], "fix": d.fix[rows]}
        ch = mc.predict_fast_search(src, l_out=d.l_out, beam=1, graph=d.graph)
        out: dict[str, Any] = {"tgt": tgt, "src": src, "chain": ch.pred, "chain_score": ch.score}
        out["seen"] = rows_in(src, tr_src)
        for dec in decoders:
            r = model.predict_fast_search(src, l_out=d.l_out, decoder=dec, **side)  # type: ignore[operator]
            out[dec] = r.pred
            if dec == "greedy":
                out["model_score"] = r.score
        if "model_score" not in out:
            r = model.predict_fast_search(src, l_out=d.l_out, decoder="greedy", **side)  # type: ignore[operator]
            out["model_score"] = r.score
        return out

    def amr(pred: npt.NDArray[np.int64], tgt: npt.NDArray[np.int64]) -> npt.NDArray[np.float64]:
        return (pred == tgt).mean(axis=1) * 100.0

    val, test = decode("val"), decode("test")
    seen = test["seen"]
    novel = ~seen & ~adjacent_in(test["src"], test["tgt"], tr_src, tr_tgt)
    cells = {"all": np.ones(len(seen), bool), "seen": seen, "unseen": ~seen, "novel": novel}
    res: dict[str, Any] = {
        "data": str(args.data),
        "model": str(args.model),
        "n_val": len(val["tgt"]),
        "n_test": len(test["tgt"]),
        "chain_score_max": float(test["chain_score"].max()),
        "model_score_max": float(test["model_score"].max()),
    }

    def table(name: str, a: npt.NDArray[np.float64]) -> None:
        res[name] = {c: round(float(a[s].mean()), 2) for c, s in cells.items()}

    table("chain greedy", amr(test["chain"], test["tgt"]))
    for dec in decoders:
        m_val, c_val = amr(val[dec], val["tgt"]), amr(val["chain"], val["tgt"])
        m_te, c_te = amr(test[dec], test["tgt"]), amr(test["chain"], test["tgt"])
        table(f"model {dec}", m_te)
        differ = (val[dec] != val["chain"]).any(axis=1)
        xv, xt = gate_features(val, dec, deg), gate_features(test, dec, deg)
        prob = fit_logistic(xv[differ], (c_val > m_val)[differ].astype(float))
        val["gate_p"] = np.where(differ, prob(xv), 0.0)
        res[f"{dec}: validation windows whose two paths differ"] = {
            "n": int(differ.sum()),
            "chain better_pct": round(100 * float((c_val > m_val)[differ].mean()), 2),
            "model better_pct": round(100 * float((m_val > c_val)[differ].mean()), 2),
            "logistic P(chain better) max": round(float(val["gate_p"].max()), 3),
        }
        test["gate_p"] = np.where((test[dec] != test["chain"]).any(axis=1), prob(xt), 0.0)
        for rule, params in RULES.items():
            scores = [float(np.where(use_chain(rule, p, val), c_val, m_val).mean()) for p in params]
            best = params[int(np.argmax(scores))]
            take = use_chain(rule, best, test)
            table(f"gate {dec}, {rule} {best} (from val)", np.where(take, c_te, m_te))
            res[f"gate {dec}, {rule}: val"] = {
                "model alone": round(float(m_val.mean()), 2),
                "gate at its best": round(max(scores), 2),
                "params": best,
                "test windows taken from the chain_pct": round(100 * float(take.mean()), 2),
            }
        table(f"oracle {dec} (better of the two per window)", np.maximum(m_te, c_te))
        res[f"{dec}: test windows where model and chain differ_pct"] = round(
            100 * float((test[dec] != test["chain"]).any(axis=1).mean()), 2
        )
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
