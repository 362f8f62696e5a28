"""`cell train` and `cell predict`: the DbP model from the operator's command line."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from cell.errors import UserError


def _train_config(args):
    """The cell's `--config` is a whole cell config, validated as `cell run` would; its `training:`
    section, with the `--set` overrides, is what model.train gets."""
    from model.config import ConfigError as ModelConfigError
    from model.config import TrainConfig
    from settings.yaml_read import parse_set

    base = {}
    if args.config:
        from cell.config import load_config  # validates the whole cell config

        base = load_config(args.config).training.to_dict()
    try:
        return TrainConfig.from_dict({**base, **parse_set(args.set)})
    except ModelConfigError as exc:
        raise UserError(str(exc), status=2) from None


def _mm(x) -> str:
    return "-" if x is None else f"{x:.1f}"


def _train(args) -> int:
    from model.data import DataError
    from model.export import export_format
    from model.train import EXIT_CONFIG, EXIT_DATA, run
    from model.train_args import command_line

    for d in args.data:  # a store, or an export of one (`cell data export`): training reads both alike
        if not (Path(d) / "store.sqlite").is_file() and not export_format(d):
            raise UserError(f"{d}: not a dataset store (no store.sqlite) nor an export of one (no export.json)",
                            status=EXIT_DATA)
    cfg = _train_config(args)
    if args.nproc > 1:  # one process per device (or CPU share) under torchrun, DistributedDataParallel
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={args.nproc}",
               "-m", "model.train", *command_line(args, cfg)]
        return subprocess.call(cmd, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        res = run(args, cfg)
    except DataError as exc:
        raise UserError(str(exc), status=EXIT_DATA) from None
    except ValueError as exc:  # e.g. an unusable pretrained weights file
        raise UserError(str(exc), status=EXIT_CONFIG) from None
    m = res.get("metrics", {})
    print(f"model: {res.get('model')}")
    for split, sensor, none in (("val", "val_sensor", "no validation pokes (too few train pokes)"),
                                ("test", "sensor", "no test-split pokes yet (one episode in ten is held out)")):
        if not m.get(f"{split}_n"):
            print(f"{split}: {none}")
            continue
        how = f" (split by {m.get('val_by')}; promotion compares this)" if split == "val" else " (report only)"
        print(f"{split}: RMSE {m[f'{split}_rmse_mm']:.1f} mm, MAE {m[f'{split}_mae_mm']:.1f} mm over "
              f"{m[f'{split}_n']} picks; raw sensor RMSE {_mm(m.get(f'{sensor}_rmse_mm'))} mm on the same picks{how}")
    if "version" in res:
        print(f"registry: {res['version']} {'promoted' if res['promoted'] else 'not promoted'} ({res['reason']})")
    return 0


# ---------------------------------------------------------------------------------------- predict
def _read_rgb(path: str) -> np.ndarray:
    import cv2

    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise UserError(f"{path}: cannot read as an image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _read_depth(path: str, units: float) -> np.ndarray:
    if path.endswith(".npy"):
        d = np.load(path)
    else:
        import cv2

        d = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        if d is None:
            raise UserError(f"{path}: cannot read as a depth image")
        d = d.astype(np.float32) * units  # 16-bit PNG in sensor units (default 1 mm)
    if d.ndim != 2:
        raise UserError(f"{path}: depth must be a single-channel (H, W) image, got shape {d.shape}")
    d = d.astype(np.float32)
    d[~(d > 0)] = np.nan
    return d


def _read_record(data: str, key: str):
    from store import Store, StoreError

    try:
        store = Store.open(data, readonly=True)
    except StoreError as exc:
        raise UserError(str(exc)) from None
    with store:
        for rec in store.records():
            if rec.uid == key or str(rec.id) == key:
                arr = rec.arrays()
                return arr["rgb"], arr["depth"], rec
    raise UserError(f"{data}: no record with uid or id {key!r}")


def _predict(args) -> int:
    from cell.evaluation.report import prediction_images
    from model.inference import NoModel, Predictor

    if args.record:
        if not args.data:
            raise UserError("--record needs --data DIR (the store holding it)")
        rgb, depth, rec = _read_record(args.data, args.record)
    elif args.rgb:
        rgb, rec = _read_rgb(args.rgb), None
        depth = _read_depth(args.depth, args.depth_units) if args.depth else None
        if depth is not None and depth.shape != rgb.shape[:2]:
            raise UserError(f"--depth is {depth.shape[1]}x{depth.shape[0]}, --rgb is {rgb.shape[1]}x{rgb.shape[0]}")
    else:
        raise UserError("give --rgb FILE [--depth FILE] or --data DIR --record UID")
    source = args.model or args.data
    if not source:
        raise UserError("give --model (a model file, registry or data directory) or --data DIR")
    try:
        pred = Predictor.load(source, device=args.device)
    except (NoModel, ValueError) as exc:
        raise UserError(str(exc)) from None
    if pred.use_depth and depth is None:
        raise UserError(f"{pred.path} is an RGB-D model: give --depth too")
    z, v = pred.predict(rgb, depth if pred.use_depth else None)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    np.save(out / "depth.npy", z)
    np.save(out / "variance.npy", v)
    g = (rec.g_u, rec.g_v) if rec is not None and rec.g_u is not None else None
    pngs = prediction_images(out, rgb, depth if depth is not None else np.full(z.shape, np.nan, np.float32), z, v, g)
    print(f"model {pred.path}: depth {np.nanmin(z):.3f}..{np.nanmax(z):.3f} m, "
          f"median std {np.median(np.sqrt(v)) * 1000:.1f} mm")
    if rec is not None and rec.z_cam is not None:
        r, c = int(round(rec.g_v)), int(round(rec.g_u))
        sensor = depth[r, c] if np.isfinite(depth[r, c]) else float("nan")
        print(f"at g=({rec.g_u:.1f}, {rec.g_v:.1f}): label {rec.z_cam:.4f} m, model {z[r, c]:.4f} m "
              f"(std {np.sqrt(v[r, c]) * 1000:.1f} mm), sensor {sensor:.4f} m")
    print(f"wrote {out / 'depth.npy'}, {out / 'variance.npy'}, " + ", ".join(str(p) for p in pngs))
    return 0


def register(sub) -> None:
    from model.train_args import add_arguments  # `cell train` is model.train's command line, plus --nproc

    p = sub.add_parser("train", help="train the DbP model on a store (or several, or exports of them) and register it")
    add_arguments(p, config_help="cell config whose training: section to use, validated whole "
                                 "(default: built-in defaults)")
    p.add_argument("--nproc", type=int, default=1, help="processes (DistributedDataParallel via torchrun)")
    p.set_defaults(func=_train)
    p = sub.add_parser("predict", help="run a model on one frame and write depth, uncertainty and overlay images")
    p.add_argument("--model", help="model file, registry, or data directory (its promoted model)")
    p.add_argument("--rgb", help="RGB image (PNG/JPEG)")
    p.add_argument("--depth", help="depth: .npy in metres, or a 16-bit PNG in --depth-units")
    p.add_argument("--depth-units", type=float, default=0.001, help="metres per PNG depth unit (default 0.001)")
    p.add_argument("--data", help="a store to read --record from (also the default --model)")
    p.add_argument("--record", help="uid or id of a record in --data")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--device", default="auto")
    p.set_defaults(func=_predict)
