"""Train the aggregator with the lazy quadruplet loss: LiDAR pre-training, then fine-tuning on our VO's queries.

    # 1. pre-train on LiDAR sub-maps only (L_VtoL with LiDAR anchors)
    python tools/export/train_aggregator.py --cache CACHE --out RUNS/pretrain --stage pretrain --steps 700
    # 2. fine-tune on refined query clouds with L = L_VtoL + L_VtoV, 10x learning rate on the head
    python tools/export/train_aggregator.py --cache CACHE --out RUNS/full --stage finetune \
        --init RUNS/pretrain/last.pt --loss combined --queries qref --steps 500

``CACHE`` is written by ``aggregator_data.py`` (compressed clouds, several yaw variants each). Only the training
twins (00-06, 08, 09) are read for training; 07 and 10 appear only in the optional ``--monitor`` recall printout,
which never selects a checkpoint (``last.pt`` is what gets exported).

Tuples (per anchor): 2 positives (same world, centres < 20 m), 18 negatives (same world, > 50 m; another world
only where the anchor's has too few), and one more negative far from all of them. The loss, with Euclidean
distances between unit descriptors:

    L = max(d(a, p_h) - d(a, n_h) + alpha, 0) + max(d(a, p_h) - min_j d(s, n_j) + beta, 0),  alpha 0.5, beta 0.2

By default the hinge is averaged over all (positive, negative) pairs instead of taken at the hardest pair
(``aggregator_tuples.quadruplet_loss(lazy=False)``): on this CPU budget the lazy form collapsed every descriptor
onto one point, twice (mean pairwise distance of the 07 sub-maps 0.03 at step 200); ``--lazy-after N`` switches
to the lazy form after N steps. ``--nce-weight W`` (``--mining batch``; default 0, the issue's loss alone) adds W
times an InfoNCE term (``aggregator_tuples.info_nce``, temperature 0.07) over every in-batch negative of the
anchor, not only the 18 nearest: on the two-casts probe it made the model learn to tell places apart much faster
(tools/export/README.md, session 18).

Mining (``--mining``). ``batch`` (default): each step takes ``--places`` anchors from two worlds, pairwise > 50 m
apart within a world, half of them the places whose bank descriptors are nearest a random first one
(``aggregator_tuples.pick_places``), embeds each anchor and its positives once, and builds every anchor's tuple
from the other places' clouds of the same step: the 18 negatives are the ones nearest the anchor in the
embedding being trained (with gradients), the extra negative one that is far from the anchor and all of them.
Every cloud so serves as a negative for every anchor it is far from: about 4x the tuples per embedded cloud of
``bank``, the previous scheme, kept for comparison: per anchor, the 12 negatives nearest it in a descriptor bank
refreshed every ``--bank-every`` steps plus 6 random ones, of which the 4 nearest are embedded with gradients.
In pre-training the two positives are the anchor itself under another yaw and a neighbouring sub-map (< 20 m;
they are ~20 m apart, so some have none: then the anchor twice). Augmentation: one of the
cached yaw variants at random, a random subset of ``--max-points`` points, and a scale jitter of +-5% on query
clouds (the VO's metric scale error). ``--road-frame`` (session 26, not shipped): every cloud turned into its road
frame (``road_frame.py``) and by +-``--road-jitter`` degrees, the model's principal-axis turn off (config
``canonical: False``; ``export_aggregator.py`` refuses such a model, since the runtime does not turn its clouds).
Checkpoints every ``--save-every`` (50) steps (``last.pt``); a run resumes
where it stopped: the checkpoint holds the random generators' states, the position in the anchors' order and the
descriptor banks (refreshed at the multiples of ``--bank-every`` only), so an interrupted run that is started again
with the same arguments ends with the weights of an uninterrupted one (bit for bit on one CPU thread). A
``last.pt`` in ``--out`` that other arguments wrote (another stage, ``--init``, cache, schedule...) is refused,
naming them; a non-finite loss stops the run before it touches the weights.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from aggregator_data import SUBMAP_KINDS, CloudSet  # noqa: E402
from aggregator_model import Aggregator, count_parameters, load_checkpoint  # noqa: E402
from aggregator_tuples import (NEG_M, info_nce, negative_mask, partners, pick_places,  # noqa: E402
                               quadruplet_loss, second_negative)
from export_files import TEST_SEQUENCES, check_options, torch_bytes  # noqa: E402
from road_frame import to_road_frame  # noqa: E402

from voloc.aggregate import aggregator_input  # noqa: E402
from voloc.atomic import write_atomic, write_json  # noqa: E402

TRAIN_SEQS = ("00", "01", "02", "03", "04", "05", "06", "08", "09")
N_POS, N_NEG, N_HARD, N_FRESH = 2, 18, 12, 4


class Pool:
    """All clouds of one kind over several worlds, with global indices. ``kind`` may name several comma-separated
    kinds (``qref,pqref``: two sources of query clouds pooled; ``map,view``: sub-maps and their camera views as one
    database; a cloud's world is its file's sequence)."""

    def __init__(self, cache: Path, kind: str, seqs):
        self.kinds = kind.split(",")
        self.sets = []
        self.missing: dict[str, list[str]] = {}   # world -> its cache files that are not there (left out)
        for k in self.kinds:  # every kind named must be there: a misspelt one would shrink the pool silently
            found = []
            for s in seqs:
                p = cache / f"{k}-{s}.npz"
                if p.is_file():
                    found.append(CloudSet(p))
                else:
                    self.missing.setdefault(s, []).append(p.name)
            if not found:
                raise SystemExit(f"no {k} clouds in {cache} for {list(seqs)}")
            self.sets += found
        self.kind = kind
        self.index = [(k, i) for k, cs in enumerate(self.sets) for i in range(len(cs))]
        self.world = np.array([self.sets[k].seq for k, _ in self.index])  # the twin each cloud belongs to
        self.centres = np.concatenate([cs.centres for cs in self.sets])
        self.keys = np.concatenate([cs.keys for cs in self.sets])
        self.bank: np.ndarray | None = None  # descriptors of every cloud, refreshed during training
        self.feature_dropout = 0.0  # probability that a training cloud comes with its GPC features zeroed
        self.crop = 0.0  # probability that an anchor cloud is cut to a random half-plane (a camera's partial view)
        self.road_jitter: float | None = None   # radians: clouds in their road frame, turned by +- this at random

    def report_missing(self, cache: Path) -> None:
        """Name the worlds this pool trains without (no cache file of theirs), so a run never shrinks silently."""
        if self.missing:
            print(f"{','.join(self.kinds)}: no clouds of {', '.join(sorted(self.missing))} in {cache}; "
                  "training without them", flush=True)

    def __len__(self) -> int:
        return len(self.index)

    def cloud(self, j: int, rng: np.random.Generator, max_points: int, variant: int | None = None,
              anchor: bool = False) -> np.ndarray:
        k, i = self.index[j]
        cs = self.sets[k]
        v = rng.integers(cs.variants) if variant is None else variant
        c = cs.cloud(i, v)
        if len(c) == 0:
            c, v = cs.cloud(i, 0), 0
        if self.road_jitter is not None:
            c = to_road_frame(c, cs.road_angle(i, v) + rng.uniform(-self.road_jitter, self.road_jitter))
        if anchor and self.crop and rng.random() < self.crop:
            c = half_view(c, rng)
        if len(c) > max_points:
            c = c[rng.choice(len(c), max_points, replace=False)]
        x = aggregator_input(c[:, :3], c[:, 3:])
        if cs.kind not in SUBMAP_KINDS:   # the VO's metric scale error; LiDAR (and its views) have none
            x[:, :3] *= rng.uniform(0.95, 1.05)
        if self.feature_dropout and rng.random() < self.feature_dropout:
            x[:, 3:] = 0.0
        return x


def half_view(c: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The points of ``c`` on one side of a random vertical plane within 5 m of the box centre: a VO query
    cloud covers about half of the box a LiDAR sub-map fills (the camera looks one way along the road), so a
    LiDAR anchor cut this way spans part of the gap during pre-training. Falls back to ``c`` if the cut keeps
    fewer than a quarter of its points."""
    a = rng.uniform(0.0, 2.0 * np.pi)
    side = c[:, 0] * np.cos(a) + c[:, 1] * np.sin(a) > rng.uniform(-5.0, 5.0)
    return c[side] if side.sum() >= len(c) // 4 else c


def pad(clouds: list[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
    n = max(max(len(c) for c in clouds), 1)
    x = np.zeros((len(clouds), n, 6), np.float32)
    valid = np.zeros((len(clouds), n), bool)
    for b, c in enumerate(clouds):
        x[b, :len(c)] = c
        valid[b, :len(c)] = True
    return torch.from_numpy(x), torch.from_numpy(valid)


def embed(model, clouds: list[np.ndarray], chunk: int = 48) -> torch.Tensor:
    out = []
    for s in range(0, len(clouds), chunk):
        x, v = pad(clouds[s:s + chunk])
        out.append(model(x, v))
    return torch.cat(out)


@torch.no_grad()
def refresh_bank(model, pool: Pool, rng, max_points: int) -> None:
    model.eval()
    dropout, pool.feature_dropout = pool.feature_dropout, 0.0  # the bank sees the clouds as they are
    pool.bank = embed(model, [pool.cloud(j, rng, max_points) for j in range(len(pool))]).numpy()
    pool.feature_dropout = dropout
    model.train()


def build_tuple(anchor_pool: Pool, a: int, target: Pool, rng) -> dict | None:
    pos, neg = partners(anchor_pool.world[a], anchor_pool.centres[a], target.world, target.centres,
                        exclude=a if target is anchor_pool else None)
    if len(pos) == 0 and target is not anchor_pool:
        return None
    if target is anchor_pool:  # pre-training: the anchor itself under another yaw, and a neighbour < 20 m
        positives = [-1] + list(rng.choice(pos, min(N_POS - 1, len(pos)), replace=False))
    else:
        positives = list(rng.choice(pos, min(N_POS, len(pos)), replace=False))
    while len(positives) < N_POS:
        positives.append(-1)
    # the negatives come from the anchor's own world where it has enough (a map is searched one city at a time:
    # telling cities apart teaches nothing), else from all
    own = neg[target.world[neg] == anchor_pool.world[a]]
    if len(own) >= N_NEG:
        neg = own
    bank_d = np.linalg.norm(target.bank[neg] - anchor_pool.bank[a], axis=1)
    hard = neg[np.argsort(bank_d)[:N_HARD]]
    rest = np.setdiff1d(neg, hard)
    negatives = np.concatenate([hard, rng.choice(rest, min(N_NEG - len(hard), len(rest)), replace=False)])
    nd = np.linalg.norm(target.bank[negatives] - anchor_pool.bank[a], axis=1)
    fresh = negatives[np.argsort(nd)[:N_FRESH]]
    # the extra negative: a world other than the anchor's and every chosen negative's, if there is one
    used = set(target.world[negatives].tolist()) | {anchor_pool.world[a]}
    others = np.flatnonzero(~np.isin(target.world, list(used)))
    if len(others) == 0:  # one world only: the clouds farthest from the anchor and the negatives
        near = np.concatenate([[anchor_pool.centres[a]], target.centres[negatives]])
        gap = np.linalg.norm(target.centres[:, None] - near[None], axis=2).min(axis=1)
        others = np.flatnonzero(gap >= min(NEG_M, gap.max()))
    return {"anchor": a, "positives": positives, "fresh": fresh.tolist(), "second": int(rng.choice(others))}


class Epochs:
    """Indices 0..n-1 forever, in a fresh random order each pass (drawn from ``rng`` when the pass begins). ``state``
    (the pass's order and the position in it) goes into the checkpoint, and ``Epochs(n, rng, state)`` reads on
    from there."""

    def __init__(self, n: int, rng, state: dict | None = None):
        self.n, self.rng = n, rng
        self.order, self.pos = None, 0
        if state is not None and state["order"] is not None:
            self.order, self.pos = np.asarray(state["order"], np.int64), int(state["pos"])

    def __iter__(self):
        return self

    def __next__(self) -> int:
        if self.order is None or self.pos >= len(self.order):
            self.order, self.pos = self.rng.permutation(self.n), 0
        self.pos += 1
        return int(self.order[self.pos - 1])

    def state(self) -> dict:
        return {"order": None if self.order is None else self.order.tolist(), "pos": self.pos}


def bank_tuples(anchors: Pool, targets: list[Pool], rng, n: int, order) -> list:
    """The next ``n`` anchors of ``order`` (:class:`Epochs`), each with a tuple per target pool (``build_tuple``;
    anchors without any positive are passed over)."""
    tuples = []
    while len(tuples) < n:
        a = next(order)
        tup = [build_tuple(anchors, a, t, rng) for t in targets]
        if tup[0] is not None:
            tuples.append(tup)
    return tuples


def tuple_loss(model, tuples, anchor_pool: Pool, targets: list[Pool], rng, max_points: int,
               lazy: bool = True) -> torch.Tensor:
    """One batch: every cloud the tuples need, embedded once, then the loss per (tuple, target pool)."""
    clouds, slots = [], []
    for tup in tuples:
        a = tup[0]["anchor"]
        ai = len(clouds)
        clouds.append(anchor_pool.cloud(a, rng, max_points, anchor=True))
        per_target = []
        for t, pool in zip(tup, targets):
            if t is None:
                per_target.append(None)
                continue
            idx = {}
            for name in ("positives", "fresh"):
                idx[name] = []
                for j in t[name]:
                    idx[name].append(len(clouds))
                    clouds.append(anchor_pool.cloud(a, rng, max_points) if j < 0 else pool.cloud(j, rng, max_points))
            idx["second"] = len(clouds)
            clouds.append(pool.cloud(t["second"], rng, max_points))
            per_target.append(idx)
        slots.append((ai, per_target))
    emb = embed(model, clouds)
    losses = []
    for ai, per_target in slots:
        for idx in per_target:
            if idx is not None:
                losses.append(quadruplet_loss(emb[ai], emb[idx["positives"]], emb[idx["fresh"]], emb[idx["second"]],
                                              lazy=lazy))
    return torch.stack(losses).mean()


def has_positive(anchor_pool: Pool, target: Pool) -> np.ndarray:
    """(len(anchor_pool),) bool: the anchor has a positive among ``target`` (``partners``; itself excluded)."""
    return np.array([len(partners(anchor_pool.world[a], anchor_pool.centres[a], target.world, target.centres,
                                  exclude=a if target is anchor_pool else None)[0]) > 0
                     for a in range(len(anchor_pool))])


def batch_loss(model, anchor_pool: Pool, targets: list[Pool], rng, max_points: int, n_places: int,
               eligible: np.ndarray, lazy: bool = False, nce_weight: float = 0.0) -> torch.Tensor:
    """One in-batch step (``aggregator_tuples``): ``n_places`` anchors, each with N_POS positives from every target
    pool (pre-training: itself under another yaw and a neighbour), all embedded once; then each anchor's tuple
    per target takes the N_NEG other-place clouds of that pool nearest it in the current embedding as its
    negatives, and a cloud far from all of them as the extra one."""
    pre = targets[0] is anchor_pool
    places = pick_places(anchor_pool.world, anchor_pool.centres, n_places, rng, eligible=eligible,
                         bank=anchor_pool.bank)
    clouds, tag, worlds, centres = [], [], [], []

    def add(pool_no: int, pool: Pool, j: int, cloud: np.ndarray) -> int:
        clouds.append(cloud)
        tag.append(pool_no)
        worlds.append(pool.world[j])
        centres.append(pool.centres[j])
        return len(clouds) - 1

    # pool numbers: the anchors' pool is 0 in pre-training (one pool), else 0 = maps, 1 = queries
    anchor_no = 0 if pre else 1
    target_no = [anchor_no if pool is anchor_pool else 0 for pool in targets]
    rows = []
    for a in places:
        ai = add(anchor_no, anchor_pool, a, anchor_pool.cloud(a, rng, max_points, anchor=True))
        pos_slots = []
        for t, pool in enumerate(targets):
            pos, _ = partners(anchor_pool.world[a], anchor_pool.centres[a], pool.world, pool.centres,
                              exclude=a if pool is anchor_pool else None)
            if pre:  # itself under another yaw, and a neighbour (or itself again)
                picks = [a] + (list(rng.choice(pos, 1)) if len(pos) else [a])
            elif len(pos):
                picks = list(rng.choice(pos, N_POS, replace=len(pos) < N_POS))
            else:
                pos_slots.append(None)
                continue
            pos_slots.append([add(target_no[t], pool, int(j), pool.cloud(int(j), rng, max_points)) for j in picks])
        rows.append((ai, pos_slots))
    emb = embed(model, clouds)
    tag, neg = np.array(tag), negative_mask(worlds, centres, worlds, centres)
    dist = torch.cdist(emb, emb).detach().numpy()
    losses = []
    for ai, pos_slots in rows:
        for t, slots in enumerate(pos_slots):
            if slots is None:
                continue
            neg_t = neg & (tag == target_no[t])[None, :]
            cand = np.flatnonzero(neg_t[ai])
            if len(cand) == 0:
                continue
            hard = cand[np.argsort(dist[ai, cand])[:N_NEG]]
            s = second_negative(ai, hard, neg_t, rng)
            if s is None:
                continue
            loss = quadruplet_loss(emb[ai], emb[slots], emb[hard], emb[s], lazy=lazy)
            if nce_weight:
                loss = loss + nce_weight * info_nce(emb[ai], emb[slots], emb[cand])
            losses.append(loss)
    if not losses:
        raise SystemExit(f"--places {n_places}: no anchor of this step had {N_NEG} negatives and one more far "
                         "from them among the other places' clouds; use more places (16 works)")
    return torch.stack(losses).mean()


def monitor_files(cache: Path, queries_kind: str) -> dict[str, tuple[Path, Path]]:
    """The test twins' sub-map and query caches that ``monitor_recall`` reads: {seq: (map, eval query file)}."""
    return {seq: (cache / f"map-{seq}.npz", cache / "eval" / f"{queries_kind}-{seq}.npz") for seq in TEST_SEQUENCES}


def monitor_recall(model, cache: Path, queries_kind: str, rng, max_points: int) -> dict:
    """Recall@1 on the test twins' caches, printed for watching only (never used to pick a checkpoint); twins whose
    files are missing are left out (``main`` says which when the run starts)."""
    from voloc.recall import recall_at_k

    out = {}
    for seq, (db_path, q_path) in monitor_files(cache, queries_kind).items():
        if not (db_path.is_file() and q_path.is_file()):
            continue
        db, q = CloudSet(db_path), CloudSet(q_path)
        with torch.no_grad():
            model.eval()
            d_db = embed(model, [aggregator_input(db.cloud(i)[:, :3], db.cloud(i)[:, 3:]) for i in range(len(db))])
            d_q = embed(model, [aggregator_input(q.cloud(i)[:, :3], q.cloud(i)[:, 3:]) for i in range(len(q))])
            model.train()
        r = recall_at_k(db.centres, d_db.numpy(), q.centres, d_q.numpy())
        out[seq] = round(r["recall_at_1"], 2)
    return out


def held_out(text: str) -> list[str]:
    """``--hold-out``: comma-separated training twins, spaces stripped and zero-padded (``3`` is ``03``); names that
    are not training twins are refused (a typo would silently train on the twin meant for validation)."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    names = [f"{int(n):02d}" if n.isdigit() else n for n in names]
    unknown = [n for n in names if n not in TRAIN_SEQS]
    if unknown:
        raise SystemExit(f"--hold-out {text!r}: {', '.join(unknown)} not among the training twins "
                         f"{', '.join(TRAIN_SEQS)}")
    if len(set(names)) == len(TRAIN_SEQS):
        raise SystemExit(f"--hold-out {text!r} leaves no training twin")
    return names


def extra_worlds(text: str) -> list[str]:
    """``--extra-worlds``: comma-separated cache names of more training worlds, each a training twin's drive in
    another world (``00s7``: 00's poses, world seed 7, cached as ``map-00s7.npz``). A name must start with a
    training twin's number: 07's or 10's drive in any world is the test set's drive and is refused."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n[:2] not in TRAIN_SEQS or n in TRAIN_SEQS]
    if bad:
        raise SystemExit(f"--extra-worlds {text!r}: {', '.join(bad)} not a training twin's drive in another world "
                         f"(a name like 00s7 that starts with one of {', '.join(TRAIN_SEQS)})")
    return names


# a run's arguments that a resumed run may change: where it writes and how fast, not what it trains
RESUMABLE_CHANGES = ("out", "threads", "save_every", "monitor_every")


def refuse_another_run(last: Path, before: dict, now: dict) -> None:
    """Starting again in a folder whose ``last.pt`` another command wrote would go on with that run's weights under
    this one's name (``--init`` ignored, config.json rewritten): refused, naming the arguments that differ."""
    differ = [k for k in now if k in before and k not in RESUMABLE_CHANGES and before[k] != now[k]]
    if differ:
        said = ", ".join(f"--{k.replace('_', '-')} {before[k]!r} then, {now[k]!r} now" for k in differ)
        raise SystemExit(f"{last} is another run's ({said}): a run goes on only with its own arguments; "
                         "choose another --out (or --init it from this last.pt)")


def save_checkpoint(path: Path, model, opt, step: int, args, history, resume: dict | None = None) -> None:
    """``last.pt``, written whole (``write_atomic``); ``resume``: the generators, order and banks to go on from."""
    write_atomic(path, [torch_bytes({"model": model.state_dict(), "opt": opt.state_dict(), "step": step,
                                     "config": model.config, "args": vars(args), "history": history,
                                     **(resume or {})})])


def resume_state(rng, order: Epochs, banked: list, running: list) -> dict:
    """What a resumed run needs beyond the weights to go on exactly where this one stopped."""
    return {"rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(), "order": order.state(),
            "banks": [(p.kind, len(p), p.bank) for p in banked], "running": list(running)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--stage", choices=("pretrain", "finetune"), required=True)
    ap.add_argument("--init", default=None, help="checkpoint to start from (fine-tuning); none: from scratch")
    ap.add_argument("--loss", choices=("vtol", "combined"), default="combined", help="fine-tuning loss")
    ap.add_argument("--queries", default="qref", help="fine-tuning query clouds: qref (refined) or qraw, or "
                    "several comma-separated cache kinds pooled (e.g. qref,pqref with pseudo clouds linked in as "
                    "pqref-XX.npz)")
    ap.add_argument("--maps", default="map", help="the database side: map (LiDAR sub-maps) or view (their "
                    "camera views, voloc.camview: what `voloc build-map --views` describes), or both "
                    "comma-separated (map,view: one database pool)")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--mining", choices=("batch", "bank"), default="batch", help="batch: tuples from the other "
                    "places of each step's batch, negatives mined by the current embedding (default); bank: "
                    "per-anchor tuples with negatives mined from a descriptor bank")
    ap.add_argument("--places", type=int, default=16, help="places (anchors) per step with --mining batch")
    ap.add_argument("--batch", type=int, default=6, help="tuples per step with --mining bank")
    ap.add_argument("--fourier", type=int, default=6, help="Fourier frequencies of xyz in the point embedding "
                    "(new models only; 0: none)")
    ap.add_argument("--feature-dropout", type=float, default=0.0, help="probability of zeroing a training "
                    "cloud's 3 GPC features (their distribution differs between LiDAR and VO clouds; xyz does not)")
    ap.add_argument("--crop-anchors", type=float, default=0.0, help="pre-training: probability of cutting an "
                    "anchor sub-map to a random half-plane (the partial view of a VO query; default 0: never)")
    ap.add_argument("--hold-out", default="", help="comma-separated training twins to leave out (validation)")
    ap.add_argument("--extra-worlds", default="", help="comma-separated cache names of more training worlds: the "
                    "training twins' drives rendered in other worlds (e.g. 00s7,05s7 for CACHE/map-00s7.npz, "
                    "made by make_submaps.py --seed 7 and aggregator_data.py, files renamed); never 07's or 10's")
    ap.add_argument("--lr", type=float, default=None, help="default 3e-4 pre-training, 1e-4 fine-tuning")
    ap.add_argument("--max-points", type=int, default=640)
    ap.add_argument("--bank-every", type=int, default=75)
    ap.add_argument("--save-every", type=int, default=50, help="write last.pt every N steps (and at the end)")
    ap.add_argument("--lazy-after", type=int, default=-1, help="switch from the pair-averaged to the lazy "
                    "quadruplet loss after this many steps (default -1: never; see the module docstring)")
    ap.add_argument("--nce-weight", type=float, default=0.0, help="add W x an InfoNCE term over every in-batch "
                    "negative to the quadruplet loss (--mining batch; default 0: the quadruplet loss alone)")
    ap.add_argument("--monitor-every", type=int, default=0, help="print the 07/10 recall every N steps (0: off)")
    ap.add_argument("--road-frame", action="store_true", help="feed every cloud in its road frame (road_frame.py: "
                    "the drive's direction along x) instead of the model's principal-axis turn; query caches need "
                    "query_roads.py's angles")
    ap.add_argument("--road-jitter", type=float, default=10.0, help="--road-frame: random turn, +- degrees")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    if args.nce_weight and args.mining != "batch":
        raise SystemExit("--nce-weight needs --mining batch (the bank tuples have no in-batch negatives)")
    count, share = (True, 1, True), (False, 0, True, 1)
    check_options(ap, args, {**dict.fromkeys(("steps", "bank_every", "save_every", "threads", "batch"), count),
                             "places": (True, 2, True), "max_points": (True, 3, True), "fourier": (True, 0, True),
                             "feature_dropout": share, "crop_anchors": share, "lr": (False, 0, False),
                             "lazy_after": (True, -1, True), "nce_weight": (False, 0, True),
                             "monitor_every": (True, 0, True), "road_jitter": (False, 0, True)})
    held = held_out(args.hold_out)
    extra = [n for n in extra_worlds(args.extra_worlds) if n[:2] not in held]
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    cache, out = Path(args.cache), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    last = out / "last.pt"
    ck = None
    if last.is_file():
        ck = load_checkpoint(last, "--out's last.pt")
        refuse_another_run(last, ck.get("args", {}), vars(args))
        print(f"resumed at step {ck['step']}")
    elif args.init and args.init != "none":
        ck = load_checkpoint(Path(args.init), "--init")
        print(f"initialised from {args.init}")

    seqs = [q for q in TRAIN_SEQS if q not in held] + extra
    maps = Pool(cache, args.maps, seqs)
    if lost := [n for n in extra if n in maps.missing]:   # named on the command line, so not skipped silently
        raise SystemExit(f"--extra-worlds: no {args.maps} clouds for {', '.join(lost)} in {cache} "
                         f"(expected {', '.join(f for n in lost for f in maps.missing[n])})")
    maps.report_missing(cache)
    if args.stage == "pretrain":
        anchors, targets = maps, [maps]
    else:
        anchors = Pool(cache, args.queries, seqs)
        anchors.report_missing(cache)   # the query clouds: camera twins are often rendered for a few drives only
        targets = [maps] + ([anchors] if args.loss == "combined" else [])
    lr = args.lr or (3e-4 if args.stage == "pretrain" else 1e-4)
    head_lr = lr * (10.0 if args.stage == "finetune" else 1.0)
    base_lrs = [lr, head_lr]
    step, history = 0, []
    config = dict(ck["config"]) if ck else {"fourier": args.fourier}
    if args.road_frame:
        config["canonical"] = False
    model = Aggregator(**config)
    if ck:
        model.load_state_dict(ck["model"])
    opt = torch.optim.AdamW([{"params": [p for n, p in model.named_parameters() if not n.startswith("head.")],
                              "lr": lr}, {"params": list(model.head.parameters()), "lr": head_lr}],
                            weight_decay=1e-4)
    pools = list({id(x): x for x in [anchors, *targets]}.values())  # each pool once
    for pool in pools:
        pool.feature_dropout = args.feature_dropout
        pool.road_jitter = math.radians(args.road_jitter) if args.road_frame else None
    anchors.crop = args.crop_anchors if args.stage == "pretrain" else 0.0
    banked = [anchors] if args.mining == "batch" else pools  # the pools whose descriptor bank the mining reads
    order, running = Epochs(len(anchors), rng), []
    if last.is_file():
        opt.load_state_dict(ck["opt"])
        step, history = ck["step"], ck["history"]
        if all(k in ck for k in ("rng", "torch_rng", "order", "banks")):   # go on exactly where it stopped
            rng.bit_generator.state = ck["rng"]
            torch.set_rng_state(ck["torch_rng"])
            if ck["order"]["order"] is None or len(ck["order"]["order"]) == len(anchors):
                order = Epochs(len(anchors), rng, ck["order"])
            else:
                print(f"warning: {last} was written with {len(ck['order']['order'])} anchors, now {len(anchors)}: "
                      "the anchors' order starts afresh", flush=True)
            if [(k, n) for k, n, _ in ck["banks"]] == [(p.kind, len(p)) for p in banked]:
                for p, (_, _, bank) in zip(banked, ck["banks"]):
                    p.bank = bank
            else:
                print(f"warning: {last}'s descriptor banks are of other pools: refreshed now", flush=True)
            running = list(ck.get("running", []))
        else:
            print(f"warning: {last} holds no random states, anchors' order or banks (written before they were "
                  "saved): resuming with a generator seeded by seed + step and the banks refreshed now, which an "
                  "uninterrupted run would not have done", flush=True)
            rng = np.random.default_rng(args.seed + step)
            order = Epochs(len(anchors), rng)
    eligible = np.ones(len(anchors), bool) if args.stage == "pretrain" else has_positive(anchors, maps)
    # the eval query clouds of the monitor are our VO's (aggregator_data.py --kinds qraw,qref into CACHE/eval)
    monitor_kind = args.queries.split(",")[0]
    if args.monitor_every:
        missing = [str(p) for pair in monitor_files(cache, monitor_kind).values() for p in pair if not p.is_file()]
        if missing:
            print(f"warning: --monitor-every: {', '.join(missing)} not found, so a test twin without them is not "
                  f"monitored (its eval query clouds of kind {monitor_kind}, --queries' first: aggregator_data.py "
                  "--kinds qraw,qref --out CACHE/eval)", flush=True)
    print(f"{args.stage}: {len(anchors)} anchors ({anchors.kind}), targets {[t.kind for t in targets]} "
          f"({[len(t) for t in targets]}), {count_parameters(model)} parameters", flush=True)
    write_json(out / "config.json", {"args": vars(args), "model": model.config, "train_sequences": seqs})
    model.train()
    t0 = time.perf_counter()
    while step < args.steps:
        if step % args.bank_every == 0 or any(p.bank is None for p in banked):
            for p in banked:
                refresh_bank(model, p, rng, args.max_points)
        for g, base in zip(opt.param_groups, base_lrs):  # warm-up 20 steps, then cosine
            g["lr"] = base * min(1.0, (step + 1) / 20) * 0.5 * (1 + math.cos(math.pi * step / args.steps))
        lazy = 0 <= args.lazy_after <= step
        if args.mining == "batch":
            loss = batch_loss(model, anchors, targets, rng, args.max_points, args.places, eligible, lazy=lazy,
                              nce_weight=args.nce_weight)
        else:
            loss = tuple_loss(model, bank_tuples(anchors, targets, rng, args.batch, order), anchors, targets, rng,
                              args.max_points, lazy=lazy)
        if not torch.isfinite(loss):   # nothing is saved from here on: last.pt keeps the last finite weights
            raise SystemExit(f"loss {float(loss)} at step {step + 1}: stopped before it reached the weights; "
                             f"{last} holds the last save before it, if any. Check the clouds of {cache} and --lr")
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        step += 1
        running.append(float(loss.detach()))
        if step % 10 == 0:
            rec = {"step": step, "loss": float(np.mean(running)), "seconds": round(time.perf_counter() - t0, 1)}
            running = []
            if args.monitor_every and step % args.monitor_every == 0:
                rec["monitor_recall_at_1"] = monitor_recall(model, cache, monitor_kind, rng, args.max_points)
            history.append(rec)
            print(json.dumps(rec), flush=True)
        if step % args.save_every == 0 or step == args.steps:
            save_checkpoint(last, model, opt, step, args, history, resume_state(rng, order, banked, running))
    print(f"done: {step} steps in {time.perf_counter() - t0:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
