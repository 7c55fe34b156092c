"""Training tuples and the lazy quadruplet loss, free of torch so the rules are tested without it.

Rules (the paper's, on centres in the map frame): positives are clouds of the same world whose centres are
closer than 20 m; negatives are farther than 50 m or from another world (each twin is its own world); clouds in
between are neither. ``quadruplet_loss`` works on numpy arrays and torch tensors alike.
"""

from __future__ import annotations

import numpy as np

POS_M, NEG_M = 20.0, 50.0
ALPHA, BETA = 0.5, 0.2


def partners(anchor_world: str, anchor_centre: np.ndarray, worlds: np.ndarray, centres: np.ndarray,
             exclude: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the positive and negative candidates among clouds (``worlds``, ``centres``) for one anchor;
    ``exclude`` is the anchor's own index when it is one of the clouds."""
    same_world = np.asarray(worlds) == anchor_world
    d = np.linalg.norm(np.asarray(centres) - np.asarray(anchor_centre), axis=1)
    pos = same_world & (d < POS_M)
    neg = ~same_world | (d > NEG_M)
    if exclude is not None:
        pos[exclude] = neg[exclude] = False
    return np.flatnonzero(pos), np.flatnonzero(neg)


def _norm_rows(x):
    return (x * x).sum(-1) ** 0.5


def _relu(x):
    return (x + abs(x)) * 0.5


def quadruplet_loss(a, p, n, s, alpha: float = ALPHA, beta: float = BETA, lazy: bool = True):
    """Quadruplet loss of one tuple, Euclidean distances: anchor a (D,), positives p (P, D), negatives
    n (M, D), the extra negative s (D,). Lazy (the paper's):

        max(d(a, p_h) - d(a, n_h) + alpha, 0) + max(d(a, p_h) - min_j d(s, n_j) + beta, 0)

    p_h is the positive farthest from the anchor, n_h the negative closest to it. ``lazy=False`` averages the
    hinge over every (positive, negative) pair instead: the training warm-up, because from a random init (where
    the features cannot tell positives from negatives yet) the max-positive / min-negative gap is positive in
    expectation and the lazy loss is minimised by collapsing every descriptor onto one point."""
    d_ap = _norm_rows(p - a)
    d_an = _norm_rows(n - a)
    d_sn = _norm_rows(n - s)
    if lazy:
        return _relu(d_ap.max() - d_an.min() + alpha) + _relu(d_ap.max() - d_sn.min() + beta)
    return (_relu(d_ap[:, None] - d_an[None, :] + alpha).mean()
            + _relu(d_ap[:, None] - d_sn[None, :] + beta).mean())
