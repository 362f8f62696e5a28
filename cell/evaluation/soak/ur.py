"""The real driver against the strict UR emulator for a long run, with the faults of a first day on
hardware injected: `cell run --config config/sim_ur.yaml` (ur_rtde, the emulator's MuJoCo bin world and
its camera) for N pokes. Three faults are injected along the way, and each must end in a pause that
`cell resume` clears:
- a protective stop (a person walked into the cell);
- a watchdog kill: the daemon is frozen (SIGSTOP) in the middle of a descent, so the control script's
  watchdog stops the program and the arm, and is then let go (SIGCONT);
- a vacuum switch stuck high.

At the end every stored record must verify. During the frozen descent the arm must stop within the
driver's bound (drivers/ur.py): no protective stop, and the force stays under safety.max_force.

Prints one line per fault and a summary, and writes `--json` if asked. It exits 1 if any check fails.
Run: python3 bench/ur_soak.py [--pokes 200] [--time-scale 3]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from cell.evaluation import ROOT
from sim_drivers.ur_emulator.testing import EmulatorProcess
from store import Store

CELL = [sys.executable, "-m", "cell.cli"]


def status(data: Path) -> dict | None:
    out = subprocess.run(CELL + ["status", "--data", str(data), "--json"], capture_output=True, text=True,
                         timeout=30, cwd=ROOT)
    return json.loads(out.stdout) if out.returncode == 0 else None


def wait_for(cond, timeout: float, what: str, run: subprocess.Popen | None = None):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if run is not None and run.poll() is not None:
            raise RuntimeError(f"the daemon exited (status {run.returncode}) while waiting for {what}")
        value = cond()
        if value:
            return value
        time.sleep(0.1)
    raise RuntimeError(f"timed out after {timeout:g} s waiting for {what}")


def picks(data: Path) -> int:
    return (status(data) or {}).get("picks", 0)


def resume(data: Path) -> None:
    subprocess.run(CELL + ["resume", "--data", str(data)], check=True, capture_output=True, timeout=30, cwd=ROOT)


def paused(data: Path, run) -> dict:
    return wait_for(lambda: (s := status(data)) and s["state"] == "paused" and s, 90, "the pause", run)


def inject_protective_stop(em, data: Path, run) -> dict:
    em.admin("protective_stop", reason="soak: a person walked into the cell")
    s = paused(data, run)
    resume(data)
    return {"fault": "protective stop", "paused": s["reason"]}


def inject_watchdog_kill(em, data: Path, run, max_force: float) -> dict:
    """Freeze the daemon while the cup is going down with the vacuum on, then look at the arm."""
    def descending():
        st = em.admin("status")
        return st["valve"] and st["motion"] is not None and st["program"] and not st["carried"] and st
    start = wait_for(descending, 120, "a descent", run)
    os.kill(run.pid, signal.SIGSTOP)
    try:
        forces, z = [], []
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            st = em.admin("status")
            forces.append(abs(st["force"]))
            z.append(st["tcp"][2])
            time.sleep(0.01)
        st = em.admin("status")
    finally:
        os.kill(run.pid, signal.SIGCONT)
    out = {"fault": "watchdog kill", "program_stopped": not st["program"], "safety_mode": st["safety_mode"],
           "max_force_n": round(max(forces), 1), "max_force_allowed_n": max_force,
           "descended_while_frozen_mm": round((start["tcp"][2] - min(z)) * 1000, 1)}
    out["ok"] = out["program_stopped"] and st["safety_mode"] == 1 and out["max_force_n"] <= max_force
    # The daemon rides out one program stop (drivers.base.ProgramStopped): picks go on without a resume.
    n = picks(data)
    s = wait_for(lambda: (st := status(data) or {}).get("state") == "paused" and st or picks(data) > n + 1,
                 120, "picks after the watchdog stop (or a pause)", run)
    out["rode_it_out"] = s is True
    out["ok"] = out["ok"] and out["rode_it_out"]
    if s is not True:
        out["paused"] = s["reason"]
        resume(data)
    return out


def inject_stuck_vacuum(em, data: Path, run) -> dict:
    em.admin("vacuum_switch", stuck="high")
    s = paused(data, run)
    em.admin("vacuum_switch", stuck=None)
    resume(data)
    return {"fault": "vacuum switch stuck high", "paused": s["reason"], "ok": s["reason"].startswith("vacuum: ")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pokes", type=int, default=200)
    ap.add_argument("--time-scale", type=float, default=3.0, help="simulated seconds per wall-clock second")
    ap.add_argument("--data", help="store directory (default: a new temporary one)")
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="dbp-ur-soak-"))
    data = Path(args.data) if args.data else tmp / "data"
    d = yaml.safe_load((ROOT / "config" / "sim_ur.yaml").read_text())
    d["arm"].update(protective_stop_holdoff_s=1.0, frequency_hz=250.0)
    d["retrain"]["enabled"] = False
    cfg = tmp / "sim_ur.yaml"
    cfg.write_text(yaml.safe_dump(d))
    max_force = float(d["safety"]["max_force"])
    at = {"protective stop": args.pokes // 10, "watchdog kill": args.pokes // 3, "vacuum": args.pokes // 2}
    faults, t0 = [], time.monotonic()
    with EmulatorProcess(cfg, world="bins", time_scale=args.time_scale, log=tmp / "emulator.log") as em:
        run = subprocess.Popen(CELL + ["run", "--config", str(cfg), "--data", str(data), "--max-picks", str(args.pokes)],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
        try:
            wait_for(lambda: picks(data) >= at["protective stop"], 600, "the first picks", run)
            faults.append(inject_protective_stop(em, data, run))
            wait_for(lambda: picks(data) >= at["watchdog kill"], 900, "more picks", run)
            faults.append(inject_watchdog_kill(em, data, run, max_force))
            wait_for(lambda: picks(data) >= at["vacuum"], 900, "more picks", run)
            faults.append(inject_stuck_vacuum(em, data, run))
            for f in faults:
                print(json.dumps(f))
            out, _ = run.communicate(timeout=max(60.0, 10.0 * args.pokes))
        finally:
            if run.poll() is None:
                run.kill()
                run.communicate()
    wall = time.monotonic() - t0
    with Store.open(data, readonly=True) as s:
        n, problems = len(s), s.verify()
    events = [json.loads(line) for line in (data / "logs" / "cell.jsonl").read_text().splitlines()]
    pauses = [e.get("reason") for e in events if e.get("event") == "state" and e.get("state") == "paused"]
    result = {"pokes_asked": args.pokes, "records": n, "verify_problems": len(problems), "exit_status": run.returncode,
              "wall_s": round(wall, 1), "time_scale": args.time_scale, "pauses": pauses, "faults": faults}
    print(f"{n} records ({args.pokes} asked) in {wall:.0f} s at time scale {args.time_scale:g}; verify: "
          f"{len(problems)} problems; daemon exit {run.returncode}; {len(pauses)} pauses")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    ok = (run.returncode == 0 and n >= args.pokes and not problems and all(f.get("ok", True) for f in faults))
    if not ok:
        print("FAILED: " + (out[-2000:] if run.returncode else json.dumps(result)))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
