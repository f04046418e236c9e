"""``snowlane fine-tune POLICY --data DIR``: a sim-trained policy plus a few minutes of recorded real driving
-> a policy that drives the real car better.

Three methods, one update rule (the agent's own, :mod:`snowlane.agents.feedforward` /
:mod:`snowlane.agents.recurrent`, adversary included, so the action robustness is not tuned away):

* ``twin`` (real -> sim -> real): continue training in the twin calibrated by ``snowlane identify``
  (its profile; run on the data when none is given), every episode a draw within ``narrow`` of the
  identified values, on the car's inputs (the perception pipeline, adapted weights when given, the map
  inside junctions);
* ``hybrid``: the recorded transitions (rewards the car computed from its own perception) and fresh
  rollouts in the calibrated twin, sampled half and half (RLPD, Ball et al. 2023: symmetric sampling,
  LayerNorm critics, ``utd`` updates per step), with TD3+BC's behaviour term on the recorded half
  (:func:`snowlane.agents.robust.behaviour_regularised`) so the policy stays where the data supports it;
* ``offline``: the recorded transitions alone, the same regularised update, no twin.

AR-RDPG learns on windows with burn-in cut from the recorded drives (the replay keeps whole drives);
AR-CADPG's encoder, trained by the critic, adapts on the recorded frames (rectified to the twin's camera
when ``camera_calibration`` is given, as the car stack does).

Held-out drives (``holdout``, whole drives, never trained on) score before and after without any truth:
offline, the policy's commands on the recorded observations (distance to what was sent, smoothness);
and, when a calibrated twin is at hand, closed loop on the held-out drives' own routes (their town and
episode seeds, from the recording's metadata), scored as the car scores itself: the reward from its
perceived inputs, its perceived lateral error, the smoothness of its commands.

Outputs in ``out``: ``policy.pt`` (the shipped format: ``eval``, ``hil session``, ``demo`` load it),
``checkpoint.pt`` (resume), ``report.json``, ``metrics.csv``, ``curves.png`` and, with a calibrated twin,
``before.rrd`` / ``after.rrd``: the first scoring route driven before and after (``snowlane review``).
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from snowlane.agents.common import ActionHistoryObservation, MixedReplay, ReplayBuffer, load_checkpoint, save_checkpoint
from snowlane.agents.loop import Hook, OffPolicyLoop
from snowlane.agents.registry import load_agent, make_agent, space_from_json
from snowlane.agents.train import ProgressBar
from snowlane.contract import observation as obs_contract
from snowlane.logs.recording import RolloutRecorder, session_metadata
from snowlane.perception.rectify import CameraCalibration, TwinView
from snowlane.plotting import pyplot
from snowlane.seeds import FINETUNE_SEED_BASE, MAX_RUN_SEED
from snowlane.sim.env import LaneKeepingEnv
from snowlane.sim.perception_error import ModelledPerception, PerceptionErrorModel
from snowlane.sim.reality import load_profile, with_fields
from snowlane.sim.task import LaneKeepingTask, RewardConfig, car_side_outcome
from snowlane.transfer.dataset import Dataset, Drive, first_minutes, load
from snowlane.transfer.perception_error import LABELS as ERROR_LABELS
from snowlane.transfer.perception_error import fit_error_model

METHODS = ("twin", "hybrid", "offline")
INPUTS = ("perceived", "modelled", "truth")
SCORING_SEED_BASE = FINETUNE_SEED_BASE + 999_000
"""Extra scoring routes (beyond the held-out drives' own): above every fine-tuning episode seed of run seed 0."""
NARROW_FIELDS = {  # identified fields randomised around their values (relative spread, or absolute where marked)
    "actuators.dead_time_s": 0.2, "actuators.servo_tau_s": 0.2, "actuators.esc_tau_s": 0.2,
    "actuators.steering_offset": ("abs", 0.01), "actuators.servo_backlash": 0.5,
    "dynamics.max_steer_rad": 0.05, "dynamics.steer_asymmetry": ("abs", 0.02), "dynamics.stall_force_n": 0.1,
    "dynamics.max_speed_mps": 0.1, "dynamics.esc_deadband": 0.3,
}


@dataclass(frozen=True)
class FineTuneConfig:
    """Arguments of ``snowlane fine-tune``."""

    policy: str = "ar-rdpg"
    """The policy to fine-tune: ddpg, ar-ddpg, ar-rdpg, ar-cadpg (shipped) or a checkpoint."""
    out: str = "runs/fine-tune"
    """Output folder (policy.pt, checkpoint.pt, report.json, metrics.csv, curves.png)."""
    method: str = "twin"
    """'twin' (continue training in the calibrated twin), 'hybrid' (recorded + calibrated-twin transitions,
    RLPD-style, behaviour-regularised) or 'offline' (recorded transitions only). The default is the one the
    experiment chose: on jetracer-tatami, scored by the car's stack with 5 minutes, the twin method closed G 0.27
    of ar-rdpg-car's gap where hybrid closed 0.04 and offline from scratch lost ground (docs/transfer.md, session 33)."""
    minutes_cap: float = 0.0
    """Use at most this many minutes of each recording (0: all)."""
    calibrated: str = ""
    """The calibrated twin: a reality profile from 'snowlane identify' (twin and hybrid; empty: identify the data
    now; offline: used only to score closed loop)."""
    centerline_weights: str = ""
    """Adapted centreline weights ('snowlane fine-tune perception') for the policy's inputs in the twin."""
    camera_calibration: str = ""
    """The car camera's calibration: AR-CADPG's recorded frames are rectified to the twin's camera, as on the car."""
    desnow: bool = False
    """The car's pipeline runs the desnowing net (``hil car --desnow``): re-perceive the recorded frames and give the
    policy its perceived inputs in the twin through it, as on the car. Recordings say how their car ran; one that
    says otherwise is an error."""
    reperceive: bool = True
    """With adapted perception (centerline_weights and/or camera_calibration), recompute the recorded steps'
    d, phi, c0..c3 from their frames with it, so the policy learns on the inputs it will get (v stays as recorded)."""
    inputs: str = "truth"
    """What the policy reads in the calibrated twin: 'truth' (the default: fast, and on jetracer-tatami the one that
    helped, docs/transfer.md), 'perceived' (the perception pipeline on the twin's frames: ~10x the cost per step),
    'modelled' (the truth turned into what the car's perception reports on its own track: the error model
    fitted on the recorded frames, :mod:`snowlane.transfer.perception_error`; fast, no rendering for state
    policies)."""
    perception_error: str = ""
    """A perception error model (JSON) for --inputs modelled; empty: fit one on the data now, with the given
    centerline weights and camera calibration (best on drives the DCNN was not fine-tuned on)."""
    perception_error_labels: str = "hindsight"
    """What that fit compares the perception with ('snowlane perception error --labels'): 'hindsight' or
    'labeller'."""
    steps: int = 4000
    """Env steps in the calibrated twin (twin, hybrid), or gradient updates (offline)."""
    critic_warmup: int = 1000
    """The first this many updates fit the critic alone, on the replay the method learns from, before the policy
    moves (a policy-only checkpoint's critic starts fresh; a sim critic meets the car's rewards)."""
    from_scratch: bool = False
    """Start from fresh networks of the policy's architecture, the normaliser fitted to the recordings (the
    baseline that learns from the real data alone; with --method offline)."""
    bc_alpha: float = -1.0
    """TD3+BC's alpha (negative: the agent's, 2.5; 0: behaviour cloning of the recorded commands alone)."""
    anchor: bool = False
    """Hold the actor near the policy it started as, on every sampled state (TD3+BC's term with the start policy's
    actions where no command was recorded; ``bc_alpha`` weighs it): the policy moves only where the critic's
    gradient outweighs the anchor, and does not follow a freshly fitted critic away from what it could do."""
    smooth_temporal: float = -1.0
    """CAPS's temporal smoothness weight in the actor's loss while fine-tuning (AgentConfig.smooth_temporal;
    negative: the policy's own, 0 for the shipped ones): the policy is asked for alike commands at consecutive
    steps, which a servo that slews slower than a jittery policy asks for can follow (docs/transfer.md)."""
    smooth_spatial: float = -1.0
    """CAPS's spatial weight (AgentConfig.smooth_spatial; negative: the policy's own): an input error of
    smooth_sigma moves the command little."""
    smooth_sigma: float = -1.0
    """CAPS's spatial noise in the normaliser's standard deviations (AgentConfig.smooth_sigma; negative: the
    policy's own, 0.1)."""
    actor_lr: float = 2e-5
    """Actor and adversary learning rate while fine-tuning (the paper's; from scratch: the policy's own)."""
    encoder_lr: float = 2e-5
    """Learning rate of the encoder the actor reads and the critic trains (AR-RDPG's recurrent one, AR-CADPG's
    CNN) while fine-tuning; at the critic's rate it reshapes a trained policy's features under it."""
    utd: float = 2.0
    """Gradient updates per env step (hybrid, twin)."""
    share: float = 0.5
    """Recorded share of every batch (hybrid)."""
    narrow: float = 1.0
    """Randomisation around the identified values, as a multiple of each field's spread (NARROW_FIELDS; 0: none)."""
    holdout: float = 0.2
    """Share of the drives held out for scoring (whole drives; at least one when there are two)."""
    eval_every: int = 1000
    """Score on the held-out drives every this many steps (or updates, offline)."""
    keep: str = "best"
    """Which policy the run returns: 'best', the one that scored best on the held-out routes (fewest closed-loop
    failures, then ``keep_by``; the policy before fine-tuning competes, so a run never returns one that scored worse
    than its input), or 'last'. Without closed-loop scoring (offline, no twin) it is the last."""
    keep_by: str = "lateral"
    """How 'best' ranks the scored policies after their failures: 'lateral' (the perceived lateral RMS, among those
    that drove at least 90 % of the input's metres) or 'reward' (the car-side reward; the default until session 33).
    Over 13 fine-tuned AR-RDPG policies on tatami the calibrated twin's perceived lateral RMS ranked the lateral RMSE
    they then drove with Spearman 0.63 (p 0.02), the reward with -0.11 (p 0.72) (docs/transfer.md)."""
    save_scored: bool = False
    """Also write every scored policy, the input's included, as ``scored/step-<N>.pt`` (the shipped format): to drive
    the candidates on the car and choose by what it does there, not by the twin's ranking."""
    eval_routes: int = 3
    """Held-out routes driven closed loop in the calibrated twin at each scoring (0: offline scores only)."""
    eval_max_s: float = 20.0
    """Longest closed-loop scoring route (s)."""
    seed: int = 0
    """Run seed (the twin's episodes: FINETUNE_SEED_BASE + 1e6 seed + k)."""
    resume: str = ""
    """A checkpoint.pt of an earlier run to continue."""
    progress: bool = True

    def validate(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown fine-tuning method {self.method!r}: choose one of {', '.join(METHODS)}")
        if self.inputs not in INPUTS:
            raise ValueError(f"inputs must be one of {', '.join(INPUTS)}, got {self.inputs!r}")
        if self.keep not in KEEP:
            raise ValueError(f"keep must be one of {', '.join(KEEP)}, got {self.keep!r}")
        if self.keep_by not in KEEP_BY:
            raise ValueError(f"keep_by must be one of {', '.join(KEEP_BY)}, got {self.keep_by!r}")
        if self.perception_error and self.inputs != "modelled":
            raise ValueError("a perception error model is used with --inputs modelled only")
        if self.perception_error_labels not in ERROR_LABELS:
            raise ValueError(f"perception_error_labels must be one of {', '.join(ERROR_LABELS)}, got "
                             f"{self.perception_error_labels!r}")
        if self.steps < 1 or self.eval_every < 1 or self.eval_routes < 0 or not self.utd > 0:
            raise ValueError("steps and eval_every must be >= 1, eval_routes >= 0 and utd > 0")
        if self.smooth_sigma == 0 or not all(math.isfinite(x) for x in (self.smooth_temporal, self.smooth_spatial,
                                                                           self.smooth_sigma)):
            raise ValueError("smooth_temporal, smooth_spatial and smooth_sigma must be finite, and smooth_sigma not 0 "
                             f"(negative: the policy's own), got {self.smooth_temporal}, {self.smooth_spatial}, "
                             f"{self.smooth_sigma}")
        if not (self.encoder_lr >= 0 and math.isfinite(self.encoder_lr)):
            raise ValueError(f"encoder_lr must be >= 0, not {self.encoder_lr}")
        if not 0 < self.share <= 1 or not 0 <= self.holdout < 1 or self.minutes_cap < 0 or self.narrow < 0:
            raise ValueError("share must be in (0, 1], holdout in [0, 1), minutes_cap and narrow >= 0")
        if not 0 <= self.seed <= MAX_RUN_SEED:
            raise ValueError(f"seed must be in [0, {MAX_RUN_SEED}], got {self.seed}")


# ---------------------------------------------------------------------------- recorded transitions
class RecordedObservations:
    """The agent's observation of each recorded step: the car's inputs (state agents), or its frame (rectified
    when calibrated, resized to the policy's) beside the kinematics (image agents)."""

    def __init__(self, agent, image_size: int, camera_calibration: str = ""):
        self.spec = agent.spec
        self.image_size = image_size
        self.rectify = TwinView(CameraCalibration.load(camera_calibration)) if camera_calibration else None
        self.history = obs_contract.ActionHistory(agent.cfg.action_history, gym.spaces.Box(agent.low, agent.high)) \
            if agent.cfg.action_history else None
        """A policy that reads its last commands reads the ones the car recorded before each step."""
        extra = self.history.values.size if self.history is not None else 0
        if self.spec.image_shape is None and self.spec.vector_dim != obs_contract.STATE_DIM + extra:
            raise ValueError(f"this policy reads a {self.spec.vector_dim}-dim observation; recordings hold the car's "
                             f"{obs_contract.STATE_DIM}-dim inputs {obs_contract.STATE_NAMES}: it was not trained on "
                             f"the snowlane env")
        if self.spec.image_shape is not None and self.spec.vector_keys != (obs_contract.KINEMATICS_KEY,):
            raise ValueError(f"this image policy reads {self.spec.vector_keys} beside its image, not the kinematics "
                             f"the car records")

    def __call__(self, d: Drive, i: int):
        obs = self._observation(d, i)
        if self.history is None:
            return obs
        self.history.reset()  # the commands of the answered steps before i, pushed oldest first
        answered = np.flatnonzero(d.has_frame[:i])
        for j in answered[len(answered) - self.history.steps:]:
            self.history.push(d.action[j])
        return self.history.observe(obs)

    def _observation(self, d: Drive, i: int):
        inputs = d.inputs[i]
        if self.spec.image_shape is None:
            return inputs
        img = d.frame(i)
        if self.rectify is not None:
            img = self.rectify(img)
        s = self.image_size
        if img.shape[:2] != (s, s):
            img = cv2.resize(img, (s, s), interpolation=cv2.INTER_AREA)
        return obs_contract.image_observation(img, inputs)


def to_agent_units(agent, action: np.ndarray) -> np.ndarray:
    """Commands in the env's units -> the agent's [-1, 1] (the inverse of ``agent.to_env``)."""
    return obs_contract.agent_units(action, agent.low, agent.high)


def recorded_replay(agent, drives: list[Drive], observe: RecordedObservations, seed: int) -> ReplayBuffer:
    """A replay holding the answered steps of ``drives``, each drive one episode (windows never cross drives)."""
    n = sum(int(d.has_frame.sum()) + 1 for d in drives)
    replay = ReplayBuffer(max(n, 2), agent.spec, agent.action_dim, seed)
    for d in drives:
        idx = np.flatnonzero(d.has_frame)
        if len(idx) < 2:
            continue
        obs = observe(d, int(idx[0]))
        for k in range(len(idx) - 1):
            nxt = observe(d, int(idx[k + 1]))
            last = k == len(idx) - 2
            replay.add(obs, to_agent_units(agent, d.action[idx[k]]), float(d.reward[idx[k]]), nxt,
                       last and d.terminal, last and not d.terminal)
            obs = nxt
    if replay.transitions == 0:
        raise ValueError("the recordings hold no complete transition (two answered frames in a row)")
    return replay


def reperceive(drives: list[Drive], centerline_weights: str, camera_calibration: str, desnow: bool = False) -> None:
    """Replace each answered step's d, phi, c0..c3 by what the adapted pipeline sees in its frame."""
    from snowlane.perception.pipeline import PerceptionPipeline

    pipe = PerceptionPipeline(centerline_weights=centerline_weights, desnow=desnow, threads=1,
                              camera_calibration=camera_calibration)
    for d in drives:
        for i in np.flatnonzero(d.has_frame):
            p = pipe(d.frame(int(i)))
            d.inputs[i] = obs_contract.state_vector(p.lateral_m, p.heading_rad, float(d.inputs[i][2]), p.coefficients)


def check_desnow(ds, desnow: bool) -> None:
    """A ValueError when a recording's car ran its pipeline otherwise than ``desnow`` says (inputs perceived through
    another pipeline than the one the policy is fine-tuned for)."""
    other = [path for path, d in ds.car_desnowed().items() if d != desnow]
    if other:
        ran = "with" if not desnow else "without"
        raise ValueError(f"{len(other)} recording(s) were driven {ran} the desnowing net, e.g. {other[0]}: pass "
                         f"{'--desnow' if not desnow else '--no-desnow'} to fine-tune for that car's pipeline")


def split_drives(ds: Dataset, holdout: float, seed: int) -> tuple[list[Drive], list[Drive]]:
    """(training drives, held-out drives): whole drives, the held-out ones drawn by the run seed."""
    drives = [d for d in ds.drives if int(d.has_frame.sum()) >= 2]
    if not drives:
        raise ValueError("the recordings hold no drive with two answered frames: record some with 'snowlane record'")
    k = int(math.ceil(holdout * len(drives))) if len(drives) > 1 and holdout > 0 else 0
    order = np.random.default_rng(seed).permutation(len(drives))
    held = set(order[:min(k, len(drives) - 1)].tolist())
    return [d for n, d in enumerate(drives) if n not in held], [d for n, d in enumerate(drives) if n in held]


# ---------------------------------------------------------------------------- scoring without truth
def offline_scores(agent, drives: list[Drive], observe: RecordedObservations) -> dict:
    """The policy's commands on held-out recorded observations: mean |a - sent| and mean |delta steering|."""
    gaps, jerks = [], []
    for d in drives:
        state = agent.initial_state()
        prev = None
        for i in np.flatnonzero(d.has_frame):
            a, state = agent.act(observe(d, int(i)), state, explore=False)
            u = agent.to_env(a)
            gaps.append(np.abs(u - d.action[i]))
            if prev is not None:
                jerks.append(abs(float(u[0] - prev[0])))
            prev = u
    g = np.array(gaps).reshape(-1, 2)
    return {"command_gap_steering": float(g[:, 0].mean()) if len(g) else None,
            "command_gap_throttle": float(g[:, 1].mean()) if len(g) else None,
            "steering_change": float(np.mean(jerks)) if jerks else None}


def held_out_routes(ds: Dataset, held: list[Drive], n: int) -> list[tuple[str, int]]:
    """``n`` (town, seed) routes to score on: each held-out drive's own (the session's seed plus the episode index,
    see hil/twin.py), then routes of the recordings' towns on seeds no fine-tuning episode uses."""
    meta = {}
    for mdict, path in zip(ds.metadata, [f["path"] for f in ds.report.files if "drives" in f]):
        try:
            meta[path] = json.loads(mdict.get("session", "{}"))
        except json.JSONDecodeError:
            meta[path] = {}
    out = []
    for d in held:
        s = meta.get(d.source, {})
        if "town" in s and "seed" in s:
            out.append((str(s["town"]), int(s["seed"]) + int(d.episode)))
    out = list(dict.fromkeys(out))[:n]
    towns = sorted({str(s["town"]) for s in meta.values() if "town" in s}) or ["maple"]
    k = 0
    while len(out) < n:
        out.append((towns[k % len(towns)], SCORING_SEED_BASE + k))
        k += 1
    return out


class CarSideScore:
    """Closed loop in the calibrated twin, scored as the car scores itself (no truth): the task's reward fed
    the car's perceived inputs, its perceived |d|, the change of its steering."""

    def __init__(self, make_env, routes: list[tuple[str, int]], max_s: float):
        self.make_env, self.routes, self.max_s = make_env, routes, max_s

    def __call__(self, agent, record: Path | None = None) -> dict:
        """Scores over the routes; ``record``: also write the first route as ``record``.rrd (and .mcap)."""
        rewards, lateral, jerks, metres, failures = [], [], [], 0.0, 0
        for n, (town, seed) in enumerate(self.routes):
            env = self.make_env(town, self.max_s)
            base = env.unwrapped  # the twin under any wrapper (modelled perception)
            obs, info = env.reset(seed=seed)
            rec = None
            if record is not None and n == 0:
                rec = RolloutRecorder(record.parent, record.name, session_metadata({"town": town}, agent.cfg.algo, seed),
                                      mcap=False)
                rec.begin(base, info, seed)
            dt = base.config.physics.control_dt_s
            task = LaneKeepingTask(RewardConfig(), base.town.lane_width_m, base.config.car.width_m,
                                   base.town.lane_width_m / 2, dt)
            state, prev, ret = agent.initial_state(), np.zeros(2, np.float32), 0.0
            for t in range(int(self.max_s / dt)):
                a, state = agent.act(obs, state, explore=False)
                u = agent.to_env(a)
                obs, _, term, trunc, info = env.step(u)
                if rec is not None:
                    rec.step(base, obs, u, info)
                d = info.get("perceived_lateral_m", info.get("lateral_error_m", 0.0))
                phi = info.get("perceived_heading_rad", info.get("heading_error_rad", 0.0))
                out = car_side_outcome(task, d, phi, float(base.state.vx), u, prev, t)
                ret += out.reward
                lateral.append(float(d))
                jerks.append(abs(float(u[0] - prev[0])))
                prev = u
                if term or trunc:
                    failures += info.get("event") in ("departure", "collision", "stall")
                    break
            if rec is not None:
                rec.end(base, info, info.get("event") or "time-limit")
                rec.close()
            metres += float(info.get("progress_m", 0.0))
            rewards.append(ret)
            env.close()
        return {"car_reward": float(np.mean(rewards)), "perceived_lateral_rms_m": float(np.sqrt(np.mean(np.square(lateral)))),
                "steering_change": float(np.mean(jerks)), "failures": failures, "routes": len(self.routes),
                "metres": metres}


# ---------------------------------------------------------------------------- the calibrated twin
def narrow_ranges(profile, spread: float) -> dict:
    """Randomisation ranges around a profile's identified values (``NARROW_FIELDS`` times ``spread``)."""
    out = {}
    for key, rel in NARROW_FIELDS.items():
        part, field_name = key.split(".")
        v = float(getattr(getattr(profile, part), field_name))
        half = rel[1] * spread if isinstance(rel, tuple) else abs(v) * rel * spread
        lo, hi = v - half, v + half
        if not isinstance(rel, tuple):
            lo = max(lo, 0.0)
        out[key] = [lo, hi]
    return out


def best_guesses(profile_path: str) -> dict:
    """The best guesses ``snowlane identify`` reported beside a calibrated profile (``<name>.report.json``:
    fields it estimated too loosely to calibrate), or none (a shipped name, a hand-written profile)."""
    report = Path(profile_path).with_name(Path(profile_path).stem + ".report.json")
    if not (Path(profile_path).is_file() and report.is_file()):
        return {}
    try:
        guesses = json.loads(report.read_text()).get("best_guesses", {})
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError) as e:
        raise ValueError(f"{report}: not an identification report ({type(e).__name__}: {e})") from None
    if not isinstance(guesses, dict):
        raise ValueError(f"{report}: best_guesses must be an object of 'part.field': {{value, range}}")
    for k, g in guesses.items():
        ok = isinstance(g, dict) and isinstance(g.get("value"), (int, float)) and isinstance(g.get("range"), list) \
            and len(g["range"]) == 2 and g["range"][0] <= g["value"] <= g["range"][1]
        if not ok:
            raise ValueError(f"{report}: best guess {k} must have a value inside its [low, high] range, got {g!r}")
    return guesses


def guessed_profile(profile, guesses: dict):
    """``profile`` with each best-guessed field at its guessed value."""
    return with_fields(profile, {k: float(g["value"]) for k, g in guesses.items()})


def twin_env_factory(cfg: FineTuneConfig, loaded, profile_path: str, ranges_path: str = "", error_model=None):
    """``make(town, max_s, car_inputs) -> env`` of the calibrated twin for the loaded policy; ``car_inputs``: the
    inputs the car has (perceived, or modelled when ``error_model`` is given) whatever ``cfg.inputs`` says."""
    image = loaded.observation == "image"
    history = loaded.agent.cfg.action_history  # a policy that reads its last commands gets them in the twin too

    def make(town: str = "all", max_s: float = 60.0, car_inputs: bool = True, randomize: bool = False):
        modelled = error_model is not None and (car_inputs or cfg.inputs == "modelled")
        perceived = not modelled and (car_inputs or cfg.inputs == "perceived")
        env = LaneKeepingEnv(observation="image" if image else ("perceived" if perceived else "state"),
                             town=town, width=loaded.image_size, height=loaded.image_size, reality=profile_path,
                             randomize=ranges_path if randomize else "", map_in_junctions=perceived or modelled,
                             perceived_kinematics=image and perceived, centerline_weights=cfg.centerline_weights,
                             desnow=cfg.desnow, max_episode_s=max_s)
        env = ModelledPerception(env, error_model) if modelled else env
        return ActionHistoryObservation(env, history) if history else env
    return make


# ---------------------------------------------------------------------------- the run
KEEP = ("best", "last")
KEEP_BY = ("reward", "lateral")


class BestPolicy:
    """The networks as they were when they scored best on the held-out routes: fewest closed-loop failures, then
    ``by`` (scores without closed-loop figures are not ranked): 'reward', the highest car-side reward, or 'lateral',
    the lowest perceived lateral RMS among the policies that drove at least ``min_metres`` of the first one offered
    (a policy that crawls has a small RMS over few metres; one that drove less is ranked after every one that did)."""

    def __init__(self, by: str = "reward", min_metres: float = 0.9):
        if by not in KEEP_BY:
            raise ValueError(f"keep_by must be one of {', '.join(KEEP_BY)}, got {by!r}")
        self.by, self.min_metres = by, min_metres
        self.rank: tuple | None = None
        self.step: int | None = None
        self.nets: dict | None = None
        self.metres: float | None = None

    def offer(self, agent, step: int, score: dict) -> bool:
        if score.get("car_reward") is None:
            return False
        if self.by == "reward":
            rank = (int(score.get("failures", 0)), -float(score["car_reward"]))
        else:
            metres = float(score.get("metres", 0.0))
            self.metres = metres if self.metres is None else self.metres
            short = metres < self.min_metres * self.metres
            rank = (int(score.get("failures", 0)), short, float(score["perceived_lateral_rms_m"]))
        if self.rank is not None and rank >= self.rank:  # ties keep the earlier (less moved) policy
            return False
        self.rank, self.step = rank, step
        self.nets = {k: copy.deepcopy(m.state_dict()) for k, m in agent.nets.items()}
        return True

    def restore(self, agent) -> None:
        for k, state in (self.nets or {}).items():
            agent.nets[k].load_state_dict(state)


class Scoring(Hook):
    """Score on the held-out drives every ``every`` steps: ``scored(agent, step)`` scores, keeps the entry for the
    report and curves, offers the policy to the best-so-far, and returns the entry."""

    def __init__(self, every: int, scored):
        self.every, self.scored = every, scored

    def on_step(self, loop) -> None:
        if loop.step % self.every == 0:
            entry = self.scored(loop.agent, loop.step)
            loop.last.update(score=entry.get("car_reward", entry.get("command_gap_steering")))


class CriticWarmup(Hook):
    """Critic-only updates until the agent has made ``until`` updates: the policy moves only once the critic
    fits the replay it learns from (a policy-only checkpoint's critic starts fresh, a sim critic meets the
    car's rewards)."""

    def __init__(self, until: int):
        self.until = until

    def on_step(self, loop, agent=None) -> None:
        agent = agent or loop.agent
        agent.freeze_policy = agent.updates < self.until

    def on_end(self, loop) -> None:
        loop.agent.freeze_policy = False


def _save(agent, path: Path, ck: dict, steps: int, with_training: bool) -> None:
    """A checkpoint in the format ``snowlane train`` writes (policy files: no targets, no optimiser states)."""
    d = agent.state_dict(with_training=with_training)
    if not with_training:  # keep what fine-tuning continues from, as exported policies do
        d["nets"] = {k: m.state_dict() for k, m in agent.nets.items() if k in ("encoder", "actor", "critic", "adversary")}
    for k in ("obs_mode", "image_size", "env", "observation_space", "action_space"):
        if k in ck:
            d[k] = ck[k]
    d["env_steps"] = int(ck.get("env_steps", 0))
    d["fine_tune_steps"] = steps
    tmp = path.with_suffix(".tmp")
    save_checkpoint(tmp, d)
    tmp.replace(path)


def fine_tune(data, cfg: FineTuneConfig = FineTuneConfig(), progress=None) -> dict:
    """Fine-tune ``cfg.policy`` on the recordings under ``data`` (see the module doc); the report."""
    cfg.validate()
    say = progress or (lambda msg: None)
    t0 = time.time()
    torch.set_num_threads(1)
    loaded = load_agent(cfg.resume or cfg.policy)
    if loaded.observation not in ("state", "image"):
        raise ValueError(f"{cfg.policy} was trained on {loaded.env}, not the snowlane env: its observations are not "
                         f"the car's")
    agent = loaded.agent
    ck = load_checkpoint(loaded.path)
    start = int(ck.get("fine_tune_steps", 0)) if cfg.resume else 0
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ds = load(data)
    check_desnow(ds, cfg.desnow)
    if cfg.minutes_cap:
        ds.drives = first_minutes(ds.drives, cfg.minutes_cap)
    if cfg.reperceive and (cfg.centerline_weights or cfg.camera_calibration):
        say("re-perceiving the recorded frames with the adapted perception")
        reperceive(ds.drives, cfg.centerline_weights, cfg.camera_calibration, cfg.desnow)
    train, held = split_drives(ds, cfg.holdout, cfg.seed)
    observe = RecordedObservations(agent, loaded.image_size, cfg.camera_calibration)
    say(f"{len(train)} training drive(s), {len(held)} held out; building the recorded replay")
    real = recorded_replay(agent, train, observe, cfg.seed)
    if cfg.from_scratch:
        agent = make_agent(agent.cfg, space_from_json(ck["observation_space"]), space_from_json(ck["action_space"]),
                           seed=cfg.seed) if "observation_space" in ck else make_agent(
            agent.cfg, obs_contract.observation_space(agent.cfg.observation_mode(), loaded.image_size),
            gym.spaces.Box(agent.low, agent.high, dtype=np.float32), seed=cfg.seed)
        agent.fit_normalizer(real)
        loaded.trained = ()
    else:  # a trained policy moves slowly
        for name in ("actor", "adversary"):
            for g in agent.optims[name].param_groups if name in agent.optims else ():
                g["lr"] = cfg.actor_lr
        for g in agent.optims["critic"].param_groups:
            if g.get("name") == "encoder":
                g["lr"] = cfg.encoder_lr
    # the agent settings a run may override (negative: the policy's own; validate refuses a sigma of 0)
    given = {k: getattr(cfg, k) for k in ("bc_alpha", "smooth_temporal", "smooth_spatial", "smooth_sigma")}
    agent.cfg = dataclasses.replace(agent.cfg, **{k: v for k, v in given.items() if v >= 0})
    if cfg.anchor:
        if cfg.from_scratch:
            raise ValueError("--anchor holds a trained policy near itself: it has no meaning with --from-scratch")
        agent.set_anchor(load_agent(cfg.policy).agent if cfg.resume else None)  # the policy the run started from
    # the calibrated twin
    profile_path = cfg.calibrated
    if not profile_path and cfg.method != "offline":
        from snowlane.transfer.identify import IdentifyConfig, run_identify

        profile_path = str(out / "calibrated.json")
        say("no --calibrated profile: identifying the twin from the recordings")
        run_identify(data, IdentifyConfig(out=profile_path), None)
    guesses = best_guesses(profile_path) if profile_path else {}
    if guesses:  # identify what can be, randomise what cannot: the twin at the best guesses, episodes over their ranges
        named = ", ".join(f"{k} {g['value']:.4g} over [{g['range'][0]:.4g}, {g['range'][1]:.4g}]" for k, g in guesses.items())
        say(f"the identification's best guesses: {named}")
        guessed = out / "calibrated.guessed.json"
        guessed.write_text(guessed_profile(load_profile(profile_path), guesses).to_json())
        profile_path = str(guessed)
    ranges_path = ""
    if profile_path and cfg.narrow > 0:
        ranges_path = str(out / "ranges.json")
        ranges = {**narrow_ranges(load_profile(profile_path), cfg.narrow), **{k: g["range"] for k, g in guesses.items()}}
        Path(ranges_path).write_text(json.dumps(ranges, indent=1))
    error_model, error_report = None, None
    if cfg.inputs == "modelled" and profile_path:  # (offline without a twin drives none)
        if cfg.perception_error:
            error_model = PerceptionErrorModel.load(cfg.perception_error)
        else:
            say("fitting the perception error model on the recorded frames")
            error_model, error_report = fit_error_model(data, cfg.centerline_weights, cfg.camera_calibration,
                                                        cfg.minutes_cap, progress=say,
                                                        labels=cfg.perception_error_labels)
            error_model.save(out / "perception_error.json")
    make = twin_env_factory(cfg, loaded, profile_path, ranges_path, error_model) if profile_path else None
    routes = held_out_routes(ds, held, cfg.eval_routes) if make is not None else []
    closed = CarSideScore(make, routes, cfg.eval_max_s) if routes else None

    def score(a, record: str = "") -> dict:
        a.train_mode(False)
        s = {f"offline_{k}": v for k, v in offline_scores(a, held, observe).items()} if held else {}
        if closed is not None:
            s.update(closed(a, out / record if record else None))
        a.train_mode(True)
        return s

    say("scoring the policy before fine-tuning")
    before = score(agent, "before")
    history = [{"step": start, **before}]
    best = BestPolicy(cfg.keep_by)  # ranked whatever --keep says: the report names the best step either way

    def offer(a, step: int, entry: dict) -> None:
        best.offer(a, step, entry)
        if cfg.save_scored:
            (out / "scored").mkdir(exist_ok=True)
            _save(a, out / "scored" / f"step-{step}.pt", ck, step, with_training=False)
    offer(agent, start, before)

    def scored(a, step: int, **extra) -> dict:
        history.append({"step": step, **score(a), **extra})
        offer(a, step, history[-1])
        return history[-1]
    agent.train_mode(True)
    warm = CriticWarmup(agent.updates + (0 if cfg.resume else cfg.critic_warmup))
    say(f"the first {cfg.critic_warmup} updates fit the critic alone "
        f"({'the checkpoint had one' if 'critic' in loaded.trained else 'the checkpoint had none'})")
    if cfg.method == "offline":
        replay = MixedReplay(real)
        bar = tqdm(total=cfg.steps, initial=start, desc=f"fine-tune {agent.cfg.algo} offline", unit="upd",
                   disable=not cfg.progress)
        losses = []
        for step in range(start + 1, cfg.steps + 1):
            warm.on_step(None, agent)
            losses.append(agent.update(replay))
            bar.update(1)
            if step % cfg.eval_every == 0 or step == cfg.steps:
                scored(agent, step, **{k: float(np.mean([x[k] for x in losses[-cfg.eval_every:] if k in x]))
                                       for k in losses[-1]})
        bar.close()
        agent.freeze_policy = False
        env_steps = 0
    else:
        env = make("all", 60.0, car_inputs=cfg.inputs != "truth", randomize=bool(ranges_path))
        online = ReplayBuffer(max(cfg.steps + 1000, 2000), agent.spec, agent.action_dim, cfg.seed)
        replay = MixedReplay(real, online, cfg.share) if cfg.method == "hybrid" else online
        hooks = [warm, Scoring(cfg.eval_every, scored)]
        if cfg.progress:
            hooks.append(ProgressBar(cfg.steps, start, f"fine-tune {agent.cfg.algo} {cfg.method}"))
        loop = OffPolicyLoop(agent, env, replay, lambda k: FINETUNE_SEED_BASE + 1_000_000 * cfg.seed + k,
                             random_until=0, fit_normalizer=False, updates_per_step=cfg.utd,
                             update_after=start + max(agent.cfg.batch_size, 64), hooks=hooks, seed=cfg.seed,
                             episode=start // 300, step=start)
        loop.run(cfg.steps)
        env.close()
        env_steps = cfg.steps - start
    agent.train_mode(False)
    if history[-1]["step"] != cfg.steps:  # the last policy is scored too, so that 'best' can weigh it
        scored(agent, cfg.steps)
    _save(agent, out / "checkpoint.pt", ck, cfg.steps, with_training=True)  # --resume continues the run as it was
    kept = {"keep": cfg.keep, "step": cfg.steps}
    if cfg.keep == "best" and best.step is not None:
        kept["step"] = best.step
        if best.step != cfg.steps:
            say(f"keeping the policy of step {best.step}: it scored best on the held-out routes")
            best.restore(agent)
    after = score(agent, "after")
    _save(agent, out / "policy.pt", ck, cfg.steps, with_training=False)
    _write_metrics(out / "metrics.csv", history)
    figure = _curves(out / "curves.png", history, cfg)
    report = {"policy": cfg.policy, "out": str(out / "policy.pt"), "method": cfg.method, "algo": agent.cfg.algo,
              "data": {"recordings": ds.report.to_dict()["recordings"], "minutes": round(ds.minutes, 2),
                       "training_drives": len(train), "held_out_drives": len(held),
                       "recorded_transitions": real.transitions},
              "calibrated": profile_path, "best_guesses": guesses, "perception_error": error_report or (cfg.perception_error or None),
              "held_out_routes": routes, "before": before, "after": after, "kept": kept,
              "history": history, "env_steps": env_steps, "updates": agent.updates, "figure": figure,
              "wall_s": round(time.time() - t0, 1), "config": dataclasses.asdict(cfg)}
    (out / "report.json").write_text(json.dumps(report, indent=1, default=float))
    return report


def _write_metrics(path: Path, history: list[dict]) -> None:
    keys = sorted({k for h in history for k in h})
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(history)


def _curves(path: Path, history: list[dict], cfg: FineTuneConfig) -> str:
    plt = pyplot()
    panels = [k for k in ("car_reward", "perceived_lateral_rms_m", "steering_change", "offline_command_gap_steering")
              if any(k in h and h[k] is not None for h in history)]
    if not panels:
        return ""
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.0), squeeze=False)
    for ax, k in zip(axes[0], panels):
        pts = [(h["step"], h[k]) for h in history if h.get(k) is not None]
        ax.plot(*zip(*pts), marker="o")
        ax.set_title(k.replace("_", " "), fontsize=9)
        ax.set_xlabel("updates" if cfg.method == "offline" else "env steps")
        ax.grid(alpha=0.3)
    fig.suptitle(f"snowlane fine-tune {cfg.policy} --method {cfg.method} (held-out drives, no truth)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.4g}"


def format_fine_tune(r: dict) -> str:
    b, a = r["before"], r["after"]
    lines = [f"fine-tuned {r['policy']} ({r['algo']}, {r['method']}) on {r['data']['minutes']:.1f} min "
             f"({r['data']['recorded_transitions']} recorded transitions) -> {r['out']}  [{r['wall_s']:.0f} s]"]
    for k in ("car_reward", "perceived_lateral_rms_m", "steering_change", "failures", "offline_command_gap_steering",
              "offline_steering_change"):
        if k in b or k in a:
            lines.append(f"  {k:32s} before {_fmt(b.get(k))}   after {_fmt(a.get(k))}")
    kept = r.get("kept") or {}
    if kept.get("keep") == "best":
        lines.append(f"  kept the policy of step {kept['step']} (best on the held-out routes"
                     + (": none scored better than the input)" if kept["step"] == r["history"][0]["step"] else ")"))
    lines.append(f"  report: {Path(r['out']).parent / 'report.json'}   curves: {r['figure']}")
    return "\n".join(lines)
