"""The place-recognition aggregator (torch, training only): compressed points -> a 256-d unit descriptor.

Input: (B, N, 6) float, per point the GPC's xyz divided by the box half-size (20, 20, 7.5 m) and its 3 features
(the contract in ``voloc.aggregate.aggregator_input``), and a (B, N) bool ``valid`` mask. Padding exists only in
training batches, and every padded point is masked out of the pooling and of the attention keys; the exported
ONNX graph takes one cloud (1, N, 6) with a dynamic N and no mask at all.

Layers, as in the paper (Sec. III-C) with the Perceiver of Jaegle et al.:

1. ``PointEmbed`` + ``FeatureTNet``: a per-point MLP to 32-d, then a T-Net (PointNet's feature transform) that
   predicts a 32x32 matrix from the masked max-pool of the points and applies it to every point, which moves
   all clouds into a common feature space; then a per-point MLP to ``point_dim`` (64): the point features F_a.
2. Two Perceiver blocks: cross-attention from ``latents`` (64 learnt vectors of ``dim`` 128) to F_a (4 heads;
   keys and values projected from 64 to 128), then four
   pre-norm self-attention layers over the latents (4 heads, feed-forward 2 x dim). The second block's queries
   are the first block's output latents.
3. ``head``: the mean and the max of the latents, an MLP to 256, L2 normalisation. ``head`` is "the last MLP"
   that fine-tuning gives a 10x learning rate.

Yaw. Queries come in the VO's arbitrary yaw, sub-maps in the map's. Before step 1 every cloud is turned so the
principal axis of its horizontal spread lies along x (``canonical_yaw``: on streets, the road's direction in both
kinds of cloud); the remaining sign ambiguity is removed exactly by embedding the cloud and its 180-degree turn
and summing the two (``forward``). Training with random yaws then only has to cover what the axis gets wrong
(crossings, open squares), not every angle.

Attention is written out (matmul, softmax) rather than taken from ``nn.MultiheadAttention`` so the mask handling
is explicit and the ONNX graph is plain MatMul/Softmax that onnxruntime quantizes well.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
from torch import nn
import torch.nn.functional as F

INPUT_DIM = 6
DESCRIPTOR_DIM = 256


def _masked_max(x: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
    if valid is not None:
        x = x.masked_fill(~valid[..., None], -1e4)
    return x.max(dim=1).values


class Attention(nn.Module):
    """Multi-head attention from ``q_in`` (B, Lq, D) to ``kv_in`` (B, Lk, D); ``valid`` (B, Lk) masks keys."""

    def __init__(self, dim: int, heads: int, kv_dim: int | None = None):
        super().__init__()
        self.heads, self.head_dim = heads, dim // heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(kv_dim or dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, q_in, kv_in, valid=None):
        b, lq, d = q_in.shape
        lk = kv_in.shape[1]
        # (B, L, 2 * dim) -> k, v as (B, heads, L, head_dim)
        q = self.q(q_in).reshape(b, lq, self.heads, self.head_dim).transpose(1, 2)
        k, v = self.kv(kv_in).reshape(b, lk, 2, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        scores = q @ k.transpose(-1, -2) * (1.0 / math.sqrt(self.head_dim))
        if valid is not None:
            scores = scores.masked_fill(~valid[:, None, None, :], -1e4)
        attn = scores.softmax(dim=-1)
        return self.out((attn @ v).transpose(1, 2).reshape(b, lq, d))


class Block(nn.Module):
    """Pre-norm attention + feed-forward; cross-attention when ``context`` is given, else self-attention."""

    def __init__(self, dim: int, heads: int, cross: bool, kv_dim: int | None = None):
        super().__init__()
        self.cross = cross
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(kv_dim or dim) if cross else None
        self.attn = Attention(dim, heads, kv_dim if cross else None)
        self.norm_ff = nn.LayerNorm(dim)
        self.ff = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))

    def forward(self, x, context=None, valid=None):
        q = self.norm_q(x)
        kv = self.norm_kv(context) if self.cross else q
        x = x + self.attn(q, kv, valid if self.cross else None)
        return x + self.ff(self.norm_ff(x))


class FeatureTNet(nn.Module):
    """Predicts a (c x c) transform from the masked max-pool of per-point features; starts at identity."""

    def __init__(self, c: int):
        super().__init__()
        self.c = c
        self.point = nn.Sequential(nn.Linear(c, 64), nn.GELU(), nn.Linear(64, 64), nn.GELU())
        self.fc = nn.Sequential(nn.Linear(64, 128), nn.GELU(), nn.Linear(128, c * c))
        nn.init.zeros_(self.fc[-1].weight)
        nn.init.zeros_(self.fc[-1].bias)

    def forward(self, x, valid=None):
        g = _masked_max(self.point(x), valid)
        m = self.fc(g).reshape(-1, self.c, self.c) + torch.eye(self.c, dtype=x.dtype)
        return x @ m, m


class Aggregator(nn.Module):
    def __init__(self, dim: int = 128, latents: int = 64, heads: int = 4, self_layers: int = 4, blocks: int = 2,
                 tnet_dim: int = 32, point_dim: int = 64, fourier: int = 0, canonical: bool = True):
        super().__init__()
        self.config = dict(dim=dim, latents=latents, heads=heads, self_layers=self_layers, blocks=blocks,
                           tnet_dim=tnet_dim, point_dim=point_dim, fourier=fourier)
        if not canonical:   # the caller turns each cloud into its road frame (road_frame.py); kept out otherwise
            self.config["canonical"] = False
        self.canonical = canonical
        # sin and cos of the (yaw-canonical) xyz at pi * 2^k, k < fourier: periods from the whole box down to
        # 1/2^(fourier-1) of it (2.5 m across a 40 m box at 6), so the point MLP can tell fine layout apart
        self.register_buffer("freqs", math.pi * 2.0 ** torch.arange(fourier, dtype=torch.float32), persistent=False)
        self.embed = nn.Sequential(nn.Linear(INPUT_DIM + 6 * fourier, tnet_dim), nn.GELU())
        self.tnet = FeatureTNet(tnet_dim)
        self.lift = nn.Sequential(nn.Linear(tnet_dim, point_dim), nn.GELU(), nn.Linear(point_dim, point_dim))
        self.latents = nn.Parameter(torch.randn(latents, dim) * 0.02)
        self.blocks = nn.ModuleList()
        for _ in range(blocks):
            self.blocks.append(nn.ModuleList([Block(dim, heads, cross=True, kv_dim=point_dim)]
                                             + [Block(dim, heads, cross=False) for _ in range(self_layers)]))
        self.norm = nn.LayerNorm(dim)
        self.head = nn.Sequential(nn.Linear(2 * dim, 256), nn.GELU(), nn.Linear(256, DESCRIPTOR_DIM))

    def forward(self, points: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """(B, N, 6) -> (B, 256): the embeddings of the yaw-canonical cloud and of it turned by 180 degrees, summed
        and normalised, so the descriptor is exactly invariant to the principal axis's sign."""
        canon = canonical_yaw(points, valid) if self.canonical else points
        flipped = torch.cat([-canon[..., :2], canon[..., 2:]], dim=-1)
        b = points.shape[0]
        both = torch.cat([canon, flipped], dim=0)
        v2 = None if valid is None else torch.cat([valid, valid], dim=0)
        raw = self.embed_raw(both, v2)
        return F.normalize(raw[:b] + raw[b:], dim=1)

    def features(self, points: torch.Tensor) -> torch.Tensor:
        """The per-point input of the first MLP: the 6 input values, then the Fourier features of xyz."""
        if not len(self.freqs):
            return points
        ang = (points[..., :3, None] * self.freqs).flatten(-2)  # (B, N, 3 * fourier)
        return torch.cat([points, torch.sin(ang), torch.cos(ang)], dim=-1)

    def embed_raw(self, points: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        x, _ = self.tnet(self.embed(self.features(points)), valid)
        x = self.lift(x)
        z = self.latents.unsqueeze(0).expand(points.shape[0], -1, -1)
        for block in self.blocks:
            z = block[0](z, x, valid)
            for layer in block[1:]:
                z = layer(z)
        z = self.norm(z)
        g = torch.cat([z.mean(dim=1), z.max(dim=1).values], dim=1)
        return self.head(g)

    def transforms(self, points, valid=None):
        """The T-Net matrices (for the orthogonality regulariser)."""
        return self.tnet(self.embed(self.features(points)), valid)[1]


def canonical_yaw(points: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Turn each cloud about the box centre so the principal axis of its horizontal spread lies along +-x.

    The angle comes in closed form from the 2x2 covariance of x, y (no atan2, which ONNX lacks): with
    a = var x, c = var y, b = cov xy, cos 2phi = (a - c) / r and sin 2phi = 2b / r. Streets make this axis the
    road's direction in LiDAR sub-maps and VO query clouds alike; its sign is left to ``Aggregator.forward``.
    """
    xy = points[..., :2]
    w = torch.ones_like(xy[..., 0]) if valid is None else valid.to(points.dtype)
    n = w.sum(dim=1).clamp(min=1.0)
    mean = (xy * w[..., None]).sum(dim=1) / n[:, None]
    d = (xy - mean[:, None, :]) * w[..., None]
    a = (d[..., 0] * d[..., 0]).sum(dim=1) / n
    c = (d[..., 1] * d[..., 1]).sum(dim=1) / n
    b = (d[..., 0] * d[..., 1]).sum(dim=1) / n
    r = torch.sqrt((a - c) ** 2 + 4 * b * b + 1e-12)
    cos2, sin2 = (a - c) / r, 2 * b / r
    cos = torch.sqrt(torch.clamp((1 + cos2) * 0.5, min=0.0))[:, None]
    sin = (torch.where(sin2 >= 0, 1.0, -1.0) * torch.sqrt(torch.clamp((1 - cos2) * 0.5, min=0.0)))[:, None]
    x, y = points[..., 0], points[..., 1]
    turned = torch.stack([cos * x + sin * y, cos * y - sin * x], dim=-1)
    return torch.cat([turned, points[..., 2:]], dim=-1)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def load_checkpoint(path: Path, what: str) -> dict:
    """A train_aggregator.py checkpoint (``export_aggregator.py --to-checkpoint`` writes one from an ONNX file),
    or SystemExit naming ``what`` and the file (``export_files.read_checkpoint``)."""
    from export_files import read_checkpoint

    return read_checkpoint(path, what, "train_aggregator.py", ("model", "config", "step"))
