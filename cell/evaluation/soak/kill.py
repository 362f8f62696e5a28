"""Kill -9 soak: the collection daemon killed at random instants, some of them during a retrain.

Each round starts `cell run` on one store (instant drivers, retraining every few records with the real
trainer), waits a random time (or until a retrain is running, then a random time), notes which records a
reader sees committed, and kills the daemon with SIGKILL. Then it checks what a kill must never cost:
- records lost: committed records (seen by the reader just before the kill) missing afterwards, or later;
- stale trainers: a trainer still alive 5 s after its daemon died;
- verify failures: `cell data verify` not exiting 0.
Prints those counts; all but kills must be 0 (the exit code says so).

With --recover-kills N it then damages the store's database N times (deleted, emptied or overwritten),
starts `cell data recover`, kills it with SIGKILL at a random instant of its rebuild, and checks what that
must never cost:
- recover_disagreements: `verify` passing while a committed record is missing or the recover unfinished,
  or failing when the store is whole (verify must agree with the checkpoint after every kill);
- recover_hidden: a `cell run` after the kill that moved a committed record's frame to quarantine/;
- recover_failures: the recover run again to its end not exiting 0, or `verify` failing after it;
- records lost, as above, over both kinds of round.

`--reset-kills N` adds N rounds killed while a bin reset awaits the operator: `cell reset-bins` over the control
socket, SIGKILL once the daemon awaits it, a restart, then checks that the restarted daemon awaits it again and
pokes nothing until `confirm-reset` (resets_forgotten, pokes_before_confirm), and that it picks after the confirm.
Run: python3 bench/soak_kill.py [--kills 100] [--recover-kills 0] [--reset-kills 0] [--seed 0] [--data DIR]
"""

from __future__ import annotations

import argparse
import copy
import os
import random
import signal
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from cell.control import ControlError, request
from cell.evaluation import ROOT
from model.parent_watch import alive
from store import DB_NAME, QUARANTINE, RECOVERING_NAME, StoreError, StoreReader


def soak_config(data: Path, retrain_every: int) -> dict:
    d = copy.deepcopy(yaml.safe_load((ROOT / "config" / "sim.yaml").read_text()))
    for section in ("camera", "arm", "gripper"):
        d[section]["kind"] = "instant"
    d["cell"]["data_dir"] = str(data)
    d["sim"]["auto_reset_after_swaps"] = 0
    # The real trainer, small enough to finish now and then on two cores, long enough to be killed mid-run.
    d["training"].update(image_size=32, epochs=2, batch_size=16, backbone="small")
    d["retrain"].update(every=retrain_every, threads=1)
    return d


def committed_uids(data: Path) -> set[str]:
    """What a reader sees committed now (read-only, as training would read it)."""
    try:
        with StoreReader.open(data) as store:
            return {r["uid"] for r in store.rows(("uid",))}
    except (StoreError, sqlite3.OperationalError):  # not yet a store, or still being created
        return set()


def trainer_ident(data: Path) -> str | None:
    try:
        with StoreReader.open(data) as store:
            value = store.get_meta_json("retrain_proc")
    except (StoreError, sqlite3.Error):
        return None
    return value["ident"] if value else None


def status(data: Path) -> dict | None:
    try:
        return request(data, "status", timeout=2)
    except (ControlError, OSError, ValueError):
        return None


def wait(pred, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return False


RECOVER_MUST_BE_ZERO = ("recover_disagreements", "recover_hidden", "recover_failures")


def cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cell.cli", *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=timeout)


def quarantined_uids(data: Path) -> set[str]:
    return {p.stem for p in (data / QUARANTINE).rglob("*.npz")} if (data / QUARANTINE).is_dir() else set()


def damage_database(data: Path, how: str) -> None:
    """What the rounds do to the database: every frame file stays."""
    db = data / DB_NAME
    for suffix in ("-wal", "-shm"):
        Path(f"{db}{suffix}").unlink(missing_ok=True)
    if how == "deleted":
        db.unlink(missing_ok=True)
    elif how == "emptied":
        db.write_bytes(b"")
    else:  # overwritten: garbage where SQLite's header and first pages were
        with open(db, "r+b") as f:
            f.write(b"\xa5" * 8192)


def start_recover(data: Path) -> subprocess.Popen:
    """`cell data recover`, returned once its rebuild has begun (store.recovering is there) or it ended."""
    p = subprocess.Popen([sys.executable, "-m", "cell.cli", "data", "recover", str(data)], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wait(lambda: (data / RECOVERING_NAME).exists() or p.poll() is not None, 60)
    return p


def timed_rebuild(data: Path) -> float:
    """Seconds a whole rebuild of the store takes (its database deleted), from store.recovering appearing."""
    damage_database(data, "deleted")
    p = start_recover(data)
    t = time.monotonic()
    p.communicate(timeout=600)
    if p.returncode != 0:
        raise SystemExit(f"{data}: `cell data recover` exit {p.returncode}")
    return max(0.05, time.monotonic() - t)


def recover_kill_rounds(n: int, data: Path, cfg: Path, rng: random.Random, seen: set[str]) -> dict[str, int]:
    """`cell data recover` killed at random instants of its rebuild (see the module's docstring); `seen`
    gains every uid committed before a round, for the records-lost count."""
    counts = {"recover_kills": 0, "recover_kills_mid_rebuild": 0, **dict.fromkeys(RECOVER_MUST_BE_ZERO, 0)}
    if len(committed_uids(data)) < 50:  # something to rebuild
        cli("run", "--config", str(cfg), "--data", str(data), "--max-picks", "80")
    seen |= committed_uids(data)
    rebuild_s = timed_rebuild(data)  # the kills come at uniform instants of a whole rebuild
    for i in range(n):
        seen |= committed_uids(data)
        damage_database(data, rng.choice(["deleted", "emptied", "overwritten"]))
        p = start_recover(data)
        time.sleep(rng.uniform(0.0, rebuild_s))
        counts["recover_kills_mid_rebuild"] += p.poll() is None
        p.kill()  # SIGKILL, unless it has already ended (and been reaped)
        p.wait()
        counts["recover_kills"] += 1
        # verify must pass exactly when nothing committed is missing and the rebuild finished
        whole = seen <= committed_uids(data) and not (data / RECOVERING_NAME).exists()
        v = cli("data", "verify", str(data))
        if (v.returncode == 0) != whole:
            counts["recover_disagreements"] += 1
            print(f"\nrecover round {i}: verify exit {v.returncode} on a store {'whole' if whole else 'missing records'}"
                  f":\n{v.stdout}{v.stderr}", file=sys.stderr)
        held = quarantined_uids(data)
        cli("run", "--config", str(cfg), "--data", str(data), "--max-picks", "2")  # refused unless whole
        hidden = (quarantined_uids(data) - held) & seen
        if hidden:
            counts["recover_hidden"] += 1
            print(f"\nrecover round {i}: `cell run` moved {len(hidden)} committed frames to {QUARANTINE}/",
                  file=sys.stderr)
        r = cli("data", "recover", str(data))  # again, to its end
        if r.returncode != 0 or cli("data", "verify", str(data)).returncode != 0:
            counts["recover_failures"] += 1
            print(f"\nrecover round {i}: recover exit {r.returncode}: {r.stdout}{r.stderr}", file=sys.stderr)
        print(f"\rrecover kill {i + 1}/{n}: {counts['recover_kills_mid_rebuild']} mid-rebuild", end="",
              file=sys.stderr, flush=True)
    return counts


def start_daemon(cfg: Path, data: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "cell.cli", "run", "--config", str(cfg), "--data", str(data)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)


def verify_passes(data: Path, what: str) -> bool:
    v = subprocess.run([sys.executable, "-m", "cell.cli", "data", "verify", str(data)], capture_output=True,
                       text=True, cwd=ROOT)
    if v.returncode != 0:
        print(f"{what}: verify failed:\n{v.stdout}{v.stderr}", file=sys.stderr)
    return v.returncode == 0


def in_state(data: Path, state: str):
    return lambda: (status(data) or {}).get("state") == state


def reset_kill_round(i: int, cfg: Path, data: Path, rng: random.Random, seen: set[str], counts: dict) -> None:
    """One daemon brought into awaiting a bin reset, killed there, restarted: it must await the reset again and
    poke nothing until it is confirmed."""
    p = start_daemon(cfg, data)
    try:
        if not wait(in_state(data, "running"), 60):
            counts["start_failures"] += 1
            return
        time.sleep(rng.uniform(0.0, 0.5))  # some picks first, or none
        request(data, "reset-bins")
        if not wait(in_state(data, "awaiting_reset"), 30):
            counts["start_failures"] += 1
            return
        time.sleep(rng.uniform(0.0, 0.5))
        before = committed_uids(data)
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        counts["reset_kills"] += 1
        seen |= before
        counts["verify_failures"] += not verify_passes(data, f"reset round {i}")
        p = start_daemon(cfg, data)
        if not wait(lambda: (status(data) or {}).get("state") not in (None, "starting"), 60):
            counts["start_failures"] += 1
            return
        counts["resets_forgotten"] += status(data)["state"] != "awaiting_reset"
        restarted = committed_uids(data)  # the killed daemon's writes are over
        time.sleep(rng.uniform(0.2, 1.0))  # a person at the bin, the cell waiting
        s = status(data) or {}
        counts["pokes_before_confirm"] += max(len(committed_uids(data) - restarted), s.get("picks", 0))
        request(data, "confirm-reset")
        counts["no_picks_after_confirm"] += not wait(lambda: (status(data) or {}).get("picks", 0) >= 1, 30)
        request(data, "stop")
        p.wait(60)
    except ControlError as exc:
        counts["start_failures"] += 1
        print(f"reset round {i}: {exc}", file=sys.stderr)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--kills", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--retrain-every", type=int, default=200)
    ap.add_argument("--during-retrain", type=float, default=0.4, help="share of kills aimed at a running retrain")
    ap.add_argument("--recover-kills", type=int, default=0, help="then kill `cell data recover` this many times")
    ap.add_argument("--data", help="store directory (default: a new temporary one)")
    ap.add_argument("--reset-kills", type=int, default=0, help="rounds killed while a bin reset awaits the operator")
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    tmp = tempfile.TemporaryDirectory(prefix="soak-")
    data = Path(args.data) if args.data else Path(tmp.name) / "data"
    # Two configs on one store: retraining on (kills aimed at a running trainer) and off (kills of the
    # pick loop alone; with retraining on, a trainer runs almost all the time on the instant cell).
    configs = {}
    for training in (True, False):
        d = soak_config(data, args.retrain_every)
        d["retrain"]["enabled"] = training
        configs[training] = Path(tmp.name) / f"soak-{'train' if training else 'notrain'}.yaml"
        configs[training].write_text(yaml.safe_dump(d, sort_keys=False))
    seen: set[str] = set()  # every uid a reader saw committed
    lost: set[str] = set()
    counts = {"kills": 0, "kills_during_retrain": 0, "records_lost": 0, "stale_trainers": 0,
              "verify_failures": 0, "start_failures": 0}
    t0 = time.monotonic()
    for i in range(args.kills):
        aim_retrain = rng.random() < args.during_retrain
        cfg = configs[aim_retrain]
        p = subprocess.Popen([sys.executable, "-m", "cell.cli", "run", "--config", str(cfg), "--data", str(data)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=ROOT)
        if not wait(lambda: (s := status(data)) is not None and s["state"] == "running", 60):
            counts["start_failures"] += 1
            p.kill()
            err = p.communicate()[1].decode(errors="replace").strip().splitlines()
            print(f"round {i}: the daemon did not start: {err[-1] if err else p.returncode}", file=sys.stderr)
            continue
        if aim_retrain:
            wait(lambda: (status(data) or {}).get("retrain", {}).get("running"), 30)
        time.sleep(rng.uniform(0.0, 2.0 if aim_retrain else 1.5))
        during = bool(((status(data) or {}).get("retrain") or {}).get("running"))
        before = committed_uids(data)
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        counts["kills"] += 1
        counts["kills_during_retrain"] += during
        seen |= before
        after = committed_uids(data)
        lost |= seen - after
        ident = trainer_ident(data)
        if ident and not wait(lambda ident=ident: not alive(ident), 5):
            counts["stale_trainers"] += 1
            os.killpg(int(ident.split(":")[0]), signal.SIGKILL)
        v = subprocess.run([sys.executable, "-m", "cell.cli", "data", "verify", str(data)], capture_output=True,
                           text=True, cwd=ROOT)
        if v.returncode != 0:
            counts["verify_failures"] += 1
            print(f"round {i}: verify failed:\n{v.stdout}{v.stderr}", file=sys.stderr)
        print(f"\rkill {i + 1}/{args.kills}: {len(after)} records, {counts['kills_during_retrain']} during retrains, "
              f"{time.monotonic() - t0:.0f} s", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    if args.recover_kills:
        counts.update(recover_kill_rounds(args.recover_kills, data, configs[False], rng, seen))
        print(file=sys.stderr)
    if args.reset_kills:
        counts.update(reset_kills=0, resets_forgotten=0, pokes_before_confirm=0, no_picks_after_confirm=0)
        for i in range(args.reset_kills):
            reset_kill_round(i, configs[False], data, rng, seen, counts)
            print(f"\rreset kill {i + 1}/{args.reset_kills}: {counts['resets_forgotten']} forgotten, "
                  f"{counts['pokes_before_confirm']} pokes before a confirm", end="", file=sys.stderr, flush=True)
        print(file=sys.stderr)
    final = committed_uids(data)
    counts["records_lost"] = len(lost | (seen - final))
    counts["records"] = len(final)
    for k, v in counts.items():
        print(f"{k}: {v}")
    ok = all(counts.get(k, 0) == 0 for k in ("records_lost", "stale_trainers", "verify_failures", "start_failures",
                                             *RECOVER_MUST_BE_ZERO, "resets_forgotten",
                                             "pokes_before_confirm", "no_picks_after_confirm"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
