"""Training tuples and the lazy quadruplet loss, free of torch so the rules are tested without it.

Rules (the paper's, on centres in the map frame): positives are clouds of the same world whose centres are
closer than 20 m; negatives are farther than 50 m or from another world (each twin is its own world); clouds in
between are neither. ``quadruplet_loss`` and ``info_nce`` work on numpy arrays and torch tensors alike.
"""

from __future__ import annotations

import numpy as np

POS_M, NEG_M = 20.0, 50.0
ALPHA, BETA = 0.5, 0.2
NCE_TEMPERATURE = 0.07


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


def info_nce(a, p, n, temperature: float = NCE_TEMPERATURE):
    """-log of the positives' share of a softmax over the anchor's cosines to its positives p (P, D) and negatives
    n (M, D), all unit vectors (InfoNCE, van den Oord et al. 2018, with several positives). Every negative
    pulls on the gradient, where the quadruplet loss's hinges see only those inside the margin: the optional
    extra term of ``train_aggregator.py --nce-weight``."""
    lp, ln = (p @ a) / temperature, (n @ a) / temperature
    m = max(lp.max(), ln.max())
    ep, en = _exp(lp - m).sum(), _exp(ln - m).sum()
    return _log(ep + en) - _log(ep)


def _exp(x):
    return x.exp() if hasattr(x, "exp") else np.exp(x)


def _log(x):
    return x.log() if hasattr(x, "log") else np.log(x)


# ------------------------------------------------------------------------------------------- in-batch tuples
#
# One training step embeds the clouds of a few places and builds every anchor's tuple from the other places'
# clouds in the same batch: each cloud is embedded once and serves as a negative for every anchor it is far from,
# and the negatives are the hardest by the embedding being trained (not a stale bank).


def negative_mask(worlds_a, centres_a, worlds_b, centres_b) -> np.ndarray:
    """(A, B) bool: cloud b is a negative of cloud a (another world, or the same one and > 50 m apart)."""
    same = np.asarray(worlds_a)[:, None] == np.asarray(worlds_b)[None, :]
    d = np.linalg.norm(np.asarray(centres_a)[:, None, :] - np.asarray(centres_b)[None, :, :], axis=2)
    return ~same | (d > NEG_M)


def pick_places(worlds, centres, n_places: int, rng: np.random.Generator, eligible=None, bank=None,
                hard_fraction: float = 0.5, groups: int = 2) -> np.ndarray:
    """Anchor indices for one in-batch step: ``groups`` worlds, ``n_places // groups`` anchors from each, every two
    anchors of a world more than 50 m apart. In each world the first anchor is random; with a descriptor ``bank``
    (one row per cloud), each later one is with probability ``hard_fraction`` the remaining candidate whose
    descriptor is nearest the first's (a place the model confuses with it), else a random one. ``eligible``: bool
    mask of the clouds that may be anchors (e.g. those with positives)."""
    worlds, centres = np.asarray(worlds), np.asarray(centres)
    ok = np.ones(len(worlds), bool) if eligible is None else np.asarray(eligible, bool)
    names = np.unique(worlds[ok])
    weight = np.array([np.count_nonzero(ok & (worlds == w)) for w in names], float)
    chosen_worlds = rng.choice(names, min(groups, len(names)), replace=False, p=weight / weight.sum())
    out = []
    per = max(n_places // len(chosen_worlds), 1)
    for w in chosen_worlds:
        cand = np.flatnonzero(ok & (worlds == w))
        first = int(rng.choice(cand))
        picked = [first]
        while len(picked) < per:
            far = np.linalg.norm(centres[cand][:, None] - centres[picked][None], axis=2).min(axis=1) > NEG_M
            cand = cand[far]
            if len(cand) == 0:
                break
            if bank is not None and rng.random() < hard_fraction:
                nxt = int(cand[np.argmin(np.linalg.norm(bank[cand] - bank[first], axis=1))])
            else:
                nxt = int(rng.choice(cand))
            picked.append(nxt)
        out.extend(picked)
    return np.array(out, dtype=np.int64)


def second_negative(anchor: int, negatives: np.ndarray, neg: np.ndarray, rng: np.random.Generator) -> int | None:
    """The extra negative of the quadruplet among a batch: a cloud that is a negative of the anchor and of every
    chosen negative (``neg``: the batch's (B, B) :func:`negative_mask`); failing that, the anchor's negative that
    is a negative of most of them. None when the anchor has no negative at all."""
    cand = np.flatnonzero(neg[anchor])
    cand = cand[~np.isin(cand, negatives)]
    if len(cand) == 0:
        return None
    score = neg[np.ix_(cand, np.asarray(negatives, dtype=np.int64))].sum(axis=1)
    best = cand[score == score.max()]
    return int(rng.choice(best))
