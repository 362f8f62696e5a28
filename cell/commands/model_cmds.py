"""`cell train` and `cell predict`: the DbP model from the operator's command line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from cell.errors import UserError


def _train_config(args):
    from model.config import ConfigError as ModelConfigError, TrainConfig
    from model.train import parse_overrides

    base = {}
    if args.config:
        from cell.config import load_config  # validates the whole cell config

        base = load_config(args.config).training.model_dump(mode="json")
    try:
        return TrainConfig.from_dict({**base, **parse_overrides(args.set)})
    except ModelConfigError as exc:
        raise UserError(str(exc), status=2) from None


def _train(args) -> int:
    from model.data import DataError
    from model.train import EXIT_CONFIG, EXIT_DATA, train

    for d in args.data:
        if not (Path(d) / "store.sqlite").is_file():
            raise UserError(f"{d}: not a dataset store (no store.sqlite)", status=EXIT_DATA)
    cfg = _train_config(args)
    if args.nproc > 1:  # one process per device (or CPU share) under torchrun, DistributedDataParallel
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={args.nproc}",
               "-m", "model.train", "--data", *args.data]
        cmd += [x for k, v in cfg.to_dict().items() for x in ("--set", f"{k}={json.dumps(v)}")]
        cmd += ["--out", args.out] if args.out else []
        cmd += ["--registry"] if args.registry else []
        cmd += ["--promote", args.promote] + (["--no-resume"] if args.no_resume else [])
        return subprocess.call(cmd, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        res = train(args.data, cfg, args.out, True if args.registry else None, args.promote,
                    resume=not args.no_resume)
    except DataError as exc:
        raise UserError(str(exc), status=EXIT_DATA) from None
    except ValueError as exc:  # e.g. an unusable pretrained weights file
        raise UserError(str(exc), status=EXIT_CONFIG) from None
    m = res.get("metrics", {})
    print(f"model: {res.get('model')}")
    if m.get("test_n"):
        print(f"test: RMSE {m['test_rmse_mm']:.1f} mm, MAE {m['test_mae_mm']:.1f} mm over {m['test_n']} picks; "
              f"raw sensor RMSE {m['sensor_rmse_mm']:.1f} mm on the same picks")
    else:
        print("test: no test-split pokes yet (one episode in ten is held out)")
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
    from cell.store import Store, StoreError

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


def _save_images(out: Path, rgb, depth, z, v, rec=None) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import colormaps

    finite = np.concatenate([z[np.isfinite(z)].ravel(), depth[np.isfinite(depth)].ravel()])
    lo, hi = np.percentile(finite, [1, 99]) if finite.size else (0.0, 1.0)
    std_mm = np.sqrt(v) * 1000.0

    def colour(a, cmap, vmin, vmax):
        t = np.clip((a - vmin) / max(vmax - vmin, 1e-9), 0, 1)
        img = colormaps[cmap](np.nan_to_num(t))[..., :3]
        img[~np.isfinite(a)] = 0.0
        return (img * 255).astype(np.uint8)

    dep = colour(z, "turbo", lo, hi)
    unc = colour(std_mm, "magma", 0.0, float(np.percentile(std_mm, 99)))
    overlay = (0.5 * rgb + 0.5 * dep).astype(np.uint8)
    paths = [out / "depth.png", out / "uncertainty.png", out / "overlay.png"]
    for p, img in zip(paths, (dep, unc, overlay)):
        plt.imsave(p, img)
    fig, ax = plt.subplots(1, 5, figsize=(17, 3.6))
    panels = [(rgb, None, "RGB"), (depth, "turbo", "sensor depth (m)"), (z, "turbo", "Z_hat (m)"),
              (std_mm, "magma", "sqrt(V_hat) (mm)"), (overlay, None, "overlay")]
    for a, (img, cmap, title) in zip(ax, panels):
        kw = {} if cmap is None else dict(cmap=cmap, vmin=lo if cmap == "turbo" else 0, vmax=hi if cmap == "turbo" else None)
        im = a.imshow(img, **kw)
        if cmap:
            fig.colorbar(im, ax=a, fraction=0.046)
        a.set_title(title)
        a.axis("off")
        if rec is not None and rec.g_u is not None:
            a.plot([rec.g_u], [rec.g_v], "w+", ms=10, mew=2)
    fig.tight_layout()
    fig.savefig(out / "panel.png", dpi=100)
    plt.close(fig)
    return paths + [out / "panel.png"]


def _predict(args) -> int:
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
    pngs = _save_images(out, rgb, depth if depth is not None else np.full(z.shape, np.nan, np.float32), z, v, rec)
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
    p = sub.add_parser("train", help="train the DbP model on a store (or several) and register it")
    p.add_argument("--data", nargs="+", required=True, metavar="DIR", help="dataset store(s)")
    p.add_argument("--config", help="cell config whose training: section to use (default: built-in defaults)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a training setting, e.g. epochs=5")
    p.add_argument("--out", help="work directory (default DATA/training/current)")
    p.add_argument("--no-registry", dest="registry", action="store_false",
                   help="do not add the model to DATA/registry")
    p.add_argument("--promote", choices=("if_better", "always", "never"), default="if_better")
    p.add_argument("--no-resume", action="store_true", help="ignore an unfinished checkpoint")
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
