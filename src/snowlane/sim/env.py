"""``snowlane/LaneKeeping-v0``: the Gymnasium env that joins world, route, camera, snow and task."""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field

import cv2
import gymnasium as gym
import numpy as np
from gymnasium import spaces

from snowlane.contract import lane
from snowlane.contract import observation as obs_contract
from snowlane.contract.camera import CameraConfig
from snowlane.sim.camera import SKY_RGB, FastRenderer, PyBulletRenderer
from snowlane.sim.car import CarParams
from snowlane.sim.emulated import ActuatorEmulator
from snowlane.sim.lens import Lens, LensRenderer
from snowlane.sim.reality import RealityProfile, car_params, draw_profile, draws_per_episode, load_profile, load_ranges
from snowlane.sim.route import Route, random_route
from snowlane.sim.snow import SNOW_LEVELS, SnowConfig, Snowfall, cover_road, hide_markers, snow_preset
from snowlane.sim.task import LaneKeepingTask, RewardConfig
from snowlane.sim.texture import Surface, bare_texture, town_texture
from snowlane.sim.town import TOWN_NAMES, load_town
from snowlane.sim.track import oil_patches, paint_features
from snowlane.sim.world import FrictionPatch, PhysicsConfig, World

OBSERVATIONS = obs_contract.OBSERVATION_MODES


@dataclass(frozen=True)
class LaneKeepingConfig:
    """Everything that defines an episode; every field is a ``gymnasium.make`` keyword."""

    observation: str = "state"
    """'state' ([d, phi, v, c0..c3], ground truth), 'image' (Dict of camera image and [v, d, phi]) or
    'perceived' (the state vector from the camera: c0..c3 by the centreline DCNN after desnowing,
    d and phi derived from them, v from the speed sensor; the camera renders at the DCNN's input
    size and ``width``/``height`` are ignored)."""
    town: str = "maple"
    """A town name, 'random:<seed>', 'random' (a new town per episode), or a comma list to draw from."""
    friction: float = 0.6
    """Tyre-road friction coefficient (paper: 0.6 training, 0.5 validation)."""
    snow: str = "heavy"
    """Snow level: 'none', 'light' or 'heavy'."""
    hidden_markers: int | None = None
    """Lane markers removed per episode (0-2); None takes the snow level's value."""
    width: int = 84
    """Camera image width (px)."""
    height: int = 84
    """Camera image height (px)."""
    renderer: str = "fast"
    """'fast' (homography) or 'pybullet' (TinyRenderer reference)."""
    low_friction_patches: int = 2
    """Ice/oil discs laid on each route."""
    patch_friction: float = 0.25
    """Friction on a patch."""
    max_episode_s: float = 60.0
    """Time limit (s): the episode is truncated after it."""
    min_route_m: float = 20.0
    """Shortest route the planner returns (m)."""
    lookahead_m: float = lane.LOOKAHEAD_M
    """Span of the centreline cubic fit ahead of the car (m)."""
    departure_m: float | None = None
    """|d| that ends the episode as a lane departure (m); None: half the lane width."""
    start_noise: bool = True
    """Start with a small random lateral and heading offset."""
    texel_m: float = 0.01
    """Road texture resolution (m per texel)."""
    desnow: bool = True
    """'perceived' mode: desnow the frame before the DCNN."""
    desnow_weights: str = ""
    """'perceived' mode: desnowing weights (empty: the shipped ones)."""
    centerline_weights: str = ""
    """'perceived' mode: centreline DCNN weights (empty: the shipped ones)."""
    camera_calibration: str = ""
    """'perceived' mode: the car camera's calibration (``snowlane camera calibrate``); perception then sees the
    frame rectified to the twin's camera (:mod:`snowlane.perception.rectify`), as the car stack does."""
    map_in_junctions: bool = False
    """'perceived' mode: inside junctions (where the camera cannot see which way the route turns) take
    d, phi, c0..c3 from the route map at the true pose, i.e. a known track map with ideal localisation
    (the car stack's map mode uses its T265 pose instead)."""
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    """Physics and control time steps."""
    car: CarParams = field(default_factory=CarParams)
    """The car body."""
    reward: RewardConfig = field(default_factory=RewardConfig)
    """Reward weights."""
    camera_mount: CameraConfig = field(default_factory=CameraConfig)
    """Camera mount and lens (its width/height are replaced by ``width``/``height``)."""
    perceived_kinematics: bool = False
    """'image' mode: d and phi of the kinematics come from the perception pipeline, as on the car (the camera
    renders at the pipeline's input size, the policy's image is that frame resized to ``width`` x ``height``)."""
    road_ahead: bool = False
    """'image' mode: put the road the frame shows in each step's info (``contract.observation.ROAD_AHEAD_KEY``, the
    twin's truth), the target of an image encoder's auxiliary head in training (``train --aux-road``); ~75 us a step,
    so off unless asked for."""
    reality: str = ""
    """Reality profile the twin plays (:mod:`snowlane.sim.reality`): 'twin', 'jetracer-tatami', 'random:<seed>',
    a profile file or a RealityProfile; empty: the plain twin. Its car, camera and track replace ``car``,
    ``camera_mount`` and (when the track sets one) ``friction``."""
    randomize: str = ""
    """Domain randomisation: 'default' or a ranges file; every episode draws its own reality profile (the ranged
    fields drawn, the rest from ``reality`` when one is given, else from jetracer-tatami)."""
    reality_devices: bool = True
    """Apply the profile's actuator models to the actions (False where the HIL twin applies them itself)."""

    def validate(self) -> None:
        if self.observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {OBSERVATIONS}, got {self.observation!r}")
        if not (isinstance(self.friction, (int, float)) and math.isfinite(self.friction) and self.friction > 0):
            raise ValueError(f"friction must be a positive number, got {self.friction!r}")
        if self.snow not in SNOW_LEVELS:
            raise ValueError(f"snow must be one of {SNOW_LEVELS}, got {self.snow!r}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"width and height must be positive, got {self.width}x{self.height}")
        if self.renderer not in ("fast", "pybullet"):
            raise ValueError(f"renderer must be 'fast' or 'pybullet', got {self.renderer!r}")
        if self.hidden_markers not in (None, 0, 1, 2):
            raise ValueError(f"hidden_markers must be None, 0, 1 or 2, got {self.hidden_markers!r}")
        if self.max_episode_s <= 0 or self.min_route_m <= 0 or self.lookahead_m <= 0:
            raise ValueError("max_episode_s, min_route_m and lookahead_m must be positive")
        if not 0 < self.patch_friction or self.low_friction_patches < 0:
            raise ValueError("patch_friction must be positive and low_friction_patches >= 0")
        for name in self.town_choices():
            if name != "random":
                load_town(name)  # raises ValueError naming the town
        self.physics.substeps()
        self.camera().validate()
        if self.reality and self.randomize == "default":
            raise ValueError("randomize 'default' draws around jetracer-tatami: with a reality, give a ranges file "
                             "(ranges around that reality, e.g. the one 'snowlane fine-tune' writes)")

    def town_choices(self) -> list[str]:
        if not isinstance(self.town, str) or not self.town.strip():
            raise ValueError(f"town must be a non-empty string, got {self.town!r}")
        if self.town == "all":
            return list(TOWN_NAMES)
        return [t.strip() for t in self.town.split(",")]

    def camera(self) -> CameraConfig:
        return dataclasses.replace(self.camera_mount, width=self.width, height=self.height)

    def snow_config(self) -> SnowConfig:
        cfg = snow_preset(self.snow)
        if self.hidden_markers is not None:
            cfg = dataclasses.replace(cfg, hidden_markers=self.hidden_markers)
        return cfg


class LaneKeepingEnv(gym.Env):
    """Lane keeping on a snowy town route with the JetRacer twin.

    Action: Box(-1, 1, (2,)) = [steering, throttle] (JetRacer: -1 full left / full
    brake). Observation: see :class:`LaneKeepingConfig`. An episode terminates on a
    lane departure, a collision, a stall or reaching the goal, and is truncated at
    ``max_episode_s``. The reward is documented in :mod:`snowlane.sim.task`.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, render_mode: str | None = None, config: LaneKeepingConfig | None = None, pipeline=None,
                 **kwargs):
        if config is not None and kwargs:
            raise TypeError("pass either config= or keyword fields, not both")
        if config is None:
            names = {f.name for f in dataclasses.fields(LaneKeepingConfig)}
            unknown = sorted(set(kwargs) - names)
            if unknown:
                raise TypeError(f"unknown LaneKeeping option(s) {unknown}; known: {sorted(names)}")
            config = LaneKeepingConfig(**kwargs)
        config.validate()
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.config = config
        self.render_mode = render_mode
        self.snow_cfg = config.snow_config()
        self.cam = config.camera()
        self.pipeline = None
        self.perceived = None
        self.policy_hw = (self.cam.height, self.cam.width)
        if config.observation == "perceived" or (config.observation == "image" and config.perceived_kinematics):
            from snowlane.perception.pipeline import PerceptionPipeline  # lazy: torch, only for perceived inputs

            self.pipeline = pipeline or PerceptionPipeline(config.desnow_weights, config.centerline_weights,
                                                           config.desnow, threads=0,
                                                           camera_calibration=config.camera_calibration)
            h, w = self.pipeline.input_hw
            self.cam = dataclasses.replace(self.cam, width=w, height=h)
        self.reality = load_profile(config.reality) if config.reality else None
        self.ranges = load_ranges(config.randomize) if config.randomize else None
        self.profile: RealityProfile | None = self.reality
        """This episode's reality profile (None: the plain twin)."""
        self.lens: Lens | None = None
        self.world = World(config.physics, config.car)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = obs_contract.observation_space(config.observation, *self.policy_hw)
        self.route: Route | None = None
        self._renderer = None
        self._texture = None

    # ---------------------------------------------------------------- episode
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        cfg = self.config
        if self.ranges is not None:  # domain randomisation: this episode's reality
            base = {"base": self.reality} if self.reality is not None else {}
            self.profile = draw_profile(rng, self.ranges, name="randomized", **base)
        profile = self.profile
        choices = cfg.town_choices()
        name = choices[int(rng.integers(len(choices)))]
        if name == "random":
            name = f"random:{int(rng.integers(2**31))}"
        self.town = load_town(name)
        self.route = random_route(self.town, rng, cfg.min_route_m)
        w = self.town.lane_width_m
        self.task = LaneKeepingTask(cfg.reward, w, cfg.car.width_m,
                                    cfg.departure_m if cfg.departure_m is not None else w / 2,
                                    cfg.physics.control_dt_s)
        patches = []
        for _ in range(cfg.low_friction_patches):
            s = float(rng.uniform(0.2, 0.9) * self.route.length)
            x, y, _ = self.route.path.at(s)
            kind = "ice" if rng.random() < 0.5 else "oil"
            patches.append(FrictionPatch(x, y, float(rng.uniform(0.15, 0.35)), cfg.patch_friction, kind))
        # a profile's own random parts draw from their own generators, so the plain draws above stay the same:
        # one for the track (laid once, whenever the texture is first built), one for each camera frame
        self.profile_rng = self.camera_rng = None
        if profile is not None and draws_per_episode(profile):
            self.profile_rng, self.camera_rng = (np.random.default_rng(s) for s in
                                                 np.random.SeedSequence(int(rng.integers(2**31))).spawn(2))
        wheel_factor, friction = (1.0, 1.0, 1.0, 1.0), cfg.friction
        self.oil = []
        if profile is not None:
            d, tr = profile.dynamics, profile.track
            self.world.set_car(car_params(cfg.car, d))
            friction = tr.mu if tr.mu > 0 else cfg.friction
            wheel_factor = np.asarray(d.wheel_mu, float)
            if self.profile_rng is not None:
                wheel_factor = np.maximum(wheel_factor * (1 + d.mu_spread * self.profile_rng.normal(size=4)), 0.3)
                self.oil = oil_patches(self.route, tr.oil_patches, tr.oil_mu, self.profile_rng)
            patches = patches + self.oil
        self.patches = patches
        self.world.restore()  # fresh PyBullet state: the same seed gives the same episode bit for bit
        self.world.configure_road(friction, patches, wheel_factor)
        self.actuation = ActuatorEmulator(profile.actuators, cfg.physics.physics_dt_s) \
            if profile is not None and cfg.reality_devices and not profile.actuators.neutral else None
        x, y, yaw = self.route.path.at(0.0)
        if cfg.start_noise:
            off, dyaw = float(rng.uniform(-0.04, 0.04)), float(rng.uniform(-0.05, 0.05))
            x, y, yaw = x - off * math.sin(yaw), y + off * math.cos(yaw), yaw + dyaw
        self.state = self.world.reset_car(x, y, yaw)
        self.proj = self.route.project(self.state.x, self.state.y, self.state.yaw)
        self.prev_action = np.zeros(2, np.float32)
        self.steps = 0
        self.max_steps = int(round(cfg.max_episode_s / cfg.physics.control_dt_s))
        self.scene_seed = int(rng.integers(2**31))
        self._texture = None  # snowy road texture, built on first use
        self._renderer = None
        self.snowfall = None
        self.hidden = []
        self.features = []
        if profile is not None:
            self.lens = _lens(profile.camera, self.cam.width, self.cam.height, self.config.camera_mount.far_m)
        self._history = [(0.0, self.state.x, self.state.y, self.state.yaw)]  # poses for the camera's latency
        self._frames: dict = {}
        self._delivered = None
        self.frame_dropped = False
        """Whether the camera dropped the frame :meth:`camera_image` last delivered (it repeated the one before)."""
        obs = self._observation()
        return obs, self._info(None, {})

    def step(self, action, actuate=None):
        """One control period. ``actuate(s) -> (steering, throttle)``, when given, is what the wheels execute at each
        physics step, ``s`` seconds into the period (the HIL twin's servo and ESC models); ``action`` is then the
        command they were sent."""
        if self.route is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (2,):
            raise ValueError(f"action must have 2 values [steering, throttle], got shape {np.shape(action)}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a.tolist()}")
        a = np.minimum(np.maximum(a, -1.0), 1.0).astype(np.float32)
        steer, throttle = float(a[0]), float(a[1])
        if actuate is None and self.actuation is not None:  # the profile's servo and ESC, at the physics rate
            t0 = self.world.time_s
            actuate = lambda s: self.actuation.apply(steer, throttle, t0 + s)  # noqa: E731
        self.state = self.world.step(steer, throttle, actuate)
        if self.lens is not None:
            self._history.append((self.world.time_s, self.state.x, self.state.y, self.state.yaw))
            del self._history[:-16]
        prev_s = self.proj.progress_m
        self.proj = self.route.project(self.state.x, self.state.y, self.state.yaw, hint=self.proj.index)
        at_goal = self.proj.progress_m >= self.route.length - 0.05
        out = self.task.outcome(self.proj, self.state, self.proj.progress_m - prev_s, a, self.prev_action, at_goal,
                                self.steps)
        self.prev_action = a
        self.steps += 1
        truncated = not out.terminated and self.steps >= self.max_steps
        obs = self._observation()
        return obs, out.reward, out.terminated, truncated, self._info(out.event, out.terms, a)

    def close(self):
        self.world.close()

    def place(self, x: float, y: float, yaw: float) -> None:
        """Put the car at rest at a pose on this episode's route (pictures of one pose under several profiles)."""
        self.state = self.world.reset_car(x, y, yaw)
        self.proj = self.route.project(x, y, yaw)
        self._history = [(self.world.time_s, x, y, yaw)]
        self._frames = {}

    # ---------------------------------------------------------------- observation
    def coefficients(self) -> np.ndarray:
        st = self.state
        return self.route.centerline_coefficients(st.x, st.y, st.yaw, self.proj.index, self.config.lookahead_m)

    def _observation(self):
        st, pr = self.state, self.proj
        if self.config.observation == "image":  # no centreline fit: the kinematics need d, phi, v only
            frame = self.camera_image(snowy=True)
            d, phi = pr.lateral_m, pr.heading_rad
            if self.pipeline is not None:  # the car's inputs: perceived d and phi, the map inside junctions
                p = self.perceived = self.pipeline(frame)
                if not (self.config.map_in_junctions and self._in_junction()):
                    d, phi = p.lateral_m, p.heading_rad
                if p.rectified is not None:
                    frame = p.rectified
                if frame.shape[:2] != self.policy_hw:
                    frame = cv2.resize(frame, self.policy_hw[::-1], interpolation=cv2.INTER_AREA)  # as the car stack
            state = obs_contract.state_vector(d, phi, st.vx, np.zeros(4))
            return obs_contract.image_observation(frame, state)
        d, phi, coef = pr.lateral_m, pr.heading_rad, None
        if self.config.observation == "perceived":
            p = self.perceived = self.pipeline(self.camera_image(snowy=True))
            if not (self.config.map_in_junctions and self._in_junction()):
                d, phi, coef = p.lateral_m, p.heading_rad, p.coefficients
        return obs_contract.state_vector(d, phi, st.vx, self.coefficients() if coef is None else coef)

    def _in_junction(self) -> bool:
        """Whether the route near the car (the contract's junction window) runs inside a junction."""
        s = self.proj.progress_m
        pts = np.array([self.route.path.at(min(max(s + d, 0.0), self.route.length))[:2]
                        for d in np.linspace(-lane.JUNCTION_BEHIND_M, lane.JUNCTION_AHEAD_M, 6)])
        return bool(self.town.in_junction(pts).any())

    def _info(self, event, terms, action=None) -> dict:
        st, pr = self.state, self.proj
        info = {
            "lateral_error_m": pr.lateral_m, "heading_error_rad": pr.heading_rad, "speed_mps": st.vx,
            "lane_width_m": self.town.lane_width_m, "friction": float(self.world.wheel_mu.min()),
            "progress_m": pr.progress_m, "route_length_m": self.route.length, "curvature": pr.curvature,
            "curvature_ahead": self.route.curvature_ahead(pr.index, self.config.lookahead_m),
            "slip_angle_rad": st.slip_angle, "event": event, "time_s": self.world.time_s,
            "x": st.x, "y": st.y, "yaw": st.yaw, "town": self.town.name,
        }
        if self.config.road_ahead and self.config.observation == "image":  # an auxiliary head's target, not an input
            info[obs_contract.ROAD_AHEAD_KEY] = obs_contract.road_ahead(self.coefficients(), info["curvature_ahead"])
        if self.perceived is not None:
            info["perceived_lateral_m"] = self.perceived.lateral_m
            info["perceived_heading_rad"] = self.perceived.heading_rad
        if action is not None:
            info["steering"], info["throttle"] = float(action[0]), float(action[1])
        for k, v in terms.items():
            info[f"reward_{k}"] = v
        return info

    # ---------------------------------------------------------------- camera
    def road_texture(self) -> np.ndarray:
        """This episode's road texture: the town's (or the profile's track), with the track's features,
        snow cover and hidden markers."""
        if self._texture is None:
            tr = self.profile.track if self.profile is not None else None
            surface = Surface(tr.surface, tr.line_rgb, tr.line_width_m) if tr is not None else Surface()
            winter = self.config.snow != "none" and surface.kind == "asphalt"
            base, frame = town_texture(self.town.name, self.config.texel_m, winter=winter, surface=surface)
            bare = bare_texture(self.town.name, self.config.texel_m) if surface.kind == "tatami" else None
            tex = base.copy()
            rng = np.random.default_rng(self.scene_seed)
            self.hidden = hide_markers(tex, frame, self.route, self.town, self.snow_cfg, rng, surface.line_width_m, bare)
            if tr is not None and self.profile_rng is not None:
                self.features = paint_features(tex, frame, self.route, self.town, tr, self.oil, self.profile_rng, bare)
            cover_road(tex, frame, self.route, self.town, self.snow_cfg, rng)
            if self.lens is not None:
                tex = self.lens.tone(tex)  # the camera's exposure, white balance and gamma (see sim/lens.py)
            self._texture, self._frame = tex, frame
            self.snowfall = Snowfall(self.snow_cfg, self.cam, self.scene_seed)
        return self._texture

    @property
    def texture_frame(self):
        """Placement of :meth:`road_texture` in the world (a :class:`TextureFrame`)."""
        self.road_texture()
        return self._frame

    def renderer(self):
        if self._renderer is None:
            tex = self.road_texture()
            cam = self.lens.render_camera if self.lens is not None else self.cam
            if self.config.renderer == "fast":
                if self.lens is not None and self.lens.maps is not None:  # drawn in the lens's geometry at once
                    self._renderer = LensRenderer(self.lens, tex, self._frame)
                else:
                    self._renderer = FastRenderer(cam, tex, self._frame)
                if self.lens is not None:
                    self._renderer.sky_rgb = tuple(int(v) for v in self.lens.tone(np.array([[SKY_RGB]], np.uint8))[0, 0])
            else:
                self._renderer = PyBulletRenderer(cam, tex, self._frame, self.world.client)
        return self._renderer

    def camera_image(self, snowy: bool = True) -> np.ndarray:
        """The front camera's RGB frame now; ``snowy=False`` gives the same frame without snowfall.

        Under a reality profile it is what the real camera delivers: the scene its latency ago, through
        its lens and sensor, and on a dropped frame the previous one again."""
        if self.lens is None:
            return self.twin_frame(self.state.x, self.state.y, self.state.yaw, snowy)
        key = (self.steps, snowy)
        if key not in self._frames:  # one delivered frame per step, however often it is asked for
            self._frames = {k: v for k, v in self._frames.items() if k[0] == self.steps}
            self._frames[key] = self._real_frame(snowy)
        self.frame_dropped = self._frames[key][1]
        return self._frames[key][0]

    def twin_frame(self, x: float, y: float, yaw: float, snowy: bool = True) -> np.ndarray:
        """The plain twin's camera frame from a pose (no profile's lens or sensor), with this step's snowfall."""
        img = self.renderer().render(x, y, yaw)
        return self.snowfall.apply(img, self.steps) if snowy else img

    def _real_frame(self, snowy: bool) -> tuple[np.ndarray, bool]:
        c, prng = self.profile.camera, self.camera_rng
        if snowy and self._delivered is not None and prng is not None and c.drop_rate and prng.random() < c.drop_rate:
            return self._delivered, True  # the camera delivered nothing new
        late = c.latency_s + (abs(float(prng.normal(0.0, c.jitter_s))) if prng is not None and c.jitter_s else 0.0)
        x, y, yaw = self._pose_at(self.world.time_s - late)
        renderer = self.renderer()
        img = renderer.render(x, y, yaw)
        if not isinstance(renderer, LensRenderer):
            img = self.lens.geometry(img)
        img = self.snowfall.apply(img, self.steps) if snowy else img  # the flakes fall in the delivered frame
        img = self.lens.finish(img, self.state.vx, prng)
        if snowy:
            self._delivered = img
        return img, False

    def _pose_at(self, t: float) -> tuple[float, float, float]:
        """The car's pose at sim time ``t`` (linear between control steps; the oldest kept before them)."""
        h = self._history
        if t >= h[-1][0]:
            return h[-1][1:]
        for (t0, *a), (t1, *b) in zip(h[-2::-1], h[::-1]):
            if t >= t0:
                w = (t - t0) / (t1 - t0)
                return (a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1]),
                        a[2] + w * math.remainder(b[2] - a[2], math.tau))
        return h[0][1:]

    def render(self):
        """A top-down chase view (heading up, 4 m across) beside the camera image."""
        if self.render_mode != "rgb_array":
            return None
        tex = self.road_texture()
        frame = self._frame
        st = self.state
        size, span = 320, 4.0
        scale = size / span  # px per m
        c = frame.to_pixels(np.array([st.x, st.y]))
        k = scale * frame.texel_m
        ang = math.degrees(st.yaw) - 90.0  # rotate so the heading points up
        m = cv2.getRotationMatrix2D((float(c[0]), float(c[1])), -ang, k)
        m[:, 2] += np.array([size / 2, size * 0.7]) - c
        ground = tuple(int(v) for v in tex[0, 0])  # beyond the town's texture: more of the same ground
        top = cv2.warpAffine(tex, m, (size, size), flags=cv2.INTER_AREA, borderValue=ground)
        route_px = frame.to_pixels(self.route.path.points()[::10])
        pts = (route_px @ m[:, :2].T + m[:, 2]).astype(np.int32)
        cv2.polylines(top, [pts], False, (40, 120, 255), 1, cv2.LINE_AA)
        for q in self.patches:
            pc = frame.to_pixels(np.array([q.x, q.y])) @ m[:, :2].T + m[:, 2]
            cv2.circle(top, tuple(int(v) for v in pc), int(q.radius_m * scale), (150, 60, 200), 1, cv2.LINE_AA)
        L, W = self.config.car.length_m * scale, self.config.car.width_m * scale
        cx, cy = size / 2, size * 0.7
        cv2.rectangle(top, (int(cx - W / 2), int(cy - L / 2)), (int(cx + W / 2), int(cy + L / 2)), (220, 40, 40), 2)
        cam = cv2.resize(self.camera_image(snowy=True), (size, size), interpolation=cv2.INTER_NEAREST)
        img = np.concatenate([top, cam], axis=1)
        text = f"d={self.proj.lateral_m:+.3f} m  phi={self.proj.heading_rad:+.2f}  v={st.vx:.2f} m/s"
        cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        return img


@functools.lru_cache(maxsize=16)
def _lens(camera, width: int, height: int, far_m: float) -> Lens:
    """One lens per camera profile and size (its remap is precomputed once)."""
    return Lens(camera, width, height, far_m)
