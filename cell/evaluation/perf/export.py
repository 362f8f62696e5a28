"""`cell data export`: export rate (pokes/s) and size on disk against the store's, and peak memory as the store grows.

Run: python bench/export.py [--pokes 300] [--big 20000] [--work DIR]
Synthetic stores are written with the store's own writer (`store.Store.append`) on tmpfs where there is one
(their fsyncs are not what is measured): `--pokes` at 128 x 128 and at 640 x 480, each exported in both formats;
then `--big` pokes at 32 x 32 and a tenth of them, each exported in a fresh process whose peak RSS is printed:
memory that stays flat while the store grows tenfold is what streaming means here.
"""
import argparse
import importlib
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

from model.export import export
from model.synthetic import synthetic_records
from store import Store


def du(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


def make_store(path: Path, n: int, width: int, height: int, scenes: int = 20, per_episode: int = 50) -> Path:
    """`n` pokes of `scenes` distinct synthetic scenes (rendering is not what is measured), episodes of `per_episode`."""
    recs = list(synthetic_records(min(n, scenes), width=width, height=height, pokes_per_episode=per_episode, seed=1))
    with Store.open(path, cell_id="bench") as s:
        for i in range(n):
            meta, rgb, depth, _, _ = recs[i % len(recs)]
            k = i // len(recs)  # shifted, so that no two frames are alike (Parquet would store repeats once)
            s.append({**meta, "uid": uuid.uuid4().hex, "episode": i // per_episode}, np.roll(rgb, k, axis=1),
                     np.roll(depth, k, axis=1))
    return path


def worker(src: str, out: str, fmt: str) -> None:
    res = export(src, out, fmt)
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(res))


def export_in_process(src: Path, out: Path, fmt: str) -> dict:
    cmd = [sys.executable, __file__, "--worker", str(src), str(out), fmt]
    done = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> int:
    np.seterr(all="ignore")  # for the whole run, as when it stood in the script's __main__ block
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pokes", type=int, default=300, help="pokes per store for the rates (default 300)")
    ap.add_argument("--big", type=int, default=20000, help="pokes of the memory test's large store (default 20000; 0: none)")
    ap.add_argument("--work", help="scratch folder (default: a temporary one on /dev/shm where there is one)")
    ap.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(*args.worker)
        return 0
    for name in ("cv2", "pandas", "pyarrow.parquet", "PIL.Image"):  # before timing: a first export pays for them
        importlib.import_module(name)
    base = Path(args.work) if args.work else Path(tempfile.mkdtemp(dir="/dev/shm" if Path("/dev/shm").is_dir() else None))
    try:
        print(f"{'size':>9} {'format':>8} {'pokes':>6} {'pokes/s':>8} {'MB':>8} {'store MB':>9} {'ratio':>6}")
        for w, h in ((128, 128), (640, 480)):
            src = make_store(base / f"store_{w}x{h}", args.pokes, w, h)
            store_mb = du(src) / 1e6
            for fmt in ("lerobot", "parquet"):
                t0 = time.monotonic()
                res = export(src, base / f"{fmt}_{w}x{h}", fmt)
                rate = res["frames"] / (time.monotonic() - t0)
                print(f"{w}x{h:<5} {fmt:>8} {res['frames']:>6} {rate:>8.1f} {res['bytes'] / 1e6:>8.1f} {store_mb:>9.1f} "
                      f"{res['bytes'] / 1e6 / store_mb:>6.2f}")
            shutil.rmtree(src)
        if args.big:
            print("\npeak RSS of an export in a fresh process (32x32 px), as the store grows 10x:")
        for n in (args.big // 10, args.big) if args.big else ():
            src = make_store(base / f"store_{n}", n, 32, 32, per_episode=100)
            for fmt in ("lerobot", "parquet"):
                res = export_in_process(src, base / f"{fmt}_{n}", fmt)
                print(f"  {n:>6} pokes {fmt:>8}: peak RSS {res['peak_rss_mb']:.0f} MB, "
                      f"{res['frames'] / res['seconds']:.0f} pokes/s, {res['bytes'] / 1e6:.1f} MB (store {du(src) / 1e6:.1f} MB)")
                shutil.rmtree(base / f"{fmt}_{n}")
            shutil.rmtree(src)
    finally:
        if not args.work:
            shutil.rmtree(base, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
