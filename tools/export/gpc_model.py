"""The GPC autoencoder in PyTorch: a rigid-KPConv encoder on the 0.1 / 0.5 / 1.0 m grid pyramid and an
adaptive-deconvolution decoder (Wiesmann et al. 2021, "Deep Compression for Dense Point Cloud Maps", as used by
VOLoc's Geometry-Preserving Compressor). Written for this project; the graph is plain gathers, matmuls and
elementwise ops so that it exports to ONNX with dynamic point counts and runs fast in onnxruntime on one core.

Inputs are the index arrays of ``voloc.gpc.build_pyramid`` (shadow index = n for "no point": every gather pads
its source with one zero row).

Encoder (widths 16 / 32 / 32):

1. block 0.1 m: rigid KPConv (15 kernel points, linear influence, sum aggregation, normalised by the point
   count) from all the 0.1 m points of each 0.5 m cell (``parents0``, ``ends01``), input feature 1 -> 16;
2. block 0.5 m: residual bottleneck block whose KPConv has its kernel points on the 27 cell offsets at 0.5 m
   ("closest" aggregation: slot s of ``neighbors1`` feeds kernel point s), 16 -> 32;
3. block 1.0 m: strided residual block from the 8 octant children (``pool12``) into each 1.0 m cell (kernel
   points on the octant centres, max-pooled shortcut), then a residual block on the 27 offsets at 1.0 m, 32;
4. head: linear 32 -> 3, tanh, so every feature lies in (-1, 1) (a fixed range for uint8 quantization).

Decoder: lift the 3 features to 32, two residual 27-offset KPConv blocks over the compressed points (context),
then two upsamplings that spawn children with predicted offsets: 8 per compressed point (within +-0.6 m), then
16 per child (within +-0.3 m), so a compressed point becomes 128 points. Outputs ``points`` (Nc * 128, 3) and
``points_coarse`` (Nc * 8, 3, trained against the 0.5 m level for the intermediate chamfer term).

Linear layers are ``x @ W + b`` (ONNX MatMul + Add, which ``quantize_dynamic`` turns into int8 MatMulInteger;
it leaves Gemm alone).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from voloc.gpc import DECODER_INPUTS, ENCODER_INPUTS  # noqa: F401  (the graphs' input names, defined once in the SDK)

SLOT_OFFSETS = torch.tensor([(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)],
                            dtype=torch.float32)
OCTANT_OFFSETS = torch.tensor([(dx, dy, dz) for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)],
                              dtype=torch.float32) - 0.5


def _kernel_points_15(axis: float, diagonal: float) -> torch.Tensor:
    """Rigid kernel: the centre, 6 points on the axes at ``axis`` and 8 on the diagonals at +-``diagonal``."""
    pts = [(0.0, 0.0, 0.0)]
    for d in range(3):
        for s in (-1.0, 1.0):
            p = [0.0, 0.0, 0.0]
            p[d] = s * axis
            pts.append(tuple(p))
    pts += [(sx * diagonal, sy * diagonal, sz * diagonal) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    return torch.tensor(pts, dtype=torch.float32)


def lrelu(x: torch.Tensor) -> torch.Tensor:
    return F.leaky_relu(x, 0.1)


def pad(x: torch.Tensor) -> torch.Tensor:
    """Append the shadow row (zeros) that index n points to."""
    return torch.cat([x, x.new_zeros((1,) + tuple(x.shape[1:]))], dim=0)


def norm(x: torch.Tensor) -> torch.Tensor:
    return torch.sqrt((x * x).sum(-1) + 1e-12)


class Linear(nn.Module):
    def __init__(self, cin: int, cout: int, bias: bool = True, gain: float = 1.0):
        super().__init__()
        bound = gain * math.sqrt(6.0 / (cin + cout))
        self.weight = nn.Parameter(torch.empty(cin, cout).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.zeros(cout)) if bias else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.matmul(x, self.weight)
        return y + self.bias if self.bias is not None else y


class KPConvSegment(nn.Module):
    """Rigid KPConv from points into the cells that contain them, input feature 1: each point adds its linear
    influence max(0, 1 - d / sigma) on every kernel point (placed around its cell's barycentre); the sums over a
    cell's points (contiguous rows, a float64 cumulative sum: exact, no cap, no padding) are divided by the
    point count, which makes the 15 numbers a density-independent soft histogram of the cell's shape."""

    def __init__(self, cout: int, kernel_points: torch.Tensor, sigma: float):
        super().__init__()
        self.register_buffer("kernel_points_t", kernel_points.t().contiguous().clone())  # (3, Kp)
        self.register_buffer("kernel_sq", (kernel_points * kernel_points).sum(1))
        self.sigma = sigma
        self.linear = Linear(len(kernel_points), cout)

    def forward(self, q, s, parents, ends):
        rel = s - q[parents]  # (n, 3), each point relative to its cell's barycentre
        sq = (rel * rel).sum(1, keepdim=True) - 2.0 * torch.matmul(rel, self.kernel_points_t) + self.kernel_sq
        h = F.relu(1.0 - torch.sqrt(F.relu(sq) + 1e-12) / self.sigma)  # (n, Kp)
        c = torch.cumsum(h.to(torch.float64), dim=0)
        c = torch.cat([c.new_zeros((1, c.shape[1])), c], dim=0)
        starts = torch.cat([ends.new_zeros(1), ends[:-1]])
        count = (ends - starts).to(torch.float64).clamp(min=1.0)[:, None]
        return self.linear(((c[ends] - c[starts]) / count).to(q.dtype))


class SlotConv(nn.Module):
    """Rigid KPConv with one kernel point per slot of a cell-offset table, constant influence and "closest"
    aggregation (each neighbour belongs to the kernel point of its slot): the neighbour in slot s feeds kernel
    point s's weights with its features and its position relative to that kernel point, ``(p_j - q - o_s) / g``.

    Computed without materialising the relative positions: one matmul takes the gathered features
    (``linear_f``, quantizable), another the gathered absolute positions ``p_j / g`` (``linear_p``, kept in
    float: its inputs are large and cancel), and the terms in q and o_s are subtracted through the occupancy
    mask (two small matmuls). The big tensors are two gathers and two matmuls; no concat, no elementwise pass."""

    def __init__(self, cin: int, cout: int, offsets: torch.Tensor, grid: float):
        super().__init__()
        self.register_buffer("offsets", offsets.clone())  # in cells
        self.grid = grid
        self.cout, self.slots = cout, len(offsets)
        self.linear_f = Linear(len(offsets) * cin, cout)
        self.linear_p = Linear(len(offsets) * 3, cout, bias=False, gain=0.5)

    def forward(self, q, s, features, idx):
        n, m = s.shape[0], q.shape[0]
        out = self.linear_f(pad(features)[idx].reshape(m, -1))  # shadow rows are zero
        out = out + self.linear_p(pad(s / self.grid)[idx].reshape(m, -1))
        w_pos = self.linear_p.weight.reshape(self.slots, 3, self.cout)
        mask = (idx < n).to(q.dtype)  # (m, S)
        per_q = torch.matmul(mask, w_pos.reshape(self.slots, 3 * self.cout)).reshape(m, 3, self.cout)
        per_o = torch.matmul(mask, (self.offsets[:, :, None] * w_pos).sum(1))  # (m, cout)
        return out - (per_q * (q / self.grid)[:, :, None]).sum(1) - per_o


class SlotResBlock(nn.Module):
    """Bottleneck residual block around a SlotConv; ``pool=True`` for a strided block (max-pooled shortcut)."""

    def __init__(self, cin: int, cout: int, offsets: torch.Tensor, grid: float, pool: bool = False):
        super().__init__()
        mid = max(cout // 4, 8)
        self.unary1 = Linear(cin, mid)
        self.conv = SlotConv(mid, mid, offsets, grid)
        self.unary2 = Linear(mid, cout, gain=0.5)
        self.shortcut = Linear(cin, cout) if (cin != cout) else None
        self.pool = pool

    def forward(self, q, s, features, idx):
        x = lrelu(self.unary1(features))
        x = lrelu(self.conv(q, s, x, idx))
        x = self.unary2(x)
        skip = pad(features)[idx].max(dim=1).values if self.pool else features
        if self.shortcut is not None:
            skip = self.shortcut(skip)
        return lrelu(x + skip)


class GPCEncoder(nn.Module):
    def __init__(self, widths=(16, 32, 32), n_features: int = 3, grid_sizes=(0.1, 0.5, 1.0)):
        super().__init__()
        w0, w1, w2 = widths
        g0, g1, g2 = grid_sizes
        self.conv0 = KPConvSegment(w0, _kernel_points_15(2.5 * g0, 2.0 * g0), sigma=2.5 * g0)
        self.block1 = SlotResBlock(w0, w1, SLOT_OFFSETS, g1)
        self.down2 = SlotResBlock(w1, w2, OCTANT_OFFSETS, g1, pool=True)
        self.block2 = SlotResBlock(w2, w2, SLOT_OFFSETS, g2)
        self.head = Linear(w2, n_features)

    def forward(self, points0, points1, points2, parents0, ends01, neighbors1, pool12, neighbors2):
        f1 = lrelu(self.conv0(points1, points0, parents0, ends01))
        f1 = self.block1(points1, points1, f1, neighbors1)
        f2 = self.down2(points2, points1, f1, pool12)
        f2 = self.block2(points2, points2, f2, neighbors2)
        return torch.tanh(self.head(f2))


class GPCDecoder(nn.Module):
    def __init__(self, n_features: int = 3, width: int = 32, children=(8, 16), spread=(0.6, 0.3), grid: float = 1.0):
        super().__init__()
        self.children_per_level = tuple(children)
        self.spread = tuple(spread)
        self.width = width
        self.lift = Linear(n_features, width)
        self.context1 = SlotResBlock(width, width, SLOT_OFFSETS, grid)
        self.context2 = SlotResBlock(width, width, SLOT_OFFSETS, grid)
        self.up1 = Linear(width, children[0] * (3 + width))
        self.mlp1 = Linear(width, width)
        self.mlp2 = Linear(width, width, gain=0.5)
        self.up2 = Linear(width, children[1] * 3, gain=0.5)

    def forward(self, xyz, features, neighbors):
        u1, u2 = self.children_per_level
        f = lrelu(self.lift(features))
        f = self.context1(xyz, xyz, f, neighbors)
        f = self.context2(xyz, xyz, f, neighbors)
        up = self.up1(f).reshape(-1, u1, 3 + self.width)
        coarse = xyz[:, None, :] + self.spread[0] * torch.tanh(up[:, :, :3])  # (m, u1, 3)
        f1 = lrelu(up[:, :, 3:] + f[:, None, :]).reshape(-1, self.width)
        f1 = lrelu(f1 + self.mlp2(lrelu(self.mlp1(f1))))
        coarse = coarse.reshape(-1, 3)
        fine = coarse[:, None, :] + self.spread[1] * torch.tanh(self.up2(f1).reshape(-1, u2, 3))
        return fine.reshape(-1, 3), coarse


class GPCAutoencoder(nn.Module):
    """Encoder + decoder for training; ``feature_levels`` / ``xyz_step`` add uniform quantization noise in training
    so that the decoder learns to read features and coordinates as the map file stores them."""

    def __init__(self, encoder: GPCEncoder | None = None, decoder: GPCDecoder | None = None):
        super().__init__()
        self.encoder = encoder or GPCEncoder()
        self.decoder = decoder or GPCDecoder()

    def forward(self, feeds: dict[str, torch.Tensor], feature_levels: int = 0, xyz_step: float = 0.0):
        features = self.encoder(*(feeds[k] for k in ENCODER_INPUTS))
        xyz = feeds["points2"]
        if self.training and feature_levels > 1:
            step = 2.0 / (feature_levels - 1)
            features = features + (torch.rand_like(features) - 0.5) * step
        if self.training and xyz_step > 0:
            xyz = xyz + (torch.rand_like(xyz) - 0.5) * xyz_step
        fine, coarse = self.decoder(xyz, features, feeds["neighbors2"])
        return features, fine, coarse


def pyramid_tensors(pyramid) -> dict[str, torch.Tensor]:
    """A ``voloc.gpc.Pyramid`` as the torch inputs of the encoder (same names as the ONNX graph)."""
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in pyramid.feeds().items()}


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
