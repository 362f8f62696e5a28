"""What `cell calibrate hand-eye` tells: the result's lines (reprojection px, residual mm and deg, the change from
the configured pose), the refusals above the thresholds, the report folder (report.md, result.json), and the
board as a PNG to print."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

PRINT_DPI = 300
PRINT_MARGIN_MM = 10  # white around the printed board: the markers' quiet zone


def _angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    from kinematics import matrix_to_rotvec
    return float(np.degrees(np.linalg.norm(matrix_to_rotvec(A[:3, :3].T @ B[:3, :3]))))


def report_lines(args, result: dict, T_old: np.ndarray, refused: list[str]) -> list[str]:
    from kinematics.handeye import pose_to_xyz_rpy

    T = result["T_base_cam"]
    xyz, rpy = pose_to_xyz_rpy(T)
    n = (f"{result['views']} of {result['stations']} stations" if args.method == "board"
         else f"{result['touches']} touched corners")
    lines = [f"hand-eye ({args.method}, {n}): T_base_cam xyz {np.round(xyz, 5).tolist()} m, rpy {np.round(rpy, 5).tolist()} rad",
             f"  reprojection: rms {result['reprojection_px']:.3f} px (max {result['reprojection_max_px']:.3f} px) over "
             f"{result['corners']} corners (limit {args.max_reprojection_px:g} px)"]
    res = f"  residual: rms {result['residual_mm']:.3f} mm (max {result['residual_max_mm']:.3f} mm, limit {args.max_residual_mm:g} mm)"
    if result["residual_deg"] is not None:
        res += (f", rotation rms {result['residual_deg']:.3f} deg (max {result['residual_max_deg']:.3f} deg, limit "
                f"{args.max_residual_deg:g} deg)")
    lines.append(res)
    lines.append(f"  change from camera.T_base_cam now: {np.linalg.norm(T[:3, 3] - T_old[:3, 3]) * 1000:.1f} mm, "
                 f"{_angle_deg(T, T_old):.2f} deg")
    lines += [f"  REFUSED: {r}" for r in refused]
    return lines


def refusals(args, r: dict) -> list[str]:
    out = []
    if r["residual_mm"] > args.max_residual_mm:
        out.append(f"residual {r['residual_mm']:.3f} mm is above --max-residual-mm {args.max_residual_mm:g}")
    if r["residual_deg"] is not None and r["residual_deg"] > args.max_residual_deg:
        out.append(f"rotation residual {r['residual_deg']:.3f} deg is above --max-residual-deg {args.max_residual_deg:g}")
    if r["reprojection_px"] > args.max_reprojection_px:
        out.append(f"reprojection {r['reprojection_px']:.3f} px is above --max-reprojection-px {args.max_reprojection_px:g}")
    return out


def write_report(out: Path, args, result: dict, lines: list[str]) -> None:
    from kinematics.handeye import pose_to_xyz_rpy

    def plain(v):
        if isinstance(v, np.ndarray):
            return v.tolist()
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, list):
            return [plain(x) for x in v]
        return v
    xyz, rpy = pose_to_xyz_rpy(result["T_base_cam"])
    data = {"method": args.method, "board": {"squares": list(args.squares), "square": args.square, "marker": args.marker,
                                            "dictionary": args.dictionary},
            "T_base_cam": {"xyz": xyz, "rpy": rpy}, **{k: plain(v) for k, v in result.items() if k != "T_base_cam"}}
    (out / "result.json").write_text(json.dumps(data, indent=2) + "\n")
    md = ["# Hand-eye calibration", "", "```", *lines, "```", ""]
    rows = result.get("per_station") or result.get("per_touch") or []
    if rows:
        keys = list(rows[0])
        md += ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
        md += ["| " + " | ".join(f"{v:.3f}" if isinstance(v, float) else str(v) for v in r.values()) + " |" for r in rows]
    (out / "report.md").write_text("\n".join(md) + "\n")


def write_board(spec, path: Path) -> None:
    """The board as a PNG to print at 100 % (PRINT_DPI, a white margin around it), and its measurements."""
    from PIL import Image

    px = int(round(spec.square / 0.0254 * PRINT_DPI))
    m = int(round(PRINT_MARGIN_MM / 25.4 * PRINT_DPI))
    img = np.pad(spec.image(px), m, constant_values=255)
    Image.fromarray(img).save(path, dpi=(PRINT_DPI, PRINT_DPI))
    w, h = (v * 1000 for v in spec.size)
    print(f"{path}: the {spec.squares_x} x {spec.squares_y} ChArUco board ({spec.dictionary}), {w:g} x {h:g} mm plus a "
          f"{PRINT_MARGIN_MM} mm margin at {PRINT_DPI} dpi; print it at 100 % (no fit to page), glue it flat on a "
          f"rigid plate and measure a square: it must be {spec.square * 1000:g} mm (else pass the measured --square)")

