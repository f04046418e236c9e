"""The JetRacer-like car in PyBullet: primitive shapes, Ackermann steering, open differential.

The body knows nothing of roads or rewards. It takes the JetRacer's normalised
commands (``steering``, ``throttle`` in [-1, 1]; -1 full left / full brake) and turns
them into joint targets and motor torques; tyre forces come from PyBullet's contact
friction, so the car really slides when ``mu`` is low.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from snowlane.sim.bullet import pb


@dataclass(frozen=True)
class CarParams:
    """Dimensions and drive of a 1:10 JetRacer (Waveshare JetRacer Pro class)."""

    length_m: float = 0.39
    """Chassis length (m)."""
    width_m: float = 0.19
    """Overall width including wheels (m)."""
    chassis_height_m: float = 0.06
    """Height of the chassis box (m)."""
    wheelbase_m: float = 0.26
    """Front to rear axle (m)."""
    track_m: float = 0.16
    """Left to right wheel centres (m)."""
    wheel_radius_m: float = 0.033
    """Tyre radius (m)."""
    wheel_width_m: float = 0.028
    """Tyre width (m)."""
    mass_kg: float = 2.6
    """Chassis mass incl. Jetson, battery, T265 (kg); each wheel adds ``wheel_mass_kg``."""
    wheel_mass_kg: float = 0.06
    """Mass of one wheel (kg)."""
    cog_height_m: float = 0.05
    """Height of the chassis centre of mass above the ground (m)."""
    max_steer_rad: float = 0.44
    """Road-wheel angle at steering = +-1 (rad)."""
    steer_rate_rad_s: float = 6.0
    """Servo slew rate of the road wheels (rad/s)."""
    max_speed_mps: float = 4.0
    """Motor free-running speed at throttle = 1 (m/s)."""
    stall_force_n: float = 12.0
    """Total drive force at zero speed and full throttle (N)."""
    brake_force_n: float = 14.0
    """Total braking force at throttle = -1 while moving forward (N), on all wheels."""
    reverse_speed_mps: float = 1.0
    """Reverse speed at throttle = -1 when stopped (m/s)."""
    drive: str = "rear"
    """'rear' (open differential on the rear axle) or 'all' (locked, all four wheels)."""
    cog_forward_m: float = 0.0
    """Chassis centre of mass ahead of mid-axles (m)."""
    steer_asymmetry: float = 0.0
    """Left lock minus right lock over their mean (a reality profile's uneven linkage)."""
    rolling_resistance: float = 0.0
    """Rolling-resistance coefficient: a force c * m * g against the motion (N per N of weight)."""
    esc_deadband: float = 0.0
    """|throttle| below this does nothing (the ESC's neutral band)."""
    battery_sag_per_min: float = 0.0
    """Throttle authority lost per minute the car has been driven (fraction)."""


@dataclass(frozen=True)
class CarState:
    """Kinematic state of the car body, world frame unless stated."""

    x: float
    y: float
    yaw: float
    vx: float
    """Forward speed in the body frame (m/s)."""
    vy: float
    """Leftward speed in the body frame (m/s)."""
    yaw_rate: float
    """rad/s."""
    up_z: float
    """z component of the body's up axis (1 upright, < 0.5 tipped over)."""
    steer_rad: float
    """Mean front road-wheel angle (rad)."""

    @property
    def speed(self) -> float:
        return math.hypot(self.vx, self.vy)

    @property
    def slip_angle(self) -> float:
        """Body side-slip angle beta = atan2(vy, vx) (rad); 0 when nearly stopped."""
        if abs(self.vx) < 0.2:
            return 0.0
        return math.atan2(self.vy, abs(self.vx))


# link indices of the multibody built below
_STEER_L, _WHEEL_FL, _STEER_R, _WHEEL_FR, _WHEEL_RL, _WHEEL_RR = range(6)
WHEELS = (_WHEEL_FL, _WHEEL_FR, _WHEEL_RL, _WHEEL_RR)
_STEERS, _REAR = (_STEER_L, _STEER_R), (_WHEEL_RL, _WHEEL_RR)


class JetRacerBody:
    """The car as a PyBullet multibody in an existing client."""

    def __init__(self, client: int, params: CarParams = CarParams()):
        if params.drive not in ("rear", "all"):
            raise ValueError(f"CarParams.drive must be 'rear' or 'all', got {params.drive!r}")
        self.client = client
        self.p = params
        self.body = self._build()
        self._steer_target = 0.0
        self._steer_sent: float | None = None
        """The road-wheel angle whose Ackermann targets the knuckles' motors hold."""
        self._torques = None
        self._mu = None
        self._braking = False
        self.driven_s = 0.0
        """Seconds driven since the body was built (battery sag)."""
        hl, ht = params.wheelbase_m / 2, params.track_m / 2
        self._wheel_local = np.array([[hl, ht], [hl, -ht], [-hl, ht], [-hl, -ht]])
        p = params
        self._rolling_n = p.rolling_resistance * (p.mass_kg + 4 * p.wheel_mass_kg) * 9.81
        """The rolling resistance force (N); :meth:`apply`'s constants are computed once: a reality profile's
        servo and ESC call it at the physics rate."""

    def _build(self) -> int:
        p, c = self.p, self.client
        half = [p.length_m / 2, (p.track_m - p.wheel_width_m) / 2, p.chassis_height_m / 2]
        chassis_col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
        chassis_vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=[0.1, 0.2, 0.7, 1],
                                           physicsClientId=c)
        wheel_col = pb.createCollisionShape(pb.GEOM_SPHERE, radius=p.wheel_radius_m, physicsClientId=c)
        wheel_vis = pb.createVisualShape(pb.GEOM_CYLINDER, radius=p.wheel_radius_m, length=p.wheel_width_m,
                                         rgbaColor=[0.05, 0.05, 0.05, 1], physicsClientId=c)
        knuckle_col = -1
        # chassis origin at the centre of the axles' midpoint, at wheel-centre height
        zc = p.cog_height_m - p.wheel_radius_m
        fx, rx, hy = p.wheelbase_m / 2, -p.wheelbase_m / 2, p.track_m / 2
        wheel_rot = pb.getQuaternionFromEuler([math.pi / 2, 0, 0])
        masses = [0.01, p.wheel_mass_kg, 0.01, p.wheel_mass_kg, p.wheel_mass_kg, p.wheel_mass_kg]
        cols = [knuckle_col, wheel_col, knuckle_col, wheel_col, wheel_col, wheel_col]
        vis = [-1, wheel_vis, -1, wheel_vis, wheel_vis, wheel_vis]
        pos = [[fx, hy, 0], [0, 0, 0], [fx, -hy, 0], [0, 0, 0], [rx, hy, 0], [rx, -hy, 0]]
        orn = [[0, 0, 0, 1], wheel_rot, [0, 0, 0, 1], wheel_rot, wheel_rot, wheel_rot]
        parents = [0, 1, 0, 3, 0, 0]
        joint_types = [pb.JOINT_REVOLUTE] * 6
        # wheel axes are local z of the rotated wheel frame (the cylinder axis, along body y)
        axes = [[0, 0, 1], [0, 0, 1], [0, 0, 1], [0, 0, 1], [0, 0, 1], [0, 0, 1]]
        body = pb.createMultiBody(
            baseMass=p.mass_kg, baseCollisionShapeIndex=chassis_col, baseVisualShapeIndex=chassis_vis,
            basePosition=[0, 0, p.wheel_radius_m], baseInertialFramePosition=[p.cog_forward_m, 0, zc],
            linkMasses=masses, linkCollisionShapeIndices=cols, linkVisualShapeIndices=vis,
            linkPositions=pos, linkOrientations=orn,
            linkInertialFramePositions=[[0, 0, 0]] * 6, linkInertialFrameOrientations=[[0, 0, 0, 1]] * 6,
            linkParentIndices=parents, linkJointTypes=joint_types, linkJointAxis=axes,
            physicsClientId=c)
        for j in range(6):  # free wheels and knuckles: no default motors, no damping
            pb.changeDynamics(body, j, linearDamping=0, angularDamping=0, physicsClientId=c)
        _free_joints(c, body)
        pb.changeDynamics(body, -1, linearDamping=0, angularDamping=0, physicsClientId=c)
        for w in WHEELS:
            pb.changeDynamics(body, w, rollingFriction=0.0, spinningFriction=0.0, physicsClientId=c)
        # the chassis never touches the road; only wheels do
        pb.setCollisionFilterGroupMask(body, -1, 2, 0, physicsClientId=c)
        return body

    def set_friction(self, mu: tuple[float, float, float, float] | float) -> None:
        """Tyre-road friction coefficient per wheel (FL, FR, RL, RR); the road's is 1."""
        mu = (mu,) * 4 if np.isscalar(mu) else tuple(mu)
        if mu == self._mu:
            return
        for w, m in zip(WHEELS, mu):
            pb.changeDynamics(self.body, w, lateralFriction=float(m), physicsClientId=self.client)
        self._mu = mu

    def reset(self, x: float, y: float, yaw: float, speed: float = 0.0, yaw_rate: float = 0.0,
              steer_rad: float = 0.0) -> None:
        """Put the car at a pose, rolling forward at ``speed``, turning at ``yaw_rate``, its road wheels at
        ``steer_rad`` (+ left; a replay starts mid-drive from a measured state)."""
        c = self.client
        pb.resetBasePositionAndOrientation(self.body, [x, y, self.p.wheel_radius_m],
                                           pb.getQuaternionFromEuler([0, 0, yaw]), physicsClientId=c)
        v = [speed * math.cos(yaw), speed * math.sin(yaw), 0]
        pb.resetBaseVelocity(self.body, v, [0, 0, yaw_rate], physicsClientId=c)
        left, right = _ackermann(steer_rad, self.p.wheelbase_m, self.p.track_m)
        for j in range(6):
            wv = speed / self.p.wheel_radius_m if j in WHEELS else 0.0
            angle = left if j == _STEER_L else right if j == _STEER_R else 0.0
            pb.resetJointState(self.body, j, angle, wv, physicsClientId=c)
        self._steer_target = -steer_rad  # the servo's target is kept in JetRacer's sign (+ right)
        self._steer_sent = None  # resetJointState leaves the knuckles' motor targets where they were: send anew
        _free_joints(c, self.body)  # ... and the brakes on: a new start has none
        self._braking = False

    def reset_commands(self) -> None:
        """Forget servo position, drive torques, brakes and tyre friction (after a state restore).

        ``restoreState`` restores positions, velocities and contacts, not the joints' motors: brakes held when an
        episode ended would stay on through the next one (a car at full throttle crawling at 0.5 m/s, until its
        next brake released them), so every motor is freed as at construction."""
        _free_joints(self.client, self.body)
        self._steer_target = 0.0
        self._steer_sent = None
        self._torques = None
        self._mu = None
        self._braking = False

    def wheel_positions(self, state: CarState) -> np.ndarray:
        """World (x, y) of the four tyre contact points, FL, FR, RL, RR."""
        c, s = math.cos(state.yaw), math.sin(state.yaw)
        return np.array([state.x, state.y]) + self._wheel_local @ np.array([[c, s], [-s, c]])

    def rear_speed(self) -> float:
        """Forward speed of the driven rear wheels' rims (m/s)."""
        wheels = pb.getJointStates(self.body, _REAR, physicsClientId=self.client)
        # wheel joint axis is body -y after the +90 deg roll, so forward rolling is a negative rate
        return -0.5 * (wheels[0][1] + wheels[1][1]) * self.p.wheel_radius_m

    def apply(self, steering: float, throttle: float, dt: float) -> None:
        """Set joint targets and motor torques held for the next ``dt`` seconds."""
        p, c, b = self.p, self.client, self.body
        # servo: slew-rate-limited road-wheel angle, Ackermann split between the knuckles
        target = (-1.0 if steering < -1.0 else 1.0 if steering > 1.0 else steering) * p.max_steer_rad
        if p.steer_asymmetry:  # JetRacer: steering < 0 turns left
            target *= 1.0 + (0.5 if target < 0 else -0.5) * p.steer_asymmetry
        step = p.steer_rate_rad_s * dt
        move = target - self._steer_target
        self._steer_target += -step if move < -step else step if move > step else move
        delta = self._steer_target
        # JetRacer: steering +1 is full right, i.e. a negative (clockwise) road-wheel angle
        if delta != self._steer_sent:  # PyBullet keeps a motor's target: an unchanged one is not re-sent
            left, right = _ackermann(-delta, p.wheelbase_m, p.track_m)
            pb.setJointMotorControlArray(b, _STEERS, pb.POSITION_CONTROL, targetPositions=(left, right),
                                         forces=(5.0, 5.0), positionGains=(0.5, 0.5), physicsClientId=c)
            self._steer_sent = delta
        # drive: DC motor (force falls linearly to zero at free speed) through an open differential
        wheels = pb.getJointStates(b, _REAR, physicsClientId=c)  # rear_speed(), inlined
        rear_speed = -0.5 * (wheels[0][1] + wheels[1][1]) * p.wheel_radius_m
        throttle = -1.0 if throttle < -1.0 else 1.0 if throttle > 1.0 else throttle
        if p.esc_deadband and abs(throttle) < p.esc_deadband:
            throttle = 0.0
        if p.battery_sag_per_min:  # the body's driving time is not reset between episodes: a session's battery
            self.driven_s += dt
            throttle *= max(1.0 - p.battery_sag_per_min * self.driven_s / 60.0, 0.2)
        r, stall = p.wheel_radius_m, p.stall_force_n
        if throttle >= 0.0:
            force = stall * (throttle - rear_speed / p.max_speed_mps)
            force = -stall if force < -stall else stall if force > stall else force
            brake = 0.0
        elif rear_speed > 0.05:  # negative throttle while moving forward brakes
            force, brake = 0.0, -throttle * p.brake_force_n
        else:  # ... and reverses when stopped
            force = stall * (throttle * p.reverse_speed_mps / p.max_speed_mps - rear_speed / p.max_speed_mps)
            force = -stall if force < -stall else stall if force > stall else force
            brake = 0.0
        if p.rolling_resistance and abs(rear_speed) > 0.01:  # against the motion, through the drive
            force -= math.copysign(self._rolling_n, rear_speed)
        self._torques = None
        if p.drive == "rear":  # open differential: equal torque on both rear wheels
            self._torques = (-force * r / 2,) * 2
        else:  # locked: all wheels held at one speed (the understeering case)
            v = p.max_speed_mps * throttle / r
            pb.setJointMotorControlArray(b, list(WHEELS), pb.VELOCITY_CONTROL, targetVelocities=[-v] * 4,
                                         forces=[stall * r / 4] * 4, physicsClientId=c)
        if brake > 0.0:  # brakes on all wheels: velocity motors towards zero with limited torque
            pb.setJointMotorControlArray(b, list(WHEELS), pb.VELOCITY_CONTROL, targetVelocities=[0.0] * 4,
                                         forces=[brake * r / 4] * 4, physicsClientId=c)
            self._braking = True
        elif self._braking and p.drive == "rear":  # release the brakes once
            pb.setJointMotorControlArray(b, list(WHEELS), pb.VELOCITY_CONTROL, targetVelocities=[0.0] * 4,
                                         forces=[0.0] * 4, physicsClientId=c)
            self._braking = False

    def hold(self) -> None:
        """Re-apply the drive torques before each physics step (PyBullet clears them)."""
        if self._torques is not None:
            pb.setJointMotorControlArray(self.body, _REAR, pb.TORQUE_CONTROL,
                                         forces=self._torques, physicsClientId=self.client)

    def state(self) -> CarState:
        c, b = self.client, self.body
        pos, orn = pb.getBasePositionAndOrientation(b, physicsClientId=c)
        lin, ang = pb.getBaseVelocity(b, physicsClientId=c)
        qx, qy, qz, qw = orn
        yaw = math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
        up_z = 1 - 2 * (qx * qx + qy * qy)
        cy, sy = math.cos(yaw), math.sin(yaw)
        vx = lin[0] * cy + lin[1] * sy
        vy = -lin[0] * sy + lin[1] * cy
        return CarState(pos[0], pos[1], yaw, vx, vy, ang[2], up_z, -self._steer_target)


def _free_joints(client: int, body: int) -> None:
    """No motor on any wheel or knuckle (PyBullet gives each joint a velocity motor by default)."""
    pb.setJointMotorControlArray(body, list(range(6)), pb.VELOCITY_CONTROL, targetVelocities=[0.0] * 6,
                                 forces=[0.0] * 6, physicsClientId=client)


def _ackermann(delta: float, wheelbase: float, track: float) -> tuple[float, float]:
    """Left and right road-wheel angles for a bicycle-model angle ``delta`` (+ left)."""
    if abs(delta) < 1e-6:
        return 0.0, 0.0
    radius = wheelbase / math.tan(delta)
    return math.atan(wheelbase / (radius - track / 2)), math.atan(wheelbase / (radius + track / 2))
