"""A small sparse UNet for semantic segmentation: the measuring instrument of ``bench_downstream.py``.

Not a product command. It exists to answer one question with the same recipe for every training set: how well
does a network trained on this set label the true scans of the target sensor? So everything here is plain and
fixed: voxels of ``voxel_size`` (0.2 m), feature = the mean of the voxel's points (x / 50, y / 50,
z / 3, range / 50, 1), a stem and three stride-2 levels built from :mod:`lidpm_model.blocks` (the project's
sparse convolutions, BatchNorm), a linear class head read out per point (every point takes its voxel's logits),
cross-entropy over the labelled points, Adam, random rotation about z, mirror and scale augmentation, a fixed
number of steps and scans per step. Class ids are SemanticKITTI's learning classes (0 = ignored).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from lidpm_model.blocks import ConvBlock, DeconvBlock, ResidualBlock, stem
from lidpm_model.norm import SparseBatchNorm
from lidpm_model.sparse import SparseTensor, voxelize

IGNORE = 0  # learning class 0: unlabeled / outlier, never a target


class SegNetConfig(BaseModel):
    """The network and its training recipe (the same for every training set)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    n_classes: int = Field(20, ge=2, description="learning classes including the ignored class 0")
    voxel_size: float = Field(0.2, gt=0, description="voxel edge (m)")
    channels: tuple[int, ...] = Field((16, 32, 48, 64), description="stem, then one entry per stride-2 level")
    max_range: float = Field(50.0, gt=0, description="points beyond this range are left out of training and tests")
    steps: int = Field(600, ge=1, description="optimizer steps")
    batch: int = Field(2, ge=1, description="scans per step")
    lr: float = Field(2e-3, gt=0, description="Adam learning rate (cosine decay to 5 % over the steps)")
    weight_decay: float = Field(1e-4, ge=0)
    augment: bool = Field(True, description="random rotation about z, mirror in y, scale 0.95-1.05")


def point_features(xyz: np.ndarray | torch.Tensor) -> torch.Tensor:
    """(N, 5) float32 per point: x / 50, y / 50, z / 3, range / 50, 1 (the voxel feature is their mean)."""
    p = torch.as_tensor(np.asarray(xyz, np.float32)[:, :3])
    r = torch.linalg.norm(p, dim=1, keepdim=True)
    return torch.cat([p[:, :2] / 50.0, p[:, 2:3] / 3.0, r / 50.0, torch.ones_like(r)], dim=1)


IN_CHANNELS = 5


class SegNet(nn.Module):
    """Stem at stride 1, then per level a stride-2 conv block and a residual block; the decoder mirrors it with
    transposed convs and the encoder's skip features; a linear head gives per-voxel class logits."""

    def __init__(self, cfg: SegNetConfig):
        super().__init__()
        cs = list(cfg.channels)
        self.cfg = cfg
        bn = SparseBatchNorm
        self.stem = stem(IN_CHANNELS, cs[0], bn)
        self.down = nn.ModuleList(
            nn.Sequential(ConvBlock(cs[k], cs[k], bn), ResidualBlock(cs[k], cs[k + 1], bn)) for k in range(len(cs) - 1))
        self.up = nn.ModuleList(
            nn.ModuleList([DeconvBlock(cs[k + 1], cs[k], bn), ResidualBlock(2 * cs[k], cs[k], bn)])
            for k in reversed(range(len(cs) - 1)))
        self.head = nn.Linear(cs[0], cfg.n_classes)

    def forward(self, x: SparseTensor) -> torch.Tensor:
        skips = [self.stem(x)]
        for stage in self.down:
            skips.append(stage(skips[-1]))
        y = skips.pop()
        for deconv, block in self.up:
            up = deconv(y)
            y = block(up.replace(torch.cat([up.feats, skips.pop().feats], dim=1)))
        return self.head(y.feats)

    def point_logits(self, clouds: Sequence[np.ndarray]) -> torch.Tensor:
        """(sum of points, n_classes) logits, every point its voxel's, clouds in order."""
        pts = [torch.as_tensor(np.asarray(c, np.float32)[:, :3]) for c in clouds]
        x, field = voxelize(pts, self.cfg.voxel_size, features=[point_features(p) for p in pts])
        return self(x)[field.inverse]


def in_range(xyz: np.ndarray, max_range: float) -> np.ndarray:
    return np.linalg.norm(np.asarray(xyz)[:, :3], axis=1) < max_range


def augment(xyz: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random rotation about z, a mirror in y (half the time) and a scale in 0.95-1.05."""
    a = rng.uniform(0, 2 * math.pi)
    c, s = math.cos(a), math.sin(a)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32)
    if rng.random() < 0.5:
        rot = rot @ np.diag([1, -1, 1]).astype(np.float32)
    return (xyz[:, :3] @ rot.T) * np.float32(rng.uniform(0.95, 1.05))


@dataclass
class Scan:
    """One labelled scan: points (N, 3) in its sensor frame and learning classes (N,) int64."""

    xyz: np.ndarray
    labels: np.ndarray


def train(scans: Sequence[Scan], cfg: SegNetConfig, seed: int,
          log: Callable[[str], None] | None = None) -> tuple[SegNet, dict]:
    """Train a fresh network on ``scans`` with the fixed recipe; returns it (eval mode) and a log of losses."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    data = [Scan(s.xyz[in_range(s.xyz, cfg.max_range), :3].astype(np.float32),
                 np.asarray(s.labels)[in_range(s.xyz, cfg.max_range)].astype(np.int64)) for s in scans]
    data = [s for s in data if (s.labels != IGNORE).any()]
    if not data:
        raise ValueError("no labelled point in the training scans")
    net = SegNet(cfg)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda k: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(k, cfg.steps) / cfg.steps)))
    loss_fn = nn.CrossEntropyLoss(ignore_index=IGNORE)
    net.train()
    losses = []
    t0 = time.perf_counter()
    order: list[int] = []
    for step in range(cfg.steps):
        batch = []
        for _ in range(min(cfg.batch, len(data))):
            if not order:
                order = list(rng.permutation(len(data)))
            batch.append(data[order.pop()])
        clouds = [augment(s.xyz, rng) if cfg.augment else s.xyz for s in batch]
        target = torch.as_tensor(np.concatenate([s.labels for s in batch]))
        logits = net.point_logits(clouds)
        loss = loss_fn(logits, target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if log is not None and (step + 1) % max(1, cfg.steps // 5) == 0:
            log(f"step {step + 1}/{cfg.steps} loss {np.mean(losses[-20:]):.3f} ({time.perf_counter() - t0:.0f} s)")
    net.eval()
    return net, {"losses": losses, "seconds": time.perf_counter() - t0}


@torch.no_grad()
def predict(net: SegNet, xyz: np.ndarray) -> np.ndarray:
    """Learning class per point of one scan (points beyond ``max_range`` get class 0)."""
    keep = in_range(xyz, net.cfg.max_range)
    out = np.zeros(len(xyz), np.int64)
    if keep.any():
        logits = net.point_logits([xyz[keep]])
        logits[:, IGNORE] = -torch.inf
        out[keep] = logits.argmax(1).numpy()
    return out


def confusion(net: SegNet, scans: Sequence[Scan], masks: Sequence[np.ndarray] | None = None) -> np.ndarray:
    """(C, C) counts, rows = true class, columns = predicted, over the points within range (and, with ``masks``,
    only the points each scan's mask keeps; the network still sees the whole scan)."""
    preds = [predict(net, s.xyz) for s in scans]
    return count_confusion(scans, preds, net.cfg.n_classes, net.cfg.max_range, masks)


def count_confusion(scans: Sequence[Scan], preds: Sequence[np.ndarray], n_classes: int, max_range: float,
                    masks: Sequence[np.ndarray] | None = None) -> np.ndarray:
    """:func:`confusion` from predictions made once (so that several masks of one test set share them)."""
    c = n_classes
    conf = np.zeros((c, c), np.int64)
    for k, (s, pred) in enumerate(zip(scans, preds, strict=True)):
        keep = in_range(s.xyz, max_range) & (s.labels != IGNORE)
        if masks is not None:
            keep &= masks[k]
        conf += np.bincount(s.labels[keep] * c + pred[keep], minlength=c * c).reshape(c, c)
    return conf


def iou_per_class(conf: np.ndarray) -> dict[int, float]:
    """IoU = TP / (TP + FP + FN) of every class present in the truth (rows with points), class 0 left out."""
    tp = np.diag(conf).astype(np.float64)
    fp = conf.sum(0) - tp
    fn = conf.sum(1) - tp
    return {k: float(tp[k] / (tp[k] + fp[k] + fn[k])) for k in range(1, len(conf)) if conf[k].sum() > 0}
