"""Benchmark of the learned penalty's pipeline on this machine.

Times (wall clock, compilation included) the generation of the default quadrotor dataset
(SE(3) on the hummingbird, ``groundstation.research.train.DEFAULT_SETS`` Lissajous sets x 8
references) and the training of one cost network (the paper's 500-400-200 MLP at rho = 10, the
command's default step budget with early stopping), then measures it on a held-out set.
``--quick``: a small dataset and step budget (under a minute).

    .venv/bin/python bench/train.py [--quick]

The LAST line is one JSON object: dataset_s, train_s, dataset_size, rollouts_per_s, steps,
test_size, spearman, r2 (held-out, log g at rho = 10).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    import jax.numpy as jnp
    import numpy as np

    from groundstation.research.train import DEFAULT_SETS, DEFAULT_TEST_SETS
    from planner import dataset as dsm
    from planner import features as ft
    from planner import penalty as pen
    from planner import training as tr

    n_sets = 250 if args.quick else DEFAULT_SETS
    test_sets = 128 if args.quick else DEFAULT_TEST_SETS  # >= 1024 rollouts: same compiled chunk
    steps = 2000 if args.quick else 15000
    rho = 10.0
    hidden = (500, 400, 200)

    t = time.perf_counter()
    train = dsm.generate(dsm.DatasetConfig(n_sets=n_sets), args.seed)
    dataset_s = time.perf_counter() - t
    # Steady-state throughput: a second, same-shape draw reuses the compiled rollout.
    t = time.perf_counter()
    test = dsm.generate(dsm.DatasetConfig(n_sets=test_sets), args.seed + 1000)
    test_s = time.perf_counter() - t
    print(f"dataset: {train.size} rollouts in {dataset_s:.1f} s; test {test.size} in {test_s:.1f} s", file=sys.stderr)

    layout = ft.FeatureLayout()
    t = time.perf_counter()
    mu = tr.dataset_inputs(train, layout)
    m, s = tr.fit_normalisation(mu)
    y = np.log(train.g(rho))[:, None]
    ym, ys = tr.fit_normalisation(y)
    val = train.family["set_index"] % 10 == 0
    z, yn = (mu - m) / s, (y - ym) / ys
    cfg = tr.TrainConfig(max_steps=steps, eval_every=500)
    res = tr.train_mlp(z[~val], yn[~val], z[val], yn[val], hidden, cfg)
    train_s = time.perf_counter() - t
    zt = (tr.dataset_inputs(test, layout) - m) / s
    pred = np.asarray(pen.apply_mlp(res.params, hidden, 1, jnp.asarray(zt)))[:, 0] * ys[0] + ym[0]
    true = np.log(test.g(rho))
    out = dict(
        dataset_s=round(dataset_s, 2),
        train_s=round(train_s, 2),
        dataset_size=train.size,
        rollouts_per_s=round(test.size / test_s, 1),
        steps=res.steps,
        best_step=res.best_step,
        test_size=test.size,
        rho=rho,
        spearman=round(tr.spearman(pred, true), 4),
        r2=round(tr.r2(pred, true), 4),
        quick=args.quick,
    )
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
