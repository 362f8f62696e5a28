"""Train the DbP network on stores' train splits, evaluate on their test splits, register the result.

    python -m model.train --data DIR [DIR ...] [--config FILE] [--out DIR] [--registry [DIR]]
    torchrun --nproc-per-node N -m model.train --data DIR ...        (DistributedDataParallel)

One run: read the usable pokes (ids up to each store's current maximum, fixed for the run), train for
`epochs` with the configured loss, evaluate at the test grasp pixels every `eval_every` epochs (RMSE/MAE
in mm, and the raw sensor's on the same pixels), write `OUT/checkpoint.pt` after every epoch (a rerun with
the same settings resumes it), `OUT/metrics.jsonl` (one JSON object per epoch), `OUT/model.pt`, and
`OUT/status.json`. With `--registry`, the model becomes a registry version, promoted if it beats the
current one. OUT defaults to `DATA/training/current`.

Exit status: 0 trained, 1 failed (see the log), 2 bad settings, 3 unusable data (too few pokes, unreadable
store). The last line on stdout is a JSON summary with the same `status`/`exit_code`.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import json
import math
import os
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DistributedSampler

from model.config import ConfigError, TrainConfig, load_train_config
from model.data import DataError, PokeDataset, TensorSet, augment, loader
from model.io import atomic_torch_save, atomic_write_json, save_model
from model.losses import dbp_loss, gather_at
from model.metrics import predict_points, summarise
from model.network import build_network, count_parameters
from model.parent_watch import watch_parent
from model.registry import Registry

EXIT_OK, EXIT_FAILED, EXIT_CONFIG, EXIT_DATA = 0, 1, 2, 3
# Settings that change what is learnt: a checkpoint resumes only if these match.
_IDENTITY_SKIP = {"retrain_every", "enabled", "retrain_threads", "retrain_nice", "device", "num_workers", "cache",
                  "cache_max_mb", "eval_every"}


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    owns_group: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self):
        if self.world > 1:
            dist.barrier()


def resolve_device(pref: str, local_rank: int = 0) -> torch.device:
    if pref == "auto":
        pref = "cuda" if torch.cuda.is_available() else "cpu"
    if pref.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"training.device: {pref!r} requested but this machine has no CUDA device")
    if pref == "cuda":
        return torch.device("cuda", local_rank)
    return torch.device(pref)


def init_distributed(pref: str) -> Dist:
    """Read torchrun's environment; start the process group (nccl on GPUs, gloo on CPUs) if needed."""
    world, rank = int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("RANK", 0))
    local = int(os.environ.get("LOCAL_RANK", 0))
    device = resolve_device(pref, local)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    owns = False
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        owns = True
    if world > 1 and device.type == "cpu":  # share the cores among the local processes
        local_world = int(os.environ.get("LOCAL_WORLD_SIZE", world))
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // local_world))
    return Dist(rank, world, local, device, owns)


class Progress:
    """One self-rewriting line on a terminal, else a log line every `every_s` and at each epoch's end."""

    def __init__(self, total_steps: int, done_steps: int, enabled: bool, every_s: float = 10.0, stream=None):
        self.total, self.done, self.enabled = total_steps, done_steps, enabled
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.every = 0.25 if self.tty else every_s
        self.t0 = self.last = time.monotonic()
        self.start_done, self.samples = done_steps, 0

    def rate(self) -> float:
        return self.samples / max(time.monotonic() - self.t0, 1e-9)

    def update(self, steps: int, samples: int, text, force: bool = False) -> None:
        """`text`: a string or a function giving one (called only when a line is printed)."""
        self.done += steps
        self.samples += samples
        now = time.monotonic()
        if not self.enabled or (not force and now - self.last < self.every):
            return
        self.last = now
        spent = now - self.t0
        per_step = spent / max(self.done - self.start_done, 1)
        eta = per_step * (self.total - self.done)
        frac = self.done / max(self.total, 1)
        bar = "#" * int(20 * frac) + "." * (20 - int(20 * frac))
        text = text() if callable(text) else text
        line = f"train [{bar}] {100 * frac:3.0f}% {text} {self.rate():.0f} samples/s ETA {_hms(eta)}"
        if self.tty:
            self.stream.write("\r\033[K" + line + ("\n" if force else ""))  # epoch lines stay
        else:
            self.stream.write(line + "\n")
        self.stream.flush()


def _hms(s: float) -> str:
    s = int(max(s, 0))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def _schedule(total_steps: int):
    """Linear warm-up over 5 % of the steps, then cosine decay to 5 % of the peak rate."""
    warm = max(1, int(0.05 * total_steps))

    def f(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        t = (step - warm) / max(1, total_steps - warm)
        return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(t, 1.0)))
    return f


@contextlib.contextmanager
def _out_lock(out: Path, enabled: bool):
    if not enabled:
        yield
        return
    out.mkdir(parents=True, exist_ok=True)
    with open(out / ".lock", "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RuntimeError(f"another training run is using {out}") from None
        yield


def _identity(cfg: TrainConfig, roots: list[str]) -> dict:
    d = {k: v for k, v in cfg.to_dict().items() if k not in _IDENTITY_SKIP}
    d["data"] = roots
    return d


def _load_checkpoint(path: Path, identity: dict, log) -> dict | None:
    if not path.is_file():
        return None
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        log(f"checkpoint {path} unreadable ({exc}); starting afresh")
        return None
    if ck.get("finished"):
        return None
    if ck.get("identity") != identity:
        log(f"checkpoint {path} is for other settings or data; starting afresh")
        return None
    return ck


def train(data, cfg: TrainConfig = TrainConfig(), out: str | Path | None = None, registry=None,
          promote: str = "if_better", resume: bool = True, progress: bool = True, log=None,
          stop_after_epochs: int | None = None, on_finish=None) -> dict:
    """Train and evaluate; see the module doc. `registry`: None (don't register), True (the first
    store's `registry/`) or a directory. `stop_after_epochs` ends the run early, as an interruption would
    (tests of resuming). `on_finish(net)` is called on every rank with the final network. Returns the
    summary (also in OUT/status.json); rank 0's is the complete one."""
    roots = [str(Path(d)) for d in ([data] if isinstance(data, (str, Path)) else data)]
    dd = init_distributed(cfg.device)
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    say = log if dd.main else (lambda msg: None)
    out = Path(out) if out is not None else Path(roots[0]) / "training" / "current"
    try:
        with _out_lock(out, dd.main):
            return _train(roots, cfg, out, registry, promote, resume, progress, say, stop_after_epochs, dd,
                          on_finish)
    finally:
        if dd.owns_group:
            dist.destroy_process_group()


def _train(roots, cfg, out, registry, promote, resume, progress, say, stop_after, dd: Dist, on_finish) -> dict:
    device = dd.device
    identity = _identity(cfg, roots)
    ck = _load_checkpoint(out / "checkpoint.pt", identity, say) if resume else None
    max_ids = ck["max_ids"] if ck else None
    train_ds = PokeDataset(roots, "train", cfg.image_size, max_ids, cfg.exclude_reasons)
    max_ids = train_ds.max_ids
    test_ds = PokeDataset(roots, "test", cfg.image_size, max_ids, cfg.exclude_reasons, size=train_ds.size)
    if len(train_ds) < cfg.min_train:
        raise DataError(f"{', '.join(roots)}: {len(train_ds)} usable train-split pokes, need at least "
                        f"{cfg.min_train} (training.min_train)")
    size = train_ds.size
    depth_ref = float(sum(r["z_cam"] for r in train_ds.records) / len(train_ds))
    torch.manual_seed(cfg.seed)
    net = build_network(cfg.backbone, cfg.use_depth, cfg.depth_scale, depth_ref,
                        None if ck else cfg.pretrained, cfg.input_skip).to(device)
    snaps = [s.to_dict() for s in train_ds.snapshots()]
    for s, t in zip(snaps, test_ds.snapshots()):
        s.update(test=t.records, records=s["records"] + t.records)
    nbytes = (len(train_ds) + len(test_ds)) * size[0] * size[1] * 7
    cached = cfg.cache == "always" or (cfg.cache == "auto" and nbytes <= cfg.cache_max_mb * 2**20)
    say(f"data: {len(train_ds)} train / {len(test_ds)} test pokes from {len(roots)} store(s) "
        f"(max ids {list(max_ids.values())}); {size[1]}x{size[0]} px; "
        f"{'in memory (%.1f MB)' % (nbytes / 2**20) if cached else 'streamed from disk'}; device {device}; "
        f"world {dd.world}; backbone {cfg.backbone} ({count_parameters(net) / 1e6:.2f}M params); loss {cfg.loss}")

    sampler = DistributedSampler(train_ds, num_replicas=dd.world, rank=dd.rank, shuffle=True, seed=cfg.seed)
    per_rank = len(sampler)
    drop_last = per_rank > cfg.batch_size
    steps_per_epoch = per_rank // cfg.batch_size if drop_last else math.ceil(per_rank / cfg.batch_size)
    total_steps = steps_per_epoch * cfg.epochs
    if cached:
        train_set = TensorSet.from_dataset(train_ds, cfg.num_workers).to(device)
        test_set = TensorSet.from_dataset(test_ds, cfg.num_workers).to(device) if dd.main and len(test_ds) else None
        train_loader = None
    else:
        train_loader = loader(train_ds, cfg.batch_size, num_workers=cfg.num_workers, sampler=sampler,
                              drop_last=drop_last)
        test_set = None

    opt = adamw(net, cfg)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _schedule(total_steps))
    start_epoch, step, history = 0, 0, []
    if ck:
        net.load_state_dict(ck["net"])
        opt.load_state_dict(ck["opt"])
        sched.load_state_dict(ck["sched"])
        start_epoch, step, history = ck["epoch"], ck["step"], json.loads(ck["history"])
        say(f"resuming {out / 'checkpoint.pt'} after epoch {start_epoch}")
    model = DistributedDataParallel(net) if dd.world > 1 else net
    if dd.main:
        out.mkdir(parents=True, exist_ok=True)
        if not ck:
            (out / "metrics.jsonl").unlink(missing_ok=True)
    prog = Progress(total_steps, step, progress and dd.main)
    metrics: dict = {}
    epoch = start_epoch
    for epoch in range(start_epoch, cfg.epochs):
        if stop_after is not None and epoch - start_epoch >= stop_after:
            break
        sampler.set_epoch(epoch)
        gen = torch.Generator().manual_seed(cfg.seed * 7919 + epoch * 101 + dd.rank)
        if cached:
            batches = train_set.batches(torch.tensor(list(iter(sampler))), cfg.batch_size, drop_last)
        else:
            batches = train_loader
        t0, n_seen, loss_sum = time.monotonic(), 0, torch.zeros((), device=device)
        model.train()
        warm = cfg.loss == "lldbp" and epoch < cfg.warmup_epochs
        for b in batches:
            loss = train_step(model, opt, sched, b, cfg, device, gen, warm)
            step += 1
            loss_sum += loss.detach()
            n_seen += len(b["z"])
            prog.update(1, len(b["z"]) * dd.world, lambda: f"epoch {epoch + 1}/{cfg.epochs} loss {loss.item():.4f}")
        n_steps = max(1, math.ceil(n_seen / cfg.batch_size))
        row = {"event": "epoch", "epoch": epoch + 1, "step": step, "train_loss": float(loss_sum) / n_steps,
               "lr": sched.get_last_lr()[0], "samples_per_s": n_seen * dd.world / (time.monotonic() - t0),
               "time": time.time()}
        last = epoch + 1 == cfg.epochs
        if dd.main and ((epoch + 1) % cfg.eval_every == 0 or last):
            metrics = _evaluate(net, test_set, test_ds, cfg, device)
            row.update(metrics)
        history.append(row)
        if dd.main:
            with open(out / "metrics.jsonl", "a") as f:
                f.write(json.dumps(row) + "\n")
            prog.update(0, 0, _epoch_text(row, cfg), force=True)
            atomic_torch_save(out / "checkpoint.pt", {
                "identity": identity, "max_ids": max_ids, "epoch": epoch + 1, "step": step,
                "net": net.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                "history": json.dumps(history), "finished": last})
        dd.barrier()
    finished = bool(history) and history[-1]["epoch"] == cfg.epochs
    _sync_buffers(net, dd)  # BatchNorm statistics: every rank ends with rank 0's
    if on_finish is not None:
        on_finish(net)
    result = {"status": "trained" if finished else "interrupted", "exit_code": EXIT_OK, "out": str(out),
              "epochs_done": history[-1]["epoch"] if history else start_epoch, "data": snaps}
    if not dd.main:
        return result
    if finished and not metrics:
        metrics = _evaluate(net, test_set, test_ds, cfg, device)
    metrics = {**metrics, "train_n": len(train_ds), "train_loss": history[-1]["train_loss"] if history else None}
    result["metrics"] = metrics
    if finished:
        info = {"config": cfg.to_dict(), "metrics": metrics, "data": snaps, "epochs": cfg.epochs}
        save_model(out / "model.pt", net, size, info)
        result["model"] = str(out / "model.pt")
        if registry:
            reg = Registry(roots[0] if registry is True else registry)
            meta = reg.register(out / "model.pt", cfg.to_dict(), metrics, snaps, promote=promote)
            result.update(version=meta["version"], promoted=meta["promoted"], reason=meta["reason"],
                          registry=str(reg.root))
            say(f"registry: {meta['version']} {'promoted' if meta['promoted'] else 'kept'}: {meta['reason']}")
    atomic_write_json(out / "status.json", result)
    return result


def train_step(model, opt, sched, batch: dict, cfg: TrainConfig, device, gen: torch.Generator,
               warm: bool = False) -> torch.Tensor:
    """One optimisation step on a batch (dict from `model.data`); returns the loss (not synchronised)."""
    b = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
    if cfg.augment:
        b = augment(b, gen, flips=True, jitter=cfg.jitter)
    with torch.autocast("cuda", dtype=torch.bfloat16, enabled=cfg.amp and torch.device(device).type == "cuda"):
        zh, vh = model(b["rgb"], b["depth"])
    zg, vg = gather_at(zh, b["g"])[:, 0], gather_at(vh, b["g"])[:, 0]
    loss = dbp_loss(cfg.loss, zg, vg, b["z"], b["y"], cfg.depth_scale, cfg.lambda_pos, cfg.lambda_neg,
                    cfg.lambda_v, cfg.nll_beta, warm)
    if warm:
        loss = loss + 0.0 * vg.sum()  # keep the variance head in the graph (DDP expects every param)
    return optimise(model, opt, sched, loss, cfg.grad_clip)


def adamw(net: torch.nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """The optimiser of every training here; foreach kernels cut its CPU step time (~12 % of a small step)."""
    return torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, foreach=True)


def optimise(model, opt, sched, loss: torch.Tensor, grad_clip: float) -> torch.Tensor:
    """Backward, optional gradient clipping, optimiser and schedule step; returns the detached loss."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    if grad_clip:
        torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    opt.step()
    sched.step()
    return loss.detach()


def _epoch_text(row: dict, cfg: TrainConfig) -> str:
    text = f"epoch {row['epoch']}/{cfg.epochs} loss {row['train_loss']:.4f}"
    if row.get("test_rmse_mm") is not None:
        text += f" | test RMSE {row['test_rmse_mm']:.1f} mm (sensor {_fmt(row.get('sensor_rmse_mm'))} mm, n={row['test_n']})"
    return text


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.1f}"


def _evaluate(net, test_set, test_ds, cfg: TrainConfig, device) -> dict:
    if not len(test_ds):
        return summarise({k: torch.zeros(0).numpy() for k in ("z_hat", "v_hat", "z", "sensor", "gt")})
    batches = (test_set.batches(torch.arange(len(test_set)), 64) if test_set is not None
               else loader(test_ds, 64, num_workers=cfg.num_workers))
    return summarise(predict_points(net, batches, device))


def _sync_buffers(net: torch.nn.Module, dd: Dist) -> None:
    if dd.world > 1:
        for buf in net.buffers():
            dist.broadcast(buf, 0)


# ---------------------------------------------------------------------------------------------- CLI
def parse_overrides(items: list[str] | None) -> dict:
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m model.train", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", nargs="+", required=True, metavar="DIR", help="dataset store(s) to train on")
    p.add_argument("--config", help="cell config (its training: section) or a training-only YAML/JSON")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a training setting")
    p.add_argument("--out", help="work directory (default DATA/training/current)")
    p.add_argument("--registry", nargs="?", const=True, default=None, metavar="DIR",
                   help="register the model (default registry: the first store's registry/)")
    p.add_argument("--promote", choices=("if_better", "always", "never"), default="if_better")
    p.add_argument("--no-resume", action="store_true", help="ignore an unfinished checkpoint in OUT")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    watch_parent()  # started by the cell daemon: end with it
    main_rank = int(os.environ.get("RANK", 0)) == 0
    summary: dict = {}
    try:
        cfg = load_train_config(args.config, parse_overrides(args.set))
        summary = train(args.data, cfg, args.out, args.registry, args.promote, not args.no_resume,
                        not args.quiet)
    except ConfigError as exc:
        summary = {"status": "error", "exit_code": EXIT_CONFIG, "message": str(exc)}
    except DataError as exc:
        summary = {"status": "error", "exit_code": EXIT_DATA, "message": str(exc)}
    except Exception as exc:  # noqa: BLE001 (the daemon needs a status, whatever went wrong)
        traceback.print_exc()
        summary = {"status": "error", "exit_code": EXIT_FAILED, "message": f"{type(exc).__name__}: {exc}"}
    if summary.get("status") == "error":
        print(f"model.train: {summary['message']}", file=sys.stderr)
        out = Path(args.out) if args.out else Path(args.data[0]) / "training" / "current"
        if main_rank and (args.out or Path(args.data[0]).is_dir()):
            with contextlib.suppress(OSError):
                atomic_write_json(out / "status.json", summary)
    if main_rank:
        print(json.dumps({k: summary.get(k) for k in ("status", "exit_code", "message", "version", "promoted",
                                                      "reason", "model", "metrics") if k in summary}))
    return int(summary.get("exit_code", EXIT_FAILED))


if __name__ == "__main__":
    sys.exit(main())
