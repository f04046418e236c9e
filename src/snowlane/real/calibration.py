"""JetRacer calibration (``steering_gain``, ``steering_offset``, ``throttle_gain``) and command limits."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

from snowlane.contract.files import read_json


@dataclass(frozen=True)
class Calibration:
    """What ``jetracer.nvidia_racecar.NvidiaRacecar`` needs, plus the stack's own command limits.

    Servo value = steering * steering_gain + steering_offset; ESC value = throttle * throttle_gain
    (NvidiaRacecar's formula; its defaults are -0.65, 0 and 0.8).
    """

    steering_gain: float = -0.65
    steering_offset: float = 0.0
    throttle_gain: float = 0.8
    max_throttle: float = 1.0
    """Largest |throttle| the stack sends."""
    steering_rate: float = 12.0
    """Largest steering change per second (full lock to lock in ~0.17 s)."""
    throttle_rate: float = 6.0
    """Largest throttle change per second."""

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"calibration {f.name} must be a finite number, got {v!r}")
        if not 0 < abs(self.steering_gain) <= 1 or not 0 < self.throttle_gain <= 1:
            raise ValueError("calibration steering_gain must be in [-1, 0) or (0, 1], throttle_gain in (0, 1]")
        if abs(self.steering_offset) > 0.5:
            raise ValueError(f"calibration steering_offset must be within +-0.5, got {self.steering_offset}")
        if not 0 < self.max_throttle <= 1 or self.steering_rate <= 0 or self.throttle_rate <= 0:
            raise ValueError("calibration max_throttle must be in (0, 1] and the rates positive")

    def servo(self, steering: float) -> float:
        return max(-1.0, min(1.0, steering * self.steering_gain + self.steering_offset))

    def esc(self, throttle: float) -> float:
        return max(-1.0, min(1.0, throttle * self.throttle_gain))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(dataclasses.asdict(self), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> "Calibration":
        data = read_json(path, "calibration file")
        if not isinstance(data, dict):
            raise ValueError(f"calibration file {path} must hold a JSON object")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"calibration file {path}: unknown field(s) {unknown}; known: {sorted(names)}")
        cal = cls(**data)
        cal.validate()
        return cal


class CommandLimiter:
    """Clips commands to [-1, 1] (throttle to max_throttle) and limits their rate of change."""

    def __init__(self, cal: Calibration):
        self.cal = cal
        self.last: tuple[float, float] | None = None
        self.last_t: float | None = None

    def reset(self) -> None:
        self.last = self.last_t = None

    def __call__(self, steering: float, throttle: float, t: float) -> tuple[float, float]:
        if not (math.isfinite(steering) and math.isfinite(throttle)):
            steering, throttle = 0.0, 0.0  # a policy that emits NaN must not reach the servo
        s = max(-1.0, min(1.0, steering))
        th = max(-self.cal.max_throttle, min(self.cal.max_throttle, throttle))
        if self.last is not None and self.last_t is not None:
            dt = max(t - self.last_t, 0.0)
            ds, dth = self.cal.steering_rate * dt, self.cal.throttle_rate * dt
            s = min(max(s, self.last[0] - ds), self.last[0] + ds)
            th = min(max(th, self.last[1] - dth), self.last[1] + dth)
        self.last, self.last_t = (s, th), t
        return s, th
