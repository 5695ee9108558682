"""The masked-tactile figures of pretraining: the binned AUROC and what the verdict line says."""

import numpy as np
import pytest
import torch
from sklearn.metrics import roc_auc_score

from vtmae.engine_pretrain import AUROC_BINS, _bin_scores, per_pad_auroc, tactile_summary, tactile_verdict


def _hist(score, target, mask=None):
    score, target = torch.as_tensor(score, dtype=torch.float32), torch.as_tensor(target, dtype=torch.float32)
    hist = torch.zeros(2, score.shape[1], AUROC_BINS, dtype=torch.float64)
    _bin_scores(hist, score, target, torch.ones_like(target) if mask is None else torch.as_tensor(mask))
    return hist


def _auroc(score, target, mask=None):
    """One pad's AUROC (a single column)."""
    score, target = np.asarray(score, float).reshape(-1, 1), np.asarray(target).reshape(-1, 1)
    mask = None if mask is None else np.asarray(mask, float).reshape(-1, 1)
    return per_pad_auroc(*_hist(score, target, mask))[0]


def test_per_pad_auroc_matches_the_exact_one_and_ignores_base_rates():
    rng = np.random.default_rng(0)
    rate = np.linspace(0.01, 0.5, 20)  # pads as rare and as common as a glove's
    target = rng.random((2000, 20)) < rate
    score = 1 / (1 + np.exp(-(3.0 * target - 6 + rng.normal(size=target.shape) + np.log(rate))))
    exact = np.mean([roc_auc_score(target[:, k], score[:, k]) for k in range(20)])
    auc, ci = per_pad_auroc(*_hist(score, target))
    assert 0.8 < exact < 0.99 and auc == pytest.approx(exact, abs=2e-3)
    quarter = per_pad_auroc(*_hist(score[:500], target[:500]))[1]
    assert 0 < ci < 0.01 and 1.5 < quarter / ci < 3.5  # the 95 % half-width shrinks with n (about 1/sqrt(n))
    prior = np.broadcast_to(rate, target.shape).copy()  # each pad's contact rate: pooled it would rank well, per pad it is chance
    assert roc_auc_score(target.ravel(), prior.ravel()) > 0.7
    assert per_pad_auroc(*_hist(prior, target))[0] == 0.5


def test_binned_auroc_ends_ties_and_masks():
    target = np.array([[1, 0, 1, 0]])
    assert _auroc([[0.9, 0.1, 0.8, 0.2]], target) == 1.0
    assert _auroc([[0.1, 0.9, 0.2, 0.8]], target) == 0.0
    assert _auroc([[0.5, 0.5, 0.5, 0.5]], target) == 0.5  # a constant score is chance, as the prior of one pad
    # only masked entries count: the unmasked mis-ranked pair is left out
    assert _auroc([[0.9, 0.1, 0.1, 0.9]], target, mask=[[1, 1, 0, 0]]) == 1.0
    assert _auroc([[0.9, 0.8]], [[1, 1]]) is None  # one class: no AUROC
    assert _auroc([[0.001, 0.0005, 0.002, 0.0001]], target) == 1.0  # rare contacts' small probabilities keep their order


BASE = {"tactile_acc": 0.895, "per_sensor_majority_acc": 0.997, "train_prior_majority_acc": 0.990}


def test_verdict_says_what_the_figures_mean():
    assert tactile_verdict({}) == ""
    learned = tactile_verdict({**BASE, "tactile_acc": 0.995})
    assert learned.startswith("touch is learned")
    partly = tactile_verdict({**BASE, "tactile_auroc": 0.61, "tactile_auroc_ci": 0.04})
    assert partly.startswith("touch is partly learned") and "AUROC 0.610 ± 0.040" in partly
    assert "does rank contact" in partly and "pipelines/cpu.toml" in partly
    not_yet = tactile_verdict({**BASE, "tactile_auroc": 0.53, "tactile_auroc_ci": 0.04})  # within chance
    assert not_yet.startswith("touch is NOT learned yet") and "does not rank" in not_yet
    assert tactile_verdict(BASE).startswith("touch is NOT learned yet")  # no AUROC (one class on val)
    line = tactile_summary({**BASE, "tactile_auroc": 0.61, "tactile_auroc_ci": 0.04})
    assert "per-pad AUROC 0.610 ± 0.040" in line and "(-0.102)" in line
