"""The PyBullet world: a client, a flat road plane, tyre friction and low-friction patches."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from snowlane.sim.bullet import pb
from snowlane.sim.car import CarParams, CarState, JetRacerBody


@dataclass(frozen=True)
class FrictionPatch:
    """A disc of lower friction on the road (ice, oil)."""

    x: float
    y: float
    radius_m: float
    mu: float
    kind: str = "ice"


@dataclass(frozen=True)
class PhysicsConfig:
    physics_dt_s: float = 1.0 / 90.0
    """PyBullet step (s). 90 Hz turns the same circles as 240 Hz within 1 % at mu = 0.9
    and 6 % at mu = 0.3 (README), at 3 steps per control period instead of 8."""
    control_dt_s: float = 1.0 / 30.0
    """Control period (s): the camera rate; a whole multiple of ``physics_dt_s``."""
    solver_iterations: int = 10
    """PyBullet constraint-solver iterations per step."""

    def substeps(self) -> int:
        """Physics steps per control step; raises ``ValueError`` unless it is a whole number."""
        if self.physics_dt_s <= 0 or self.control_dt_s <= 0:
            raise ValueError(f"physics_dt_s and control_dt_s must be positive, got "
                             f"{self.physics_dt_s} and {self.control_dt_s}")
        n = self.control_dt_s / self.physics_dt_s
        if abs(n - round(n)) > 1e-6 or round(n) < 1:
            raise ValueError(f"control_dt_s ({self.control_dt_s}) must be a whole multiple of "
                             f"physics_dt_s ({self.physics_dt_s})")
        return int(round(n))


class World:
    """One PyBullet client with the ground and one car. Use as a context manager."""

    def __init__(self, physics: PhysicsConfig = PhysicsConfig(), car: CarParams = CarParams()):
        self.physics = physics
        self.substeps = physics.substeps()
        self.client = pb.connect(pb.DIRECT)
        self.car_params = car
        self._populate()
        self._initial_state = None
        self.mu = 0.6
        self.patches: list[FrictionPatch] = []
        self._patch_arr = None
        self._patch_reach = []
        self.wheel_mu = None
        self.wheel_factor = np.ones(4)
        self.time_s = 0.0
        self.trace: list | None = None
        """Set to a list to get the car's state after each physics step but the last of every control
        period, as (time, CarState) (the HIL twin samples its T265 from them)."""

    def set_car(self, car: CarParams) -> None:
        """Rebuild the world for another car (a reality profile's body); nothing happens for the same one."""
        if car == self.car_params:
            return
        pb.resetSimulation(physicsClientId=self.client)
        self.car_params = car
        self._populate()
        self._initial_state = None

    def _populate(self) -> None:
        c = self.client
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        pb.setPhysicsEngineParameter(fixedTimeStep=self.physics.physics_dt_s,
                                     numSolverIterations=self.physics.solver_iterations,
                                     deterministicOverlappingPairs=1, physicsClientId=c)
        plane = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=c)
        self.ground = pb.createMultiBody(0, plane, physicsClientId=c)
        pb.changeDynamics(self.ground, -1, lateralFriction=1.0, restitution=0.0, physicsClientId=c)
        self.car = JetRacerBody(c, self.car_params)

    def restore(self) -> None:
        """Return PyBullet to the state right after construction (bodies, contacts, solver caches).

        Restoring a saved state is ~10x cheaper than rebuilding the bodies and, like a
        rebuild, leaves nothing of the previous episode behind (a test checks bit-for-bit
        equality with a fresh world).
        """
        if self._initial_state is None:
            self._initial_state = pb.saveState(physicsClientId=self.client)
        else:
            pb.restoreState(stateId=self._initial_state, physicsClientId=self.client)
        self.car.reset_commands()

    def close(self) -> None:
        if self.client is not None and pb.isConnected(self.client):
            pb.disconnect(self.client)
        self.client = None

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def configure_road(self, mu: float, patches: list[FrictionPatch] = (), wheel_factor=(1.0, 1.0, 1.0, 1.0)) -> None:
        """The road's friction, its low-friction patches, and each tyre's factor on them (FL, FR, RL, RR)."""
        if not (math.isfinite(mu) and mu > 0):
            raise ValueError(f"friction must be a positive number, got {mu}")
        self.mu = float(mu)
        self.wheel_factor = np.asarray(wheel_factor, float)
        self._uniform = bool(np.all(self.wheel_factor == 1.0))
        self._base_mu = self.mu * self.wheel_factor
        self.patches = list(patches)
        for q in self.patches:
            if not (q.mu > 0 and q.radius_m > 0):
                raise ValueError(f"friction patch needs positive mu and radius, got {q}")
        reach = 0.5 * math.hypot(self.car.p.wheelbase_m, self.car.p.track_m)
        self._patch_reach = [(q.x, q.y, (q.radius_m + reach) ** 2) for q in self.patches]
        self.wheel_mu = None
        self._patch_arr = np.array([[q.x, q.y, q.radius_m, q.mu] for q in self.patches]) \
            if self.patches else None

    def friction_at(self, xy: np.ndarray) -> np.ndarray:
        """Road friction at each (x, y): the base ``mu`` or the lowest patch covering it."""
        mu = np.full(len(xy), self.mu)
        if self._patch_arr is not None:
            d = np.hypot(xy[:, None, 0] - self._patch_arr[None, :, 0], xy[:, None, 1] - self._patch_arr[None, :, 1])
            inside = d < self._patch_arr[None, :, 2]
            pm = np.where(inside, self._patch_arr[None, :, 3], np.inf).min(axis=1)
            mu = np.minimum(mu, pm)
        return mu

    def reset_car(self, x: float, y: float, yaw: float, speed: float = 0.0, yaw_rate: float = 0.0,
                  steer_rad: float = 0.0) -> CarState:
        self.car.reset(x, y, yaw, speed, yaw_rate, steer_rad)
        self.time_s = 0.0
        st = self.car.state()
        self._update_tyres(st)
        return st

    def _update_tyres(self, st: CarState) -> None:
        near = False
        for px, py, reach2 in self._patch_reach:
            if (st.x - px) ** 2 + (st.y - py) ** 2 < reach2:
                near = True
                break
        if near:
            self.wheel_mu = self.friction_at(self.car.wheel_positions(st)) * self.wheel_factor
            self.car.set_friction(tuple(self.wheel_mu.tolist()))
        elif self.wheel_mu is not self._base_mu:  # no patch within reach of any wheel
            self.wheel_mu = self._base_mu
            self.car.set_friction(self.mu if self._uniform else tuple(self._base_mu.tolist()))

    def step(self, steering: float, throttle: float, actuate=None) -> CarState:
        """Advance one control period with constant commands, or with ``actuate(s) -> (steering, throttle)``
        evaluated at every physics step, ``s`` seconds into the period (actuator models whose dead time and
        lags act within the period)."""
        if actuate is None:
            # motor and servo targets are set once per control period: the motor's speed time
            # constant (~1 s) and the servo's slew are far slower than the 33 ms period
            self.car.apply(steering, throttle, self.physics.control_dt_s)
        dt = self.physics.physics_dt_s
        if self.trace is not None:
            self.trace.clear()
        car, client, trace = self.car, self.client, self.trace
        apply, hold, step = car.apply, car.hold, pb.stepSimulation  # looked up once: the loop runs at 90 Hz
        for i in range(self.substeps):
            if actuate is not None:
                s, th = actuate(i * dt)
                apply(s, th, dt)
            hold()
            step(physicsClientId=client)
            if trace is not None and i < self.substeps - 1:  # the last one is the state returned below
                trace.append((self.time_s + (i + 1) * dt, car.state()))
        self.time_s += self.physics.control_dt_s
        st = self.car.state()
        self._update_tyres(st)  # tyre friction follows the patch under each wheel, once per period
        return st
