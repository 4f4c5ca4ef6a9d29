"""The learned penalty corrected by flights (groundstation.research.flight_correction): the residual
model recovers a known plan-dependent error of the network and is judged on samples it was not
fitted on; the command reads real flight datasets (../shared/px4-flights/full_flight through
``groundstation dataset``) and refuses what it cannot use in one line."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from groundstation import cli
from groundstation.research import flight_correction as fc
from groundstation.research import flight_data

REPO = Path(__file__).resolve().parents[1]
FULL_FLIGHT = REPO.parent / "shared" / "px4-flights" / "full_flight"


def _synthetic_set(rng, n):
    refs = np.zeros((n, 301, 14), np.float32)
    speed = rng.uniform(0.2, 1.5, n)
    acc = rng.uniform(0.5, 4.0, n)
    refs[:, :, 3] = speed[:, None]
    refs[:, :, 6] = acc[:, None]
    x0 = {k: np.zeros((n, 3), np.float32) for k in ("p", "v", "w")}
    x0["R"] = np.tile(np.eye(3, dtype=np.float32), (n, 1, 1))
    x0["c"] = np.full(n, 9.81, np.float32)
    g_hat = rng.uniform(20, 400, n)
    # the truth: a floor the network does not know (half its log scale) plus an accel effect
    g = np.exp(3.5 + 0.5 * np.log(g_hat) + 0.3 * acc + rng.normal(0, 0.05, n))
    fs = fc.FlightSet(g=g, refs=refs, x0=x0, labels=("truth",) * n, policy="px4_cascade", vehicle="px4_sih", files=())
    return fs, g_hat


def test_the_residual_recovers_a_known_error_and_generalises():
    rng = np.random.default_rng(0)
    fit_set, gh_fit = _synthetic_set(rng, 60)
    test_set, gh_test = _synthetic_set(rng, 60)
    model = fc.fit(fc.features(gh_fit, fit_set), gh_fit, fit_set.g)
    before = fc.errors(gh_test, test_set.g)
    after = fc.errors(fc.apply(model, fc.features(gh_test, test_set), gh_test), test_set.g)
    assert before["median_abs_log_ratio"] > 1.0
    assert after["median_abs_log_ratio"] < 0.1
    assert after["spearman"] > before["spearman"] + 0.2
    c = dict(zip(model["features"], model["coef"]))
    assert c["log g_hat"] * 1 / model["scale"][1] == pytest.approx(-0.5, abs=0.1)
    assert c["rms accel ref"] > 0


def test_too_few_flights_are_refused():
    rng = np.random.default_rng(1)
    fs, gh = _synthetic_set(rng, 8)
    with pytest.raises(fc.CorrectionError, match="fly more"):
        fc.fit(fc.features(gh, fs), gh, fs.g)


@pytest.fixture(scope="module")
def real_dataset(tmp_path_factory):
    d = tmp_path_factory.mktemp("fc")
    folder = d / "full_flight"
    shutil.copytree(FULL_FLIGHT, folder)
    flight_data.build_dataset([folder], d / "one.npz")
    return d


def _replicated(src: Path, dst: Path, k: int, seed: int):
    """The real flight's samples k times over with E scaled: enough samples to fit six coefficients."""
    rng = np.random.default_rng(seed)
    with np.load(src) as z:
        arrays = {name: z[name] for name in z.files}
    n = len(arrays["E"])
    for name in ("E", "U", "refs", "flown", "family_has_U", "family_source", "family_window", "family_set_index"):
        arrays[name] = np.concatenate([arrays[name]] * k)
    for name in [f for f in arrays if f.startswith("x0_")]:
        arrays[name] = np.concatenate([arrays[name]] * k)
    arrays["E"] = arrays["E"] * rng.uniform(0.5, 2.0, n * k).astype(np.float32)
    meta = json.loads(str(arrays["meta_json"]))
    meta["sources"] = meta["sources"] * k
    arrays["meta_json"] = np.array(json.dumps(meta))
    np.savez(dst, **arrays)


def test_command_on_real_flight_data(real_dataset, capsys):
    d = real_dataset
    _replicated(d / "one.npz", d / "fit.npz", 8, 0)
    _replicated(d / "one.npz", d / "held.npz", 4, 1)
    rc = cli.main(
        ["correct", "--fit", str(d / "fit.npz"), "--held-out", str(d / "held.npz"), "--out", str(d / "c.json")]
    )
    out = capsys.readouterr()
    assert rc == 0, out.err
    rec = json.loads((d / "c.json").read_text())
    assert rec["held_out"]["g_hat"]["n"] == 8 and rec["fit_labels"] == {"truth": 16}
    assert set(rec["held_out"]) == {"g_hat", "level_only", "corrected"}
    # the network alone predicts a fraction of a real flight's true cost (EKF2's error is not in it)
    assert rec["held_out"]["g_hat"]["median_ratio"] < 0.7
    # too few samples, a missing file: one line each
    rc = cli.main(
        ["correct", "--fit", str(d / "one.npz"), "--held-out", str(d / "held.npz"), "--out", str(d / "x.json")]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "fly more" in err and len(err.splitlines()) == 1
    rc = cli.main(
        ["correct", "--fit", str(d / "nope.npz"), "--held-out", str(d / "held.npz"), "--out", str(d / "x.json")]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 8 and len(err.splitlines()) == 1
    assert not (d / "x.json").exists()
