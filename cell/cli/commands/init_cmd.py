"""`cell init --config C`: a new cell's YAML, from the documented template of a real cell (UR arm,
RealSense camera, suction on the UR's IO: config/ur5e_realsense.yaml) or of the simulated ones, with the
few facts an integrator knows before bring-up filled in. The bring-up commands then write what they
measure into it: `cell arm calibration`, `cell teach bins`, `cell calibrate tcp`, `cell gripper check`,
`cell calibrate hand-eye` (README: "A real cell, step by step")."""

from __future__ import annotations

from pathlib import Path

from cell.config import parse_config
from cell.errors import UserError

CONFIG_DIR = Path(__file__).resolve().parents[3] / "config"
TEMPLATES = {"ur-realsense": "ur5e_realsense.yaml", "sim": "sim.yaml", "sim-ur": "sim_ur.yaml"}


def _init(args) -> int:
    from settings.yaml_edit import FileChanged, edited_text, replace_text
    from settings.yaml_read import parse_yaml, read_text

    out = Path(args.config)
    old = read_text(out) if out.exists() else None
    if old is not None and not args.force:
        raise UserError(f"{out}: already exists; `cell init` never overwrites a config (pass --force to replace it, "
                        "its old text is kept as .bak)", status=2)
    template = CONFIG_DIR / TEMPLATES[args.template]
    updates = {}
    if args.id:
        updates["cell.id"] = args.id
    if args.data_dir:
        updates["cell.data_dir"] = args.data_dir
    if args.host:
        if args.template == "sim":
            raise UserError("--host: the simulated cell has no controller to name", status=2)
        updates["arm.host"] = args.host
    if args.camera_serial:
        if args.template != "ur-realsense":
            raise UserError("--camera-serial: only a RealSense camera has a serial to set", status=2)
        updates["camera.serial"] = args.camera_serial
    text = edited_text(template.read_text(encoding="utf-8"), updates)
    parse_config(parse_yaml(text, out), str(out))  # the template with the facts given must be a config `cell run` loads
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        replace_text(out, text, old)  # under the editors' lock, and only over the text read above
    except FileChanged as exc:
        raise UserError(str(exc)) from None
    except OSError as exc:  # a read-only or full filesystem, a directory of someone else's
        where = f": {exc.filename}" if exc.filename and str(exc.filename) != str(out) else ""
        raise UserError(f"{out}: cannot write it ({exc.strerror or exc}{where}): nothing written") from None
    print(f"wrote {out} from {template.name}" + (f" (the previous version is {out.name}.bak)" if old is not None else ""))
    print(f"next: `cell check-config {out}`, then the bring-up steps of the README's \"A real cell, step by step\"")
    return 0


def register(sub) -> None:
    p = sub.add_parser("init", help="write a new cell's config from a documented template")
    p.add_argument("--config", required=True, help="the YAML file to create")
    p.add_argument("--template", choices=sorted(TEMPLATES), default="ur-realsense",
                   help="ur-realsense: a UR arm, a RealSense camera and a suction cup on the UR's IO (default); "
                        "sim / sim-ur: the simulated cell, alone or behind the UR emulator")
    p.add_argument("--id", help="cell.id: this cell's name, stored with every record")
    p.add_argument("--data-dir", help="cell.data_dir: where the store, logs and models live")
    p.add_argument("--host", help="arm.host: the UR controller's address")
    p.add_argument("--camera-serial", help="camera.serial: the RealSense's serial number (rs-enumerate-devices)")
    p.add_argument("--force", action="store_true", help="replace an existing file (its old text is kept as .bak)")
    p.set_defaults(func=_init)
