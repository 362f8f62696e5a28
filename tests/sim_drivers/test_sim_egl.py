"""The optional EGL colour renderer (MuJoCo's OpenGL renderer, headless): it sees the same scene, through
the same camera, as the ray-cast shading. Runs in a subprocess because MUJOCO_GL must be set before import."""

import subprocess
import sys
import textwrap

import pytest

from conftest import ROOT

PROBE = textwrap.dedent("""
    import os, sys
    os.environ["MUJOCO_GL"] = "egl"
    sys.path.insert(0, sys.argv[1])
    import numpy as np
    from conftest import sim_dict
    from cell.config import parse_config
    from sim_drivers.build import build_sim_cell
    d = sim_dict(); d["camera"]["sensor"] = {"rgb": "egl"}
    try:
        egl = build_sim_cell(parse_config(d)).camera.read()
    except RuntimeError as exc:
        print("unavailable", exc); sys.exit(0)
    ray = build_sim_cell(parse_config(sim_dict())).camera.read()
    a, b = egl.rgb.astype(float).mean(2).ravel(), ray.rgb.astype(float).mean(2).ravel()
    print("corr", np.corrcoef(a, b)[0, 1], egl.rgb.shape, np.array_equal(egl.depth, ray.depth, equal_nan=True))
""")


def test_egl_render_matches_the_ray_cast_scene():
    out = subprocess.run([sys.executable, "-c", PROBE, str(ROOT / "tests")], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    if out.stdout.startswith("unavailable"):
        pytest.skip(f"no EGL here: {out.stdout.strip()}")
    _, corr, *rest = out.stdout.split(" ", 2)
    assert float(corr) > 0.4  # measured 0.59: same geometry, different lighting and no textures
    assert "(128, 128, 3) True" in out.stdout  # colour only: the sensor depth is the same ray-cast model
