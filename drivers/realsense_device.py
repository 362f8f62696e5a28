"""What the RealSense driver sets and checks on a live device: the sensor options of `camera.options`
(applied and read back at connect, after a hardware reset and after librealsense restarts a pipeline), the
global time domain, and whether the link (USB 2 or 3) can carry the requested profile. `drivers.realsense`
uses these; they take the pyrealsense2 module as `rs`, so tests hand in the real one with a software device.
The driver's import of pyrealsense2 (`_rs`, with its install hint) is here too, so imports go one way:
drivers.realsense -> drivers.realsense_device."""

from __future__ import annotations

import contextlib
from typing import Any

from drivers.base import DriverError

INSTALL_HINT = "pip install 'dbp-cell[realsense]'"


def _rs():
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise DriverError(f"the RealSense driver needs pyrealsense2, which is not installed: {INSTALL_HINT}") from exc
    return rs


# ------------------------------------------------------------------------------------ sensor options
# camera.options field -> (sensor, librealsense option, the option's auto switch). Applied in this order: a
# visual preset rewrites laser power and exposure, and librealsense turns the emitter on when laser power is
# set while the emitter is off (ds-active-common.cpp: laser power is an auto_disabling_control of
# emitter_enabled), so the emitter comes after laser_power.
SENSOR_OPTIONS = {
    "visual_preset": ("depth", "visual_preset", None),
    "laser_power": ("depth", "laser_power", None),
    "emitter": ("depth", "emitter_enabled", None),
    "depth_exposure": ("depth", "exposure", "enable_auto_exposure"),
    "exposure": ("colour", "exposure", "enable_auto_exposure"),
    "white_balance": ("colour", "white_balance", "enable_auto_white_balance"),
}


def sensor_roles(device, rs) -> dict[str, tuple[int, Any]]:
    """{"depth": (index, sensor), "colour": (index, sensor)}: the depth sensor and the sensor that streams
    colour (the RGB camera; on a D405 the depth sensor itself)."""
    roles = {}
    for index, sensor in enumerate(device.query_sensors()):
        if sensor.is_depth_sensor():
            roles.setdefault("depth", (index, sensor))
        if any(p.stream_type() == rs.stream.color for p in sensor.get_stream_profiles()):
            roles.setdefault("colour", (index, sensor))
    return roles


def _sensor_name(sensor, rs) -> str:
    return sensor.get_info(rs.camera_info.name) if sensor.supports(rs.camera_info.name) else "sensor"


def _set_option(sensor, name: str, value: float, where: str, rs) -> float:
    """Sets one option after checking it against the sensor's own range, and returns what it reads back."""
    opt = getattr(rs.option, name)
    if not sensor.supports(opt):
        raise DriverError(f"{where}: this camera's {_sensor_name(sensor, rs)} has no {name} option")
    r = sensor.get_option_range(opt)
    off_step = r.step > 0 and abs((value - r.min) / r.step - round((value - r.min) / r.step)) > 1e-3
    if not r.min <= value <= r.max or off_step:
        raise DriverError(f"{where}: {value:g} is outside this camera's {name} range {r.min:g}..{r.max:g}"
                          + (f" in steps of {r.step:g}" if r.step > 0 and r.step != 1 else ""))
    try:
        sensor.set_option(opt, float(value))
        got = float(sensor.get_option(opt))
    except RuntimeError as exc:
        raise DriverError(f"{where}: the camera refused {name} {value:g} ({exc})") from None
    if abs(got - value) > max(r.step / 2, 1e-3 * max(1.0, abs(value))):
        raise DriverError(f"{where}: {name} was set to {value:g} but reads back {got:g}")
    return got


def _set_preset(sensor, preset: str, where: str, rs) -> str:
    opt, value = rs.option.visual_preset, int(getattr(rs.rs400_visual_preset, preset))
    if not sensor.supports(opt):
        raise DriverError(f"{where}: this camera's {_sensor_name(sensor, rs)} has no visual presets")
    r = sensor.get_option_range(opt)
    if not r.min <= value <= r.max:
        names = [rs.rs400_visual_preset(v).name for v in range(int(r.min), int(r.max) + 1)
                 if v < len(rs.rs400_visual_preset.__members__)]
        raise DriverError(f"{where}: this camera has no {preset} preset (its visual_preset range {r.min:g}..{r.max:g}: "
                          f"{', '.join(names)})")
    got = int(round(_set_option(sensor, "visual_preset", value, where, rs)))
    return rs.rs400_visual_preset(got).name


def apply_sensor_options(device, options: dict[str, Any], rs=None) -> dict[str, Any]:
    """Sets `camera.options` (field -> preset name, number, bool or "auto"; None fields are left alone) on
    the device's sensors in SENSOR_OPTIONS' order, each checked against the sensor's range
    (sensor.get_option_range) and read back: {field: what the camera reads back}. A value the camera
    cannot take is a `DriverError` naming the field and the camera's range."""
    if rs is None:
        rs = _rs()
    options = {k: v for k, v in options.items() if v is not None}
    roles, applied = sensor_roles(device, rs), {}
    exposures = [options.get(k) for k in ("depth_exposure", "exposure")]
    if None not in exposures and exposures[0] != exposures[1] and "depth" in roles and "colour" in roles \
            and roles["depth"][0] == roles["colour"][0]:
        raise DriverError("camera.options.exposure: this camera streams depth and colour from one sensor, so exposure "
                          "and depth_exposure must agree (or leave one null)")
    for field, (role, name, auto) in SENSOR_OPTIONS.items():
        if field not in options:
            continue
        value, where = options[field], f"camera.options.{field}"
        if role not in roles:
            raise DriverError(f"{where}: this camera has no {role} sensor")
        sensor = roles[role][1]
        if field == "visual_preset":
            applied[field] = _set_preset(sensor, value, where, rs)
        elif field == "emitter":
            applied[field] = bool(_set_option(sensor, name, 1.0 if value else 0.0, where, rs))
        elif value == "auto":
            _set_option(sensor, auto, 1.0, where, rs)
            applied[field] = "auto"
        else:
            if auto is not None and sensor.supports(getattr(rs.option, auto)):
                _set_option(sensor, auto, 0.0, where, rs)  # lock it: auto off, then the value
            applied[field] = _set_option(sensor, name, float(value), where, rs)
    return applied


def enable_global_time(device, rs) -> None:
    """Turns librealsense's global time on where a sensor has it (the D400 default): frames are then stamped
    with the camera's clock mapped onto the host's, comparable with `RealSenseCamera.clock()`."""
    for sensor in device.query_sensors():
        opt = rs.option.global_time_enabled
        if sensor.supports(opt) and not sensor.is_option_read_only(opt) and sensor.get_option(opt) != 1.0:
            with contextlib.suppress(RuntimeError):  # then the stamps fall back to the arrival time (_stamp)
                sensor.set_option(opt, 1.0)


# ------------------------------------------------------------------------------------- stream profiles
def stream_profiles(device, rs) -> set[tuple[int, int, int]]:
    """(width, height, fps) at which the device streams both depth (z16) and colour (rgb8), what `_Live`
    asks for. librealsense lists only what the current link carries (a USB 2 link: a few small profiles)."""
    found = {True: set(), False: set()}  # is depth -> profiles
    for sensor in device.query_sensors():
        for p in sensor.get_stream_profiles():
            kind, fmt = p.stream_type(), p.format()
            if not p.is_video_stream_profile() or (kind, fmt) not in ((rs.stream.depth, rs.format.z16),
                                                                      (rs.stream.color, rs.format.rgb8)):
                continue
            v = p.as_video_stream_profile()
            found[kind == rs.stream.depth].add((int(v.width()), int(v.height()), int(p.fps())))
    return found[True] & found[False]


def describe_profiles(profiles: set[tuple[int, int, int]]) -> str:
    """'1280x720 @ 6/15/30 fps, 640x480 @ 6/15/30 fps', largest first."""
    by_size: dict[tuple[int, int], set[int]] = {}
    for w, h, fps in profiles:
        by_size.setdefault((w, h), set()).add(fps)
    return ", ".join(f"{w}x{h} @ {'/'.join(map(str, sorted(f)))} fps"
                     for (w, h), f in sorted(by_size.items(), key=lambda kv: (-kv[0][0] * kv[0][1], -kv[0][0])))


def check_stream_request(device, serial: str, width: int, height: int, fps: int, rs) -> None:
    """`DriverError` unless the device can stream depth and colour at width x height @ fps; it names what it
    can, and a USB 2 link as the reason (librealsense itself says only "Couldn't resolve requests")."""
    profiles = stream_profiles(device, rs)
    if (width, height, fps) in profiles:
        return
    usb = device.get_info(rs.camera_info.usb_type_descriptor) if device.supports(rs.camera_info.usb_type_descriptor) else ""
    want, can = f"{width}x{height} @ {fps} fps", describe_profiles(profiles) or "nothing"
    if usb.startswith("2"):
        raise DriverError(f"RealSense {serial} is on a USB {usb} link, which cannot carry depth and colour at {want}; "
                          f"over it the camera can stream {can} (a USB 3 port and cable carry the rest)")
    raise DriverError(f"RealSense {serial} cannot stream depth and colour at {want}; it can stream {can}")
