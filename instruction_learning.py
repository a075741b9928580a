"""Instruction learning for whole-body humanoid motion: a teaching implementation.

Reimplements, in one file, "Learning Whole-body Motion Control through Instruction Learning
and Human Motion Data" (Xu, Chen, Ye, Xing). A Unitree H1 (19 joints, MuJoCo model in h1/)
imitates human motion: the joint targets are a feedforward u_ff taken from a retargeted motion
clip plus a bounded, low-pass filtered feedback u_fb from a policy network (Eqs. 3-4); the
reward only asks the robot to stay alive and keep its pelvis near the reference (Eq. 5); an
episode ends when the pelvis drifts too far (Eq. 6).

The file follows the paper's order:
  1. configuration (every constant a student may change, settable from the command line)
  2. motion clips and the feedforward (Sec. 2.1)
  3. observation (Eq. 2) and action (Eqs. 3-4)
  4. reward (Eq. 5) and the feedforward-switching window (Sec. 2.3)
  5. termination (Eq. 6)
  6. the environment: N copies of H1 stepped together
  7. joint-drive check and benchmark
  8. command line

Conventions: MuJoCo world, Z up, x forward, metres and radians; quaternions are (w, x, y, z)
as in MuJoCo. The paper's k_b and the reward's angles are in degrees, as in the paper.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import mujoco.batch
import numpy as np

HERE = Path(__file__).resolve().parent
SCENE_XML = HERE / "h1" / "scene.xml"

# The 19 actuated joints, in the order of the paper's data and of the reference system
# (= qpos order after the 7 free-joint values = actuator order in h1/h1.xml).
JOINT_NAMES = (
    "left_hip_yaw", "left_hip_roll", "left_hip_pitch", "left_knee", "left_ankle",
    "right_hip_yaw", "right_hip_roll", "right_hip_pitch", "right_knee", "right_ankle",
    "torso",
    "left_shoulder_pitch", "left_shoulder_roll", "left_shoulder_yaw", "left_elbow",
    "right_shoulder_pitch", "right_shoulder_roll", "right_shoulder_yaw", "right_elbow",
)
NUM_JOINTS = len(JOINT_NAMES)

# Observation layout, Eq. (2): 2 + 3 + 3 + 19 + 19 = 46 values.
OBS_NAMES = (
    ["roll", "pitch"]
    + ["lin_vel_x", "lin_vel_y", "lin_vel_z"]
    + ["ang_vel_x", "ang_vel_y", "ang_vel_z"]
    + [f"q_{n}" for n in JOINT_NAMES]
    + [f"qdot_{n}" for n in JOINT_NAMES]
)
OBS_SIZE = len(OBS_NAMES)


# =============================================================================================
# 1. Configuration
# =============================================================================================

@dataclass
class Config:
    # --- action, Eqs. (3)-(4) ---
    k_b: float = field(default=30.0, metadata={"help": "feedback gain k_b of Eq. (4), in DEGREES: "
                       "the policy can move each joint at most k_b away from the feedforward"})
    k_k: float = field(default=0.9, metadata={"help": "feedback filter coefficient k_k of Eq. (3) "
                       "(0 = no filtering, close to 1 = heavy low-pass)"})
    # --- reward, Eq. (5) ---
    k_r: float = field(default=0.01, metadata={"help": "reward weight k_r of Eq. (5), per degree "
                       "of pelvis orientation error"})
    k_p: float = field(default=1.0, metadata={"help": "reward weight k_p of Eq. (5), per metre "
                       "of pelvis position error"})
    # --- feedforward-switching window, Sec. 2.3 ---
    switch_window: int = field(default=3, metadata={"help": "W: for the first W control steps "
                               "after the feedforward changes (every episode start) only the "
                               "alive reward counts and termination is not checked"})
    hold_pelvis: bool = field(default=True, metadata={"help": "during the switching window, weld "
                              "the pelvis to its reference pose (as the reference system did)"})
    # --- termination, Eq. (6) ---
    max_angle_deg: float = field(default=30.0, metadata={"help": "terminate when the pelvis "
                                 "orientation error exceeds this many degrees, Eq. (6)"})
    max_pos_err: float = field(default=0.3, metadata={"help": "terminate when the pelvis position "
                               "error exceeds this many metres, Eq. (6)"})
    max_episode_steps: int = field(default=1000, metadata={"help": "truncate an episode after "
                                   "this many control steps (the reference's MaxStep)"})
    # --- simulation ---
    num_envs: int = field(default=24, metadata={"help": "copies of the robot stepped together "
                          "(the paper used 24)"})
    control_dt: float = field(default=0.02, metadata={"help": "control step in seconds (paper: "
                              "0.02)"})
    physics_dt: float = field(default=0.005, metadata={"help": "physics timestep in seconds; "
                              "control_dt must be a whole multiple of it"})
    threads: int = field(default=0, metadata={"help": "physics threads (0 = all cores)"})
    seed: int = field(default=1, metadata={"help": "random seed"})

    def __post_init__(self):
        substeps = self.control_dt / self.physics_dt
        if self.physics_dt <= 0 or abs(substeps - round(substeps)) > 1e-6 or round(substeps) < 1:
            raise ValueError(f"control_dt ({self.control_dt}) must be a whole multiple of "
                             f"physics_dt ({self.physics_dt})")
        if not 0.0 <= self.k_k < 1.0:
            raise ValueError(f"k_k must be in [0, 1), got {self.k_k}")
        if self.num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {self.num_envs}")
        if self.switch_window < 0:
            raise ValueError(f"switch_window must be >= 0, got {self.switch_window}")

    @property
    def substeps(self) -> int:
        return int(round(self.control_dt / self.physics_dt))


def add_config_flags(parser: argparse.ArgumentParser, cls=Config) -> None:
    """One --flag per field of the dataclass, with the field's help line."""
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        help_ = f.metadata.get("help", "") + f" (default: {f.default})"
        if f.type in (bool, "bool"):
            parser.add_argument(flag, type=_parse_bool, default=f.default, metavar="{true,false}",
                                help=help_)
        else:
            parser.add_argument(flag, type=type(f.default), default=f.default, help=help_)


def config_from_args(args: argparse.Namespace, cls=Config):
    return cls(**{f.name: getattr(args, f.name) for f in dataclasses.fields(cls)})


def _parse_bool(text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


# =============================================================================================
# 2. Motion clips and the feedforward (Sec. 2.1)
# =============================================================================================
# A clip is what the robot should do: per frame, the 19 joint angles (this is the feedforward
# u_ff of Eq. 4) and the pelvis pose (the reference p_ref, q_ref of Eqs. 5-6).

@dataclass
class Clip:
    name: str
    time: np.ndarray        # (T,) seconds, increasing, time[0] = 0
    joints: np.ndarray      # (T, 19) rad, in JOINT_NAMES order
    pelvis_pos: np.ndarray  # (T, 3) m, world frame
    pelvis_quat: np.ndarray  # (T, 4) (w, x, y, z), world frame

    @property
    def duration(self) -> float:
        return float(self.time[-1])

    def __post_init__(self):
        T = len(self.time)
        shapes = {"time": (T,), "joints": (T, NUM_JOINTS), "pelvis_pos": (T, 3),
                  "pelvis_quat": (T, 4)}
        for key, shape in shapes.items():
            value = np.asarray(getattr(self, key), dtype=np.float64)
            if value.shape != shape:
                raise ValueError(f"clip {self.name!r}: {key} has shape {value.shape}, "
                                 f"expected {shape}")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"clip {self.name!r}: {key} contains NaN or infinite values")
            setattr(self, key, value)
        if T < 2:
            raise ValueError(f"clip {self.name!r}: needs at least 2 frames, got {T}")
        if abs(self.time[0]) > 1e-9 or np.any(np.diff(self.time) <= 0):
            raise ValueError(f"clip {self.name!r}: time must start at 0 and increase")
        self.pelvis_quat = self.pelvis_quat / np.linalg.norm(self.pelvis_quat, axis=1,
                                                              keepdims=True)


def standing_clip(duration: float = 10.0, name: str = "stand") -> Clip:
    """A constant clip: H1 standing with bent knees (the scene's 'stand' keyframe)."""
    model = load_model()
    key = model.keyframe("stand")
    T = 2
    return Clip(name=name, time=np.array([0.0, duration]),
                joints=np.tile(key.qpos[7:], (T, 1)),
                pelvis_pos=np.tile(key.qpos[:3], (T, 1)),
                pelvis_quat=np.tile(key.qpos[3:7], (T, 1)))


def quat_slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation between unit quaternions, row by row."""
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)  # take the short way round
    dot = np.abs(dot)
    s = np.asarray(s)[..., None]
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(theta)
    near = sin < 1e-6  # nearly equal: linear interpolation is exact enough
    safe = np.where(near, 1.0, sin)
    w0 = np.where(near, 1.0 - s, np.sin((1.0 - s) * theta) / safe)
    w1 = np.where(near, s, np.sin(s * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def sample_clip(clip: Clip, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The clip at times t (clamped to the clip): joints and position interpolated linearly,
    orientation by slerp. Returns (joints (n,19), pelvis_pos (n,3), pelvis_quat (n,4))."""
    t = np.clip(np.atleast_1d(np.asarray(t, dtype=np.float64)), 0.0, clip.duration)
    i = np.clip(np.searchsorted(clip.time, t, side="right") - 1, 0, len(clip.time) - 2)
    s = (t - clip.time[i]) / (clip.time[i + 1] - clip.time[i])
    lerp = lambda a: a[i] + s[:, None] * (a[i + 1] - a[i])  # noqa: E731
    return (lerp(clip.joints), lerp(clip.pelvis_pos),
            quat_slerp(clip.pelvis_quat[i], clip.pelvis_quat[i + 1], s))


def resample_clip(clip: Clip, dt: float) -> Clip:
    """The clip on a uniform grid of step dt, by interpolation (never one data row per step:
    the reference played 30 fps data at 50 Hz, 1.67x too fast). The last sample is the clip's
    last frame, so the duration is kept to within dt."""
    n = int(np.floor(clip.duration / dt + 1e-9)) + 1
    t = np.arange(n) * dt
    joints, pos, quat = sample_clip(clip, t)
    return Clip(clip.name, t, joints, pos, quat)


# =============================================================================================
# 3. Observation, Eq. (2), and action, Eqs. (3)-(4)
# =============================================================================================

def _rotation_entries(q: np.ndarray) -> np.ndarray:
    """The 9 entries of R(q), row by row, for quaternions (n,4), (w, x, y, z), written as
    homogeneous quadratics (w^2 + x^2 + y^2 + z^2 = 1 replaces each '1')."""
    w, x, y, z = q.T
    return np.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
                    axis=-1)


# Every entry of R(q) is a quadratic form in q, R_ij = q^T M_ij q, so for a batch
# R = (q q^T) M with one constant (16, 9) matrix M: one matrix product instead of ~30 small
# numpy operations (6x faster for 24 copies; this runs every control step). M is read off
# _rotation_entries by polarisation: q^T M q for basis vectors e_a and e_a + e_b.
_E = np.eye(4)
_QUAT_TO_MATRIX = np.array([[
    _rotation_entries(_E[[a]])[0] if a == b else
    (_rotation_entries(_E[[a]] + _E[[b]])[0] - _rotation_entries(_E[[a]])[0]
     - _rotation_entries(_E[[b]])[0]) / 2 for b in range(4)] for a in range(4)]).reshape(16, 9)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (n,3,3) of unit quaternions (n,4), (w, x, y, z)."""
    return ((q[:, :, None] * q[:, None, :]).reshape(-1, 16) @ _QUAT_TO_MATRIX).reshape(-1, 3, 3)


def roll_pitch(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Roll (about x) and pitch (about y) of the z-y-x (yaw-pitch-roll) Euler decomposition
    R = Rz(yaw) Ry(pitch) Rx(roll), radians. Yaw is not observed: the task does not depend on
    heading."""
    R = quat_to_matrix(q)
    return np.arctan2(R[:, 2, 1], R[:, 2, 2]), np.arcsin(np.clip(-R[:, 2, 0], -1.0, 1.0))


def observe(qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """Eq. (2): O_t = [roll, pitch, v (3), omega (3), Theta (19), Theta_dot (19)], 46 values
    (names in OBS_NAMES). v and omega are the pelvis linear and angular velocity in the pelvis
    (body) frame. MuJoCo's free joint stores the linear velocity in the world frame and the
    angular velocity in the body frame, so only the linear one needs rotating: v_body = R^T v.
    (The reference system orders pitch before roll and interleaves each joint's angle and
    velocity; the order does not matter to an MLP, this one reads like the paper.)"""
    R = quat_to_matrix(qpos[:, 3:7])
    obs = np.empty((len(qpos), OBS_SIZE))
    obs[:, 0] = np.arctan2(R[:, 2, 1], R[:, 2, 2])                  # roll
    obs[:, 1] = np.arcsin(np.clip(-R[:, 2, 0], -1.0, 1.0))          # pitch
    obs[:, 2:5] = np.einsum("nji,nj->ni", R, qvel[:, 0:3])          # v, body frame
    obs[:, 5:8] = qvel[:, 3:6]                                      # omega, body frame
    obs[:, 8:27] = qpos[:, 7:]                                      # joint angles
    obs[:, 27:46] = qvel[:, 6:]                                     # joint velocities
    return obs


def feedback_filter(u_fb_last: np.ndarray, u_nn: np.ndarray, k_k: float) -> np.ndarray:
    # Eq. (3): u_fb = k_k * u_fb_last + (1 - k_k) * u_nn, with u_nn clipped to [-1, 1]
    # (the reference clamps the network output the same way), so |u_fb| <= 1 always.
    return k_k * u_fb_last + (1.0 - k_k) * np.clip(u_nn, -1.0, 1.0)


def joint_targets(u_fb: np.ndarray, u_ff: np.ndarray, k_b_deg: float) -> np.ndarray:
    # Eq. (4): u_total = k_b * u_fb + u_ff. k_b is in degrees as in the paper; MuJoCo's
    # position servos take radians. k_b = 0 replays the feedforward exactly.
    return np.radians(k_b_deg) * u_fb + u_ff


# =============================================================================================
# 4. Reward, Eq. (5), and the feedforward-switching window (Sec. 2.3)
# =============================================================================================

def quat_angle_deg(q_b: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """The angle of the rotation between two orientations, 2 arccos|<q_b, q_ref>|, in degrees.
    The absolute value makes q and -q (the same orientation) give 0."""
    dot = np.abs(np.sum(q_b * q_ref, axis=-1))
    return np.degrees(2.0 * np.arccos(np.clip(dot, 0.0, 1.0)))


def reward(angle_deg: np.ndarray, pos_err: np.ndarray, k_r: float, k_p: float,
           in_window: np.ndarray | bool = False) -> np.ndarray:
    r_alive = 1.0                                 # r_a = 1 at every step before termination
    r_body = -k_r * angle_deg - k_p * pos_err     # Eq. (5): r_b = -k_r angle - k_p |p_b - p_ref|
    # Sec. 2.3: during the switching window only the alive term counts.
    return r_alive + np.where(in_window, 0.0, r_body)


# =============================================================================================
# 5. Termination, Eq. (6)
# =============================================================================================

def terminated(angle_deg: np.ndarray, pos_err: np.ndarray, max_angle_deg: float,
               max_pos_err: float, in_window: np.ndarray | bool = False) -> np.ndarray:
    # Eq. (6): 2 arccos|<q_b, q_ref>| > 30 deg  or  |p_b - p_ref| > 0.3 m; not checked in the
    # switching window. No terminal penalty: losing the future alive reward is the penalty.
    too_far = (angle_deg > max_angle_deg) | (pos_err > max_pos_err)
    return too_far & ~np.asarray(in_window)


# =============================================================================================
# 6. The environment: N copies of H1 stepped together
# =============================================================================================
# Joint drives. Every joint has a MuJoCo position servo, torque = kp (target - q) - kv qdot,
# clipped at the paper's Table 1 torque limits (hip 220, knee 360, ankle 59, arm 75, torso 220
# N m). The gains, per group (kp N m/rad, kv N m s/rad): hip, knee, torso 3000/30; ankle 750/8;
# arm 1000/8. Physics: timestep 0.005 s (4 substeps per 0.02 s control step) with MuJoCo's
# implicitfast integrator, which treats the servo and joint damping implicitly, so stiff
# gains stay stable. Why these, measured by `python instruction_learning.py drives`: with the
# pelvis held fixed in the air and a 1 Hz, 0.5 rad sine target on every joint (amplitude
# reduced to fit the hip yaw/roll ranges), the RMS error is 0.1-0.6 degrees per joint when
# each control step aims at the target at the step's end (as this environment does with the
# feedforward), and 1.8-2.5 degrees when it aims one step behind (most of that is the lag of
# holding a target for 0.02 s). The test suite checks both stay under 3 degrees. Halving the
# gains gives 2.5-3.3 degrees one step behind. One stiffness for every joint, as in the
# reference system, cannot suit both the 0.45 kg foot and the 18 kg torso. A 0.01 s timestep
# would halve the physics cost; 0.005 s keeps the foot contacts (solref time constant 0.02 s)
# and the stiffest servo (knee, natural frequency ~120 rad/s) well resolved.

def load_model(physics_dt: float | None = None) -> mujoco.MjModel:
    model = mujoco.MjModel.from_xml_path(str(SCENE_XML))
    if physics_dt is not None:
        model.opt.timestep = physics_dt
    return model


class InstructionEnv:
    """N copies of H1 playing clips, with the paper's observation, action, reward and
    termination. All copies are stepped together by mujoco.batch.Batch on a thread pool, so
    the per-step Python work is a handful of numpy operations on (N, ...) arrays.

    step(u_nn) applies Eqs. (3)-(4) for one control step and returns
    (obs, reward, terminated, truncated, info); copies whose episode ended are reset at once
    (info["final_obs"] holds their last observation, for bootstrapping truncated episodes).

    Time: copy i is at episode step k_i (time k_i * control_dt of its clip). Its action for the
    step from k to k+1 uses the feedforward at k+1, the pose the robot should reach at the end
    of the step, and the reward compares the pelvis with the reference at k+1.

    Clips: set_clip(i) chooses the clip that copies play from their next episode start, so a
    motion switch always coincides with an episode start and the switching window covers it.
    """

    def __init__(self, cfg: Config, clips: list[Clip] | Clip | None = None):
        self.cfg = cfg
        if clips is None:
            clips = [standing_clip()]
        if isinstance(clips, Clip):
            clips = [clips]
        self.clips = [resample_clip(c, cfg.control_dt) for c in clips]
        # Per clip and control step: [feedforward joints (19) | p_ref (3) | q_ref (4)].
        self.refs = [np.hstack([c.joints, c.pelvis_pos, c.pelvis_quat]) for c in self.clips]
        self.model = load_model(cfg.physics_dt)
        self.n = cfg.num_envs
        self.batch = mujoco.batch.Batch(self.model, self.n, nthread=cfg.threads)
        # Live (N, ...) views of the batch's state rows: writing them sets the simulation state.
        self.qpos, self.qvel, self.ctrl = self.batch.qpos, self.batch.qvel, self.batch.ctrl
        self.eq_active, self.mocap_pos = self.batch.eq_active, self.batch.mocap_pos
        self.mocap_quat = self.batch.mocap_quat
        self.next_clip = 0
        self.clip_id = np.zeros(self.n, dtype=np.int64)
        self.step_count = np.zeros(self.n, dtype=np.int64)
        self.u_fb = np.zeros((self.n, NUM_JOINTS))
        self.episode_steps = np.zeros(self.n, dtype=np.int64)   # when each episode truncates
        self.faults = 0             # numerical faults (MuJoCo warning or NaN), each reset
        self.all_ids = np.arange(self.n)
        self._holding = False
        self.record_states: list | None = None
        self._warnings = np.zeros(self.n, dtype=np.int64)
        # Every episode of a clip starts from the same state: the clip's first frame (pelvis
        # pose and joint angles), zero velocity, servo targets = those angles. Build it once
        # per clip; a reset is then one copy of a state row.
        self.start_state = np.empty((len(self.clips), self.batch.nstate))
        self.start_obs = np.empty((len(self.clips), OBS_SIZE))
        for c, ref in enumerate(self.refs):
            self.batch.reset([0], stage=mujoco.mjtStage.mjSTAGE_NONE)
            self.qpos[0, 7:], self.qpos[0, 0:3], self.qpos[0, 3:7] = ref[0, :19], ref[0, 19:22], \
                ref[0, 22:]
            self.ctrl[0] = ref[0, :19]
            self.start_state[c] = self.batch.state[0]
            self.start_obs[c] = observe(self.qpos[:1], self.qvel[:1])[0]
        self._reset()

    # ------------------------------------------------------------------ clip bookkeeping
    def set_clip(self, index: int) -> None:
        """Play clip `index` from each copy's next episode start."""
        if not 0 <= index < len(self.clips):
            raise IndexError(f"clip index {index} out of range (have {len(self.clips)} clips)")
        self.next_clip = index

    def reference(self, k: np.ndarray):
        """Feedforward joints, p_ref and q_ref of every copy at its clip step k."""
        if self.clip_id.min() == self.clip_id.max():  # usual case: every copy on one clip
            ref = self.refs[self.clip_id[0]][k]
        else:                                  # just after a motion switch: two clips
            ref = np.stack([self.refs[c][kk] for c, kk in zip(self.clip_id, k)])
        return ref[:, :19], ref[:, 19:22], ref[:, 22:]

    # ------------------------------------------------------------------ reset
    def reset(self, ids: np.ndarray | None = None) -> np.ndarray:
        """Reset copies ids (all by default) to their clip's first frame: pelvis pose and joint
        angles from the clip, zero velocity, zero feedback. Returns the observation of all."""
        self._reset(ids)
        return observe(self.qpos, self.qvel)

    def _reset(self, ids: np.ndarray | None = None) -> None:
        ids = self.all_ids if ids is None else np.asarray(ids)
        c = self.next_clip
        self.clip_id[ids] = c
        self.step_count[ids] = 0
        # The last step of a clip ends on its last frame; the step cap may come first.
        self.episode_steps[ids] = min(len(self.refs[c]) - 1, self.cfg.max_episode_steps)
        self.u_fb[ids] = 0.0
        self.batch.state[ids] = self.start_state[c]

    # ------------------------------------------------------------------ step
    def step(self, u_nn: np.ndarray):
        cfg = self.cfg
        k_next = self.step_count + 1
        u_ff, ref_pos, ref_quat = self.reference(k_next)

        self.u_fb = feedback_filter(self.u_fb, u_nn, cfg.k_k)             # Eq. (3)
        self.ctrl[:] = joint_targets(self.u_fb, u_ff, cfg.k_b)            # Eq. (4)
        # (MuJoCo clamps each target to its joint's range: ctrlrange = joint range.)

        in_window = k_next <= cfg.switch_window                           # Sec. 2.3
        if cfg.hold_pelvis and (self._holding or in_window.any()):
            self.eq_active[:, 0] = in_window           # weld the pelvis to the anchor ...
            self.mocap_pos[:, 0], self.mocap_quat[:, 0] = ref_pos, ref_quat  # ... at p_ref, q_ref
            self._holding = bool(in_window.any())

        if self.record_states is not None:   # the benchmark replays these states
            self.record_states.append(self.batch.state.copy())
        fault = np.zeros(self.n, dtype=bool)
        try:
            self.batch.step(nstep=cfg.substeps)                           # physics
        except mujoco.batch.SimulationError as error:                     # a copy raised
            fault[error.ids] = True
        self.step_count = k_next

        obs = observe(self.qpos, self.qvel)
        angle = quat_angle_deg(self.qpos[:, 3:7], ref_quat)
        pos_err = np.linalg.norm(self.qpos[:, 0:3] - ref_pos, axis=1)

        # A numerical fault resets that copy, is counted, and never stops the run. MuJoCo
        # itself resets a copy whose state or accelerations blow up, with a warning.
        warnings = self.batch.warning[:, :, 1].sum(axis=1)   # (lastinfo, number) per kind
        fault |= (warnings != self._warnings) | ~np.isfinite(obs).all(axis=1) \
            | ~np.isfinite(pos_err)
        self._warnings = warnings
        if fault.any():
            self.faults += int(fault.sum())
            obs[fault], angle[fault], pos_err[fault] = 0.0, 0.0, 0.0

        rew = reward(angle, pos_err, cfg.k_r, cfg.k_p, in_window)        # Eq. (5)
        term = terminated(angle, pos_err, cfg.max_angle_deg, cfg.max_pos_err, in_window) \
            | fault                                                       # Eq. (6)
        # Truncated, not terminated, at the clip's end and at the step cap: the value of the
        # state that was reached still counts (the learner bootstraps from final_obs).
        trunc = ~term & (k_next >= self.episode_steps)
        if fault.any():
            rew[fault] = 0.0

        info = {"angle_deg": angle, "pos_err": pos_err, "fault": fault, "in_window": in_window,
                "final_obs": obs}
        done = np.flatnonzero(term | trunc)
        if len(done):
            info["final_obs"] = obs.copy()
            self._reset(done)
            obs[done] = self.start_obs[self.next_clip]
        return obs, rew, term, trunc, info


# =============================================================================================
# 7. Joint-drive check and benchmark
# =============================================================================================

def measure_joint_tracking(cfg: Config, frequency: float = 1.0, amplitude: float = 0.5,
                           seconds: float = 3.0, aim_ahead: bool = True) -> dict[str, float]:
    """RMS joint-tracking error (degrees) of the position servos, per joint, with the pelvis
    held fixed in the air (2 m up, so the feet cannot touch the floor) and a sine target of
    `frequency` Hz on every joint, updated once per control step as the policy's would be.
    aim_ahead: each control step aims at the target's value at the END of the step, as the
    environment does with the feedforward; False aims at its value at the start (one step of
    lag). The amplitude is reduced where a joint's range is smaller (hip yaw and roll:
    +-0.43 rad), and the sine is centred where it fits the range. The first second is left out
    (transient); the error is measured against the continuous sine at every physics step."""
    spec = mujoco.MjSpec.from_file(str(SCENE_XML))
    spec.delete(spec.joint("pelvis"))      # no free joint: the pelvis is fixed to the world
    spec.delete(spec.key("stand"))
    spec.body("pelvis").pos = [0.0, 0.0, 2.0]
    spec.option.timestep = cfg.physics_dt
    model = spec.compile()
    data = mujoco.MjData(model)
    lo, hi = model.jnt_range[:, 0], model.jnt_range[:, 1]
    amp = np.minimum(amplitude, 0.45 * (hi - lo))
    centre = np.clip(0.0, lo + amp, hi - amp)
    target = lambda t: centre + amp * np.sin(2 * np.pi * frequency * t)  # noqa: E731
    data.qpos[:] = target(0.0)
    errors = []
    for k in range(int(round(seconds / cfg.control_dt))):
        data.ctrl[:] = target((k + aim_ahead) * cfg.control_dt)
        for s in range(cfg.substeps):
            mujoco.mj_step(model, data)
            if data.time >= 1.0:
                errors.append(data.qpos - target(data.time))
    rms = np.degrees(np.sqrt(np.mean(np.square(errors), axis=0)))
    return dict(zip(JOINT_NAMES, rms.tolist()))


def bench(cfg: Config, steps: int = 1000, json_path: str | None = None) -> dict:
    """Throughput, in control steps per second summed over the copies.

    env: InstructionEnv.step with random actions (Eqs. 3-6, physics, resets).
    physics: the same model and substeps, mujoco.batch.Batch.step only (what the environment
        uses), replaying exactly the states the environment stepped from, so both do the same
        physics work (random actions make the robots flail and fall: more contacts than
        standing). ratio = env / physics: the share of time that is physics.
    For comparison, the other two ways to step many copies replay the same states: a Python
    loop of mj_step over one MjData per copy (one thread), and mujoco.rollout's thread pool."""
    from mujoco import rollout
    n, sub = cfg.num_envs, cfg.substeps
    nthread = cfg.threads or os.cpu_count()
    env = InstructionEnv(cfg)
    model, batch = env.model, env.batch   # one thread pool: two would compete for the cores
    rounds = 5
    k = max(10, steps // rounds)
    actions = np.random.default_rng(cfg.seed).uniform(-1, 1, (k, n, NUM_JOINTS))

    def env_steps():
        for a in actions:
            env.step(a)

    def physics(states):
        for state in states:
            batch.state[:] = state
            batch.step(nstep=sub)

    # This machine's speed drifts (shared CPUs): alternate the two cases in short rounds and
    # take the medians, so that their ratio compares like with like.
    phys, envs, recorded = [], [], []
    for _ in range(rounds + 1):  # the first round warms up
        start = env.batch.state.copy()
        envs.append(n * k / _seconds(env_steps))
        env.batch.state[:] = start            # the same episodes again, recording the states
        env.record_states = recorded = []
        env_steps()
        env.record_states = None
        phys.append(n * k / _seconds(physics, recorded))
    phys, envs = np.array(phys[1:]), np.array(envs[1:])
    results = {"physics_steps_per_s": float(np.median(phys)),
               "env_steps_per_s": float(np.median(envs)),
               "ratio": float(np.median(envs / phys)),
               "num_envs": n, "substeps": sub, "physics_dt": cfg.physics_dt,
               "threads": nthread, "control_steps_per_round": k, "rounds": rounds}
    del env, batch

    # The same recorded states, stepped the two other ways.
    integration, full = mujoco.mjtState.mjSTATE_INTEGRATION, mujoco.mjtState.mjSTATE_FULLPHYSICS
    datas = [mujoco.MjData(model) for _ in range(max(n, nthread))]

    def loop():
        for states in recorded:
            for d, state in zip(datas, states):
                mujoco.mj_setState(model, d, state, integration)
                mujoco.mj_step(model, d, sub)
    results["mj_step_loop_1thread_steps_per_s"] = n * k / _seconds(loop)

    full_states = np.empty((k, n, mujoco.mj_stateSize(model, full)))
    controls = np.empty((k, n, 1, model.nu))
    for i, states in enumerate(recorded):
        for j, state in enumerate(states):
            mujoco.mj_setState(model, datas[0], state, integration)
            mujoco.mj_getState(model, datas[0], full_states[i, j], full)
            controls[i, j, 0] = datas[0].ctrl
    out = np.empty((n, sub, full_states.shape[-1]))
    with rollout.Rollout(nthread=nthread) as pool:
        def roll():
            for i in range(k):
                pool.rollout(model, datas[:nthread], full_states[i],
                             np.repeat(controls[i], sub, axis=1), nstep=sub, state=out)
        results["rollout_steps_per_s"] = n * k / _seconds(roll)

    print(f"H1 benchmark: {n} copies, {sub} physics substeps of {cfg.physics_dt} s per "
          f"{cfg.control_dt} s control step, {nthread} threads, random actions, "
          f"median of {rounds} rounds of {k} control steps")
    print(f"  physics only (Batch.step)       {results['physics_steps_per_s']:8.0f} control steps/s")
    print(f"  environment (Eqs. 2-6, resets)  {results['env_steps_per_s']:8.0f} control steps/s")
    print(f"  ratio env / physics             {results['ratio']:8.2f}")
    print(f"  for comparison, the same physics stepped by a Python loop of mj_step (1 thread): "
          f"{results['mj_step_loop_1thread_steps_per_s']:.0f}; by mujoco.rollout "
          f"({nthread} threads): {results['rollout_steps_per_s']:.0f} control steps/s")
    if json_path:
        write_json_atomic(json_path, results)
        print(f"  written to {json_path}")
    return results


def _seconds(fn, *args) -> float:
    start = time.perf_counter()
    fn(*args)
    return time.perf_counter() - start


def write_json_atomic(path: str | os.PathLike, obj) -> None:
    """Write JSON to a temporary file in the same folder, then rename: a reader never sees a
    half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f, indent=2)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# =============================================================================================
# 8. Command line
# =============================================================================================

def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="instruction_learning.py",
        description="Instruction learning for Unitree H1 whole-body motion (Xu et al.).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("bench", help="physics and environment throughput")
    p.add_argument("--steps", type=int, default=1000, help="control steps to time per case")
    p.add_argument("--json", metavar="PATH", help="also write the figures as JSON to PATH")
    add_config_flags(p)

    p = sub.add_parser("drives", help="measure how well the joint servos track a moving target")
    p.add_argument("--frequency", type=float, default=1.0, help="sine frequency, Hz")
    p.add_argument("--amplitude", type=float, default=0.5, help="sine amplitude, rad")
    add_config_flags(p)

    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        cfg = config_from_args(args)
    except ValueError as error:
        parser.error(str(error))
    if args.command == "bench":
        if args.steps < 10:
            parser.error(f"--steps must be at least 10, got {args.steps}")
        bench(cfg, steps=args.steps, json_path=args.json)
    elif args.command == "drives":
        ahead = measure_joint_tracking(cfg, args.frequency, args.amplitude, aim_ahead=True)
        behind = measure_joint_tracking(cfg, args.frequency, args.amplitude, aim_ahead=False)
        print(f"Joint tracking with the pelvis fixed in the air: {args.frequency} Hz sine target "
              f"(amplitude {args.amplitude} rad or less) on every joint, updated every "
              f"{cfg.control_dt} s; RMS error in degrees")
        print(f"  {'joint':22s} {'aim at step end':>16s} {'aim at step start':>18s}")
        for name in JOINT_NAMES:
            print(f"  {name:22s} {ahead[name]:16.2f} {behind[name]:18.2f}")
        print(f"  {'worst joint':22s} {max(ahead.values()):16.2f} {max(behind.values()):18.2f}")
        print("  (the environment aims each step at the feedforward's value at the step's end)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
