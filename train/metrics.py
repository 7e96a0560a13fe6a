"""Pair-verification metrics in NumPy: ROC AUC and accuracy at the best threshold."""

from __future__ import annotations

import numpy as np


def _check(scores, labels) -> tuple[np.ndarray, np.ndarray]:
    scores = np.asarray(scores, np.float64).reshape(-1)
    labels = np.asarray(labels).reshape(-1).astype(bool)
    if scores.shape != labels.shape:
        raise ValueError(f"scores {scores.shape} and labels {labels.shape} differ in shape.")
    if not np.all(np.isfinite(scores)):
        raise ValueError("scores must be finite.")
    return scores, labels


def roc_auc(scores, labels) -> float:
    """Area under the ROC curve (Mann-Whitney U with tied scores counted one half).

    Args:
      scores: (P,) similarity, higher meaning "same".
      labels: (P,) 1 or True for positive pairs.

    Returns:
      AUC in [0, 1]; NaN when one class is absent.
    """
    scores, labels = _check(scores, labels)
    n_pos = int(labels.sum())
    n_neg = labels.size - n_pos
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    _, inverse, counts = np.unique(scores, return_inverse=True, return_counts=True)
    upper = np.cumsum(counts)  # 1-based rank of the last member of each tie group
    mean_rank = upper - (counts - 1) / 2.0
    rank_sum = mean_rank[inverse][labels].sum()
    return float((rank_sum - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def best_threshold(scores, labels) -> tuple[float, float]:
    """The accuracy-maximising rule "same iff score >= threshold".

    Every distinct score (and +inf: all "different") is tried; ties go to the highest
    threshold. The threshold returned is the midpoint between the winning score and the next
    lower distinct score (the same accuracy on these pairs, a margin for new ones).

    Returns:
      (accuracy, threshold).
    """
    scores, labels = _check(scores, labels)
    uniq, inverse = np.unique(scores, return_inverse=True)
    pos = np.bincount(inverse, weights=labels, minlength=uniq.size)[::-1]  # descending scores
    neg = np.bincount(inverse, weights=~labels, minlength=uniq.size)[::-1]
    tp = np.concatenate([[0.0], np.cumsum(pos)])  # threshold above all, then each score
    fp = np.concatenate([[0.0], np.cumsum(neg)])
    correct = tp + (neg.sum() - fp)
    best = int(np.argmax(correct))
    desc = uniq[::-1]
    if best == 0:
        threshold = desc[0] + 1e-6
    elif best == desc.size:
        threshold = desc[-1] - 1e-6
    else:
        threshold = 0.5 * (desc[best - 1] + desc[best])
    return float(correct[best] / scores.size), float(threshold)


def accuracy_at(scores, labels, threshold: float) -> float:
    """Accuracy of the rule "same iff score >= threshold"."""
    scores, labels = _check(scores, labels)
    return float(np.mean((scores >= threshold) == labels))
