"""planner.training: SGD with momentum reduces the loss; metrics; the `train` command end to end."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from groundstation.research import train
from groundstation.storage import penalty_io as pio
from planner import training as tr


def test_training_reduces_the_loss_on_a_tiny_problem():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((256, 6)).astype(np.float32)
    y = np.stack([np.sin(x[:, 0]) + 0.5 * x[:, 1] * x[:, 2], np.cos(x[:, 3])], 1).astype(np.float32)
    y = (y - y.mean(0)) / y.std(0)
    cfg = tr.TrainConfig(lr=1e-2, max_steps=600, eval_every=100, warmup=10)
    res = tr.train_mlp(x[:200], y[:200], x[200:], y[200:], (32, 32), cfg)
    first_train, last_train = res.history[0][1], min(h[1] for h in res.history)
    assert last_train < 0.5 * first_train
    assert res.best_val < 0.5  # well below the variance (1) of the normalised targets
    assert res.best_step > 0 and res.steps <= 600


def test_early_stopping_stops_before_the_budget():
    rng = np.random.default_rng(1)
    x = rng.standard_normal((128, 4)).astype(np.float32)
    y = rng.standard_normal((128, 1)).astype(np.float32)  # pure noise: validation cannot improve long
    cfg = tr.TrainConfig(lr=1e-2, max_steps=20000, eval_every=50, patience=3, warmup=5)
    res = tr.train_mlp(x[:96], y[:96], x[96:], y[96:], (64,), cfg)
    assert res.steps < 20000


def test_training_refuses_bad_input():
    with pytest.raises(ValueError, match="batch"):
        tr.train_mlp(np.zeros((10, 3)), np.zeros((10, 1)), np.zeros((4, 3)), np.zeros((4, 1)), (4,))
    with pytest.raises(ValueError):
        tr.TrainConfig(momentum=1.5)


def test_spearman_and_r2():
    a = np.array([0.1, 0.5, 0.2, 3.0, 2.0])
    assert tr.spearman(np.exp(a), a) == pytest.approx(1.0)
    assert tr.spearman(-a, a) == pytest.approx(-1.0)
    assert tr.r2(a, a) == 1.0
    assert tr.r2(np.full(5, a.mean()), a) == pytest.approx(0.0)
    scipy_stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(2)
    p, t = rng.standard_normal(50), rng.standard_normal(50)
    assert tr.spearman(p, t) == pytest.approx(scipy_stats.spearmanr(p, t)[0], abs=1e-12)


def test_train_command_writes_checkpoint_dataset_and_report(tmp_path):
    parser = train.add_train_arguments(argparse.ArgumentParser())
    args = parser.parse_args(
        [
            "--policy",
            "se3",
            "--seed",
            "7",
            "--n-sets",
            "4",
            "--test-sets",
            "4",
            "--refs-per-set",
            "4",
            "--hidden",
            "8",
            "--flown-hidden",
            "8",
            "--max-steps",
            "16",
            "--batch",
            "8",
            "--out",
            str(tmp_path / "ck"),
            "--dataset-dir",
            str(tmp_path / "data"),
            "--report-dir",
            str(tmp_path / "rep"),
            "--no-progress",
        ]
    )
    assert train.run_train(args) == 0
    p = pio.load_penalty(tmp_path / "ck", system="quadrotor", policy="se3", vehicle="hummingbird")
    assert p.meta.dataset_seed == 7 and p.meta.test_seed == 1007 and p.meta.dataset_size == 16
    assert len(p.meta.metrics) == 5
    rep = json.loads((tmp_path / "rep" / "ck.json").read_text())
    assert rep["policy"] == "se3" and len(rep["metrics"]) == 5 and "dataset_s" in rep
    assert (tmp_path / "rep" / "ck.png").stat().st_size > 1000
    assert len(list((tmp_path / "data").glob("*.npz"))) == 2
    bad = parser.parse_args(["--system", "unicycle", "--policy", "se3", "--out", str(tmp_path / "x")])
    assert train.run_train(bad) == 2


def test_a_dataset_is_never_reused_for_a_changed_vehicle(monkeypatch):
    """The dataset file is named by its vehicle preset's values, not only its name: a preset fitted
    again (px4_sih_identified) must not find the rollouts of its old values."""
    import dataclasses

    from planner import dataset as dsm
    from planner import params

    cfg = dsm.DatasetConfig(policy="px4_cascade", vehicle="px4_sih_identified")
    before = train._dataset_name("stem", 1, cfg)
    assert before == train._dataset_name("stem", 1, cfg)  # deterministic
    moved = dataclasses.replace(params.PRESETS["px4_sih_identified"], drag=0.5)
    monkeypatch.setitem(params.PRESETS, "px4_sih_identified", moved)
    assert train._dataset_name("stem", 1, cfg) != before
