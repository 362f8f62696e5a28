"""The paper's autoencoder baseline: the DbP architecture trained without pokes, by an L2 loss that
reconstructs the sensor depth D at every valid pixel. It learns what the sensor would say (denoised,
holes filled) but never what the surface really is, which is the point of the comparison."""

from __future__ import annotations

import time

import torch

from model.config import TrainConfig
from model.data import PokeDataset, TensorSet, augment
from model.network import build_network
from model.train import adamw, optimise


def reconstruction_loss(z_hat: torch.Tensor, depth: torch.Tensor, scale: float) -> torch.Tensor:
    """Mean squared error over the valid pixels of `depth`, in units of `scale` (NaN/0 = hole)."""
    valid = torch.isfinite(depth) & (depth > 0)
    err = torch.where(valid, (z_hat - torch.nan_to_num(depth)) / scale, 0.0)
    return (err ** 2).sum() / valid.sum().clamp(min=1)


def train_autoencoder(train: TensorSet, depth_ref: float, cfg: TrainConfig, log=print) -> torch.nn.Module:
    torch.manual_seed(cfg.seed)
    net = build_network(cfg.backbone, True, cfg.depth_scale, depth_ref, cfg.pretrained, cfg.input_skip)
    opt = adamw(net, cfg)
    steps = cfg.epochs * max(1, len(train) // cfg.batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=steps, pct_start=0.1)
    gen = torch.Generator().manual_seed(cfg.seed)
    net.train()
    t0, step = time.monotonic(), 0
    for epoch in range(cfg.epochs):
        order = torch.randperm(len(train), generator=gen)
        total = 0.0
        for b in train.batches(order, cfg.batch_size, drop_last=len(train) > cfg.batch_size):
            if step >= steps:
                break
            b = augment(b, gen, flips=cfg.augment, jitter=cfg.jitter if cfg.augment else 0.0)
            z_hat, _ = net(b["rgb"], b["depth"])
            loss = optimise(net, opt, sched, reconstruction_loss(z_hat, b["depth"], cfg.depth_scale), cfg.grad_clip)
            step += 1
            total += loss.item()
        log(f"autoencoder epoch {epoch + 1}/{cfg.epochs} loss {total / max(1, len(train) // cfg.batch_size):.4f} "
            f"({time.monotonic() - t0:.0f} s)")
    net.eval()
    return net


def dataset_tensors(root, split: str, cfg: TrainConfig, size=None) -> tuple[PokeDataset, TensorSet]:
    ds = PokeDataset(root, split, cfg.image_size, exclude_reasons=cfg.exclude_reasons, size=size)
    return ds, TensorSet.from_dataset(ds, cfg.num_workers)
