"""The masked-tactile figures of pretraining: the binned AUROC and what the verdict line says."""

import numpy as np
import pytest
import torch
from sklearn.metrics import roc_auc_score

from vtmae.engine_pretrain import AUROC_BINS, _bin_scores, binned_auroc, tactile_summary, tactile_verdict


def _auroc(score, target, mask=None):
    hist = torch.zeros(2, AUROC_BINS, dtype=torch.float64)
    score, target = torch.as_tensor(score, dtype=torch.float32), torch.as_tensor(target, dtype=torch.float32)
    _bin_scores(hist, score, target, torch.ones_like(target) if mask is None else torch.as_tensor(mask))
    return binned_auroc(hist[0], hist[1])


def test_binned_auroc_matches_the_exact_one():
    rng = np.random.default_rng(0)
    target = rng.random((400, 20)) < 0.2
    score = np.clip(0.3 * target + rng.random((400, 20)) * 0.7, 0, 1)
    exact = roc_auc_score(target.ravel(), score.ravel())
    assert 0.6 < exact < 0.95
    assert _auroc(score, target) == pytest.approx(exact, abs=2e-3)


def test_binned_auroc_ends_ties_and_masks():
    target = np.array([[1, 0, 1, 0]])
    assert _auroc([[0.9, 0.1, 0.8, 0.2]], target) == 1.0
    assert _auroc([[0.1, 0.9, 0.2, 0.8]], target) == 0.0
    assert _auroc([[0.5, 0.5, 0.5, 0.5]], target) == 0.5  # a constant score is chance, as the prior of one pad
    # only masked entries count: the unmasked mis-ranked pair is left out
    assert _auroc([[0.9, 0.1, 0.1, 0.9]], target, mask=[[1, 1, 0, 0]]) == 1.0
    assert _auroc([[0.9, 0.8]], [[1, 1]]) is None  # one class: no AUROC


BASE = {"tactile_acc": 0.895, "per_sensor_majority_acc": 0.997, "train_prior_majority_acc": 0.990}


def test_verdict_says_what_the_figures_mean():
    assert tactile_verdict({}) == ""
    learned = tactile_verdict({**BASE, "tactile_acc": 0.995})
    assert learned.startswith("touch is learned")
    partly = tactile_verdict({**BASE, "tactile_auroc": 0.81, "train_prior_auroc": 0.62})
    assert partly.startswith("touch is partly learned") and "AUROC 0.810 vs 0.620" in partly
    assert "does tell contact" in partly and "pipelines/cpu.toml" in partly
    not_yet = tactile_verdict({**BASE, "tactile_auroc": 0.55, "train_prior_auroc": 0.62})
    assert not_yet.startswith("touch is NOT learned yet") and "does not tell" in not_yet
    assert tactile_verdict(BASE).startswith("touch is NOT learned yet")  # no AUROC (one class on val)
    line = tactile_summary({**BASE, "tactile_auroc": 0.81, "train_prior_auroc": 0.62})
    assert "AUROC 0.810 vs train contact rates 0.620" in line and "(-0.102)" in line
