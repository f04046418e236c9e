"""Reality profiles: the car and the track that the twin is not.

A :class:`RealityProfile` makes the twin play a real JetRacer on a real track. It is data (a JSON
file with the schema of ``snowlane reality show --json``), applied by the twin side only: the env
(``LaneKeepingEnv(reality=...)``) applies the car dynamics, the actuators, the camera and the
track; the HIL twin applies the actuators and the T265 through its device models. The car stack
never reads it, and recordings keep it out of ``session.mcap`` (it goes only into the truth file).

Shipped profiles (:func:`load_profile`):

* ``twin`` — the training twin itself: every effect neutral (the zero-gap check).
* ``jetracer-tatami`` — a plausible JetRacer on the paper's tatami track; each value's source is
  in :data:`TATAMI_SOURCES`.
* ``random:<seed>`` — a draw from :data:`DEFAULT_RANGES` around ``jetracer-tatami`` (domain
  randomisation, and realities no one tuned for).

Each effect is a small model with its own test: dynamics in ``sim/car.py`` and ``sim/world.py``,
actuators in ``sim/emulated.py``, the camera in ``sim/lens.py``, the track in ``sim/texture.py``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from snowlane.sim.emulated import ActuatorProfile, T265Profile


@dataclass(frozen=True)
class DynamicsProfile:
    """The car body, its tyres and its ESC (neutral values: the training twin's CarParams)."""

    mass_kg: float = 2.6
    """Chassis mass incl. Jetson, battery, T265 (kg)."""
    cog_height_m: float = 0.05
    """Height of the centre of mass (m)."""
    cog_forward_m: float = 0.0
    """Centre of mass ahead of mid-axles (m; + loads the front axle)."""
    stall_force_n: float = 12.0
    """Motor drive force at zero speed and full throttle (N)."""
    max_speed_mps: float = 4.0
    """Motor free speed at full throttle (m/s)."""
    max_steer_rad: float = 0.44
    """Road-wheel angle at full steering (rad)."""
    steer_asymmetry: float = 0.0
    """Left lock minus right lock over their mean (0: symmetric; 0.1: left lock 10 % larger)."""
    steer_rate_rad_s: float = 6.0
    """Servo slew rate at the road wheels (rad/s)."""
    wheel_mu: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    """Per-wheel friction factor on the road's mu (FL, FR, RL, RR)."""
    mu_spread: float = 0.0
    """Per-episode random spread of each wheel's factor (1 sigma, fraction)."""
    rolling_resistance: float = 0.0
    """Rolling-resistance coefficient (force = c * m * g against the motion)."""
    esc_deadband: float = 0.0
    """|throttle| below this does nothing (the ESC's neutral band)."""
    battery_sag_per_min: float = 0.0
    """Throttle authority lost per minute of driving (fraction; a draining battery)."""


@dataclass(frozen=True)
class CameraProfile:
    """The real camera (neutral values: the twin's pinhole camera)."""

    hfov_deg: float = 100.0
    """Horizontal field of view of the lens (deg)."""
    capture_aspect: float = 1.0
    """Capture width over height before the resize to the policy's square frame (jetcam: 640/480)."""
    k1: float = 0.0
    """Radial distortion, r^2 term (< 0: barrel)."""
    k2: float = 0.0
    """Radial distortion, r^4 term."""
    mount_height_m: float = 0.14
    """Lens height above the road (m)."""
    mount_forward_m: float = 0.12
    """Lens ahead of mid-axles (m)."""
    pitch_deg: float = 22.0
    """Downward tilt (deg)."""
    yaw_deg: float = 0.0
    """Mount yaw (deg, + to the left)."""
    roll_deg: float = 0.0
    """Mount roll (deg, + clockwise in the image)."""
    exposure: float = 1.0
    """Brightness gain."""
    gamma: float = 1.0
    """Tone curve exponent (out = in^gamma)."""
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Per-channel gain (R, G, B)."""
    vignetting: float = 0.0
    """Brightness lost at the image corners (fraction)."""
    noise: float = 0.0
    """Sensor noise (grey levels, 1 sigma)."""
    motion_blur_s: float = 0.0
    """Exposure time smearing the image as the car moves (s)."""
    jpeg_quality: int = 0
    """JPEG compression quality of the delivered frame (0: raw frames)."""
    latency_s: float = 0.0
    """Capture latency: a frame shows the scene this long before it is delivered (s)."""
    jitter_s: float = 0.0
    """Capture-time jitter (s, 1 sigma)."""
    drop_rate: float = 0.0
    """Fraction of frames that never arrive (the car keeps the previous one)."""


@dataclass(frozen=True)
class TrackProfile:
    """The surface under the car (neutral values: the twin's asphalt town)."""

    surface: str = "asphalt"
    """'asphalt' (the twin's roads) or 'tatami' (straw mats with seams and cloth borders)."""
    mu: float = 0.0
    """Tyre-surface friction (0: the env's own ``friction``)."""
    line_rgb: tuple[int, int, int] = (238, 238, 232)
    """Colour of the lane markings (tape on tatami)."""
    line_width_m: float = 0.025
    """Width of the lane markings (m)."""
    glare_spots: int = 0
    """Specular glare spots per 10 m of road."""
    occluders: int = 0
    """Objects lying at the road edges per 10 m of route."""
    missing_segments: int = 0
    """Stretches of marking missing along each route (no snow needed)."""
    oil_patches: int = 0
    """Extra oil patches per route (low friction, darker and glossy)."""
    oil_mu: float = 0.25
    """Friction on an oil patch."""


SURFACES = ("asphalt", "tatami")


@dataclass(frozen=True)
class RealityProfile:
    """A car on a track, as the twin plays it; every part neutral gives the training twin."""

    name: str = "twin"
    dynamics: DynamicsProfile = field(default_factory=DynamicsProfile)
    actuators: ActuatorProfile = field(default_factory=lambda: NEUTRAL_ACTUATORS)
    camera: CameraProfile = field(default_factory=CameraProfile)
    track: TrackProfile = field(default_factory=TrackProfile)
    t265: T265Profile = field(default_factory=T265Profile)

    def validate(self) -> None:
        for part in ("dynamics", "actuators", "camera", "track", "t265"):
            for f in dataclasses.fields(getattr(self, part)):
                v = getattr(getattr(self, part), f.name)
                for x in (v if isinstance(v, tuple) else (v,)):
                    if isinstance(x, (int, float)) and not isinstance(x, bool) and not math.isfinite(x):
                        raise ValueError(f"reality profile field {part}.{f.name} must be finite, got {v!r}")
        d, c, t = self.dynamics, self.camera, self.track
        _positive("dynamics", d, ("mass_kg", "stall_force_n", "max_speed_mps", "max_steer_rad", "steer_rate_rad_s"))
        _at_least("dynamics", d, ("cog_height_m", "rolling_resistance"))
        if any(m <= 0 for m in d.wheel_mu):
            raise ValueError(f"reality profile field dynamics.wheel_mu must be positive, got {d.wheel_mu}")
        _within("dynamics", d, {"steer_asymmetry": (-0.5, 0.5), "esc_deadband": (0, 0.5),
                                "battery_sag_per_min": (0, 0.5), "mu_spread": (0, 0.5), "cog_forward_m": (-0.1, 0.1)})
        self.actuators.validate()
        _within("camera", c, {"hfov_deg": (40, 150), "capture_aspect": (0.5, 2.5), "k1": (-0.6, 0.6),
                              "k2": (-0.3, 0.3), "mount_height_m": (0.03, 0.5), "pitch_deg": (0, 60),
                              "yaw_deg": (-15, 15), "roll_deg": (-15, 15), "exposure": (0.2, 4), "gamma": (0.3, 3),
                              "vignetting": (0, 0.9), "noise": (0, 40), "motion_blur_s": (0, 0.05),
                              "jpeg_quality": (0, 100), "latency_s": (0, 0.3), "jitter_s": (0, 0.05),
                              "drop_rate": (0, 0.5)})
        corner = 2.0  # r^2 of a corner of the square frame, in half-widths
        if min(1 + c.k1 * r2 + c.k2 * r2 * r2 for r2 in np.linspace(0, corner, 9)) < 0.3:
            raise ValueError(f"reality profile fields camera.k1, camera.k2 ({c.k1}, {c.k2}) fold the image over: "
                             f"1 + k1 r^2 + k2 r^4 must stay above 0.3 out to the corners")
        if any(not 0.2 <= g <= 4 for g in c.white_balance):
            raise ValueError(f"reality profile field camera.white_balance must lie in [0.2, 4], got {c.white_balance}")
        if t.surface not in SURFACES:
            raise ValueError(f"reality profile field track.surface must be one of {SURFACES}, got {t.surface!r}")
        _within("track", t, {"mu": (0, 2), "line_width_m": (0.005, 0.08), "glare_spots": (0, 20), "occluders": (0, 20),
                             "missing_segments": (0, 10), "oil_patches": (0, 10), "oil_mu": (0.02, 2)})
        if any(not 0 <= v <= 255 for v in t.line_rgb):
            raise ValueError(f"reality profile field track.line_rgb must be RGB in 0..255, got {t.line_rgb}")
        self.t265.validate()
        _within("t265", self.t265, {"latency_s": (0, 0.3)})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)


NEUTRAL_ACTUATORS = ActuatorProfile(dead_time_s=0.0, servo_tau_s=0.0, servo_rate=0.0, servo_backlash=0.0,
                                    steering_offset=0.0, esc_tau_s=0.0)
"""Actuators that pass commands through unchanged (the training twin's)."""


def _positive(part: str, obj, names) -> None:
    for n in names:
        if not getattr(obj, n) > 0:
            raise ValueError(f"reality profile field {part}.{n} must be positive, got {getattr(obj, n)!r}")


def _at_least(part: str, obj, names, low: float = 0.0) -> None:
    for n in names:
        if not getattr(obj, n) >= low:
            raise ValueError(f"reality profile field {part}.{n} must be >= {low}, got {getattr(obj, n)!r}")


def _within(part: str, obj, bounds: dict) -> None:
    for n, (lo, hi) in bounds.items():
        v = getattr(obj, n)
        if not lo <= v <= hi:
            raise ValueError(f"reality profile field {part}.{n} must lie in [{lo}, {hi}], got {v!r}")


# ---------------------------------------------------------------------------- JSON
_PARTS = {"dynamics": DynamicsProfile, "actuators": ActuatorProfile, "camera": CameraProfile, "track": TrackProfile,
          "t265": T265Profile}


def _typed(part: str, name: str, value, default):
    """``value`` as the type of ``default``, or a ValueError naming the field."""
    where = f"reality profile field {part}.{name}"
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)) or len(value) != len(default):
            raise ValueError(f"{where} must be a list of {len(default)} numbers, got {value!r}")
        return tuple(_typed(part, name, v, d) for v, d in zip(value, default))
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ValueError(f"{where} must be a string, got {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{where} must be a number, got {value!r}")
    if isinstance(default, int):
        if float(value) != int(value):
            raise ValueError(f"{where} must be a whole number, got {value!r}")
        return int(value)
    return float(value)


def profile_from_dict(d: dict, source: str = "profile") -> RealityProfile:
    """A validated profile from its JSON dict; unknown or out-of-range fields are named."""
    if not isinstance(d, dict):
        raise ValueError(f"{source}: a reality profile is a JSON object, got {type(d).__name__}")
    unknown = sorted(set(d) - {"name", *_PARTS})
    if unknown:
        raise ValueError(f"{source}: unknown reality profile field(s) {unknown}; known: name, {', '.join(_PARTS)}")
    parts = {}
    for part, cls in _PARTS.items():
        base = getattr(TWIN, part)
        given = d.get(part, {})
        if not isinstance(given, dict):
            raise ValueError(f"{source}: reality profile field {part} must be an object, got {given!r}")
        names = {f.name for f in dataclasses.fields(cls)}
        bad = sorted(set(given) - names)
        if bad:
            raise ValueError(f"{source}: unknown reality profile field(s) {[f'{part}.{b}' for b in bad]}")
        parts[part] = dataclasses.replace(base, **{k: _typed(part, k, v, getattr(base, k)) for k, v in given.items()})
    name = d.get("name", Path(source).stem)
    if not isinstance(name, str):
        raise ValueError(f"{source}: reality profile field name must be a string, got {name!r}")
    profile = RealityProfile(name=name, **parts)
    try:
        profile.validate()
    except ValueError as e:
        raise ValueError(f"{source}: {e}") from None
    return profile


# ---------------------------------------------------------------------------- shipped profiles
TWIN = RealityProfile()

STOCK = RealityProfile(name="jetracer-stock", actuators=ActuatorProfile())
"""The plain twin driven through a stock JetRacer's servo and ESC (80 ms dead time, lags, play, mis-trim): what
``hil session`` plays without ``--reality``, and what ``train --reality jetracer-stock`` trains on."""

TATAMI = RealityProfile(
    name="jetracer-tatami",
    dynamics=DynamicsProfile(mass_kg=2.9, cog_height_m=0.07, cog_forward_m=-0.02, stall_force_n=10.0,
                             max_speed_mps=3.2, max_steer_rad=0.40, steer_asymmetry=0.06, steer_rate_rad_s=5.0,
                             wheel_mu=(1.0, 0.95, 1.0, 0.97), mu_spread=0.03, rolling_resistance=0.03,
                             esc_deadband=0.08, battery_sag_per_min=0.02),
    actuators=ActuatorProfile(),
    camera=CameraProfile(hfov_deg=120.0, capture_aspect=640 / 480, k1=-0.22, k2=0.04, mount_height_m=0.15,
                         mount_forward_m=0.11, pitch_deg=25.0, yaw_deg=1.5, roll_deg=1.0, exposure=1.15, gamma=0.9,
                         white_balance=(1.06, 1.0, 0.9), vignetting=0.3, noise=3.0, motion_blur_s=0.008, jpeg_quality=0,
                         latency_s=0.03, jitter_s=0.003, drop_rate=0.02),
    track=TrackProfile(surface="tatami", mu=0.55, line_rgb=(245, 245, 240), line_width_m=0.04, glare_spots=3,
                       occluders=2, missing_segments=2, oil_patches=1, oil_mu=0.2),
    t265=dataclasses.replace(T265Profile(), latency_s=0.006),
)
TATAMI_SOURCES = {
    "dynamics.mass_kg": "assumed: JetRacer Pro kit with Jetson Nano, battery pack and T265 on top",
    "dynamics.cog_height_m": "assumed: battery and T265 above the chassis",
    "dynamics.cog_forward_m": "assumed: battery behind the rear axle line",
    "dynamics.stall_force_n": "assumed: below the twin's, a worn 3-cell pack",
    "dynamics.max_speed_mps": "assumed: JetRacer free speed at throttle_gain 0.8",
    "dynamics.max_steer_rad": "assumed: a stock servo horn limits the lock below the twin's",
    "dynamics.steer_asymmetry": "assumed: uneven linkage, a common RC car fault",
    "dynamics.steer_rate_rad_s": "assumed: a standard analog servo (~0.12 s/60 deg at the horn)",
    "dynamics.wheel_mu": "assumed: uneven tyre wear",
    "dynamics.mu_spread": "assumed: tyre and mat variation from run to run",
    "dynamics.rolling_resistance": "assumed: rubber on woven straw",
    "dynamics.esc_deadband": "assumed: typical RC ESC neutral band",
    "dynamics.battery_sag_per_min": "assumed: pack voltage falling over a run",
    "actuators": "the emulated stock JetRacer (sim/emulated.py ActuatorProfile defaults: 80 ms dead time)",
    "camera.hfov_deg": "JetRacer's IMX219-160 wide-angle lens, horizontal field after jetcam's 640x480 capture (assumed)",
    "camera.capture_aspect": "jetcam CSICamera defaults: capture 640x480 resized to 224x224",
    "camera.k1 camera.k2": "assumed: barrel distortion of a wide-angle lens",
    "camera.mount_height_m camera.mount_forward_m camera.pitch_deg camera.yaw_deg camera.roll_deg":
        "assumed: a hand-mounted camera, small offsets",
    "camera.exposure camera.gamma camera.white_balance": "assumed: indoor light on straw-coloured mats",
    "camera.vignetting camera.noise": "assumed: a small sensor behind a wide lens",
    "camera.motion_blur_s": "assumed: indoor exposure time",
    "camera.jpeg_quality": "jetcam's CSI pipeline delivers raw frames (no JPEG)",
    "camera.latency_s": "docs/reference.md: about 32 ms per frame through jetcam",
    "camera.jitter_s camera.drop_rate": "assumed",
    "track": "the paper's section V: tatami mats with lane markings, reflective surfaces, occlusions, missing lane "
             "segments and oil patches; friction and tape sizes assumed",
    "t265.latency_s": "docs/reference.md: ~6 ms T265 latency",
    "t265": "noise, drift, gaps: docs/reference.md, via sim/emulated.py's T265Profile defaults",
}
"""Where each value of ``jetracer-tatami`` comes from (a key names one or more fields, or a whole part)."""

DEFAULT_RANGES = {
    "dynamics.mass_kg": (2.4, 3.4), "dynamics.cog_height_m": (0.04, 0.09), "dynamics.cog_forward_m": (-0.04, 0.02),
    "dynamics.stall_force_n": (8.0, 13.0), "dynamics.max_speed_mps": (2.6, 4.2), "dynamics.max_steer_rad": (0.34, 0.46),
    "dynamics.steer_asymmetry": (-0.1, 0.1), "dynamics.steer_rate_rad_s": (3.5, 7.0), "dynamics.mu_spread": (0.0, 0.06),
    "dynamics.rolling_resistance": (0.0, 0.05), "dynamics.esc_deadband": (0.0, 0.12),
    "dynamics.battery_sag_per_min": (0.0, 0.04),
    "actuators.dead_time_s": (0.03, 0.13), "actuators.servo_tau_s": (0.02, 0.09), "actuators.servo_rate": (5.0, 12.0),
    "actuators.servo_backlash": (0.0, 0.04), "actuators.steering_offset": (-0.05, 0.05), "actuators.esc_tau_s": (0.06, 0.2),
    "camera.hfov_deg": (100.0, 130.0), "camera.k1": (-0.3, -0.05), "camera.k2": (0.0, 0.08),
    "camera.mount_height_m": (0.12, 0.18), "camera.pitch_deg": (19.0, 29.0), "camera.yaw_deg": (-3.0, 3.0),
    "camera.roll_deg": (-2.5, 2.5), "camera.exposure": (0.8, 1.4), "camera.gamma": (0.75, 1.25),
    "camera.vignetting": (0.0, 0.45), "camera.noise": (0.0, 6.0), "camera.motion_blur_s": (0.0, 0.015),
    "camera.latency_s": (0.0, 0.06), "camera.jitter_s": (0.0, 0.006), "camera.drop_rate": (0.0, 0.05),
    "track.mu": (0.4, 0.75), "track.line_width_m": (0.02, 0.05), "track.glare_spots": (0, 6), "track.occluders": (0, 4),
    "track.missing_segments": (0, 3), "track.oil_patches": (0, 2), "track.oil_mu": (0.12, 0.3),
    "t265.latency_s": (0.0, 0.02), "t265.drift_fraction": (0.005, 0.02), "t265.position_noise_m": (0.001, 0.006),
}
"""Documented ranges of ``random:<seed>`` and of ``snowlane train --randomize default``: each drawn
uniformly (integers over whole numbers) around ``jetracer-tatami``; the white balance gains are drawn
in [0.85, 1.15] per channel and the wheel factors in [0.9, 1.05]; everything else keeps tatami's values."""


def draw_profile(rng: np.random.Generator, ranges: dict = DEFAULT_RANGES, base: RealityProfile = TATAMI,
                 name: str = "random") -> RealityProfile:
    """A profile with each ranged field drawn uniformly from its range."""
    parts = {p: {} for p in _PARTS}
    for key in sorted(ranges):
        part, fname = _split_key(key)
        lo, hi = ranges[key]
        current = getattr(getattr(base, part), fname)
        v = rng.uniform(lo, hi)
        parts[part][fname] = int(round(v)) if isinstance(current, int) and not isinstance(current, bool) else float(v)
    if ranges is DEFAULT_RANGES:
        parts["camera"]["white_balance"] = tuple(float(x) for x in rng.uniform(0.85, 1.15, 3))
        parts["dynamics"]["wheel_mu"] = tuple(float(x) for x in rng.uniform(0.9, 1.05, 4))
    profile = RealityProfile(name=name, **{p: dataclasses.replace(getattr(base, p), **kw) for p, kw in parts.items()})
    profile.validate()
    return profile


def with_fields(profile: RealityProfile, values: dict) -> RealityProfile:
    """``profile`` with ``{"part.field": value}`` set (a key that names no field is an error that names it)."""
    parts: dict[str, dict] = {}
    for key, v in values.items():
        part, fname = _split_key(key)
        parts.setdefault(part, {})[fname] = v
    out = dataclasses.replace(profile, **{p: dataclasses.replace(getattr(profile, p), **kw) for p, kw in parts.items()})
    out.validate()
    return out


def _split_key(key: str) -> tuple[str, str]:
    part, _, fname = key.partition(".")
    if part not in _PARTS or fname not in {f.name for f in dataclasses.fields(_PARTS[part])}:
        raise ValueError(f"{key!r} names no field of a reality profile: use PART.FIELD with PART one of {', '.join(_PARTS)}")
    return part, fname


def load_ranges(spec: str) -> dict:
    """'default' or a JSON file ``{"part.field": [low, high], ...}``."""
    if spec == "default":
        return DEFAULT_RANGES
    path = Path(spec)
    try:
        raw = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"randomisation ranges {spec}: cannot read ({type(e).__name__}: {e})") from None
    if not isinstance(raw, dict):
        raise ValueError(f"randomisation ranges {spec}: a JSON object of 'part.field': [low, high]")
    out = {}
    for k, v in raw.items():
        _split_key(k)
        if not (isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) and math.isfinite(x) for x in v)
                and v[0] <= v[1]):
            raise ValueError(f"randomisation ranges {spec}: {k} must be [low, high] with low <= high, got {v!r}")
        out[k] = (float(v[0]), float(v[1]))
    draw_profile(np.random.default_rng(0), out)  # every draw must be a valid profile: check one
    return out


def load_profile(spec: str | RealityProfile) -> RealityProfile:
    """``twin``, ``jetracer-stock``, ``jetracer-tatami``, ``random:<seed>`` or a profile JSON file."""
    if isinstance(spec, RealityProfile):
        spec.validate()
        return spec
    if not isinstance(spec, str) or not spec:
        raise ValueError(f"reality must be a profile name or file, got {spec!r}")
    if spec == "twin":
        return TWIN
    if spec == "jetracer-tatami":
        return TATAMI
    if spec == "jetracer-stock":
        return STOCK
    if spec.startswith("random:"):
        try:
            seed = int(spec.partition(":")[2])
        except ValueError:
            raise ValueError(f"reality {spec!r}: use random:<integer seed>") from None
        return draw_profile(np.random.default_rng(seed), name=spec)
    path = Path(spec)
    if path.is_dir():
        raise ValueError(f"reality {spec}: is a folder, not a profile file")
    if not path.exists():
        raise ValueError(f"reality {spec!r}: not a profile name (twin, jetracer-stock, jetracer-tatami, random:<seed>) or a file")
    try:
        raw = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"reality profile {spec}: not a JSON profile ({type(e).__name__}: {e})") from None
    return profile_from_dict(raw, str(path))


_TYRE_FIELDS = ("wheel_mu", "mu_spread")
"""Dynamics fields the world applies (tyre friction); every other one is a CarParams field of the same name."""


def car_params(base, d: DynamicsProfile):
    """The twin's :class:`~snowlane.sim.car.CarParams` with the profile's body, motor, steering and ESC."""
    return dataclasses.replace(base, **{f.name: getattr(d, f.name) for f in dataclasses.fields(d)
                                        if f.name not in _TYRE_FIELDS})


def draws_per_episode(p: RealityProfile) -> bool:
    """Whether the profile has per-episode random parts (they get their own seeded generator)."""
    t, c = p.track, p.camera
    return bool(p.dynamics.mu_spread or t.glare_spots or t.occluders or t.missing_segments or t.oil_patches
                or c.noise or c.drop_rate or c.jitter_s)


def format_profile(p: RealityProfile) -> str:
    """A profile as ``snowlane reality show`` prints it: each part's fields, tatami's sources beside them."""
    lines = [f"reality profile {p.name}"]
    sources = {k: v for keys, v in TATAMI_SOURCES.items() for k in keys.split()} if p.name == TATAMI.name else {}
    for part in _PARTS:
        lines.append(f"  {part}:")
        obj = getattr(p, part)
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            shown = ", ".join(f"{x:g}" for x in v) if isinstance(v, tuple) else (f"{v:g}" if isinstance(v, float) else v)
            src = sources.get(f"{part}.{f.name}") or sources.get(part, "")
            lines.append(f"    {f.name:<24}{shown!s:<22}{src}")
    return "\n".join(lines)
