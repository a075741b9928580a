"""Instruction learning for whole-body humanoid motion: a teaching implementation.

Reimplements, in one file, "Learning Whole-body Motion Control through Instruction Learning
and Human Motion Data" (Xu, Chen, Ye, Xing). A Unitree H1 (19 joints, MuJoCo model in h1/)
imitates human motion: the joint targets are a feedforward u_ff taken from a retargeted motion
clip plus a low-pass filtered feedback u_fb from a policy network (Eqs. 3-4; bounded to
[-1, 1] as the reference system clips the network's output); the
reward only asks the robot to stay alive and keep its pelvis near the reference (Eq. 5); an
episode ends when the pelvis drifts too far (Eq. 6).

The file follows the paper's order, the method first:
  1. configuration (every constant a student may change, settable from the command line)
  2. a motion clip: the feedforward u_ff and the reference pelvis pose, per frame
  3-5. observation (Eq. 2), action (Eqs. 3-4), reward (Eq. 5), termination (Eq. 6)
  6. the environment: N copies of H1 stepped together
  7. the curriculum (Sec. 2.5)
  8. PPO (Sec. 2.2)
  9. training: the loop, a function per stage
 10. evaluation (Sec. 3.2)
and then where the clips come from and what a program needs around the method:
 11. motion data (Sec. 2.1): rotations, the AMASS reader, the SMPL skeleton, retargeting to
     H1, Eq. (1), already-retargeted H1 clips, clip files, the motions by name and path
 12. runs: starting, resuming, fine-tuning, the log, checkpoints, signals
 13. plumbing: the settings' checks, files written whole, run folders, checkpoint files
 14. the command line: `python instruction_learning.py --help`; README.md has the details

The lab is beside it and this file never imports it: experiments.py (watching a policy, the
paper's figures, robustness training and testing, the ablation, leave-out evaluation, the
drive check, the benchmark, export, clip conversion) and warp_backend.py (--backend warp:
MuJoCo Warp).

Conventions: MuJoCo world, Z up, x forward, metres and radians; quaternions are (w, x, y, z)
as in MuJoCo. k_b and the reward's angles are in degrees: the paper gives them no unit, and
degrees are the reference system's choice (it adds k_b u_fb to joint targets in degrees).
"""

from __future__ import annotations

import os
import sys

if __name__ == "__main__":   # Ctrl-C while the libraries load: one line, no traceback
    import signal
    signal.signal(signal.SIGINT, lambda *_: os._exit(
        print("interrupted (Ctrl-C); nothing was written", file=sys.stderr) or 130))

import argparse
import contextlib
import copy
import dataclasses
import errno
import functools
import json
import numbers
import re
import tempfile
import time
import warnings
import zipfile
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
JOINT = {name: i for i, name in enumerate(JOINT_NAMES)}    # H1 joint name -> column

# Observation layout, Eq. (2): 2 + 3 + 3 + 19 + 19 = 46 values.
OBS_NAMES = (
    ["roll", "pitch"]
    + ["lin_vel_x", "lin_vel_y", "lin_vel_z"]
    + ["ang_vel_x", "ang_vel_y", "ang_vel_z"]
    + [f"q_{n}" for n in JOINT_NAMES]
    + [f"qdot_{n}" for n in JOINT_NAMES]
)
OBS_SIZE = len(OBS_NAMES)
# Where each part of Eq. (2) sits in an observation row.
OBS_ROLL_PITCH, OBS_LIN_VEL, OBS_ANG_VEL = slice(0, 2), slice(2, 5), slice(5, 8)
OBS_JOINT_POS, OBS_JOINT_VEL = slice(8, 27), slice(27, 46)


# =============================================================================================
# 1. Configuration
# =============================================================================================

def setting(default, valid: str = "", doc: str = ""):
    """A Config field: its default, the interval check_config holds it to ("[0, 1)": "[" and
    "]" ends included, "(" and ")" excluded; "": only the type is checked) and its one-line
    help, which is also its command-line flag's."""
    return field(default=default, metadata={"help": doc, **({"range": valid} if valid else {})})


# Named recipes, --preset NAME: the settings a preset gives; the flags given on the command line
# override them. "paper" is the paper's method and schedule (every default below). "class" is
# this project's recipe, not the paper's: the same method (Eqs. 2-6, k_b = 30, the 13 slots as
# motion weights) trained to stop by itself once the seven motions meet the bar (ours: see
# bar_pos_err), so a class can retrain them in a lesson (docs/speed.md: what each setting buys).
PRESETS = {
    "paper": {},
    "class": {"mix_motions": True, "random_start": 0.5, "init_log_std": -1.0,
              "k_r": 0.03, "steps": 4_000_000, "eval_every": 500_000, "stop_at_bar": True},
    # a new motion (--motions my.npz) from the shipped starter generalist (shipped/starter/:
    # it plays what replay plays on real motion), its own clips rehearsed, episodes started
    # where the new motion fails (real golf, 3 seeds: 307-512 k steps against 512-819 k)
    "finetune": {"init_from": "shipped/starter/policy.pt", "rehearse": "own",
                 "rehearse_share": 0.5, "mix_motions": True, "random_start": 0.8,
                 "failure_sampling": 1.0,
                 "steps": 2_000_000, "eval_every": 100_000, "stop_at_bar": True},
}


def preset_config(name: str, config_class=None, **given) -> "Config":
    """The Config (or config_class) of a preset with the settings given (flags) over it."""
    if name not in PRESETS:
        raise ValueError(f"preset (--preset) must be one of {', '.join(PRESETS)}, got {name!r}")
    return (config_class or Config)(**{**PRESETS[name], "preset": name, **given})


def describe_preset(name: str) -> str:
    """A preset as the flags it sets, e.g. '--mix-motions true --steps 6000000'."""
    flag = lambda k, v: f"--{k.replace('_', '-')} {str(v).lower() if isinstance(v, bool) else v}"
    return " ".join(flag(k, v) for k, v in PRESETS[name].items()) or "the defaults"


@dataclass
class Config:
    # --- the paper's method: Eqs. (3)-(6), the switching window (Sec. 2.3), the clock
    k_b: float = setting(30.0, "[0, 360]", "Eq. (4): feedback gain, degrees as the reference "
                         "system's (u_fb in [-1, 1]; the paper gives no unit)")
    k_k: float = setting(0.9, "[0, 1)", "Eq. (3): low-pass coefficient of u_fb (0: no filter)")
    k_r: float = setting(0.01, "[0, 10]", "Eq. (5): weight per degree of orientation error")
    k_p: float = setting(1.0, "[0, 1000]", "Eq. (5): weight per metre of position error")
    max_angle_deg: float = setting(30.0, "(0, 180]", "Eq. (6): the largest orientation error")
    max_pos_err: float = setting(0.3, "(0, 100]", "Eq. (6): the largest position error, m")
    switch_window: int = setting(3, "[0, inf)", "Sec. 2.3's window: W steps after each episode "
                                 "start (the reference system's choice) with the alive "
                                 "reward only and no termination (the reference's too)")
    hold_pelvis: bool = setting(True, "", "weld the pelvis to its reference in the switching "
                                "window (as the reference system)")
    max_episode_steps: int = setting(1000, "[1, inf)", "truncate an episode after this many "
                                     "control steps (the reference's MaxStep)")
    control_dt: float = setting(0.02, "(0, 1]", "control step, s (paper: 0.02)")
    physics_dt: float = setting(0.005, "(0, 1]", "physics step, s (control_dt / a whole number)")
    # --- the paper's motions and curriculum, Sec. 2.5
    motions: str = setting("all", "", "comma-separated mix: 'all' (the paper's seven), motion "
                           "names, clip paths (AMASS .npz, H2O folder, .clip.npz), folders")
    clips: str = setting("clips", "", "folder where motion names are looked up (name prefix)")
    slot_seconds: float = setting(300.0, "(0, inf)", "phase 1: simulated s per slot and copy")
    fast_slot_seconds: float = setting(30.0, "(0, inf)", "phase 2: simulated s per slot")
    fast_phase_fraction: float = setting(2 / 12, "[0, 1)", "share of the run in phase 2 "
                                         "(paper: the last 2 M of 12 M steps)")
    curriculum: str = setting("", "", "the slot pattern, comma-separated motions (empty: the "
                              "paper's, or plan_curriculum's for other motions)")
    # --- the paper's PPO, Sec. 2.2 (with ML-Agents' schedules, as the reference system)
    steps: int = setting(12_000_000, "[1, inf)", "environment steps, summed over the copies")
    num_envs: int = setting(24, "[1, inf)", "copies of the robot stepped together (paper: 24)")
    buffer_size: int = setting(20480, "[1, inf)", "samples collected per PPO update")
    minibatch_size: int = setting(2048, "[2, inf)", "PPO minibatch ('batch size'; its "
                                 "advantages are normalised, so at least 2)")
    epochs: int = setting(3, "[1, inf)", "passes over the buffer per update")
    learning_rate: float = setting(3e-4, "(0, 1]", "Adam step size, decays linearly to 0")
    clip_epsilon: float = setting(0.2, "(0, 1]", "PPO clip range, decays linearly to 0.1")
    entropy_beta: float = setting(0.005, "[0, 1]", "entropy bonus, decays linearly to 1e-5")
    gamma: float = setting(0.995, "[0, 1]", "discount factor")
    gae_lambda: float = setting(0.95, "[0, 1]", "GAE lambda")
    value_coef: float = setting(0.5, "[0, 100]", "weight of the value loss")
    max_grad_norm: float = setting(0.5, "(0, 1000]", "gradient norm clip")
    init_log_std: float = setting(0.0, "[-20, 5]", "initial log std of the Gaussian over a")
    action_clip: float = setting(3.0, "(0, 100]", "u_nn = clip(a, -c, c) / c (the reference: 3)")
    # --- ours, not the paper's: what the presets need (clips, the generalist, time to result)
    prepare_clips: bool = setting(True, "", "imported H1 clips: soles flat, centre of mass over "
                                  "the feet (prepare_clip); false: as they are")
    mix_motions: bool = setting(False, "", "each copy draws its motion at every episode start, "
                                "weighted by its slots (the generalist)")
    random_start: float = setting(0.0, "[0, 1]", "share of training episodes that start at a "
                                  "random frame (0: the reference system)")
    failure_sampling: float = setting(0.0, "[0, 1]", "share of those random starts drawn "
                                      "where training episodes fail, and of the motion weights "
                                      "given by each motion's failures (0: uniform, the slots)")
    eval_every: int = setting(0, "[0, inf)", "evaluate every motion every this many steps of "
                              "training and at its end, as --eval does (0: never); evals.jsonl")
    eval_episodes: int = setting(10, "[1, 1000]", "episodes per motion of those evaluations")
    bar_pos_err: float = setting(0.10, "(0, inf)", "the bar (ours) a motion meets: every "
                                 "episode complete, mean pelvis position error at most this, m")
    bar_rot_err_deg: float = setting(10.0, "(0, 180]", "... and mean orientation error at most "
                                     "this, deg (the paper's Fig. 6 says only 'less than 0.1')")
    stop_at_bar: bool = setting(False, "", "end training at the first evaluation where every "
                                "motion meets the bar; its checkpoint is that policy")
    preset: str = setting("paper", "", "the named settings the others start from, flags given "
                          "override them: " + "; ".join(f"{n}: {describe_preset(n)}"
                                                        for n in PRESETS))
    init_from: str = setting("", "", "fine-tuning: a new run whose networks, observation "
                             "statistics (and optimiser, from a training checkpoint) start "
                             "as this checkpoint's; the schedules start again over --steps")
    rehearse: str = setting("", "", "fine-tuning: motions trained beside --motions so the "
                            "policy keeps them ('own': the --init-from checkpoint's; needs "
                            "--mix-motions true); evaluation and the bar are --motions' only")
    rehearse_share: float = setting(0.5, "[0, 1)", "share of the episodes that play a rehearse "
                                    "motion (each equally often)")
    # --- system: how the run uses the machine (may change on --resume), reproducibility
    backend: str = setting("batch", "", "physics: batch (mujoco.batch, CPU threads) or warp "
                           "(MuJoCo Warp, warp_backend.py; pip install -r requirements-warp.txt)")
    device: str = setting("cpu", "", "where warp steps the copies and the networks run: cpu "
                          "or cuda (a GPU; cuda:1 the second)")
    threads: int = setting(0, "[0, inf)", "physics threads and the PPO update's (0: all cores)")
    precision: str = setting("auto", "", "the actor's matrix products: bf16, fp32 or auto "
                             "(bf16 where the CPU has bf16 instructions)")
    checkpoint_every: int = setting(400_000, "[1, inf)", "steps between checkpoints")
    seed: int = setting(1, "[0, inf)", "random seed")

    def __post_init__(self):
        for f in dataclasses.fields(self):     # Config(init_log_std=-1): a float all the same
            value = getattr(self, f.name)
            if type(f.default) is float and isinstance(value, numbers.Integral) and \
                    not isinstance(value, (bool, np.bool_)):
                setattr(self, f.name, float(value))
        check_config(self)

    @property
    def substeps(self) -> int:
        return int(round(self.control_dt / self.physics_dt))

    @property
    def obs_size(self) -> int:
        return OBS_SIZE         # Eq. (2); a variant may observe more (experiments.AblationConfig)


# =============================================================================================
# 2. A motion clip: the feedforward u_ff and the reference p_ref, q_ref
# =============================================================================================
# Where clips come from (AMASS motion capture retargeted to H1, Sec. 2.1, with Eq. (1);
# already-retargeted H1 clips) is the second half of this file, section 11.

# --- motion clips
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
        check_clip(self)        # shapes, finite values, increasing time (section 13)


def standing_clip(duration: float = 10.0, name: str = "stand") -> Clip:
    """A constant clip: H1 standing with bent knees (the scene's 'stand' keyframe)."""
    model = load_model()
    key = model.keyframe("stand")
    T = 2
    return Clip(name=name, time=np.array([0.0, duration]),
                joints=np.tile(key.qpos[7:], (T, 1)),
                pelvis_pos=np.tile(key.qpos[:3], (T, 1)),
                pelvis_quat=np.tile(key.qpos[3:7], (T, 1)))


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

def observe(qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """Eq. (2): O_t = [roll, pitch, v (3), omega (3), Theta (19), Theta_dot (19)], 46 values
    (names in OBS_NAMES). v and omega are the pelvis linear and angular velocity in the pelvis
    (body) frame. MuJoCo's free joint stores the linear velocity in the world frame and the
    angular velocity in the body frame, so only the linear one needs rotating: v_body = R^T v.
    (The reference system orders pitch before roll and interleaves each joint's angle and
    velocity; the order does not matter to an MLP, this one reads like the paper.)"""
    R = quat_to_matrix(qpos[:, 3:7])
    obs = np.empty((len(qpos), OBS_SIZE))
    # roll and pitch of R = Rz(yaw) Ry(pitch) Rx(roll); yaw is not observed (the task does
    # not depend on heading)
    obs[:, 0] = np.arctan2(R[:, 2, 1], R[:, 2, 2])                       # roll
    obs[:, 1] = np.arcsin(np.minimum(np.maximum(-R[:, 2, 0], -1.0), 1.0))   # pitch
    obs[:, OBS_LIN_VEL] = np.einsum("nji,nj->ni", R, qvel[:, 0:3])       # v, body frame
    obs[:, OBS_ANG_VEL] = qvel[:, 3:6]                                   # omega, body frame
    obs[:, OBS_JOINT_POS] = qpos[:, 7:]                                  # joint angles
    obs[:, OBS_JOINT_VEL] = qvel[:, 6:]                                  # joint velocities
    return obs


def feedback_filter(u_fb_last: np.ndarray, u_nn: np.ndarray, k_k: float) -> np.ndarray:
    # Eq. (3): u_fb = k_k * u_fb_last + (1 - k_k) * u_nn, with u_nn clipped to [-1, 1]
    # (the reference clamps the network output the same way), so |u_fb| <= 1 always.
    return k_k * u_fb_last + (1.0 - k_k) * np.clip(u_nn, -1.0, 1.0)


def joint_targets(u_fb: np.ndarray, u_ff: np.ndarray, k_b_deg: float) -> np.ndarray:
    # Eq. (4): u_total = k_b * u_fb + u_ff. The paper gives k_b (30) no unit; k_b is in
    # degrees here because the reference system adds k_b * u_fb to joint targets in degrees.
    # MuJoCo's position servos take radians. k_b = 0 replays the feedforward exactly.
    return np.radians(k_b_deg) * u_fb + u_ff


# =============================================================================================
# 4. Reward, Eq. (5), and the feedforward-switching window (Sec. 2.3)
# =============================================================================================

def quat_angle_deg(q_b: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """The angle of the rotation between two orientations, 2 arccos|<q_b, q_ref>|, in degrees.
    The absolute value makes q and -q (the same orientation) give 0."""
    dot = np.abs(np.einsum("...i,...i->...", q_b, q_ref))
    return np.degrees(2.0 * np.arccos(np.minimum(dot, 1.0)))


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
# Joint drives: a MuJoCo position servo per joint, torque = kp (target - q) - kv qdot, clipped
# at the paper's Table 1 limits; kp/kv (N m/rad, N m s/rad) 3000/30 for hip, knee and torso,
# 750/8 ankle, 1000/8 arm. Physics: 0.005 s steps (4 per 0.02 s control step), implicitfast
# (stiff servos stay stable). `experiments.py drives` measures how they track; why
# these values: docs/clips_and_retargeting.md, "Joint drives".

def load_model(physics_dt: float | None = None) -> mujoco.MjModel:
    model = mujoco.MjModel.from_xml_path(str(SCENE_XML))
    if physics_dt is not None:
        model.opt.timestep = physics_dt
    return model


def make_physics(model: mujoco.MjModel, cfg: Config):
    """The N copies' physics (Config backend): mujoco.batch.Batch, the copies on a CPU thread
    pool; or, with backend "warp", MuJoCo Warp's WarpBatch (warp_backend.py, optional), the
    same interface over a GPU or Warp's CPU device."""
    if cfg.backend == "batch":
        return mujoco.batch.Batch(model, cfg.num_envs, nthread=cfg.threads)
    check_device(cfg)                       # one line if MuJoCo Warp is not installed
    from warp_backend import WarpBatch
    return WarpBatch(model, cfg.num_envs, cfg.device)


class InstructionEnv:
    """N copies of H1 playing clips, with the paper's observation, action, reward and
    termination. All copies are stepped together by mujoco.batch.Batch on a thread pool
    (make_physics), so the per-step Python work is a handful of numpy operations on (N, ...)
    arrays.

    step(u_nn) applies Eqs. (3)-(4) for one control step and returns
    (obs, reward, terminated, truncated, info); copies whose episode ended are reset at once
    (info["final_obs"] holds their last observation, for bootstrapping truncated episodes).

    Time: copy i is at episode step k_i (time k_i * control_dt of its clip). Its action for the
    step from k to k+1 uses the feedforward at k+1, the pose the robot should reach at the end
    of the step, and the reward compares the pelvis with the reference at k+1.

    Clips: set_clip(i) chooses the clip that copies play from their next episode start, so a
    motion switch always coincides with an episode start and the switching window covers it.
    (experiments.py's variants of this class change the feedforward, the observation, the
    reward or the robot; the method is this class.)
    """

    config_class = Config       # the settings it reads (a variant may read more)

    def __init__(self, cfg: Config, clips: list[Clip] | Clip | None = None):
        self.cfg = cfg
        if clips is None:
            clips = [standing_clip()]
        if isinstance(clips, Clip):
            clips = [clips]
        self.clips = [resample_clip(c, cfg.control_dt) for c in clips]
        self.rng = np.random.default_rng(cfg.seed)    # episode draws (motion, start frame)
        # Per clip and control step: [feedforward joints (19) | p_ref (3) | q_ref (4)].
        self.refs = [np.hstack([c.joints, c.pelvis_pos, c.pelvis_quat]) for c in self.clips]
        self.clip_last = np.array([len(r) - 1 for r in self.refs])   # last step of each clip
        self.model = load_model(cfg.physics_dt)
        self.n = cfg.num_envs
        self.batch = make_physics(self.model, cfg)        # Batch (or WarpBatch: backend)
        # Live (N, ...) views of the batch's state rows: writing them sets the simulation state.
        self.qpos, self.qvel, self.ctrl = self.batch.qpos, self.batch.qvel, self.batch.ctrl
        self.eq_active, self.mocap_pos = self.batch.eq_active, self.batch.mocap_pos
        self.mocap_quat = self.batch.mocap_quat
        self.next_clip = 0
        self.motion_weights = None    # mix_motions: each episode's clip drawn with these
        self.clip_id = np.zeros(self.n, dtype=np.int64)
        self.step_count = np.zeros(self.n, dtype=np.int64)
        self.start_step = np.zeros(self.n, dtype=np.int64)     # the frame each episode began at
        self.episode_steps = np.zeros(self.n, dtype=np.int64)   # when each episode truncates
        self.u_fb = np.zeros((self.n, NUM_JOINTS))
        self.faults = 0             # numerical faults (MuJoCo warning or NaN), each reset
        self.all_ids = np.arange(self.n)
        self._holding = False
        self._one_clip = True
        self._warnings = np.zeros(self.n, dtype=np.int64)
        # An episode starts from a frame of its clip: that frame's pelvis pose and joint
        # angles, servo targets = those angles; at the first frame with zero velocity (as the
        # reference system), at a later one (random_start) with the clip's own velocities.
        # Build these states once per clip; a reset is then one copy of a state row.
        self.start_states = [self._start_states(ref) for ref in self.refs]
        # failure_sampling (ours): per clip, failures per bin (averaged, and since the last
        # update), episodes ended and failed; the start distribution they give
        bins = [int(np.ceil(len(r) * cfg.control_dt / BIN_SECONDS)) for r in self.refs]
        self.failures = [np.zeros(b) for b in bins]
        self.new_failures = [np.zeros(b) for b in bins]
        self.ended, self.failed = np.zeros(len(self.clips)), np.zeros(len(self.clips))
        self.failure_rates = np.zeros(len(self.clips))
        self.start_weights = [None] * len(self.clips)
        self._reset()

    def _start_states(self, ref: np.ndarray) -> np.ndarray:
        """(K, nstate): the simulation state at each frame k of a clip (ref, per control step)."""
        dt = self.cfg.control_dt
        joint_vel = np.gradient(ref[:, :19], dt, axis=0)
        pelvis_vel = np.gradient(ref[:, 19:22], dt, axis=0)          # world frame
        q, q_next = ref[:, 22:], np.vstack([ref[1:, 22:], ref[-1:, 22:]])
        # angular velocity in the body frame from q^-1 q_next, the small rotation over dt
        dq = quat_multiply(q * [1, -1, -1, -1], q_next)
        dq *= np.sign(dq[:, :1] + 1e-12)
        omega = 2.0 * dq[:, 1:] / dt
        states = np.empty((len(ref), self.batch.nstate))
        for k in range(len(ref)):
            self.batch.reset([0], stage=mujoco.mjtStage.mjSTAGE_NONE)
            self.qpos[0, 7:], self.qpos[0, 0:3], self.qpos[0, 3:7] = ref[k, :19], ref[k, 19:22], \
                ref[k, 22:]
            if k > 0:
                self.qvel[0, 6:], self.qvel[0, 0:3], self.qvel[0, 3:6] = joint_vel[k], \
                    pelvis_vel[k], omega[k]
            self.ctrl[0] = ref[k, :19]
            states[k] = self.batch.state[0]
        return states

    # ------------------------------------------------------------------ clips
    def set_clip(self, index: int) -> None:
        """Play clip `index` from each copy's next episode start."""
        if not 0 <= index < len(self.clips):
            raise IndexError(f"clip index {index} out of range (have {len(self.clips)} clips)")
        self.next_clip = index

    def reference(self, k: np.ndarray):
        """Feedforward joints, p_ref and q_ref of every copy at its clip step k."""
        if self._one_clip:                     # the usual case: every copy on the same clip
            ref = self.refs[self.clip_id[0]][k]
        else:                                  # just after a motion switch: two clips
            ref = np.stack([self.refs[c][kk] for c, kk in zip(self.clip_id, k)])
        return ref[:, :19], ref[:, 19:22], ref[:, 22:]

    def feedforward(self, k: np.ndarray) -> np.ndarray:
        """u_ff of Eq. (4) for every copy at its clip step k: the clip's joint angles."""
        return self.reference(k)[0]

    # ------------------------------------------------------------------ reset
    def reset(self, ids: np.ndarray | None = None) -> np.ndarray:
        """Reset copies ids (all by default) to their clip's first frame: pelvis pose and joint
        angles from the clip, zero velocity, zero feedback. Returns the observation of all."""
        self._reset(ids)
        return self.observation()

    def observation(self) -> np.ndarray:
        """The observation of every copy's current state (Eq. 2; a variant may add to it)."""
        return observe(self.qpos, self.qvel)

    def _reset(self, ids: np.ndarray | None = None) -> None:
        ids = self.all_ids if ids is None else np.asarray(ids)
        if self.motion_weights is None:             # every copy: the curriculum's clip
            c = np.full(len(ids), self.next_clip)
        else:                                       # mix_motions: each copy draws its own
            c = self.rng.choice(len(self.clips), size=len(ids), p=self.motion_weights)
        last = self.clip_last[c]
        start = np.zeros(len(ids), dtype=np.int64)
        if self.cfg.random_start:       # some episodes start at a random frame (not the last)
            late = self.rng.random(len(ids)) < self.cfg.random_start
            start[late] = self.rng.integers(0, last[late])
            if self.cfg.failure_sampling:   # ... of those, some where episodes fail
                self._failure_starts(c, start, late)
        self.clip_id[ids] = c
        self.step_count[ids] = self.start_step[ids] = start
        # The last step of a clip ends on its last frame; the step cap may come first.
        self.episode_steps[ids] = np.minimum(last, start + self.cfg.max_episode_steps)
        self.u_fb[ids] = 0.0
        for clip in np.unique(c):
            mine = c == clip
            self.batch.state[ids[mine]] = self.start_states[clip][start[mine]]
        self._one_clip = bool((self.clip_id == self.clip_id[0]).all())

    def _failure_starts(self, c: np.ndarray, start: np.ndarray, late: np.ndarray) -> None:
        """failure_sampling of the random starts: a bin drawn by failure_start_weights, a
        frame uniformly within it (not the clip's last)."""
        frames = int(round(BIN_SECONDS / self.cfg.control_dt))
        chosen = late & (self.rng.random(len(c)) < self.cfg.failure_sampling)
        for i in np.flatnonzero(chosen):
            weights = self.start_weights[c[i]]
            if weights is not None:
                b = self.rng.choice(len(weights), p=weights)
                start[i] = min(b * frames + self.rng.integers(frames), self.clip_last[c[i]] - 1)

    def count_failures(self, term: np.ndarray, trunc: np.ndarray, k: np.ndarray) -> None:
        """failure_sampling: the episodes that ended at this step, and where they failed."""
        np.add.at(self.ended, self.clip_id[term | trunc], 1)
        np.add.at(self.failed, self.clip_id[term], 1)
        for c, kk in zip(self.clip_id[term], k[term]):
            bins = self.new_failures[c]
            bins[min(int(kk * self.cfg.control_dt / BIN_SECONDS), len(bins) - 1)] += 1

    def update_sampling(self, slot_weights: np.ndarray | None, own: int | None = None) -> None:
        """Once per PPO update (failure_sampling): fold the update's failures into the
        averages, and redraw from them: start bins per clip, motion weights (mix_motions;
        own: mixed_motion_weights's)."""
        a = FAILURE_EMA
        for c in range(len(self.clips)):
            self.failures[c] = (1 - a) * self.failures[c] + a * self.new_failures[c]
            self.new_failures[c][:] = 0.0
            self.start_weights[c] = failure_start_weights(self.failures[c])
        seen = self.ended > 0
        self.failure_rates[seen] = (1 - a) * self.failure_rates[seen] + \
            a * self.failed[seen] / self.ended[seen]
        self.ended[:], self.failed[:] = 0.0, 0.0
        if slot_weights is not None:
            self.motion_weights = mixed_motion_weights(slot_weights, self.failure_rates,
                                                       self.cfg.failure_sampling, own)

    # ------------------------------------------------------------------ step
    def step(self, u_nn: np.ndarray):
        cfg = self.cfg
        k_next = self.step_count + 1
        _, ref_pos, ref_quat = self.reference(k_next)
        u_ff = self.feedforward(k_next)

        self.u_fb = feedback_filter(self.u_fb, u_nn, cfg.k_k)             # Eq. (3)
        self.ctrl[:] = joint_targets(self.u_fb, u_ff, cfg.k_b)            # Eq. (4)
        # (MuJoCo clamps each target to its joint's range: ctrlrange = joint range.)

        in_window = k_next - self.start_step <= cfg.switch_window         # Sec. 2.3
        if cfg.hold_pelvis and (self._holding or in_window.any()):
            self.eq_active[:, 0] = in_window           # weld the pelvis to the anchor ...
            self.mocap_pos[:, 0], self.mocap_quat[:, 0] = ref_pos, ref_quat  # ... at p_ref, q_ref
            self._holding = bool(in_window.any())

        fault = np.zeros(self.n, dtype=bool)
        try:
            self.batch.step(nstep=cfg.substeps)                           # physics
        except mujoco.batch.SimulationError as error:                     # a copy raised
            fault[error.ids] = True
        self.step_count = k_next

        obs = observe(self.qpos, self.qvel)                               # Eq. (2)
        angle = quat_angle_deg(self.qpos[:, 3:7], ref_quat)
        offset = self.qpos[:, 0:3] - ref_pos
        pos_err = np.sqrt(np.einsum("ij,ij->i", offset, offset))

        # A numerical fault resets that copy, is counted, and never stops the run. MuJoCo
        # itself resets a copy whose state or accelerations blow up, with a warning; a NaN or
        # an infinity anywhere in the observation makes their sum non-finite.
        warning_counts = self.batch.warning[:, :, 1].sum(axis=1)   # (lastinfo, number) per kind
        fault |= (warning_counts != self._warnings) | ~np.isfinite(obs.sum(axis=1) + pos_err)
        self._warnings = warning_counts
        if fault.any():
            self.faults += int(fault.sum())
            obs[fault], angle[fault], pos_err[fault] = 0.0, 0.0, 0.0

        rew = reward(angle, pos_err, cfg.k_r, cfg.k_p, in_window)         # Eq. (5)
        term = terminated(angle, pos_err, cfg.max_angle_deg, cfg.max_pos_err, in_window) \
            | fault                                                       # Eq. (6)
        rew[fault] = 0.0
        # Truncated, not terminated, at the clip's end and at the step cap: the value of the
        # state that was reached still counts (the learner bootstraps from final_obs).
        trunc = ~term & (k_next >= self.episode_steps)
        if cfg.failure_sampling:
            self.count_failures(term, trunc, k_next)

        info = {"angle_deg": angle, "pos_err": pos_err, "fault": fault, "in_window": in_window,
                "final_obs": obs}
        done = np.flatnonzero(term | trunc)
        if len(done):
            info["final_obs"] = obs.copy()
            self._reset(done)
            obs[done] = observe(self.qpos[done], self.qvel[done])
        return obs, rew, term, trunc, info


# =============================================================================================
# 7. Curriculum (Sec. 2.5)
# =============================================================================================
# All copies play the same motion; the motion changes slot by slot in this 13-slot order
# (the paper's table in Sec. 3.2, harder motions repeated). Phase 1: 300 s of simulated time
# per slot (per copy); phase 2, the last 2 M of 12 M steps: 30 s per slot, switching 10x more
# often to reduce forgetting. The phase changes by itself (the reference needed a code edit).
CURRICULUM = ("golf", "golf", "tennis", "tennis", "guitar", "violin", "wave_both",
              "golf", "golf", "tennis", "tennis", "wave_left", "wave_right")


@dataclass
class Curriculum:
    slots: tuple            # the slot pattern, restricted to the motions being trained
    phase2_start: int       # step (summed over copies) where phase 2 begins
    slot_steps: tuple       # steps per slot in phase 1 and phase 2 (summed over copies)
    scaled: bool            # slots shortened so each phase visits every motion


def curriculum_pattern(motions: list[str], hard: set[str]) -> tuple:
    """The paper's slot pattern, generalised to any motion set: every motion gets a slot, in
    the given order, and each `hard` motion (one that pure replay cannot play to the end) gets
    two slots in a row, twice per cycle, as the paper gave golf and tennis. The easy motions
    are split between the two halves of the cycle. For the paper's seven with hard = {golf,
    tennis} this is exactly the paper's 13 slots (a test checks it)."""
    twice = tuple(m for m in motions if m in hard for _ in range(2))
    easy = [m for m in motions if m not in hard]
    half = (len(easy) + 1) // 2
    return twice + tuple(easy[:half]) + twice + tuple(easy[half:])


def make_curriculum(cfg: Config) -> Curriculum:
    """The slot schedule for cfg.steps: the pattern cfg.curriculum if set, else the paper's
    13 slots restricted to cfg.motions (a subset keeps their order and repeats). A phase too short
    for one cycle at the paper's slot length gets shorter slots, so it visits every motion once
    (`scaled` says so)."""
    if cfg.curriculum:
        slots = tuple(m.strip() for m in cfg.curriculum.split(","))
    else:
        motions = parse_motions(cfg.motions)
        slots = tuple(m for m in CURRICULUM if m in motions)
    phase2_start = int(round(cfg.steps * (1.0 - cfg.fast_phase_fraction)))
    slot_steps = [int(round(seconds / cfg.control_dt)) * cfg.num_envs
                  for seconds in (cfg.slot_seconds, cfg.fast_slot_seconds)]
    scaled = False
    for phase, length in enumerate((phase2_start, cfg.steps - phase2_start)):
        if 0 < length < slot_steps[phase] * len(slots):
            slot_steps[phase] = max(cfg.num_envs, length // len(slots))
            scaled = True
    return Curriculum(slots, phase2_start, tuple(slot_steps), scaled)


def plan_curriculum(cfg: Config, clips: dict[str, Clip], log=print) -> tuple:
    """The slot pattern of a run: the paper's 13 slots for the paper's motions (a subset of
    them keeps its order and repeats); for any other set, curriculum_pattern with the motions
    that pure replay cannot play to the end as the hard ones (one replay from each clip's
    start, k_b = 0), as the paper repeated the two motions that need the feedback most."""
    if set(clips) <= set(MOTIONS):
        return make_curriculum(dataclasses.replace(cfg, motions=",".join(clips))).slots
    replay = dataclasses.replace(cfg, k_b=0.0, threads=1)
    hard = {name for name, clip in clips.items()
            if not evaluate_clip(replay, clip, episodes=1)["completed"]}
    log(f"curriculum: pure replay cannot play {sorted(hard) or 'none'} to the end: "
        f"{'they get' if hard else 'a hard motion would get'} two slots in a row, twice a "
        f"cycle (as the paper's golf and tennis); the others one slot each")
    return curriculum_pattern(list(clips), hard)


# Failure-driven sampling (ours, not the paper's: failure_sampling > 0), after BeyondMimic's
# adaptive sampling and PHC's hard-negative mining: each clip is cut into bins of BIN_SECONDS;
# the terminations of training episodes in each bin are averaged over PPO updates
# (FAILURE_EMA); a start bin weighs the failures in it and in the following bins
# (FAILURE_KERNEL: a fall at second 4 was set up at seconds 2-3). Nothing is simulated for it:
# the statistics are the training episodes'.
BIN_SECONDS, FAILURE_EMA, FAILURE_KERNEL = 1.0, 0.2, (1.0, 0.5, 0.25)


def failure_start_weights(failures: np.ndarray) -> np.ndarray | None:
    """The distribution of episode starts over a clip's bins from its averaged failures per
    bin: w_b = sum_k K_k f_(b+k); None where the clip has no failure (draw uniformly)."""
    padded = np.concatenate([failures, np.zeros(len(FAILURE_KERNEL) - 1)])
    w = sum(k * padded[i:i + len(failures)] for i, k in enumerate(FAILURE_KERNEL))
    return w / w.sum() if w.sum() > 0 else None


def mixed_motion_weights(slot_weights: np.ndarray, failure_rates: np.ndarray,
                         share: float, own: int | None = None) -> np.ndarray:
    """Motion weights: (1 - share) of the curriculum's slots, share by each motion's rate of
    failed episodes (PHC: the motions the policy fails are drawn more often). Fine-tuning: only
    the run's own motions (the first `own`) are redistributed; the rehearsed keep their share."""
    own = len(slot_weights) if own is None else own
    rates = failure_rates[:own]
    if rates.sum() <= 0:
        return slot_weights
    if own == len(slot_weights):
        return (1 - share) * slot_weights + share * rates / rates.sum()
    weights = slot_weights.copy()
    weights[:own] = (1 - share) * weights[:own] + share * weights[:own].sum() * rates / rates.sum()
    return weights


def curriculum_slot(cur: Curriculum, step: int) -> tuple[int, str, int]:
    """(slot index, motion, phase) at a step count. As in the reference,
    slot = floor((t mod 13 T_slot) / T_slot), t the simulated time per copy."""
    if step < cur.phase2_start:
        phase, k = 1, step // cur.slot_steps[0]
    else:
        phase, k = 2, (step - cur.phase2_start) // cur.slot_steps[1]
    index = int(k % len(cur.slots))
    return index, cur.slots[index], phase


# =============================================================================================
# 8. PPO (Sec. 2.2), written out
# =============================================================================================
# Actor: MLP 46 -> 512 -> 512 -> 512 -> 19, the mean of a Gaussian over the output a (Eq. 3
# takes u_nn = clip(a, -3, 3) / 3), with a learned state-independent log std; critic: a
# separate MLP 46 -> 128 -> 128 -> 1 (paper Sec. 2.2 B).
# SiLU (swish) activations, as ML-Agents, which the paper used.

class RunningNorm:
    """Running mean and variance of the observations (ML-Agents' `normalize: true`):
    x -> clip((x - mean) / std, -5, 5). Updated with every batch collected."""

    def __init__(self, size: int, clip: float = 5.0):
        self.mean, self.var, self.count, self.clip = np.zeros(size), np.ones(size), 1e-4, clip

    def update(self, x: np.ndarray) -> None:
        # Chan et al.'s parallel update of mean and variance with a batch
        b_mean, b_var, b_count = x.mean(axis=0), x.var(axis=0), len(x)
        delta, total = b_mean - self.mean, self.count + b_count
        self.mean = self.mean + delta * b_count / total
        self.var = (self.var * self.count + b_var * b_count
                    + delta ** 2 * self.count * b_count / total) / total
        self.count = total

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return np.clip((x - self.mean) / np.sqrt(self.var + 1e-8), -self.clip, self.clip)


def mlp(sizes: list[int]):
    import torch.nn as nn
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.SiLU())
    return nn.Sequential(*layers)


def make_agent(cfg: Config):
    """The actor-critic as a torch ModuleDict: actor (mean), log_std, critic."""
    import torch
    import torch.nn as nn
    actor = mlp([cfg.obs_size, 512, 512, 512, NUM_JOINTS])
    with torch.no_grad():       # small initial actions: start from the feedforward's replay
        actor[-1].weight.mul_(0.01)
        actor[-1].bias.zero_()
    agent = nn.ModuleDict({"actor": actor, "critic": mlp([cfg.obs_size, 128, 128, 1])})
    agent.log_std = nn.Parameter(torch.full((NUM_JOINTS,), cfg.init_log_std))
    return agent


HALF_LOG_2PI = 0.5 * float(np.log(2 * np.pi))


def use_bf16(cfg: Config) -> bool:
    """Whether the actor's matrix products run in bfloat16 (Config.precision)."""
    import torch
    if cfg.device != "cpu":     # torch.autocast("cpu") below; on a GPU: float32
        return False
    if cfg.precision == "auto":
        return cpu_has_bf16() and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    return cfg.precision == "bf16"


def cpu_has_bf16() -> bool:
    """Whether the CPU multiplies bfloat16 in hardware (x86: the avx512_bf16 or amx_bf16
    flags; ARM: bf16). oneDNN also reports bf16 as supported on plain AVX-512, where it is
    emulated and 5-10x slower than float32 (seen on an Intel Xeon without avx512_bf16)."""
    try:
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:          # not Linux: trust oneDNN
        return True
    return any(f in flags for f in ("avx512_bf16", "amx_bf16", "bf16"))


def actor_mean(agent, obs, bf16: bool = False):
    """The actor's output. bf16: mixed precision (torch.autocast): the weights stay float32
    and Adam updates them in float32, the matrix products take bfloat16 inputs (8 bits of
    mantissa) and sum in float32. The critic stays float32: it is 1/25 of the arithmetic
    and its targets (returns ~100) would lose their last digits."""
    import torch
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        return agent["actor"](obs).float()


def policy(agent, obs, bf16: bool = False):
    """The Gaussian policy pi(a | o) over the network's output a (u_nn = clip(a, -3, 3) / 3)
    and the value V(o), for normalised observations."""
    import torch
    mean = actor_mean(agent, obs, bf16)
    return torch.distributions.Normal(mean, agent.log_std.exp().expand_as(mean)), \
        agent["critic"](obs).squeeze(-1)


def gae(rewards, values, next_values, dones, gamma: float, lam: float):
    """Generalised advantage estimation (Schulman et al. 2016), arrays (T, N):
    delta_t = r_t + gamma V(s_t+1) - V(s_t);  A_t = delta_t + gamma lam (1 - done_t) A_t+1.
    next_values holds V(s_t+1): 0 where the episode terminated (no future), V(final
    observation) where it was truncated (the future still counts), else V of the next obs."""
    advantages = np.zeros_like(rewards)
    last = np.zeros(rewards.shape[1:], dtype=rewards.dtype)
    for t in reversed(range(len(rewards))):
        delta = rewards[t] + gamma * next_values[t] - values[t]
        last = delta + gamma * lam * (1.0 - dones[t]) * last
        advantages[t] = last
    return advantages, advantages + values


def clipped_surrogate(ratio, advantages, epsilon: float):
    """L^CLIP per sample (Schulman et al. 2017, Eq. 7):
    min(r_t A_t, clip(r_t, 1 - epsilon, 1 + epsilon) A_t), r_t = pi(a|s) / pi_old(a|s).
    Once the ratio has moved more than epsilon in the direction the advantage favours, the
    objective is flat: no incentive to move the policy further from the one that collected
    the data."""
    import torch
    return torch.min(ratio * advantages, torch.clamp(ratio, 1 - epsilon, 1 + epsilon) * advantages)


def ppo_loss(agent, obs, actions, old_logp, advantages, returns, epsilon: float, beta: float,
             value_coef: float, bf16: bool = False):
    """The PPO objective on one minibatch (Schulman et al. 2017), to be minimised."""
    import torch
    dist, value = policy(agent, obs, bf16)
    logp = dist.log_prob(actions).sum(-1)
    ratio = torch.exp(logp - old_logp)                                 # r_t = pi / pi_old
    adv = (advantages - advantages.mean()) / (advantages.std() + 1e-8)  # normalised A_t
    policy_loss = -clipped_surrogate(ratio, adv, epsilon).mean()       # -L^CLIP
    value_loss = 0.5 * (value - returns).pow(2).mean()                 # (V - R)^2 / 2
    entropy = dist.entropy().sum(-1).mean()                            # H[pi], exploration
    loss = policy_loss + value_coef * value_loss - beta * entropy
    return loss, {"policy_loss": policy_loss.item(), "value_loss": value_loss.item(),
                  "entropy": entropy.item(),
                  "clip_fraction": ((ratio - 1).abs() > epsilon).float().mean().item()}


def network_to_u_nn(a: np.ndarray, action_clip: float) -> np.ndarray:
    """The network's output a as u_nn of Eq. (3): clip(a, -c, c) / c, in [-1, 1]."""
    return np.clip(a, -action_clip, action_clip) / action_clip


def schedule(start: float, end: float, progress: float) -> float:
    """Linear decay from start (progress 0) to end (progress 1), as ML-Agents' 'linear'."""
    return start + (end - start) * min(max(progress, 0.0), 1.0)


# =============================================================================================
# 9. Training: `python instruction_learning.py --motions all`
# =============================================================================================

def collect_rollout(run: Run) -> dict[str, np.ndarray]:
    """T = buffer_size / N steps of each of the N copies with the current policy: arrays
    (T, N, ...) of observations (normalised), actions, log-probabilities, values, rewards,
    dones and next values V(s_t+1) (0 after a termination: there is no next state)."""
    import torch
    cfg, env, norm = run.cfg, run.env, run.norm
    T, N = cfg.buffer_size // cfg.num_envs, cfg.num_envs
    buf = {k: np.zeros((T, N) + shape, dtype=np.float32) for k, shape in (
        ("obs", (cfg.obs_size,)), ("actions", (NUM_JOINTS,)), ("logp", ()), ("values", ()),
        ("rewards", ()), ("dones", ()), ("next_values", ()))}
    # One torch thread here: a 24-row forward pass gains nothing from more, and idle torch
    # worker threads spin-wait on the core that MuJoCo's second thread needs.
    torch.set_num_threads(1)
    # The actor that acts: in bf16 a bfloat16 copy of its weights, cast once here (the
    # update's autocast rounds them the same way), not at every step.
    bf16 = use_bf16(cfg)
    act_dtype = torch.bfloat16 if bf16 else torch.float32
    acting = copy.deepcopy(run.agent["actor"]).to(act_dtype) if bf16 else run.agent["actor"]
    critic = run.agent["critic"]
    device = cfg.device           # the networks' (the arrays below stay numpy, on the host)
    log_std = run.agent.log_std.detach().cpu().numpy().copy()
    std = np.exp(log_std)
    obs = run.obs
    for t in range(T):
        if not cfg.mix_motions:        # the curriculum's clip, from each next episode start
            env.set_clip(run.motions.index(curriculum_slot(run.cur, run.step)[1]))
        norm.update(obs)
        o = norm(obs).astype(np.float32)
        with torch.inference_mode():
            mean = acting(torch.from_numpy(o).to(device, act_dtype)).float().cpu().numpy()
        # a ~ N(mean, std), and log pi(a) = sum -(a - mean)^2 / 2 std^2 - log std
        # - log(2 pi) / 2: written out in numpy, as torch.distributions costs more than the
        # network itself on 24 rows
        noise = run.rng.standard_normal(mean.shape, dtype=np.float32)
        action = mean + std * noise
        logp = (-0.5 * noise ** 2 - log_std - HALF_LOG_2PI).sum(-1)
        playing = env.clip_id.copy() if cfg.mix_motions else None   # (an ended episode resets)
        obs, reward, term, trunc, info = env.step(
            network_to_u_nn(action.astype(np.float64), cfg.action_clip))
        buf["obs"][t], buf["actions"][t], buf["logp"][t] = o, action, logp
        buf["rewards"][t] = reward
        done = term | trunc
        buf["dones"][t] = done
        # V(s_t+1) of a truncated copy: the value of its final observation (the reset obs
        # is another episode's); of a continuing copy: filled from the next step's value
        if trunc.any():
            with torch.no_grad():
                fo = torch.from_numpy(norm(info["final_obs"][trunc]).astype(np.float32))
                buf["next_values"][t][trunc] = critic(fo.to(device)).squeeze(-1).cpu().numpy()
        run.ep_return += reward
        run.ep_length += 1
        for i in np.flatnonzero(done):    # (return, length, reached the end)
            run.episodes.append((run.ep_return[i], run.ep_length[i], bool(trunc[i])))
            run.ep_return[i], run.ep_length[i] = 0.0, 0
            if cfg.mix_motions:           # which of many motions end their episodes
                counts = run.by_motion.setdefault(run.motions[playing[i]], [0, 0])
                counts[0] += 1
                counts[1] += int(trunc[i])
        run.step += N
    run.obs = obs
    # V(s_t) of every step at once: the critic does not change during the rollout, so one
    # pass over the T x N observations gives the values 853 passes of 24 rows would
    with torch.inference_mode():
        all_obs = torch.from_numpy(buf["obs"].reshape(T * N, -1)).to(device)
        buf["values"][:] = critic(all_obs).reshape(T, N).cpu().numpy()
        last_value = critic(torch.from_numpy(norm(obs).astype(np.float32)).to(device)).cpu().numpy()
    following = np.concatenate([buf["values"][1:], last_value.T], axis=0)
    buf["next_values"] += (1.0 - buf["dones"]) * following
    return buf


# Where the decaying clip range and entropy bonus end (as in the reference trainer); the
# learning rate ends at 0.
EPSILON_END, BETA_END = 0.1, 1e-5


def ppo_update(run: Run, buf: dict[str, np.ndarray]) -> dict:
    """`epochs` passes of PPO over the rollout in minibatches; the learning rate, epsilon and
    beta decay linearly over the run. Returns the schedule's values and the mean losses."""
    import torch
    cfg = run.cfg
    T, N = buf["rewards"].shape
    if T * N < cfg.minibatch_size:       # (no minibatch would fit: no step, no error)
        raise ValueError(f"the rollout holds {T * N} samples, fewer than one minibatch "
                         f"({cfg.minibatch_size}): give a smaller minibatch_size")
    torch.set_num_threads(cfg.threads or os.cpu_count())
    progress = run.step / cfg.steps
    lr = schedule(cfg.learning_rate, 0.0, progress)
    epsilon = schedule(cfg.clip_epsilon, EPSILON_END, progress)
    beta = schedule(cfg.entropy_beta, BETA_END, progress)
    for group in run.optimizer.param_groups:
        group["lr"] = lr
    advantages, returns = gae(buf["rewards"], buf["values"], buf["next_values"], buf["dones"],
                              cfg.gamma, cfg.gae_lambda)
    flat = {k: torch.from_numpy(v.reshape(T * N, *v.shape[2:])).to(cfg.device) for k, v in (
        ("obs", buf["obs"]), ("actions", buf["actions"]), ("logp", buf["logp"]),
        ("advantages", advantages), ("returns", returns))}
    bf16 = use_bf16(cfg)          # once: it reads /proc/cpuinfo
    stats = []
    for _ in range(cfg.epochs):
        order = torch.from_numpy(run.rng.permutation(T * N)).to(cfg.device)
        for lo in range(0, T * N - cfg.minibatch_size + 1, cfg.minibatch_size):
            idx = order[lo:lo + cfg.minibatch_size]
            loss, info = ppo_loss(run.agent, flat["obs"][idx], flat["actions"][idx],
                                  flat["logp"][idx], flat["advantages"][idx],
                                  flat["returns"][idx], epsilon, beta, cfg.value_coef, bf16)
            run.optimizer.zero_grad()
            loss.backward()
            # clip the actor's and the critic's gradients separately: the value loss is on
            # the scale of returns (~100) and would swamp the policy's
            for part in ("actor", "critic"):
                torch.nn.utils.clip_grad_norm_(run.agent[part].parameters(), cfg.max_grad_norm)
            run.optimizer.step()
            stats.append(info)
    check_update(run, stats)      # a NaN stops the run here, before any checkpoint holds it
    run.iteration += 1
    return {"lr": lr, "epsilon": epsilon, "beta": beta,
            **{k: float(np.mean([s[k] for s in stats])) for k in stats[0]}}


def train_one_update(run: Run, log=print) -> dict:
    """Collect a rollout, update the networks, log; a checkpoint every checkpoint_every."""
    rollout = collect_rollout(run)
    if run.cfg.failure_sampling:        # ours: starts and motions where the episodes failed
        run.env.update_sampling(run.slot_weights, len(run.clips))
    row = log_update(run, ppo_update(run, rollout), log)
    if run.step - run.last_checkpoint >= run.cfg.checkpoint_every:
        save_run(run)
    return row


def train(cfg: Config, run_dir: str | os.PathLike, resume: bool = False, log=print,
          resume_overrides: dict | None = None, env_class=None) -> dict:
    """PPO with the curriculum, `python instruction_learning.py --motions all`. Writes
    run_dir/config.json, metrics.jsonl (a row per update) and checkpoint.pt (at the start,
    every checkpoint_every steps, at the end, on Ctrl-C / SIGTERM). resume: continue from
    run_dir/checkpoint.pt. env_class: InstructionEnv (default) or a variant of it (the
    lab's). Returns the last metrics row. The run's bookkeeping: section 12."""
    with training_run(cfg, run_dir, resume, log, resume_overrides,
                      env_class or InstructionEnv) as run:
        if run.cfg.eval_every and run.cfg.init_from and run.step == 0 and not run.evals:
            evaluate_run(run, log)   # the policy fine-tuning starts from may play it already
        while run.step < run.cfg.steps and not run.stop and not reached_bar(run):
            train_one_update(run, log)
            if evaluation_due(run):     # ours: time to result (Config "time to result")
                evaluate_run(run, log)
        if run.cfg.eval_every and not run.stop:
            log(closing_line(run))   # what its evaluations say, at the bar or not
    return run.row


# =============================================================================================
# 10. Evaluation (Sec. 3.2)
# =============================================================================================

# A policy is judged by the paper's Eq. (6), whatever termination it trained with (a tighter
# one is a training choice); give --max-pos-err / --max-angle-deg to --eval to judge by another.
PAPER_TERMINATION = {f.name: f.default for f in dataclasses.fields(Config)   # 30 deg, 0.3 m:
                     if f.name in ("max_angle_deg", "max_pos_err")}          # Config's defaults


def evaluation_config(cfg: Config) -> Config:
    """A training config as evaluation plays it: every episode from the clip's first frame,
    Eq. (6) as published. (InstructionEnv plays it: a variant's training perturbations,
    experiments.RobustEnv's, are not there.)"""
    return dataclasses.replace(cfg, random_start=0.0, **PAPER_TERMINATION)


def load_policy(checkpoint: str | os.PathLike):
    """(agent, normaliser, config) of a checkpoint, ready to act; the config is the run's as
    evaluation plays it (evaluation_config; settings Config does not have are left out)."""
    import torch
    state = load_checkpoint(checkpoint)
    cfg = evaluation_config(config_from_checkpoint(state, Config))
    agent, norm = make_agent(cfg), RunningNorm(cfg.obs_size)
    _restore(agent, None, norm, state)
    agent.eval()
    torch.set_num_threads(1)     # it acts on a few rows at a time (see evaluate_clip)
    return agent, norm, cfg


def mean_action(agent, norm: RunningNorm, obs: np.ndarray, action_clip: float) -> np.ndarray:
    """u_nn of the policy's mean action (deterministic play, as evaluation in the paper)."""
    import torch
    device = agent.log_std.device           # (a run on device cuda evaluates there)
    with torch.no_grad():
        a = agent["actor"](torch.from_numpy(norm(obs).astype(np.float32)).to(device))
    a = a.cpu().numpy()
    return network_to_u_nn(a.astype(np.float64), action_clip)


def evaluate_clip(cfg: Config, clip: Clip, agent=None, norm=None, episodes: int = 10,
                  start_noise_deg: float = 1.0, seed: int = 0, trace: bool = False,
                  env_class=None) -> dict:
    """Play a clip from its start `episodes` times at once (one copy each) with the policy's
    mean action (agent None: u_nn = 0, with k_b = 0 pure replay) until every episode ends. The
    copies after the first start with the joints perturbed by up to start_noise_deg (uniform), so
    that the deterministic episodes differ. Returns the completions and, over the steps, the
    pelvis position error (m), orientation error (deg) and mean |joint angle - u_ff| (deg); trace:
    also episode 0 step by step (result["trace"]). env_class: a variant of InstructionEnv."""
    cfg = dataclasses.replace(cfg, num_envs=episodes, threads=min(cfg.threads or 0, episodes),
                              random_start=0.0)
    import torch
    torch.set_num_threads(1)     # a few rows per forward pass: more threads only spin-wait
    env = (env_class or InstructionEnv)(cfg, clip)
    rng = np.random.default_rng(seed)
    obs = env.reset()
    noise = rng.uniform(-1, 1, (episodes, NUM_JOINTS)) * np.radians(start_noise_deg)
    noise[0] = 0.0
    env.qpos[:, 7:] += noise
    obs = env.observation()
    alive = np.ones(episodes, dtype=bool)
    completed = np.zeros(episodes, dtype=bool)
    faulted = np.zeros(episodes, dtype=bool)    # ended by a non-finite state (env.step)
    pos_err, rot_err, joint_dev = [], [], []     # per step, of the copies still playing
    length = np.zeros(episodes, dtype=np.int64)
    first = {"pos_err": [], "rot_err_deg": []}      # episode 0, step by step
    while alive.any():
        u_nn = np.zeros((episodes, NUM_JOINTS)) if agent is None \
            else mean_action(agent, norm, obs, cfg.action_clip)
        u_ff, _, _ = env.reference(env.step_count + 1)
        obs, _, term, trunc, info = env.step(u_nn)
        q = info["final_obs"][:, OBS_JOINT_POS]
        # a step that ended in a numerical fault has no errors to average (env.step sets
        # them to 0): it ends its episode, counted in "faults"
        ok = alive & ~info["fault"]
        faulted |= alive & info["fault"]
        pos_err.append(info["pos_err"][ok])
        rot_err.append(info["angle_deg"][ok])
        joint_dev.append(np.degrees(np.abs(q - u_ff).mean(axis=1))[ok])
        if alive[0]:
            first["pos_err"].append(info["pos_err"][0] if ok[0] else np.nan)
            first["rot_err_deg"].append(info["angle_deg"][0] if ok[0] else np.nan)
        length[alive] += 1
        completed |= alive & trunc
        alive &= ~(term | trunc)
    pos_err, rot_err, joint_dev = (np.concatenate(x) for x in (pos_err, rot_err, joint_dev))
    of = lambda f, x: float(f(x)) if len(x) else float("nan")  # noqa: E731 (no finite step)
    result = {"episodes": episodes, "completed": int(completed.sum()),
            "terminated": int(episodes - completed.sum()), "faults": int(faulted.sum()),
            "clip_steps": int(len(env.refs[0]) - 1), "mean_length": float(length.mean()),
            "pos_err_mean": of(np.mean, pos_err), "pos_err_max": of(np.max, pos_err),
            "rot_err_mean_deg": of(np.mean, rot_err), "rot_err_max_deg": of(np.max, rot_err),
            "joint_dev_mean_deg": of(np.mean, joint_dev)}
    if trace:
        result["trace"] = {k: np.array(v) for k, v in first.items()}
        result["trace"]["time"] = np.arange(1, length[0] + 1) * cfg.control_dt
        result["trace"]["completed"] = bool(completed[0])
    return result


def meets_bar(result: dict, cfg: Config) -> bool:
    """The bar (ours, not the paper's) for one motion (evaluate_clip's result): every episode
    completes, the mean pelvis errors within bar_pos_err (m) and bar_rot_err_deg (deg)."""
    return (result["completed"] == result["episodes"] and
            result["pos_err_mean"] <= cfg.bar_pos_err and
            result["rot_err_mean_deg"] <= cfg.bar_rot_err_deg)


def evaluate_run(run, log=print) -> dict:
    """Evaluation during training (ours, eval_every): the current policy on every motion of
    the run, eval_episodes each, exactly as --eval plays a checkpoint (mean action, no
    perturbations, Eq. (6) as published). A row in evals.jsonl and run.evals, its
    evaluation_lines printed. It draws no random numbers of the run's, so training goes on as
    if it had not happened."""
    started = time.perf_counter()
    cfg = evaluation_config(run.cfg)
    results = {name: evaluate_clip(cfg, clip, run.agent, run.norm, run.cfg.eval_episodes)
               for name, clip in run.clips.items()}
    met = {name: meets_bar(r, cfg) for name, r in results.items()}
    wall = run.wall_before + time.perf_counter() - run.started
    row = {"step": run.step, "wall_seconds": round(wall, 1),
           "eval_seconds": round(time.perf_counter() - started, 1),
           "episodes": run.cfg.eval_episodes, "at_bar": all(met.values()),
           "motions": {name: {"completed": r["completed"], "pos_err_mean": r["pos_err_mean"],
                              "rot_err_mean_deg": r["rot_err_mean_deg"],
                              "pos_err_max": r["pos_err_max"],
                              "rot_err_max_deg": r["rot_err_max_deg"], "at_bar": met[name]}
                       for name, r in results.items()}}
    append_jsonl(run.run_dir / "evals.jsonl", row)     # (OutputError if it cannot)
    run.evals.append(row)
    for line in evaluation_lines(row, cfg):
        log(line)
    return row


def evaluation_lines(row: dict, cfg: Config) -> list[str]:
    """What evaluate_run prints of an evals.jsonl row: a summary, and a line per motion (all
    of them up to 10 motions, else the first 10 short of the bar)."""
    met = {name: r["at_bar"] for name, r in row["motions"].items()}
    lines = [f"eval at step {row['step']:,} ({row['wall_seconds'] / 60:.1f} min, "
             f"{row['eval_seconds']:.0f} s): {sum(met.values())}/{len(met)} motions at the bar "
             f"(every episode of {row['episodes']} complete, <= {cfg.bar_pos_err} m, <= "
             f"{cfg.bar_rot_err_deg} deg)"]
    for name in [n for n in met if len(met) <= 10 or not met[n]][:10]:
        r = row["motions"][name]
        lines.append(f"  {name:24s} {r['completed']:>3d}/{row['episodes']:<3d} "
                     f"{r['pos_err_mean']:6.3f} m {r['rot_err_mean_deg']:6.2f} deg  "
                     f"{'at the bar' if met[name] else '-'}")
    return lines


def tracking_trace(cfg: Config, clip: Clip, agent=None, norm=None) -> dict[str, np.ndarray]:
    """One episode from the clip's start with the mean action: time, pelvis position error
    and orientation error per step (for Fig. 6), and whether it completed."""
    return evaluate_clip(dataclasses.replace(cfg, threads=1), clip, agent, norm, episodes=1,
                         trace=True)["trace"]


def evaluate(checkpoint: str | None, motions: str | list[str], clips_dir: str, episodes: int,
             overrides: dict, json_path: str | None = None, log=print) -> dict:
    """Evaluate a checkpoint (None: no policy, u_nn = 0) on a motion set (as --motions: names,
    clip paths, folders; a string or a list). overrides: config values to change for the
    evaluation (e.g. k_b = 0 for pure replay)."""
    motions = motions if isinstance(motions, str) else ",".join(map(str, motions))
    if checkpoint is None:
        agent = norm = None
        cfg = Config(**overrides)
    else:
        agent, norm, cfg = load_policy(checkpoint)
        cfg = dataclasses.replace(cfg, **overrides)
    cfg = dataclasses.replace(cfg, clips=clips_dir)
    paths = motion_paths(motions, clips_dir)
    clips, results = load_motions(cfg, motions, log=log), {}
    log(f"{'motion':30s} {'done':>7s} {'pos err mean/max (m)':>21s} "
        f"{'rot err mean/max (deg)':>23s} {'joint dev (deg)':>15s}")
    for name, clip in clips.items():
        r = evaluate_clip(cfg, clip, agent, norm, episodes)
        r["clip"] = str(paths[name])
        results[name] = r
        log(f"{name:30s} {r['completed']:>3d}/{r['episodes']:<3d} {r['pos_err_mean']:10.3f} / "
            f"{r['pos_err_max']:.3f} {r['rot_err_mean_deg']:11.2f} / {r['rot_err_max_deg']:6.2f} "
            f"{r['joint_dev_mean_deg']:15.2f}" + (f"  ({r['faults']} ended in a non-finite "
                                                  f"state)" if r["faults"] else ""))
    report = {"checkpoint": checkpoint, "k_b": cfg.k_b, "prepare_clips": cfg.prepare_clips,
              "motions": results}
    if json_path:
        write_json_atomic(json_path, report)
    return report


# =============================================================================================
# 11. Motion data (Sec. 2.1): from human motion capture to an H1 clip, and where clips are
# =============================================================================================
# --- rotations (used throughout). Quaternions are (w, x, y, z), matrices act on column vectors.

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


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (n,4), w >= 0, of rotation matrices (n,3,3): the largest of the four
    candidate pivots is used for accuracy (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    r = lambda i, j: R[:, i, j]  # noqa: E731
    t = np.stack([1 + r(0, 0) + r(1, 1) + r(2, 2), 1 + r(0, 0) - r(1, 1) - r(2, 2),
                  1 - r(0, 0) + r(1, 1) - r(2, 2), 1 - r(0, 0) - r(1, 1) + r(2, 2)], 1)
    # 4 q_a q_b (a < b) from the entries off the diagonal; 4 q_a^2 = t_a
    pair = {(0, 1): r(2, 1) - r(1, 2), (0, 2): r(0, 2) - r(2, 0), (0, 3): r(1, 0) - r(0, 1),
            (1, 2): r(0, 1) + r(1, 0), (1, 3): r(0, 2) + r(2, 0), (2, 3): r(1, 2) + r(2, 1)}
    pivot = np.argmax(t, axis=1)
    q = np.empty((len(R), 4))
    for k in range(4):                     # rows whose largest component is q_k
        sel = pivot == k
        s = 0.5 / np.sqrt(t[sel, k])       # 1 / (4 q_k)
        q[sel] = np.stack([0.25 / s if a == k else pair[min(a, k), max(a, k)][sel] * s
                           for a in range(4)], 1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def axis_angle_to_matrix(v: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: rotation matrices (..., 3, 3) of axis-angle vectors (..., 3), the
    rotation of |v| radians about v / |v| (the representation of AMASS poses)."""
    v = np.asarray(v, dtype=np.float64)
    angle = np.linalg.norm(v, axis=-1)[..., None, None]
    axis = v / np.maximum(angle[..., 0], 1e-12)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = np.zeros_like(x)
    K = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1),
                  np.stack([-y, x, zero], -1)], -2)  # cross-product matrix of the axis
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def matrix_to_axis_angle(R: np.ndarray) -> np.ndarray:
    """Axis-angle vectors (n,3) of rotation matrices (n,3,3), via the quaternion."""
    q = quat_from_matrix(R)
    half = np.arctan2(np.linalg.norm(q[:, 1:], axis=1), q[:, 0])
    scale = np.where(half > 1e-12, 2 * half / np.maximum(np.sin(half), 1e-12), 2.0)
    return q[:, 1:] * scale[:, None]


def rot(axis: str, angle) -> np.ndarray:
    """Elementary rotation matrices (..., 3, 3) about 'x', 'y' or 'z' by angle (rad)."""
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    one, zero = np.ones_like(c), np.zeros_like(c)
    i = "xyz".index(axis)
    rows = {0: [[one, zero, zero], [zero, c, -s], [zero, s, c]],
            1: [[c, zero, s], [zero, one, zero], [-s, zero, c]],
            2: [[c, -s, zero], [s, c, zero], [zero, zero, one]]}[i]
    return np.stack([np.stack(r, -1) for r in rows], -2)


def euler_from_matrix(R: np.ndarray, axes: str) -> np.ndarray:
    """Angles (..., 3) of R = R_a(t0) R_b(t1) R_c(t2) for axes = 'abc', three different axes
    (intrinsic: a chain of joints a, then b, then c, as in a robot's joint chain). The middle
    angle is in [-pi/2, pi/2]."""
    i, j, k = ("xyz".index(a) for a in axes)
    sign = 1.0 if (i, j, k) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1.0
    t1 = np.arcsin(np.clip(sign * R[..., i, k], -1.0, 1.0))
    t0 = np.arctan2(-sign * R[..., j, k], R[..., k, k])
    t2 = np.arctan2(-sign * R[..., i, j], R[..., i, i])
    return np.stack([t0, t1, t2], axis=-1)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The Hamilton product a b of (w, x, y, z) quaternions, row by row."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw],
                    axis=-1)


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


# --- AMASS human motion files
# AMASS stores each capture as an .npz: per frame, axis-angle rotations of the body joints in
# the SMPL skeleton (root first), a root translation, all in a Z-up world, and the frame rate.
# SMPL+H files (*_poses.npz, e.g. the KIT captures the paper used): poses (T, 156) = 52 joints
# x 3; SMPL-X files (*_stageii.npz): poses (T, 165) = 55 x 3, and root_orient / pose_body.

class MotionFileError(ValueError):
    """A motion file or folder that cannot be read; the message names it and the problem."""


# Frame rates a motion file may declare (AMASS: 60-250; H2O: 30): anything outside is a
# damaged file, and would make a clip of a few microseconds or of millions of years.
MIN_FPS, MAX_FPS = 1.0, 1000.0


def read_npz(path: Path) -> dict[str, np.ndarray]:
    """The arrays of an .npz file, never unpickling anything (allow_pickle=False)."""
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
    except FileNotFoundError:
        raise MotionFileError(f"{path}: no such file") from None
    except OSError as error:
        raise MotionFileError(f"{path}: cannot be read ({error.strerror})") from None
    if magic not in (b"PK\x03\x04", b"PK\x05\x06"):    # an .npz is a zip archive
        raise MotionFileError(f"{path}: not an .npz file (an .npz is a zip archive of "
                              f"arrays; this file starts with {magic!r})")
    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {key: npz[key] for key in npz.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as error:
        raise MotionFileError(f"{path}: not a readable .npz file ({error})") from None
    for key, value in data.items():     # (np.load gives a member that is not .npy as bytes)
        if not isinstance(value, np.ndarray):
            raise MotionFileError(f"{path}: member {key!r} is not an array (raw bytes, not "
                                  f"a .npy file)")
    return data


@dataclass
class HumanMotion:
    name: str
    fps: float
    root_orient: np.ndarray  # (T, 3) axis-angle of the SMPL pelvis, in the Z-up world
    body_pose: np.ndarray    # (T, 21, 3) axis-angle of SMPL joints 1..21, each in its parent
    trans: np.ndarray        # (T, 3) m, root translation, Z-up world
    source: str = ""         # where it came from (file name, synthetic stand-in, ...)

    @property
    def num_frames(self) -> int:
        return len(self.trans)


def load_amass(path: str | os.PathLike) -> HumanMotion:
    """An AMASS SMPL+H (*_poses.npz) or SMPL-X (*_stageii.npz) file as distributed; only the
    body joints are kept."""
    path = Path(path)
    fail = lambda problem: MotionFileError(f"{path}: {problem}")  # noqa: E731
    data = read_npz(path)
    if "poses" not in data or "trans" not in data:
        missing = [k for k in ("poses", "trans") if k not in data]
        raise fail(f"missing key(s) {missing}; an AMASS file has 'poses', 'trans' and "
                   f"'mocap_framerate' (SMPL+H) or 'mocap_frame_rate' (SMPL-X)")
    rate_key = next((k for k in ("mocap_framerate", "mocap_frame_rate") if k in data), None)
    if rate_key is None:
        raise fail("missing frame rate: expected key 'mocap_framerate' or 'mocap_frame_rate'")
    fps = data[rate_key]
    if fps.size != 1 or not np.issubdtype(fps.dtype, np.number) or not np.isfinite(fps) \
            or not MIN_FPS <= float(fps) <= MAX_FPS:
        raise fail(f"frame rate {rate_key} must be a number from {MIN_FPS:g} to {MAX_FPS:g} "
                   f"frames per second, got {fps!r}")
    poses, trans = data["poses"], data["trans"]
    for key, value in (("poses", poses), ("trans", trans)):
        if not np.issubdtype(value.dtype, np.number) or np.iscomplexobj(value):
            raise fail(f"'{key}' must be real numbers, got dtype {value.dtype}")
    if poses.ndim != 2 or poses.shape[1] < 66 or poses.shape[1] % 3:
        raise fail(f"'poses' has shape {poses.shape}, expected (T, 156) for SMPL+H or "
                   f"(T, 165) for SMPL-X")
    if len(poses) < 2:
        raise fail(f"has {len(poses)} frame(s); a motion needs at least 2")
    if trans.shape != (len(poses), 3):
        raise fail(f"'trans' has shape {trans.shape}, expected ({len(poses)}, 3) to match "
                   f"'poses'")
    body = poses[:, :66].astype(np.float64)
    if "root_orient" in data and "pose_body" in data:  # SMPL-X: use the explicit fields
        body = np.hstack([data["root_orient"], data["pose_body"]]).astype(np.float64)
        if body.shape != (len(poses), 66):
            raise fail(f"'root_orient' + 'pose_body' have shape {body.shape}, expected "
                       f"({len(poses)}, 66)")
    for key, value in (("poses", body), ("trans", trans)):
        bad = ~np.isfinite(value)
        if bad.any():
            row, column = np.argwhere(bad)[0]
            raise fail(f"'{key}' holds NaN or infinite values (first at frame {row + 1}, "
                       f"column {column + 1}; counted from 1)")
    source = str(data["stand_in_note"]) if "stand_in_note" in data else path.name
    name = path.name.removesuffix(".npz")
    return HumanMotion(name=name, fps=float(fps), root_orient=body[:, :3],
                       body_pose=body[:, 3:].reshape(-1, 21, 3),
                       trans=trans.astype(np.float64), source=source)


# --- the SMPL skeleton: 22 body joints, parents and neutral rest offsets (betas = 0)
# In the SMPL rest pose the body stands in a T-pose, Y up, facing +Z, +X to its left.
SMPL_JOINTS = ("pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee",
               "spine2", "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot",
               "neck", "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
               "left_elbow", "right_elbow", "left_wrist", "right_wrist")
SMPL_JOINT = {name: i for i, name in enumerate(SMPL_JOINTS)}   # name -> index
SMPL_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19)
SMPL_REST_OFFSETS = np.array([  # m, each joint relative to its parent; pelvis: J0
    (-0.0018, -0.2233, 0.0282), (0.0695, -0.0914, -0.0068), (-0.0677, -0.0905, -0.0043),
    (-0.0025, 0.1090, -0.0267), (0.0343, -0.3752, -0.0045), (-0.0383, -0.3826, -0.0089),
    (0.0055, 0.1352, 0.0011), (-0.0136, -0.3980, -0.0437), (0.0158, -0.3984, -0.0423),
    (0.0015, 0.0529, 0.0254), (0.0264, -0.0558, 0.1193), (-0.0254, -0.0481, 0.1233),
    (-0.0028, 0.2139, -0.0429), (0.0788, 0.1217, -0.0341), (-0.0818, 0.1188, -0.0386),
    (0.0052, 0.0650, 0.0513), (0.0910, 0.0305, -0.0089), (-0.0960, 0.0326, -0.0091),
    (0.2596, -0.0128, -0.0275), (-0.2537, -0.0133, -0.0214), (0.2492, 0.0090, -0.0012),
    (-0.2553, 0.0078, -0.0056)])


def smpl_forward_kinematics(motion: HumanMotion) -> tuple[np.ndarray, np.ndarray]:
    """World positions (T, 22, 3) and rotations (T, 22, 3, 3) of the SMPL body joints:
    G_j = G_parent R_j, p_j = p_parent + G_parent offset_j, the pelvis at trans + J0."""
    local = axis_angle_to_matrix(np.concatenate([motion.root_orient[:, None],
                                                 motion.body_pose], axis=1))
    T = motion.num_frames
    G = np.empty((T, 22, 3, 3))
    p = np.empty((T, 22, 3))
    G[:, 0], p[:, 0] = local[:, 0], motion.trans + SMPL_REST_OFFSETS[0]
    for j in range(1, 22):
        parent = SMPL_PARENTS[j]
        G[:, j] = G[:, parent] @ local[:, j]
        p[:, j] = p[:, parent] + G[:, parent] @ SMPL_REST_OFFSETS[j]
    return p, G


# --- retargeting a human motion to H1: direct joint-angle mapping
# SMPL's body frame (x left, y up, z forward) and H1's (x forward, y left, z up) differ by a
# fixed rotation C: v_H1 = C v_SMPL. A SMPL rotation R, expressed in H1's axes, is C R C^T,
# and a SMPL joint's world frame G seen as an H1-convention frame is G C^T.
SMPL_TO_H1 = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
SHOULDER_ROLL_OFFSET = np.radians(25.0)  # H1's shoulder-pitch frames are rolled +-25 deg


def _in_h1_axes(R: np.ndarray) -> np.ndarray:
    return SMPL_TO_H1 @ R @ SMPL_TO_H1.T


def retarget_angles(motion: HumanMotion) -> tuple[np.ndarray, np.ndarray]:
    """The 19 H1 joint angles (T, 19), before clamping, and the pelvis world rotation
    (T, 3, 3) of a human motion, by direct joint-angle mapping: hips decomposed yaw-roll-pitch;
    knees, ankles and elbows the bend in H1's joint plane; torso the spine chain's yaw; shoulders
    the upper arm's world orientation relative to H1's torso, from SMPL's T-pose to H1's arms-down
    zero, decomposed pitch-roll-yaw; wrists, hands and head dropped
    (docs/clips_and_retargeting.md)."""
    _, G = smpl_forward_kinematics(motion)
    local = axis_angle_to_matrix(motion.body_pose)        # (T, 21, 3, 3), joint j at j - 1
    J = SMPL_JOINT
    loc = lambda name: _in_h1_axes(local[:, J[name] - 1])  # noqa: E731
    pelvis = G[:, 0] @ SMPL_TO_H1.T                        # pelvis world rotation, H1 axes
    q = np.zeros((motion.num_frames, NUM_JOINTS))
    col = JOINT
    down, forward = np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0])

    for side in ("left", "right"):
        yaw, roll, pitch = np.moveaxis(euler_from_matrix(loc(f"{side}_hip"), "zxy"), -1, 0)
        q[:, col[f"{side}_hip_yaw"]], q[:, col[f"{side}_hip_roll"]] = yaw, roll
        q[:, col[f"{side}_hip_pitch"]] = pitch
        d = loc(f"{side}_knee") @ down                     # shank direction in the thigh frame
        q[:, col[f"{side}_knee"]] = np.arctan2(-d[:, 0], -d[:, 2])
        f = loc(f"{side}_ankle") @ forward                 # foot direction in the shank frame
        q[:, col[f"{side}_ankle"]] = np.arctan2(-f[:, 2], f[:, 0])

    spine = loc("spine1") @ loc("spine2") @ loc("spine3")
    q[:, col["torso"]] = euler_from_matrix(spine, "zyx")[:, 0]
    torso = pelvis @ rot("z", q[:, col["torso"]])          # H1 torso world rotation

    for side, sign in (("left", 1.0), ("right", -1.0)):
        t_pose = rot("x", sign * np.pi / 2)                # H1 zero arm (down) -> T-pose arm
        upper = np.swapaxes(torso, -1, -2) @ G[:, J[f"{side}_shoulder"]] @ SMPL_TO_H1.T @ t_pose
        pitch, roll, yaw = np.moveaxis(euler_from_matrix(
            rot("x", -sign * SHOULDER_ROLL_OFFSET) @ upper, "yxz"), -1, 0)
        q[:, col[f"{side}_shoulder_pitch"]] = pitch
        q[:, col[f"{side}_shoulder_roll"]] = roll + sign * SHOULDER_ROLL_OFFSET
        q[:, col[f"{side}_shoulder_yaw"]] = yaw
        elbow = t_pose.T @ loc(f"{side}_elbow") @ t_pose    # in the zero-arm frame
        d = elbow @ down                                   # forearm in the upper-arm frame
        q[:, col[f"{side}_elbow"]] = np.arctan2(-d[:, 2], d[:, 0])
    return q, pelvis


def unwrap_joint_angles(joints: np.ndarray, model: mujoco.MjModel | None = None) -> np.ndarray:
    """retarget_angles' angles come from atan2, in (-pi, pi]: an arm raised overhead turns its
    shoulder pitch or yaw past 180 degrees and the value jumps by 360 in one frame, which the
    clamp then throws to the opposite joint limit (a 330-degree swing of the target). Make each
    joint continuous in time (np.unwrap), then turn its whole trajectory by the multiple of 2 pi
    (-1, 0 or +1) that leaves the least of it outside the joint's range (0 where tied)."""
    model = model or load_model()
    q = np.unwrap(joints, axis=0)
    lo, hi = model.jnt_range[1:, 0], model.jnt_range[1:, 1]
    turns = np.array([0.0, -1.0, 1.0])                       # 0 first: it wins ties
    shifted = q[None] + 2 * np.pi * turns[:, None, None]      # (3, T, 19)
    outside = (np.clip(lo - shifted, 0, None) + np.clip(shifted - hi, 0, None)).sum(axis=1)
    return q + 2 * np.pi * turns[np.argmin(outside, axis=0)]


def clamp_to_joint_limits(joints: np.ndarray, model: mujoco.MjModel | None = None) -> np.ndarray:
    model = model or load_model()
    return np.clip(joints, model.jnt_range[1:, 0], model.jnt_range[1:, 1])


def shift_yaw_to_torso(joints: np.ndarray, pelvis_rot: np.ndarray,
                       model: mujoco.MjModel | None = None):
    """H1's hips turn only +-0.43 rad about their yaw axes, a person's about twice that:
    where the mapped hip yaws leave H1's range, turn the pelvis back about its z axis by the
    excess e and add e to both hip yaws and the torso yaw, so the legs and the chest keep their
    orientation and the turn moves into H1's waist (+-2.35 rad) instead of swinging the feet."""
    model = model or load_model()
    col = JOINT
    lo, hi = model.jnt_range[1 + col["left_hip_yaw"]]
    yaws = joints[:, [col["left_hip_yaw"], col["right_hip_yaw"]]]
    need_up, room_down = lo - yaws.min(axis=1), hi - yaws.max(axis=1)   # e must be in between
    e = np.where(need_up > 0, need_up, np.where(room_down < 0, room_down, 0.0))
    e = np.where(need_up > room_down, (need_up + room_down) / 2, e)     # cannot fit both
    joints = joints.copy()
    for name in ("left_hip_yaw", "right_hip_yaw", "torso"):
        joints[:, col[name]] += e
    return joints, pelvis_rot @ rot("z", -e)


def moving_average(x: np.ndarray, n: int) -> np.ndarray:
    """The centred mean over n frames along axis 0, the first and last frames held."""
    pad = np.pad(x, [(n // 2, n - 1 - n // 2)] + [(0, 0)] * (x.ndim - 1), mode="edge")
    kernel = np.ones(n) / n
    return np.apply_along_axis(lambda column: np.convolve(column, kernel, mode="valid"), 0, pad)


def pose_h1(model: mujoco.MjModel, data: mujoco.MjData, pelvis_pos, pelvis_quat, joints,
            com: bool = False) -> None:
    """Put H1 in a pose without physics: set the pelvis pose and the 19 joint angles, then
    run forward kinematics (body, site and geom poses in data; com: also subtree centres of
    mass)."""
    data.qpos[:3], data.qpos[3:7], data.qpos[7:] = pelvis_pos, pelvis_quat, joints
    mujoco.mj_kinematics(model, data)
    if com:
        mujoco.mj_comPos(model, data)


# Damped least-squares inverse kinematics of the legs (balance_over_feet): iterations per
# frame, damping (m^2) and the largest joint change per iteration (rad).
IK_ITERATIONS, IK_DAMPING, IK_MAX_STEP = 8, 1e-4, 0.2
# Retargeting: H1's hip-to-ankle length (m; the human's is scaled to it), and how close
# (m) to the lower ankle a person's ankle counts as planted.
H1_LEG_LENGTH, HUMAN_PLANTED_TOL = 0.8, 0.03


def balance_over_feet(joints: np.ndarray, pelvis_pos: np.ndarray, pelvis_quat: np.ndarray,
                      planted: np.ndarray, model: mujoco.MjModel | None = None,
                      iterations: int = 3, max_shift: float = 0.15, smooth: int = 0):
    """Make each frame statically balanced fore and aft with the planted feet (planted,
    (T, 2)) flat on the floor: the pelvis moves along its heading until the centre of mass is
    over the middle of the planted feet (at most max_shift, m), the legs follow by damped
    least-squares inverse kinematics (hip roll, hip pitch, knee) and the ankles level the feet;
    the upper body does not change. A human pose copied joint by joint can put H1's centre of
    mass behind its heels, where it falls whatever its controller does.
    smooth (frames, 0: off): the shifts averaged over that many frames and every frame solved
    again for its averaged shift, the pelvis height free, so a foot put down or lifted moves the
    weight over several frames and an over-reaching leg bends instead of flipping.
    Returns joints, pelvis positions and the shift per frame (m). The details and why:
    docs/real_motion.md."""
    model = model or load_model()
    data = mujoco.MjData(model)
    original_joints, original_pos = joints, pelvis_pos
    joints, pelvis_pos = joints.copy(), pelvis_pos.copy()
    col = JOINT
    geoms = np.array([model.geom(name).id for name in SOLE_GEOMS]).reshape(2, 3)
    legs = [(model.site(f"{side}_ankle").id, model.site(f"{side}_foot").id,
             model.body(f"{side}_ankle_link").id,
             [col[f"{side}_hip_roll"], col[f"{side}_hip_pitch"], col[f"{side}_knee"]],
             col[f"{side}_ankle"]) for side in ("left", "right")]
    lo, hi = model.jnt_range[1:, 0], model.jnt_range[1:, 1]
    jac = np.zeros((3, model.nv))
    shift = np.zeros(len(joints))

    def pose(t):
        pose_h1(model, data, pelvis_pos[t], pelvis_quat[t], joints[t], com=True)

    def reach_each_leg(t, targets):      # each leg's ankle onto its target, the pelvis fixed
        for i, (ankle_site, _, _, dofs, _) in enumerate(legs):
            for _ in range(IK_ITERATIONS):
                pose(t)
                residual = targets[i] - data.site_xpos[ankle_site]
                if residual @ residual < 1e-10:
                    break
                mujoco.mj_jacSite(model, data, jac, None, ankle_site)
                A = jac[:, [6 + d for d in dofs]]
                step = A.T @ np.linalg.solve(A @ A.T + IK_DAMPING * np.eye(3), residual)
                step *= min(1.0, IK_MAX_STEP / max(np.abs(step).max(), 1e-12))   # small steps
                joints[t, dofs] = np.clip(joints[t, dofs] + step, lo[dofs], hi[dofs])

    def reach_with_height(t, targets):   # the planted ankles and the pelvis height together
        on = [i for i in range(2) if planted[t, i]]
        dofs = [d for i in on for d in legs[i][3]]
        for _ in range(20):
            pose(t)
            residual = np.concatenate([targets[i] - data.site_xpos[legs[i][0]] for i in on])
            if residual @ residual < 1e-8:
                break
            rows = []
            for i in on:
                mujoco.mj_jacSite(model, data, jac, None, legs[i][0])
                rows.append(jac[:, [2] + [6 + d for d in dofs]].copy())
            A = np.concatenate(rows)
            for _ in range(2):            # a joint at its limit (a straight knee) is left out
                step = A.T @ np.linalg.solve(A @ A.T + IK_DAMPING * np.eye(len(A)), residual)
                q = joints[t, dofs]
                stuck = ((q <= lo[dofs] + 1e-6) & (step[1:] < 0)) | \
                    ((q >= hi[dofs] - 1e-6) & (step[1:] > 0))
                if not stuck.any():
                    break
                A[:, 1:][:, stuck] = 0.0
            step *= min(1.0, 0.1 / max(np.abs(step).max(), 1e-12))
            pelvis_pos[t, 2] += step[0]
            joints[t, dofs] = np.clip(joints[t, dofs] + step[1:], lo[dofs], hi[dofs])

    data.qpos[:] = model.qpos0                       # all joints 0: the feet flat
    mujoco.mj_kinematics(model, data)
    ankle_over_sole = data.site_xpos[[leg[0] for leg in legs], 2] - \
        sole_heights(model, data, geoms)         # (2,) ankle height over a flat sole

    def heading_of(t):                  # the pelvis's heading, horizontal unit vector
        R = quat_to_matrix(pelvis_quat[t:t + 1])[0]
        return np.array([R[0, 0], R[1, 0], 0.0]) / max(np.hypot(R[0, 0], R[1, 0]), 1e-9)

    def solve(t, fixed_shift=None):
        pose(t)
        floor = sole_heights(model, data, geoms).min()
        heights = sole_heights(model, data, geoms) - floor
        targets = [data.site_xpos[leg[0]] - [0, 0, heights[i] if planted[t, i] else 0.0]
                   for i, leg in enumerate(legs)]
        if fixed_shift is not None:   # a planted ankle at its height over the floor when flat
            for i, leg in enumerate(legs):
                if planted[t, i]:
                    targets[i][2] = floor + ankle_over_sole[i]
        # a planted foot ends level (the z of its x axis 0), a lifted one keeps its pitch
        flat = [0.0 if planted[t, i] else data.xmat[leg[2]][6] for i, leg in enumerate(legs)]
        heading = heading_of(t)
        for _ in range(iterations if fixed_shift is None else 1):
            if fixed_shift is None:
                centre = np.mean([data.site_xpos[legs[i][1]] for i in range(2)
                                  if planted[t, i]], axis=0)
                error = float((data.subtree_com[1] - centre) @ heading)
                error = shift[t] - np.clip(shift[t] - error, -max_shift, max_shift)
            else:
                error = shift[t] - fixed_shift
            pelvis_pos[t] -= error * heading
            shift[t] -= error
            if fixed_shift is None:
                reach_each_leg(t, targets)
            else:
                reach_with_height(t, targets)
            pose(t)                       # level the planted feet again with the ankles
            for i, (_, _, foot_body, _, ankle_joint) in enumerate(legs):
                joints[t, ankle_joint] = np.clip(
                    joints[t, ankle_joint] + np.arcsin(np.clip(data.xmat[foot_body][6], -1, 1))
                    - np.arcsin(np.clip(flat[i], -1, 1)), lo[ankle_joint], hi[ankle_joint])
            pose(t)

    for t in range(len(joints)):
        if planted[t].any():
            solve(t)
    if smooth > 1:
        averaged = moving_average(shift, smooth)
        joints, pelvis_pos, shift = original_joints.copy(), original_pos.copy(), np.zeros_like(shift)
        for t in range(len(joints)):
            if planted[t].any():
                solve(t, fixed_shift=averaged[t])
            else:                          # no foot down: the pelvis moves, the legs keep
                pelvis_pos[t] += averaged[t] * heading_of(t)
                shift[t] = averaged[t]
        # the legs' corrections averaged the same way: a leg at its knee limit can take one
        # solution in a frame and another in the next (a knee snapping by 0.7 rad)
        joints = np.clip(original_joints + moving_average(joints - original_joints, smooth),
                         lo, hi)
        pelvis_pos[:, 2] = original_pos[:, 2] + moving_average(
            pelvis_pos[:, 2] - original_pos[:, 2], smooth)
    return joints, pelvis_pos, shift


# H1 keypoints (sites in h1/h1.xml) and the SMPL joints they are compared with.
KEYPOINTS = {"left_knee": "left_knee", "right_knee": "right_knee", "left_ankle": "left_ankle",
             "right_ankle": "right_ankle", "left_elbow": "left_elbow",
             "right_elbow": "right_elbow", "left_hand": "left_wrist", "right_hand": "right_wrist"}
SOLE_GEOMS = tuple(f"{side}_{part}" for side in ("left", "right")
                   for part in ("heel", "sole", "toe"))


def h1_kinematics(joints: np.ndarray, pelvis_pos: np.ndarray, pelvis_quat: np.ndarray,
                  model: mujoco.MjModel | None = None, with_hips: bool = False):
    """H1's forward kinematics frame by frame, world frame: the keypoint sites (T, 8, 3),
    each foot's lowest sole point (T, 2) and, with_hips, the middle of the hip-pitch joints
    (T, 3)."""
    model = model or load_model()
    data = mujoco.MjData(model)
    sites = [model.site(name).id for name in KEYPOINTS]
    geoms = np.array([model.geom(name).id for name in SOLE_GEOMS]).reshape(2, 3)
    hip_bodies = [model.body(f"{side}_hip_pitch_link").id for side in ("left", "right")]
    T = len(joints)
    keypoints, lowest, hips = np.empty((T, len(sites), 3)), np.empty((T, 2)), np.empty((T, 3))
    for t in range(T):
        pose_h1(model, data, pelvis_pos[t], pelvis_quat[t], joints[t])
        keypoints[t] = data.site_xpos[sites]
        hips[t] = data.xpos[hip_bodies].mean(axis=0)
        lowest[t] = sole_heights(model, data, geoms)
    return (keypoints, lowest, hips) if with_hips else (keypoints, lowest)


def sole_heights(model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray) -> np.ndarray:
    """The lowest point of each foot's sole capsules (2,), after mj_kinematics."""
    axis_z = data.geom_xmat[geoms, 8] * model.geom_size[geoms, 1]
    return np.min(data.geom_xpos[geoms, 2] - np.abs(axis_z) - model.geom_size[geoms, 0], axis=1)


def feet_yaw_and_position(clip: Clip, model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, each foot's heading (rad, unwrapped over time) and ankle position (x, y)."""
    data = mujoco.MjData(model)
    feet = [model.body(f"{side}_ankle_link").id for side in ("left", "right")]
    yaw, xy = np.empty((len(clip.time), 2)), np.empty((len(clip.time), 2, 2))
    for t in range(len(clip.time)):
        pose_h1(model, data, clip.pelvis_pos[t], clip.pelvis_quat[t], clip.joints[t])
        yaw[t] = np.arctan2(data.xmat[feet, 3], data.xmat[feet, 0])
        xy[t] = data.xpos[feet, :2]
    return np.unwrap(yaw, axis=0), xy


PLANTED_TOL = 0.05   # m: a foot stands when its sole is this close to the other foot's


def standing_feet(lowest: np.ndarray, planted_tol: float = PLANTED_TOL) -> np.ndarray:
    """(T, 2) which feet stand: lowest sole point (lowest, (T, 2)) within planted_tol of the
    lower foot's."""
    return lowest < lowest.min(axis=1, keepdims=True) + planted_tol


def anchor_planted_feet(clip: Clip, planted: np.ndarray, model: mujoco.MjModel):
    """Keep the standing feet where they were put down: wherever a foot stands in two
    frames running, the turn and slide of the standing feet between them are taken out of the
    pelvis and the turn is put into the waist (as shift_yaw_to_torso). The H2O retargeter clips
    H1's hip yaw and turns its loaded feet on the floor instead, which H1 cannot follow.
    Returns the clip and the largest turn (deg) and slide (m) taken out."""
    both = planted[1:] & planted[:-1]                    # (T-1, 2) standing in both frames
    count = np.maximum(both.sum(axis=1), 1)

    def standing_change(values):                         # per frame, mean over standing feet
        step = np.where(both.reshape(both.shape + (1,) * (values.ndim - 2)),
                        np.diff(values, axis=0), 0.0).sum(axis=1)
        return np.concatenate([np.zeros((1,) + step.shape[1:]),
                               np.cumsum(step / count.reshape((-1,) + (1,) * (step.ndim - 1)),
                                         axis=0)])
    yaw, _ = feet_yaw_and_position(clip, model)
    turn = standing_change(yaw)                          # (T,) accumulated swivel, rad
    joints = clip.joints.copy()
    torso = JOINT["torso"]
    joints[:, torso] = np.clip(joints[:, torso] + turn, *model.jnt_range[1 + torso])
    back = np.stack([rot("z", -a) for a in turn])
    quat = quat_from_matrix(back @ quat_to_matrix(clip.pelvis_quat))
    turned = Clip(clip.name, clip.time, joints, clip.pelvis_pos, quat)
    _, xy = feet_yaw_and_position(turned, model)
    slide = standing_change(xy)                          # (T, 2) accumulated slide, m
    pos = clip.pelvis_pos.copy()
    pos[:, :2] -= slide
    return (Clip(clip.name, clip.time, joints, pos, quat), float(np.degrees(np.abs(turn).max())),
            float(np.linalg.norm(slide, axis=1).max()))


def prepare_clip(clip: Clip, model: mujoco.MjModel | None = None,
                 planted_tol: float = PLANTED_TOL, anchor_feet: bool = True,
                 smooth_s: float = 0.3) -> tuple[Clip, float]:
    """An imported H1 clip (H2O folder, .clip.npz) made playable by H1's own body, with the
    corrections this project's retargeting applies to human motion: the standing feet (lowest
    sole point within planted_tol of the other's) kept from turning and sliding (anchor_feet,
    anchor_planted_feet), put flat on the floor with the centre of mass over them
    (balance_over_feet, its shift averaged over smooth_s seconds), then the lower sole on the
    floor. Why: docs/real_motion.md. Returns the clip
    and the largest fore-aft pelvis shift (m)."""
    model = model or load_model()
    _, lowest = h1_kinematics(clip.joints, clip.pelvis_pos, clip.pelvis_quat, model)
    planted = standing_feet(lowest, planted_tol)
    if anchor_feet:
        clip, _, _ = anchor_planted_feet(clip, planted, model)
    fps = 1.0 / np.diff(clip.time).mean() if len(clip.time) > 1 else 30.0
    joints, pos, shift = balance_over_feet(clip.joints, clip.pelvis_pos, clip.pelvis_quat,
                                           planted, model, smooth=int(round(smooth_s * fps)))
    _, lowest = h1_kinematics(joints, pos, clip.pelvis_quat, model)
    pos[:, 2] -= lowest.min(axis=1)
    return Clip(clip.name, clip.time, joints, pos, clip.pelvis_quat), float(np.abs(shift).max())


@dataclass
class RetargetReport:
    keypoint_error: dict    # mean distance (m) per keypoint, human scaled to H1 vs H1
    mean_keypoint_error: float
    scale: float            # H1 leg length / human leg length
    clamped_fraction: float  # share of joint values that hit a joint limit
    foot_slide: float       # m, horizontal travel of the lower (stance) foot's ankle, summed
    balance_shift_max: float = 0.0  # m, the largest fore-aft pelvis shift of balance_over_feet


def retarget(motion: HumanMotion, model: mujoco.MjModel | None = None,
             dt: float | None = 0.02, balance: bool = True) -> tuple[Clip, RetargetReport]:
    """A human motion as an H1 clip: the joint angles by direct mapping (retarget_angles,
    unwrap_joint_angles, shift_yaw_to_torso), clamped to H1's limits; the pelvis orientation the human's, its position
    the human's scaled to H1's leg length, at the height that puts the lower sole on the floor;
    balance: then the centre of mass over the planted feet (balance_over_feet). Resampled to dt
    (None: the file's rate). Also measures the retargeting's quality (RetargetReport)."""
    model = model or load_model()
    human_pos, _ = smpl_forward_kinematics(motion)
    raw, pelvis_rot = retarget_angles(motion)
    raw = unwrap_joint_angles(raw, model)
    raw, pelvis_rot = shift_yaw_to_torso(raw, pelvis_rot, model)
    joints = clamp_to_joint_limits(raw, model)
    clamped = float(np.mean(np.abs(joints - raw) > 1e-9))
    quat = quat_from_matrix(pelvis_rot)

    # Scale: H1's hip-to-ankle length over the human's (thigh + shank).
    J = SMPL_JOINT
    human_leg = np.linalg.norm(SMPL_REST_OFFSETS[J["left_knee"]]) + \
        np.linalg.norm(SMPL_REST_OFFSETS[J["left_ankle"]])
    scale = H1_LEG_LENGTH / human_leg
    pos = human_pos[:, 0] * scale
    pos[:, :2] -= pos[0, :2]          # start at the origin
    pos[:, 2] = 0.0
    _, lowest = h1_kinematics(joints, pos, quat, model)
    pos[:, 2] = -lowest.min(axis=1)   # the lower foot on the floor
    balance_shift = np.zeros(len(joints))
    if balance:
        # the person's planted feet: ankles within HUMAN_PLANTED_TOL of the lower one
        ankle_z = human_pos[:, [J["left_ankle"], J["right_ankle"]], 2]
        planted = ankle_z < ankle_z.min(axis=1, keepdims=True) + HUMAN_PLANTED_TOL
        # where a foot is lifted and put down (a step), the weight moves over several frames
        # (balance_over_feet's smooth, 0.3 s); with both feet down throughout, frame by frame
        steps = bool((planted != planted[:1]).any())
        joints, pos, balance_shift = balance_over_feet(
            joints, pos, quat, planted, model, smooth=int(round(0.3 * motion.fps)) if steps else 0)
        _, lowest = h1_kinematics(joints, pos, quat, model)
        pos[:, 2] -= lowest.min(axis=1)

    clip = Clip(motion.name, np.arange(motion.num_frames) / motion.fps, joints, pos, quat)
    keypoints, lowest, hips = h1_kinematics(joints, pos, quat, model, with_hips=True)
    human_kp = human_pos[:, [J[n] for n in KEYPOINTS.values()]]
    # Compare relative to the middle of the two hip joints (the pelvis bodies' own origins
    # sit at different heights in SMPL and H1), the human scaled to H1's size.
    human_hips = human_pos[:, [J["left_hip"], J["right_hip"]]].mean(axis=1)
    dist = np.linalg.norm((keypoints - hips[:, None]) - (human_kp - human_hips[:, None]) * scale,
                          axis=-1)
    # stance foot slide: horizontal motion of the lower foot's lowest sole point
    ankles = [list(KEYPOINTS).index("left_ankle"), list(KEYPOINTS).index("right_ankle")]
    soles_xy = keypoints[:, ankles, :2]
    stance = np.argmin(lowest, axis=1)
    step = np.linalg.norm(np.diff(soles_xy, axis=0), axis=-1)    # (T-1, 2)
    slide = step[np.arange(len(step)), stance[1:]] if len(step) else np.zeros(1)
    report = RetargetReport(
        keypoint_error=dict(zip(KEYPOINTS, dist.mean(axis=0).round(4).tolist())),
        mean_keypoint_error=float(dist.mean()), scale=float(scale),
        clamped_fraction=clamped,
        foot_slide=float(slide.sum()), balance_shift_max=float(np.abs(balance_shift).max()))
    if dt is not None:
        clip = resample_clip(clip, dt)
    return clip, report


# --- Eq. (1): the paper's conversion from the Z-up motion-capture world to Unity's Y-up world
# p_Unity = R_c p_MoCap, theta_Unity = theta_MoCap * 180 / pi, and a map Q of the quaternion.
# R_c has determinant -1 (it changes handedness), and the paper's Q, (x, y, z, w) ->
# (q_y, -q_z, q_x, q_w), is not consistent with it for any rotation with an x component: the
# consistent map, R_c R(q) v = R(Q(q)) R_c v for every v, is (q_y, -q_z, -q_x, q_w). Our
# environment stays in MuJoCo's Z-up radians; this is for exporting to (and understanding)
# the Unity system.
R_C = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def quat_map_paper(q_xyzw: np.ndarray) -> np.ndarray:
    """Eq. (1) as printed: (x, y, z, w) -> (q_y, -q_z, q_x, q_w). Wrong about x."""
    x, y, z, w = np.moveaxis(np.asarray(q_xyzw, dtype=np.float64), -1, 0)
    return np.stack([y, -z, x, w], axis=-1)


def quat_map_consistent(q_xyzw: np.ndarray) -> np.ndarray:
    """The map that agrees with R_c: (x, y, z, w) -> (q_y, -q_z, -q_x, q_w)."""
    x, y, z, w = np.moveaxis(np.asarray(q_xyzw, dtype=np.float64), -1, 0)
    return np.stack([y, -z, -x, w], axis=-1)


def clip_to_unity(clip: Clip, quaternion_map: str = "consistent") -> dict[str, np.ndarray]:
    """Eq. (1): a clip in Unity's convention: pelvis positions R_c p (m), pelvis quaternions
    (x, y, z, w) by the chosen map ('consistent' by default, or 'paper' as printed), and joint
    angles in degrees."""
    maps = {"consistent": quat_map_consistent, "paper": quat_map_paper}
    if quaternion_map not in maps:
        raise ValueError(f"quaternion_map must be one of {sorted(maps)}, got {quaternion_map!r}")
    q_xyzw = clip.pelvis_quat[:, [1, 2, 3, 0]]
    return {"time": clip.time, "pelvis_pos": clip.pelvis_pos @ R_C.T,
            "pelvis_quat_xyzw": maps[quaternion_map](q_xyzw),
            "joints_deg": np.degrees(clip.joints)}


# --- already-retargeted H1 clips: the Human2Humanoid (H2O) / Unity RL Playground layout
# A folder with dof.csv (19 angles per row, rad), root_rot.csv (x y z w),
# root_trans_offset.csv (m, Z-up), each with a header row, and fps.txt (default 30).

def _is_header(line: str) -> bool:
    """Whether the first line of an H2O CSV names its columns (the reference's files number
    them: 0,1,2,...) or is already a row of data (a file written without a header)."""
    fields = [x.strip() for x in line.split(",")]
    if fields == [str(i) for i in range(len(fields))]:
        return True
    try:
        [float(x) for x in fields]
    except ValueError:
        return True
    return False


def load_h2o_folder(path: str | os.PathLike, default_fps: float = 30.0) -> Clip:
    path = Path(path)
    if not path.is_dir():
        raise MotionFileError(f"{path}: not a folder (an H2O clip is a folder with dof.csv, "
                              f"root_rot.csv, root_trans_offset.csv)")
    arrays, frames = {}, {}
    for name, columns, key in (("dof.csv", NUM_JOINTS, "joints"), ("root_rot.csv", 4,
                               "pelvis_quat"), ("root_trans_offset.csv", 3, "pelvis_pos")):
        file = path / name
        if not file.is_file():
            raise MotionFileError(f"{file}: missing (an H2O clip folder needs dof.csv, "
                                  f"root_rot.csv and root_trans_offset.csv)")
        with open(file) as f:                 # a header line of names, or data at once?
            header = int(_is_header(f.readline()))
        try:
            with warnings.catch_warnings():   # an empty file is reported below, not warned
                warnings.simplefilter("ignore", UserWarning)
                values = np.loadtxt(file, delimiter=",", skiprows=header, ndmin=2)
        except ValueError as error:
            raise MotionFileError(f"{file}: not a table of numbers ({error})") from None
        if values.size == 0:
            raise MotionFileError(f"{file}: has no data rows after the header")
        if values.shape[1] != columns:
            raise MotionFileError(f"{file}: has {values.shape[1]} columns, expected {columns}")
        # rows counted from 1 after the header, so row k is line k + 1 of the file
        at = lambda row: f"{file}: data row {row + 1} (line {row + 1 + header})"  # noqa: E731
        if not np.isfinite(values).all():
            row, column = np.argwhere(~np.isfinite(values))[0]
            raise MotionFileError(f"{at(row)}, column {column + 1}: NaN or infinite value")
        if (np.abs(values) > CLIP_LIMITS[key]).any():
            row, column = np.argwhere(np.abs(values) > CLIP_LIMITS[key])[0]
            raise MotionFileError(f"{at(row)}, column {column + 1} holds "
                                  f"{values[row, column]:g}; expected values within "
                                  f"+-{CLIP_LIMITS[key]:g}")
        zero = np.linalg.norm(values, axis=1) < 1e-6
        if key == "pelvis_quat" and zero.any():
            raise MotionFileError(f"{at(int(np.argmax(zero)))} is a zero quaternion; each row "
                                  f"must be a rotation x y z w of length > 0")
        arrays[key], frames[name] = values, len(values)
    if len(set(frames.values())) != 1:
        raise MotionFileError(f"{path}: the files have different numbers of frames {frames}")
    fps, fps_file = default_fps, path / "fps.txt"
    if fps_file.is_file():
        text = fps_file.read_text().strip()
        try:
            fps = float(text)
        except ValueError:
            raise MotionFileError(f"{fps_file}: expected a number, got {text!r}") from None
        if not (np.isfinite(fps) and MIN_FPS <= fps <= MAX_FPS):
            raise MotionFileError(f"{fps_file}: frame rate must be from {MIN_FPS:g} to "
                                  f"{MAX_FPS:g} frames per second, got {fps}")
    try:
        return Clip(path.name, np.arange(len(arrays["joints"])) / fps, arrays["joints"],
                    arrays["pelvis_pos"], arrays["pelvis_quat"][:, [3, 0, 1, 2]])
    except ValueError as error:
        raise MotionFileError(f"{path}: {error}") from None


# --- the project's clip files (.clip.npz): a Clip as arrays, written atomically

def save_clip(clip: Clip, path: str | os.PathLike, source: str = "") -> None:
    with atomic_path(path, suffix=".tmp.npz") as tmp:
        np.savez_compressed(tmp, name=np.array(clip.name), time=clip.time, joints=clip.joints,
                            pelvis_pos=clip.pelvis_pos, pelvis_quat=clip.pelvis_quat,
                            joint_names=np.array(JOINT_NAMES), source=np.array(source))


def load_clip_file(path: str | os.PathLike) -> Clip:
    path = Path(path)
    data = read_npz(path)
    missing = [k for k in ("time", "joints", "pelvis_pos", "pelvis_quat") if k not in data]
    if missing:
        raise MotionFileError(f"{path}: missing key(s) {missing} of a clip file")
    if "joint_names" in data and tuple(data["joint_names"]) != JOINT_NAMES:
        raise MotionFileError(f"{path}: joints are not in H1's order {JOINT_NAMES}")
    try:
        return Clip(str(data.get("name", path.name)), data["time"], data["joints"],
                    data["pelvis_pos"], data["pelvis_quat"])
    except ValueError as error:
        raise MotionFileError(f"{path}: {error}") from None


def load_motion(path: str | os.PathLike, model: mujoco.MjModel | None = None,
                dt: float | None = None, prepare: bool = False
                ) -> tuple[Clip, RetargetReport | None]:
    """Any motion the project reads, as an H1 clip: an AMASS file (retargeted), an H2O clip
    folder or a .clip.npz (prepare: through prepare_clip). Returns the clip and, for AMASS files,
    the retargeting report. Within one process a file is read and retargeted once (that takes
    seconds: a notebook or an evaluation asks for the same clips again and again); each call
    gets its own copy."""
    path = Path(path)
    settings = (dt, prepare)
    if model is not None or not path.exists():    # another model, or an error to report
        return _read_motion(path, model, *settings)
    key = _file_key(path) + settings
    if key not in _LOADED:
        _LOADED[key] = _cached_read_motion(path, settings)
    return copy.deepcopy(_LOADED[key])


_LOADED: dict = {}     # (file stats, settings) -> (clip, report), filled by load_motion


# --- the clip cache: a prepared clip kept on disk, so the next process reads it in milliseconds
# (a fine-tune rehearses 66 clips, tens of seconds to retarget even side by side).
# The key is the file's bytes, the settings, the source of the preamble (joint names) and of
# the clip and motion-data sections (found by their titles), MuJoCo's version and the robot
# model: an edit to any of them prepares the clip afresh. Entries end in .prepared (not .npz:
# a cache in a folder of clips is never taken for a clip). INSTRUCTION_LEARNING_CACHE names
# the folder ("~" allowed); set to "" it turns the cache off.
CLIP_CACHE = os.path.expanduser(os.environ.get(
    "INSTRUCTION_LEARNING_CACHE", str(Path.home() / ".cache" / "instruction_learning")))
_CACHE_WARNED: list = []       # a cache that cannot be used is said once per process
_PRUNED: list = []


@functools.cache
def _code_version() -> str:
    import hashlib
    source = Path(__file__).read_text()
    sections = re.split(r"\n# =+\n# (?=\d+\. )", source)   # "# N. Title" section headers
    digest = hashlib.sha256(mujoco.__version__.encode())
    for text in sections:
        if text is sections[0] or re.match(r"\d+\. (A motion clip|Motion data)", text):
            digest.update(text.encode())
    for model_file in sorted((HERE / "h1").glob("*.xml")):
        digest.update(model_file.read_bytes())
    return digest.hexdigest()


def _cache_file(path: Path, settings: tuple) -> Path:
    import hashlib
    digest = hashlib.sha256(repr(settings).encode() + _code_version().encode())
    for file in (sorted(f for f in path.rglob("*") if f.is_file()) if path.is_dir() else [path]):
        digest.update(file.relative_to(path).as_posix().encode() if path.is_dir() else b"")
        digest.update(file.read_bytes())
    name = path.resolve().name.split(".")[0][:80]       # (a file name has at most 255 bytes)
    return Path(CLIP_CACHE) / f"{name}-{_code_version()[:8]}{digest.hexdigest()[:16]}.prepared"


def _prune_cache() -> None:
    """Entries prepared by another version of the code can never be read again: remove them
    (once per process, before its first entry is written)."""
    if _CACHE_WARNED or _PRUNED:
        return
    _PRUNED.append(True)
    for entry in Path(CLIP_CACHE).glob("*-*.prepared"):
        if entry.is_file() and not entry.is_symlink() and \
                entry.name.rsplit("-", 1)[1][:8] != _code_version()[:8]:
            entry.unlink(missing_ok=True)


def _cache_warning(text: str) -> None:
    if not _CACHE_WARNED:
        _CACHE_WARNED.append(text)
        warnings.warn(f"clip cache {CLIP_CACHE}: {text}; set INSTRUCTION_LEARNING_CACHE to a "
                      f"folder that can be written, or to '' for none")


def _cached_read_motion(path: Path, settings: tuple):
    """_read_motion through the clip cache (above); an unreadable cache file is prepared again
    and replaced, a cache folder that cannot be written is only skipped."""
    if not CLIP_CACHE:
        return _read_motion(path, None, *settings)
    cache = _cache_file(path, settings)
    if cache.is_symlink() or (cache.exists() and not cache.is_file()):   # a folder, a FIFO
        _cache_warning(f"{cache.name} is not a regular file; clips prepared without the cache")
        return _read_motion(path, None, *settings)
    try:
        with np.load(cache, allow_pickle=False) as data:
            clip = Clip(str(data["name"]), data["time"], data["joints"], data["pelvis_pos"],
                        data["pelvis_quat"])
            report = json.loads(str(data["report"]))
        return clip, (RetargetReport(**report) if report else None)
    except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile, EOFError):
        pass                                             # not there (or damaged): prepare it
    clip, report = _read_motion(path, None, *settings)
    try:
        _prune_cache()
        with atomic_path(cache) as temporary, open(temporary, "wb") as f:   # whole, or not
            np.savez(f, name=clip.name, time=clip.time, joints=clip.joints,    # at all
                     pelvis_pos=clip.pelvis_pos, pelvis_quat=clip.pelvis_quat,
                     report=json.dumps(dataclasses.asdict(report) if report else None))
    except (OSError, OutputError) as error:
        _cache_warning(f"not written ({getattr(error, 'strerror', None) or error})")
    return clip, report


def prepare_side_by_side(paths: list, settings: tuple, log=print) -> None:
    """The motion files not yet in the clip cache prepared into it side by side, one process
    per core (a fresh fine-tune rehearses 66 clips of 1-2 s each). Each process runs the same
    _cached_read_motion, so the clips are those prepared one after the other; a file a worker
    cannot read is left to the caller, which reports it."""
    if not CLIP_CACHE:
        return
    todo = [str(path) for path in dict.fromkeys(Path(p) for p in paths) if path.exists()
            and _file_key(path) + settings not in _LOADED
            and not _cache_file(path, settings).is_file()]
    workers = min(len(todo), usable_cores())
    if workers < 2:
        return
    import subprocess
    log(f"preparing {len(todo)} clips on {workers} cores (once: the clip cache {CLIP_CACHE} "
        f"keeps them)")
    started = time.perf_counter()
    env = dict(os.environ, INSTRUCTION_LEARNING_CACHE=CLIP_CACHE,
               PYTHONPATH=os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]))
    command = [sys.executable, "-c", "import sys, instruction_learning as il; "
               "il._prepare_files(sys.argv[1], sys.stdin.read().splitlines())",
               json.dumps(settings)]                  # (the files on stdin: no argv limit)
    procs = [subprocess.Popen(command, env=env, stdin=subprocess.PIPE, text=True,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
             for _ in range(workers)]
    try:
        for i, proc in enumerate(procs):
            proc.stdin.write("\n".join(todo[i::workers]))
            proc.stdin.close()
        for proc in procs:
            proc.wait()
    finally:
        for proc in procs:            # Ctrl-C: the workers end with the caller
            proc.kill()
    log(f"prepared {len(todo)} clips in {time.perf_counter() - started:.0f} s")


def usable_cores() -> int:
    """The cores this process may run on (taskset, a container's CPU set), else all."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else \
        os.cpu_count() or 1


def _prepare_files(settings: str, paths: list[str]) -> None:   # prepare_side_by_side's worker
    dt, prepare = json.loads(settings)            # (None or float, bool)
    for path in paths:
        with contextlib.suppress(Exception):
            _cached_read_motion(Path(path), (dt, prepare))


def _file_key(path: Path) -> tuple:
    files = sorted(path.iterdir()) if path.is_dir() else [path]
    return (str(path.resolve()),) + tuple((f.name, f.stat().st_mtime_ns, f.stat().st_size)
                                          for f in files if f.is_file())


def _read_motion(path: Path, model, dt, prepare):
    if path.is_dir() or path.name.endswith(".clip.npz"):
        clip = load_h2o_folder(path) if path.is_dir() else load_clip_file(path)
        if prepare:
            clip, _ = prepare_clip(clip, model)
        report = None
    elif path.suffix == ".npz":
        clip, report = retarget(load_amass(path), model, dt=None)
    elif not path.exists():
        raise MotionFileError(f"{path}: no such file or folder")
    else:
        raise MotionFileError(f"{path}: unknown motion format; expected an AMASS .npz, an H2O "
                              f"clip folder or a .clip.npz")
    return (resample_clip(clip, dt) if dt else clip), report


def check_clip_length(clip: Clip, control_dt: float, path) -> None:
    """A clip to play must last at least one control step (two samples at that step)."""
    if clip.duration < control_dt:
        raise MotionFileError(f"{path}: lasts {clip.duration:g} s, less than one control "
                              f"step ({control_dt:g} s); a motion needs at least that")


# --- the paper's seven motions, found by name in a folder of clips
CLIPS_DIR = HERE / "clips"
MOTIONS = {  # short name -> file or folder name prefix (the KIT / reference names)
    "golf": "golf_drive", "tennis": "tennis_forehand_left", "guitar": "guitar_right",
    "violin": "violin_left", "wave_both": "wave_both", "wave_left": "wave_left",
    "wave_right": "wave_right",
}


# The paper's seven by kind (the clip library and the leave-out folds use them).
PAPER_FAMILY = {"golf": "swing", "tennis": "swing", "guitar": "instrument",
                "violin": "instrument", "wave_both": "wave", "wave_left": "wave",
                "wave_right": "wave"}


def parse_motions(text: str) -> list[str]:
    """'all' or a comma-separated subset of MOTIONS, in the order given."""
    names = list(MOTIONS) if text.strip() == "all" else [n.strip() for n in text.split(",")]
    unknown = [n for n in names if n not in MOTIONS]
    if unknown or not names:
        raise ValueError(f"unknown motion(s) {unknown}: expected 'all' or a comma-separated "
                         f"list of {', '.join(MOTIONS)}")
    return list(dict.fromkeys(names))


def find_motion(name: str, folder: str | os.PathLike = CLIPS_DIR) -> Path:
    """The clip of motion `name` in folder: the first entry (sorted) whose name starts with the
    motion's prefix and is an AMASS .npz, an H2O folder or a .clip.npz."""
    folder = Path(folder)
    if not folder.is_dir():
        raise MotionFileError(f"{folder}: not a folder of clips")
    prefix = MOTIONS[name]
    found = sorted(p for p in folder.iterdir() if p.name.startswith(prefix)
                   and (p.is_dir() or p.suffix == ".npz"))
    if not found:
        raise MotionFileError(f"{folder}: no clip for motion '{name}' (expected an AMASS .npz, "
                              f"an H2O folder or a .clip.npz whose name starts with '{prefix}')")
    return found[0]


# --- any motion set: names, clip paths and folders of clips, mixed

def is_clip_path(path: Path) -> bool:
    """An AMASS .npz, a .clip.npz, or an H2O clip folder (one with a dof.csv)."""
    return (path.is_file() and path.suffix == ".npz") or (path / "dof.csv").is_file()


def clip_name(path: Path) -> str:
    """A motion's name from its file: golf_drive01_poses.npz -> golf_drive01_poses ('.': the
    name of the folder it is)."""
    name = Path(path).name if Path(path).name not in ("", "..") else Path(path).resolve().name
    return name.removesuffix(".clip.npz").removesuffix(".npz")


def _resolve(folder: str) -> Path:
    """A clips folder relative to the working directory, or else to this file."""
    path = Path(folder)
    return path if path.is_dir() or path.is_absolute() else HERE / path


def _resolve_file(name: str) -> Path:
    """A file or folder relative to the working directory, or else to this file, where it is
    there (the finetune preset's shipped/starter/policy.pt and the clips its checkpoint
    names, from any folder)."""
    path = Path(name)
    return HERE / path if not path.exists() and not path.is_absolute() and \
        (HERE / path).exists() else path


def motion_paths(spec: str, clips_dir: str | os.PathLike = CLIPS_DIR, flag: str = "--motions"
                 ) -> dict[str, Path]:
    """The motions of --motions, in the order given: {name: clip path}. spec mixes 'all' and
    motion names (found by name in clips_dir), clip paths (named after the file) and folders (every
    clip in them, sorted). The same clip twice is kept once; two clips of one name are an error
    (the name identifies a motion in logs, metrics and tables). flag: what the messages blame
    (where spec came from)."""
    found: dict[str, Path] = {}

    def add(name: str, path: Path) -> None:
        if name in found and found[name].resolve() != path.resolve():
            raise MotionFileError(f"{flag}: two clips are named {name!r} ({found[name]} and "
                                  f"{path}); rename one")
        found.setdefault(name, path)

    for item in (x.strip() for x in spec.split(",")):
        if not item:
            raise MotionFileError(f"{flag}: an empty entry in {spec!r}; expected 'all', "
                                  f"motion names, clip paths or folders, comma-separated")
        if item in ("all", *MOTIONS):
            for name in (MOTIONS if item == "all" else [item]):
                add(name, find_motion(name, _resolve(clips_dir)))
            continue
        path = Path(item)
        if is_clip_path(path):
            add(clip_name(path), path)
        elif path.is_dir():
            inside = sorted(p for p in path.iterdir() if is_clip_path(p))
            if not inside:
                raise MotionFileError(f"{path}: no clips in this folder (expected AMASS .npz "
                                      f"files, .clip.npz files or H2O clip folders)")
            for p in inside:
                add(clip_name(p), p)
        else:
            raise MotionFileError(
                f"{flag}: {item!r} is neither 'all', a motion name ({', '.join(MOTIONS)}), "
                f"nor an existing clip (AMASS .npz, H2O folder, .clip.npz) or folder of clips")
    if not found:
        raise MotionFileError(f"{flag}: no motions in {spec!r}")
    return found


def load_motions(cfg: Config, spec: str | None = None, model: mujoco.MjModel | None = None,
                 flag: str = "--motions", log=print) -> dict[str, Clip]:
    """The clips of a motion set (cfg.motions by default), each named as in motion_paths and
    prepared as the config says (prepare_clips)."""
    paths = motion_paths(spec or cfg.motions, cfg.clips, flag)
    if model is None:
        prepare_side_by_side(list(paths.values()), (None, cfg.prepare_clips), log)
    clips = {}
    for name, path in paths.items():
        clip, _ = load_motion(path, model, prepare=cfg.prepare_clips)
        check_clip_length(clip, cfg.control_dt, path)
        clip.name = name
        clips[name] = clip
    return clips


# =============================================================================================
# 12. Runs: starting and resuming, fine-tuning, the log, checkpoints, signals
# =============================================================================================
# What train() (section 9) does around its loop: a run folder and its files, a checkpoint to
# resume from or to fine-tune from, the motions a fine-tune rehearses, the metrics log and the
# progress line, Ctrl-C and SIGTERM. None of it changes what a PPO update computes.

# What may change when a run is resumed: how it uses the machine, and its length (--steps, to
# extend a run: the schedules of the learning rate, epsilon and beta then stretch to the new end).
RESUME_OVERRIDES = ("threads", "checkpoint_every", "steps", "eval_every",
                    "eval_episodes", "stop_at_bar", "backend", "device")


@dataclass
class Run:
    """A training run between two PPO updates: what the loop carries from one to the next
    and what a checkpoint saves."""
    cfg: Config
    run_dir: Path
    env: InstructionEnv
    cur: Curriculum
    motions: list[str]      # the clip names, in the environment's clip order
    agent: object           # torch ModuleDict: actor, critic, log_std (make_agent)
    optimizer: object       # torch.optim.Adam
    norm: RunningNorm
    rng: np.random.Generator
    obs: np.ndarray         # (N, obs_size): the copies' current observations
    step: int = 0           # environment steps so far, summed over the copies
    iteration: int = 0      # PPO updates so far
    wall_before: float = 0.0       # seconds of training before this process
    started: float = 0.0           # time.perf_counter() when this process started training
    first_step: int = 0            # the step this process started at (for its steps/s)
    last_checkpoint: int = 0
    last_print: float = 0.0
    episodes: list = field(default_factory=list)    # (return, length, completed), last 100
    episodes_before: int = 0       # episodes that have left that list
    by_motion: dict = field(default_factory=dict)   # mix_motions: name -> [episodes, completed]
    row: dict = field(default_factory=dict)         # the last metrics row
    ep_return: np.ndarray = None   # (N,) return and length of each copy's current episode
    ep_length: np.ndarray = None
    stop: str = ""                 # the name of the signal that asked the run to stop
    clips: dict = field(default_factory=dict)       # name -> Clip, as loaded (for evaluation)
    evals: list = field(default_factory=list)       # this run's evaluations, its evals.jsonl
    slot_weights: np.ndarray = None  # mix_motions: the motion weights of the slots (rehearsal)

    @property
    def end(self) -> int:
        """The step training stops at: cfg.steps rounded up to whole updates."""
        per_update = self.cfg.buffer_size // self.cfg.num_envs * self.cfg.num_envs
        return -(-self.cfg.steps // per_update) * per_update


def start_run(cfg: Config, run_dir: Path, resume: bool = False, log=print,
              resume_overrides: dict | None = None, env_class=InstructionEnv) -> Run:
    """Everything a run needs before its first update: the clips, the curriculum (planned
    from replay when not given), the environment, the networks; from the checkpoint when
    resuming (its config wins, except the RESUME_OVERRIDES given). env_class: the
    environment, InstructionEnv or a variant of it (the ablation's)."""
    import torch
    state, resume_overrides = None, resume_overrides or {}
    if resume:
        state = load_checkpoint(run_dir / "checkpoint.pt", True, env_class.config_class)
        resume_overrides = {**edited_config(run_dir, state, env_class.config_class, log),
                            **resume_overrides}          # (a flag given wins)
        if resume_overrides.get("steps", np.inf) < state["step"]:
            raise CheckpointError(f"{run_dir}: --steps {resume_overrides['steps']:,} is below "
                                  f"the step the run has reached ({state['step']:,})")
        cfg = config_from_checkpoint(state, env_class.config_class, **resume_overrides)
        changed = {k: (state["config"].get(k), resume_overrides[k]) for k in RESUME_OVERRIDES
                   if k in resume_overrides and state["config"].get(k) != resume_overrides[k]}
        if changed:
            log("resume: applied " + ", ".join(f"--{k.replace('_', '-')} {old} -> {new}"
                                               for k, (old, new) in changed.items()))
    try:
        check_device(cfg)
    except BackendError as error:    # a run resumed on a machine without its backend
        raise BackendError(f"{error}" + ("" if state is None else "; the run may go on here "
                           "with --backend batch --device cpu (resume flags)")) from None
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    clips = load_motions(cfg, flag="--motions" if state is None else
                         f"the motions of the run (its {run_dir / 'config.json'})")
    motions = list(clips)
    if not cfg.curriculum:
        cfg = dataclasses.replace(cfg, curriculum=",".join(plan_curriculum(cfg, clips, log)))
    unknown = set(cfg.curriculum.split(",")) - set(motions)
    if unknown:
        raise MotionFileError(f"curriculum: {sorted(unknown)} are not among the motions "
                              f"{motions}")
    saved = None if state is None or not (run_dir / "rehearse.json").is_file() else \
        read_json(run_dir / "rehearse.json")
    rehearsed, rehearse_files = rehearse_clips(cfg, clips, saved)   # fine-tuning: kept
    env = env_class(cfg, list(clips.values()) + list(rehearsed.values()))
    cur = make_curriculum(cfg)
    log(f"curriculum ({len(cur.slots)} slot{'s' * (len(cur.slots) != 1)} per cycle): "
        f"{', '.join(cur.slots)}")
    if cfg.mix_motions:     # the slots become weights: each episode draws its motion
        counts = np.array([cur.slots.count(m) for m in motions], dtype=float)
        env.motion_weights = counts / counts.sum()
        log(f"mix_motions: each copy draws its motion at every episode start, "
            f"{len(cur.slots)} slots -> weights " +
            ", ".join(f"{m} {int(c)}/{len(cur.slots)}" for m, c in zip(motions, counts)))
        if rehearsed:       # the new motions keep 1 - share of the episodes
            share = cfg.rehearse_share
            n = len(rehearsed)
            env.motion_weights = np.concatenate([env.motion_weights * (1.0 - share),
                                                 np.full(n, share / n)])
            motions = motions + list(rehearsed)
            log(f"rehearse: {n} motion{'s' * (n != 1)} beside them "
                f"({', '.join(list(rehearsed)[:5])}{', ...' * (n > 5)}), {share:.0%} of the "
                f"episodes")
    slot_weights = None if env.motion_weights is None else env.motion_weights.copy()
    agent = make_agent(cfg).to(cfg.device)       # (device cuda: the networks on the GPU)
    optimizer = torch.optim.Adam(agent.parameters(), lr=cfg.learning_rate, eps=1e-5)
    run = Run(cfg, run_dir, env, cur, motions, agent, optimizer, RunningNorm(cfg.obs_size),
              rng, obs=None, ep_return=np.zeros(cfg.num_envs),
              ep_length=np.zeros(cfg.num_envs, dtype=np.int64), slot_weights=slot_weights,
              clips=clips)
    if state is None and cfg.init_from:     # fine-tuning: what was learnt, a new schedule
        start = load_checkpoint(_resolve_file(cfg.init_from))
        try:
            _restore(agent, optimizer if "optimizer" in start else None, run.norm, start)
        except (CheckpointError, RuntimeError) as error:   # (networks of another shape)
            raise CheckpointError(f"--init-from {cfg.init_from}: {error}") from None
        log(f"init: networks{', optimiser' * ('optimizer' in start)} and observation "
            f"statistics from {cfg.init_from} (step {int(start['step']):,})")
        changed = [k for k in EVALUATION_SETTINGS[:11] if k in start["config"]
                   and start["config"][k] != getattr(cfg, k)]
        if changed:      # the policy it starts from acts in another action space or clock
            log(f"note: --init-from {cfg.init_from} was trained with " + ", ".join(
                f"{k} {start['config'][k]!r}" for k in changed) + " (this run: " + ", ".join(
                f"{getattr(cfg, k)!r}" for k in changed) + "): what it played may change")
    if state is not None:
        try:
            _restore(agent, optimizer, run.norm, state)
            rng.bit_generator.state = state["numpy_rng"]
            if cfg.failure_sampling and "sampling" in state:    # where episodes failed
                restore_sampling(run, state["sampling"])
            torch.set_rng_state(state["torch_rng"])
        except (CheckpointError, KeyError, TypeError, ValueError, RuntimeError) as error:
            raise CheckpointError(f"{run_dir / 'checkpoint.pt'}: cannot resume from it "
                                  f"({error})") from None
        run.step = run.first_step = run.last_checkpoint = int(state["step"])
        run.iteration, run.wall_before = int(state["iteration"]), float(state["wall_seconds"])
        log(f"resuming {run_dir} at step {run.step:,} of {cfg.steps:,}")
        # rows logged after the checkpoint are of updates about to be redone, and a row
        # torn by a crash would swallow the next one: drop both
        repair_jsonl(run_dir / "metrics.jsonl", run.step, log)
    write_json_atomic(run_dir / "config.json", dataclasses.asdict(cfg))
    if rehearse_files and saved is None:
        write_json_atomic(run_dir / "rehearse.json", rehearse_files)
    if cur.scaled:
        log(f"note: {cfg.steps:,} steps are too few for the paper's slot lengths; slots "
            f"shortened to {cur.slot_steps[0] // cfg.num_envs * cfg.control_dt:.0f} s "
            f"(phase 1) and {cur.slot_steps[1] // cfg.num_envs * cfg.control_dt:.0f} s "
            f"(phase 2) of simulated time so every motion is visited")
    if run.end != cfg.steps:
        log(f"note: training runs whole PPO updates of "
            f"{cfg.buffer_size // cfg.num_envs * cfg.num_envs:,} steps; it ends at step "
            f"{run.end:,}")
    if state is not None:     # the evaluations of the policies up to the checkpoint's
        repair_jsonl(run_dir / "evals.jsonl", run.step, log)
        run.evals = read_evals(run_dir)
    run.started = run.last_print = time.perf_counter()
    if state is None:
        save_run(run)       # a run killed at any time can be resumed, even before update 1
    slot, motion, phase = curriculum_slot(cur, run.step)
    env.set_clip(motions.index(motion))
    run.obs = env.reset()
    return run


def edited_config(run_dir: Path, state: dict, config_class=Config, log=print) -> dict:
    """What a hand edit of run_dir/config.json (newer than the checkpoint) changed from the
    checkpoint's settings: used where a resume may change a setting (RESUME_OVERRIDES, said),
    refused elsewhere."""
    path = run_dir / "config.json"
    if not path.is_file() or \
            path.stat().st_mtime_ns <= (run_dir / "checkpoint.pt").stat().st_mtime_ns:
        return {}              # (written with the checkpoint, or before it: not an edit)
    known = {f.name for f in dataclasses.fields(config_class)}
    edited = {k: v for k, v in read_json(path).items()
              if k in known and k in state["config"] and state["config"][k] != v}
    refused = sorted(set(edited) - set(RESUME_OVERRIDES))
    if refused:
        then = state["config"]
        raise CheckpointError(
            f"{path}: differs from the run's checkpoint in " + ", ".join(
                f"{k} ({then[k]!r} there, {edited[k]!r} here)" for k in refused) +
            f"; a resume can change only {_flags(RESUME_OVERRIDES)} (as flags or here): "
            f"restore the file, or start a new run with these settings")
    if edited:
        log("resume: config.json's " + ", ".join(f"{k} {v!r}" for k, v in edited.items()) +
            " used (edited by hand)")
    return edited


def restore_sampling(run: Run, saved: dict) -> None:
    """failure_sampling on resume: the averaged failures of the checkpoint, and the draws
    they give."""
    try:
        failures = [np.array(f, dtype=float) for f in saved["failures"]]
        rates = np.array(saved["failure_rates"], dtype=float)
    except (KeyError, TypeError, ValueError) as error:
        raise CheckpointError(f"its sampling statistics are damaged ({error})") from None
    env = run.env
    if [len(f) for f in failures] != [len(f) for f in env.failures] or \
            rates.shape != env.failure_rates.shape or not all(
                np.isfinite(f).all() and (f >= 0).all() for f in failures + [rates]):
        raise CheckpointError("its sampling statistics do not fit the run's clips")
    env.failures, env.failure_rates = failures, rates
    env.start_weights = [failure_start_weights(f) for f in failures]
    if run.slot_weights is not None:
        env.motion_weights = mixed_motion_weights(run.slot_weights, rates,
                                                  run.cfg.failure_sampling, len(run.clips))


def fails_most(run: Run) -> tuple[str, int] | None:
    """failure_sampling: the motion and second where training episodes fail most (of the
    run's own motions: not a rehearsed one)."""
    best = max(((f.max(), c, int(f.argmax())) for c, f in enumerate(run.env.failures)
                if len(f) and c < len(run.clips)), default=(0, 0, 0))
    return (run.motions[best[1]], int(best[2] * BIN_SECONDS)) if best[0] > 0 else None


def save_run(run: Run, tag: str = "", log=print) -> None:
    """The run's checkpoint: networks, optimiser, observation statistics, random states."""
    import torch
    save_checkpoint(run.run_dir / "checkpoint.pt", {
        "format": "instruction-learning-1", "config": dataclasses.asdict(run.cfg),
        "agent": run.agent.state_dict(), "optimizer": run.optimizer.state_dict(),
        "obs_mean": torch.tensor(run.norm.mean), "obs_var": torch.tensor(run.norm.var),
        "obs_count": float(run.norm.count), "step": run.step, "iteration": run.iteration,
        "wall_seconds": run.wall_before + time.perf_counter() - run.started,
        "numpy_rng": run.rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
        "sampling": {"motions": list(run.motions),
                     "failures": [f.tolist() for f in run.env.failures],
                     "failure_rates": run.env.failure_rates.tolist()}})
    run.last_checkpoint = run.step
    if tag:
        log(f"checkpoint saved ({tag}) at step {run.step:,}: {run.run_dir / 'checkpoint.pt'}")


def rehearse_clips(cfg: Config, clips: dict[str, Clip], saved: dict | None = None
                   ) -> tuple[dict[str, Clip], dict[str, str]]:
    """Fine-tuning (ours, cfg.rehearse): the clips trained beside the run's own so that a
    policy learning a new motion keeps the old ones, as training on a mix does ('own': the
    motions and clips folder of the --init-from checkpoint). A motion of the run's own is
    not rehearsed twice; another clip of the same name (the real golf beside our stand-in
    golf) is rehearsed as 'golf (kept)'. They take cfg.rehearse_share of the episodes
    (start_run). Returns the clips and their files, {name: path}, which the run keeps in its
    folder (rehearse.json: saved, on resume), so a resume re-reads no --init-from file."""
    if saved is not None:
        flag = "rehearse.json (the clips the run rehearses)"
        return ({name: dataclasses.replace(next(iter(load_motions(cfg, path, flag=flag)
                                                     .values())), name=name)
                 for name, path in saved.items()}, saved)
    if not cfg.rehearse:
        return {}, {}
    spec, folder, flag = cfg.rehearse, cfg.clips, "--rehearse"
    if spec == "own":
        config = load_checkpoint(_resolve_file(cfg.init_from))["config"]
        spec, folder = config.get("motions", "all"), config.get("clips", cfg.clips)
        spec = ",".join(item if item.strip() in ("all", *MOTIONS) else str(_resolve_file(
            item.strip())) for item in spec.split(","))
        flag = f"--rehearse own (the motions of --init-from {cfg.init_from})"
    folder = str(_resolve(folder))
    kept, files = {}, {}
    for (name, clip), path in zip(load_motions(dataclasses.replace(cfg, clips=folder), spec,
                                               flag=flag).items(),
                                  motion_paths(spec, folder, flag).values()):
        if name in clips and np.array_equal(clip.joints, clips[name].joints):
            continue                               # the run's own motion
        kept[name + " (kept)" if name in clips else name] = clip
        files[name + " (kept)" if name in clips else name] = str(Path(path).resolve())
    if not kept:
        raise MotionFileError(f"{flag}: every motion it names is one of --motions; nothing "
                              f"is left to rehearse (give other motions, or no --rehearse)")
    return kept, files


# How many of the latest episodes the logged episode reward, length and completion average.
EPISODE_WINDOW = 100


def log_update(run: Run, update: dict, log=print) -> dict:
    """Append the update's metrics row to metrics.jsonl (and print a progress line every
    30 s): the curriculum's slot, the mean return, length and completion of the last
    EPISODE_WINDOW episodes, the schedule and the losses (with mix_motions, also per motion
    the episodes that ended in this update and how many of them completed: `by_motion`)."""
    cfg = run.cfg
    slot, motion, phase = curriculum_slot(run.cur, run.step - cfg.num_envs)  # the last step's
    if cfg.mix_motions:
        slot, motion = 0, "mixed"
    recent = run.episodes[-EPISODE_WINDOW:]
    mean = lambda i: float(np.mean([e[i] for e in recent])) if recent else None  # noqa: E731
    row = {"step": run.step, "iteration": run.iteration,
           "wall_seconds": round(run.wall_before + time.perf_counter() - run.started, 1),
           "motion": motion, "slot": slot, "phase": phase, "episode_reward": mean(0),
           "episode_length": mean(1), "completed": mean(2),
           "episodes": run.episodes_before + len(run.episodes), "faults": run.env.faults,
           **update}
    if cfg.mix_motions:     # per motion: [episodes ended, of them completed] in this update
        row["by_motion"], run.by_motion = dict(sorted(run.by_motion.items())), {}
    where = fails_most(run) if cfg.failure_sampling else None
    if where:               # failure_sampling: where the episodes fail most, motion and second
        row["fails_most"] = {"motion": where[0], "second": where[1]}
    run.episodes_before += max(0, len(run.episodes) - EPISODE_WINDOW)
    run.episodes = recent
    append_jsonl(run.run_dir / "metrics.jsonl", row)     # (OutputError if it cannot)
    now = time.perf_counter()
    if now - run.last_print >= 30 or run.step >= cfg.steps or run.iteration == 1:
        run.last_print = now
        rate = (run.step - run.first_step) / (now - run.started)
        log(f"step {run.step:>11,}/{run.end:,}  {rate:6.0f} steps/s  ETA "
            f"{'<=' if cfg.stop_at_bar else ''}"           # (it may stop at the bar before)
            f"{max(run.end - run.step, 0) / max(rate, 1e-9) / 60:6.1f} min  reward "
            f"{row['episode_reward'] or 0:7.2f}  length {row['episode_length'] or 0:6.1f}  " +
            (f"motions mixed ({len(run.motions)})" if cfg.mix_motions else
             f"motion {motion} (slot {slot + 1}/{len(run.cur.slots)}, phase {phase})") +
            (f"  fails most: {where[0]} at {where[1]}-{where[1] + BIN_SECONDS:g} s" if where
             else ""))
    run.row = row
    return row


@contextlib.contextmanager
def training_run(cfg: Config, run_dir: str | os.PathLike, resume: bool = False, log=print,
                 resume_overrides: dict | None = None, env_class=InstructionEnv):
    """with training_run(...) as run: the run folder claimed (claim_run_dir), the run
    started (start_run); Ctrl-C and SIGTERM set run.stop instead of killing the process, so
    the loop can finish its update; on the way out a checkpoint is saved (unless the disk
    just refused one, or an update failed: its networks are not to be trusted, so the last
    good checkpoint stays, and a TrainingError says what failed) and the folder released.
    An interrupted run's last row says by what: run.row["interrupted"] = "SIGINT"."""
    import signal
    run_dir = Path(run_dir)
    lock, created = claim_run_dir(run_dir, resume, log)
    run = None

    def on_signal(signum, frame):
        if run is None:             # still starting (clips, networks): stop at once
            raise Interrupted(signal.Signals(signum).name)
        run.stop = signal.Signals(signum).name
    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            run = start_run(cfg, run_dir, resume, log, resume_overrides, env_class)
        except Interrupted:         # a fresh run leaves no half-started folder behind
            if not resume and not (run_dir / "checkpoint.pt").exists():
                for name in ("config.json", "rehearse.json"):
                    (run_dir / name).unlink(missing_ok=True)
            raise
        failed = False
        try:
            yield run
        except OutputError:          # a checkpoint or metrics row could not be written
            failed = True
            raise
        except Exception as error:   # an update crashed or made NaN: keep the last checkpoint
            failed = True
            what = str(error) if isinstance(error, TrainingError) else \
                f"update {run.iteration + 1} (step {run.step:,}) failed " \
                f"({type(error).__name__}: {first_line(error)})"
            raise TrainingError(f"{what}; nothing saved: {run_dir / 'checkpoint.pt'} keeps "
                                f"the last good checkpoint (step {run.last_checkpoint:,})"
                                ) from None
        finally:
            if not failed:
                save_run(run, f"interrupted by {run.stop}" if run.stop else "end", log)
                if run.stop:
                    run.row = {**run.row, "interrupted": run.stop}
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        release_run_dir(lock, created)


def reached_bar(run: Run) -> bool:
    """Whether a run that stops at the bar (stop_at_bar) has met it with the policy it has:
    its last evaluation, of this very step, says every motion is at the bar."""
    last = run.evals[-1] if run.evals else None
    return bool(run.cfg.stop_at_bar and last and last["at_bar"] and last["step"] == run.step)


def closing_line(run: Run) -> str:
    """A run's last word, read from its evaluation rows as `experiments.py bar` reads them."""
    cfg, last = run.cfg, run.evals[-1] if run.evals else None
    first = next((row for row in run.evals if row["at_bar"]), None)
    when = lambda row: f"step {row['step']:,} after {row['wall_seconds'] / 60:.1f} min"  # noqa
    if last and last["at_bar"] and last["step"] == run.step:
        return (f"at the bar at {when(last)}: every motion {last['episodes']}/"
                f"{last['episodes']}, mean error <= {cfg.bar_pos_err} m and "
                f"{cfg.bar_rot_err_deg} deg; the checkpoint is that policy" +
                (f" (first at the bar at {when(first)})" if first is not last else ""))
    minutes = (run.wall_before + time.perf_counter() - run.started) / 60
    return f"not at the bar after {run.step:,} steps ({minutes:.1f} min)" + (
        f"; it was at {when(first)}" if first else "")


def evaluation_due(run: Run) -> bool:
    """eval_every > 0: the last update crossed a multiple of eval_every, or ended the run."""
    every, per_update = run.cfg.eval_every, run.cfg.buffer_size // run.cfg.num_envs * \
        run.cfg.num_envs
    return bool(every) and (run.step // every > (run.step - per_update) // every or
                            run.step >= run.cfg.steps)


# =============================================================================================
# 13. Plumbing: settings checks, files written whole, run folders, checkpoints
# =============================================================================================

# What each setting may be (Config's `setting`): check_config tests it whenever a Config is
# made: from the flags, from a checkpoint, in a notebook, by dataclasses.replace.
CONFIG_RANGES = {f.name: f.metadata["range"] for f in dataclasses.fields(Config)
                 if "range" in f.metadata}


def in_interval(value: float, interval: str) -> bool:
    """Whether value lies in an interval written like "[0, 1)"."""
    low, high = (float(x) for x in interval[1:-1].split(","))
    return (low <= value if interval[0] == "[" else low < value) and \
        (value <= high if interval[-1] == "]" else value < high)


def check_config(cfg) -> None:
    """Raise ValueError, naming the setting, its flag and what was expected, for the first
    setting of cfg that is of the wrong type, not finite, out of its CONFIG_RANGES or not one
    of its choices, or that does not fit with another."""
    def fail(name: str, expected: str):
        return ValueError(f"{name} (--{name.replace('_', '-')}) must be {expected}, got "
                          f"{getattr(cfg, name)!r}")
    for f in dataclasses.fields(cfg):
        value, kind, interval = getattr(cfg, f.name), type(f.default), f.metadata.get("range")
        if kind is bool and not isinstance(value, (bool, np.bool_)):
            raise fail(f.name, "true or false")
        if kind is str and not isinstance(value, str):
            raise fail(f.name, "text")
        if kind in (int, float) and (isinstance(value, (bool, np.bool_)) or not isinstance(
                value, numbers.Integral if kind is int else numbers.Real)):
            raise fail(f.name, "a whole number" if kind is int else "a number")
        if kind in (int, float) and not np.isfinite(value):
            raise fail(f.name, "a finite number")
        if interval and not in_interval(value, interval):
            raise fail(f.name, "in " + interval)
    for name, choices in (("preset", tuple(PRESETS)), ("backend", ("batch", "warp")),
                          ("precision", ("auto", "bf16", "fp32"))):
        if getattr(cfg, name) not in choices:
            raise fail(name, "one of " + ", ".join(choices))
    if not re.fullmatch(r"cpu|cuda(:\d+)?", cfg.device):
        raise fail("device", "cpu, cuda or cuda:N")
    substeps = cfg.control_dt / cfg.physics_dt
    if abs(substeps - round(substeps)) > 1e-6 or round(substeps) < 1:
        raise ValueError(f"control_dt ({cfg.control_dt}) must be a whole multiple of "
                         f"physics_dt ({cfg.physics_dt})")
    if cfg.minibatch_size > cfg.buffer_size:
        raise ValueError(f"minibatch_size ({cfg.minibatch_size}) must be between 2 and "
                         f"buffer_size ({cfg.buffer_size})")
    if cfg.buffer_size < cfg.num_envs:
        raise ValueError(f"buffer_size ({cfg.buffer_size}) must be at least num_envs "
                         f"({cfg.num_envs})")
    if cfg.stop_at_bar and not cfg.eval_every:
        raise ValueError("stop_at_bar (--stop-at-bar) is judged at the evaluations during "
                         "training: it needs --eval-every N")
    if cfg.rehearse and not cfg.mix_motions:
        raise ValueError("rehearse (--rehearse) mixes motions into each update: it needs "
                         "--mix-motions true")
    if cfg.rehearse == "own" and not cfg.init_from:
        raise ValueError("rehearse own means the --init-from checkpoint's motions: give "
                         "--init-from CHECKPOINT")
    if not all(item.strip() for item in cfg.motions.split(",")):
        raise ValueError(f"motions: expected a comma-separated list, got {cfg.motions!r}")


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


def given_settings(argv: list[str], cls=Config) -> set[str]:
    """The names of the settings a command line gives (--k-b 10 or --k-b=10: k_b)."""
    given = {a[2:].split("=")[0].replace("-", "_") for a in argv if a.startswith("--")}
    return given & {f.name for f in dataclasses.fields(cls)}


def config_from_args(args: argparse.Namespace, cls=Config, argv: list[str] | None = None):
    """The config of parsed flags; with argv, the --preset's settings under the flags given."""
    if argv is None:
        return cls(**{f.name: getattr(args, f.name) for f in dataclasses.fields(cls)})
    return preset_config(args.preset, cls, **{k: getattr(args, k)
                                              for k in given_settings(argv, cls)})


def one_line_errors(parser: argparse.ArgumentParser) -> None:
    """argparse's errors (its and the subcommands') as one line: its usage of 50 flags
    would fill the screen above the one line that matters."""
    parser.error = lambda message: parser.exit(
        2, f"{parser.prog}: error: {message} (--help lists the options)\n")
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                one_line_errors(sub)


def _parse_bool(text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


# --- clips: what a Clip may hold. Beyond these a value is a unit mistake or a damaged file, not a
# motion (H1's joints turn less than 4.5 rad from zero; a quaternion is normalised when read,
# so only its direction counts, but a huge one overflows). A clip is resampled to the control
# step when played: an hour of it is 180,000 rows, more would fill gigabytes.
CLIP_LIMITS = {"joints": 2 * np.pi, "pelvis_pos": 1000.0, "pelvis_quat": 1e6}
MAX_CLIP_SECONDS = 3600.0


def check_clip(clip: "Clip") -> None:
    """A Clip's arrays as float64, or a ValueError naming the clip, the array and what was
    expected; the quaternions normalised."""
    T = len(clip.time) if np.ndim(clip.time) == 1 else -1     # (-1: time is not a list)
    for key, shape in (("time", (T,)), ("joints", (T, NUM_JOINTS)), ("pelvis_pos", (T, 3)),
                       ("pelvis_quat", (T, 4))):
        value, where = np.asarray(getattr(clip, key)), f"clip {clip.name!r}: {key}"
        if np.iscomplexobj(value) or not np.issubdtype(value.dtype, np.number):
            raise ValueError(f"{where} must hold real numbers, got dtype {value.dtype}")
        value = value.astype(np.float64)
        if value.shape != shape:
            raise ValueError(f"{where} has shape {value.shape}, expected "
                             f"{shape if T >= 0 else '(T,) seconds'}")
        if not np.all(np.isfinite(value)):
            raise ValueError(f"{where} contains NaN or infinite values")
        if key in CLIP_LIMITS and np.abs(value).max() > CLIP_LIMITS[key]:
            row = int(np.abs(value).max(axis=1).argmax())
            raise ValueError(f"{where} frame {row + 1} holds "
                             f"{value[row][np.abs(value[row]).argmax()]:g}; expected values "
                             f"within +-{CLIP_LIMITS[key]:g}")
        setattr(clip, key, value)
    name, steps = f"clip {clip.name!r}", np.diff(clip.time)
    if T < 2:
        raise ValueError(f"{name}: needs at least 2 frames, got {T}")
    if abs(clip.time[0]) > 1e-9 or np.any(steps <= 0):
        raise ValueError(f"{name}: time must start at 0 and increase")
    if steps.min() < 1 / MAX_FPS - 1e-12:    # (a unit mistake: ms for s)
        raise ValueError(f"{name}: frames {steps.min():g} s apart; expected at most "
                         f"{MAX_FPS:g} frames per second")
    if clip.time[-1] > MAX_CLIP_SECONDS:
        raise ValueError(f"{name}: lasts {clip.time[-1]:g} s; expected at most "
                         f"{MAX_CLIP_SECONDS:g} s")
    norms = np.linalg.norm(clip.pelvis_quat, axis=1, keepdims=True)
    if norms.min() < 1e-6:    # not a rotation: normalising would give NaN
        raise ValueError(f"{name}: pelvis_quat frame {int(norms.argmin()) + 1} is zero; a "
                         f"quaternion needs a length > 0")
    clip.pelvis_quat = clip.pelvis_quat / norms


# --- the physics backend asked for (--backend, --device): there, or one line saying what is not
class BackendError(RuntimeError):
    """--backend or --device asks for what this installation does not have."""


def check_device(cfg: Config) -> None:
    """A clear error, before any work, when --backend/--device ask for what is missing."""
    if cfg.backend == "warp":
        try:
            import warp as wp
            import mujoco_warp  # noqa: F401
        except ImportError as error:
            raise BackendError(f"--backend warp needs MuJoCo Warp ({error.name} is not "
                               f"installed): pip install -r requirements-warp.txt") from None
        if cfg.device != "cpu" and not wp.is_cuda_available():
            raise BackendError(f"--device {cfg.device}: Warp finds no CUDA GPU here "
                               f"(--device cpu runs Warp on the CPU)")
    if cfg.device != "cpu":
        import torch
        if not torch.cuda.is_available():
            raise BackendError(f"--device {cfg.device}: this torch has no CUDA GPU "
                               f"(torch {torch.__version__}; the networks need torch's CUDA "
                               f"build: requirements-warp.txt says how)")


# --- training that cannot go on
class Interrupted(Exception):
    """Ctrl-C or SIGTERM (the signal's name) while a training was starting."""


class TrainingError(RuntimeError):
    """An update crashed or made a loss or a weight NaN or infinite; the message names the
    update and the number. The run's last good checkpoint is kept."""


def first_line(error: BaseException, width: int = 200) -> str:
    return (str(error).strip().splitlines() or [""])[0][:width]


def check_update(run, stats: list[dict]) -> None:
    """After the minibatch steps of an update: every loss finite, every weight finite."""
    import torch
    where = f"update {run.iteration + 1} (step {run.step:,})"
    for info in stats:
        for key, value in info.items():
            if not np.isfinite(value):
                raise TrainingError(f"{where}: the {key.replace('_', ' ')} is {value} (a "
                                    f"smaller --learning-rate or a larger --minibatch-size "
                                    f"may help)")
    for name, tensor in run.agent.state_dict().items():
        if not torch.isfinite(tensor).all():
            raise TrainingError(f"{where}: network weight {name!r} holds NaN or infinite "
                                f"values")


# --- files: written whole or not at all
# Every file the program writes goes to a temporary file beside it, renamed onto it when
# complete: an interrupted write (Ctrl-C, a kill, a full disk) leaves the old file as it was.
# Logs of one JSON line per row are appended one row per write call, so a crash leaves at
# worst a torn last line, which readers skip and a resumed run removes.

class OutputError(RuntimeError):
    """A place the program cannot write: a run folder in use or holding another run, an
    output path that is a folder, no permission, a full disk. The message names it."""


def refuse_special(path: str | os.PathLike, flag: str = "") -> None:
    """A rename would replace whatever is at path: a device (/dev/full), a pipe, a symlink
    (which would become a plain file, its target untouched). Only a regular file or nothing
    may be there."""
    path, name = Path(path), (flag + " " if flag else "") + str(path)
    if path.is_symlink():
        raise OutputError(f"{name}: is a symbolic link; give the path of its target "
                          f"({os.path.realpath(path)}) or a new file")
    if path.exists() and not path.is_file():
        raise OutputError(f"{name}: is not a regular file (a device, a pipe or a socket); "
                          f"expected a file path")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ".tmp"):
    """with atomic_path(p) as tmp: write tmp (a path beside p ending in suffix, for writers
    that pick a format by it); it replaces p if the block succeeds and is removed if not."""
    path = Path(path)
    refuse_special(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name[:100] + ".", suffix=suffix)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o644)         # mkstemp makes it private; an output file is not
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def strict_json(obj):
    """obj with every NaN or infinity as None (null): JSON has no NaN, and a reader of strict
    JSON (a browser, jq) refuses a file that holds one."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    return obj


def write_json_atomic(path: str | os.PathLike, obj) -> None:
    try:
        with atomic_path(path) as tmp, open(tmp, "w") as f:
            json.dump(strict_json(obj), f, indent=2, allow_nan=False)
    except OSError as error:      # a full disk: the file there before, if any, is unchanged
        raise OutputError(f"{path}: could not write ({error.strerror or error}); the file "
                          f"there before, if any, is unchanged") from None


def append_jsonl(path: str | os.PathLike, row: dict) -> None:
    """Append one JSON line in a single write call; OutputError if it cannot."""
    data = (json.dumps(strict_json(row), allow_nan=False) + "\n").encode()
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            if os.write(fd, data) != len(data):
                raise OSError(errno.ENOSPC, "short write (disk full?)", str(path))
        finally:
            os.close(fd)
    except OSError as error:
        raise OutputError(f"{path}: could not append ({error.strerror or error})") from None


def read_json(path: str | os.PathLike) -> dict:
    """A JSON table a run wrote (rehearse.json, config.json), or one line saying what is wrong."""
    try:
        value = json.loads(Path(path).read_text())
    except (OSError, ValueError) as error:
        raise CheckpointError(f"{path}: not readable as JSON ({first_line(error)})") from None
    if not isinstance(value, dict):
        raise CheckpointError(f"{path}: expected a JSON object (a table), found "
                              f"{type(value).__name__}")
    return value


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """The rows of a JSON-lines file ([] if there is none); a torn line is skipped."""
    path = Path(path)
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):     # a torn line
            rows.append(json.loads(line))
    return rows


def is_row(row) -> bool:
    """A row of a metrics (or evaluations) log: a table with a whole-number step."""
    return isinstance(row, dict) and isinstance(row.get("step"), int) and \
        not isinstance(row["step"], bool)


def read_metrics(run_dir: str | os.PathLike, name: str = "metrics.jsonl") -> list[dict]:
    """The metrics rows of a run, one per PPO update (a line damaged by hand is skipped)."""
    return [row for row in read_jsonl(Path(run_dir) / name) if is_row(row)]


def read_evals(run_dir: str | os.PathLike) -> list[dict]:
    """The evaluation rows of a run (evals.jsonl), the ones evaluate_run writes; a line that
    is not such a row (torn, edited) is skipped."""
    return [row for row in read_metrics(run_dir, "evals.jsonl")
            if isinstance(row.get("at_bar"), bool) and isinstance(row.get("motions"), dict)
            and isinstance(row.get("episodes"), int)
            and isinstance(row.get("wall_seconds"), (int, float))]


def repair_jsonl(path: Path, step: int, log=print) -> None:
    """Before a resumed run appends to a JSON-lines log: drop torn lines (saying so) and the
    rows past `step` (updates after the checkpoint, about to be redone), atomically."""
    if not path.is_file():
        return
    text, kept, torn = path.read_text(), [], 0
    for line in text.splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            row = None
        if not is_row(row):
            torn += 1
        elif row["step"] <= step:
            kept.append(line + "\n")
    if "".join(kept) != text:
        if torn:
            log(f"note: {path}: dropped {torn} line(s) that do not parse as rows (cut short "
                f"by a crash, or edited)")
        with atomic_path(path) as tmp, open(tmp, "w") as f:
            f.writelines(kept)


def check_output(path: str | os.PathLike, flag: str, inputs=()) -> Path:
    """Before the work: fail at once if an output file cannot be written where asked (a
    folder, a device or a symlink is there, the place is not writable, or it is one of the
    command's own input files); create its folder."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{flag} {path}: is a folder; expected a file path")
    refuse_special(path, flag)
    if path.name in RUN_FILES and any((path.parent / name).exists() for name in RUN_FILES):
        raise OutputError(f"{flag} {path}: is a file of the training run in {path.parent}; "
                          f"writing there would replace the run's own: give another path")
    for source in map(Path, inputs):
        source = source / "checkpoint.pt" if source.is_dir() else source
        if path.exists() and source.exists() and os.path.samefile(path, source):
            raise OutputError(f"{flag} {path}: is this command's input ({source}); writing "
                              f"there would destroy it: give another path")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, prefix=".write-test-") as test:
            test.write(b"x" * 4096)         # (an empty file needs no room: a full disk
            test.flush()                     # answers only when something is written)
            os.fsync(test.fileno())
    except OSError as error:
        raise OutputError(f"{flag} {path}: cannot write there ({error.strerror or error})"
                          ) from None
    return path


# --- run folders: one training at a time, never over another run
# The lock is an flock on run.lock, held by the open file for the run's whole life: the
# kernel gives it to one process only, and takes it back when that process ends however it
# ends (kill -9 included). So there is no moment where two processes both hold it, and no
# need to guess from a pid whether its holder is alive (pids are reused). The file also
# holds the pid, for the messages.
RUN_LOCK = "run.lock"
RUN_FILES = ("config.json", "metrics.jsonl", "evals.jsonl", "checkpoint.pt", "rehearse.json",
             RUN_LOCK)
_HELD_LOCKS: dict[str, int] = {}     # lock path -> the open file descriptor holding it


def claim_run_dir(run_dir: Path, resume: bool, log=print) -> tuple[Path, bool]:
    """Make sure run_dir can take this training and hold it: a fresh run refuses a folder
    holding a run; a lock (an flock on run.lock, which also names our pid) keeps a second
    training out while this one lives; a lock file left by a process that is gone is taken
    over. Returns the lock and whether the folder was created here."""
    import fcntl
    if run_dir.exists() and not run_dir.is_dir():
        raise OutputError(f"{run_dir}: is a file, not a run folder")
    if resume and not (run_dir / "checkpoint.pt").is_file():
        raise CheckpointError(f"{run_dir / 'checkpoint.pt'}: no such checkpoint file "
                              f"(--resume takes a run folder that holds one)")
    for file in (run_dir / name for name in RUN_FILES):   # its own files: plain files or none
        if file.is_symlink() or (file.exists() and not file.is_file()):
            what = "a symbolic link" if file.is_symlink() else "not a regular file"
            raise OutputError(f"{file}: is {what}; a run folder's files are its own: remove "
                              f"it or give another --run-dir")
    held = [n for n in RUN_FILES[:-1] if (run_dir / n).exists()]
    if held and not resume:
        raise OutputError(f"{run_dir}: already holds a training run ({', '.join(held)}); "
                          f"continue it with --resume {run_dir}, or give another --run-dir")
    created, lock = not run_dir.exists(), run_dir / RUN_LOCK
    read_pid = lambda fd: os.pread(fd, 100, 0).decode(errors="replace").strip()  # noqa: E731
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        refuse_special(lock)
        while True:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                pid = read_pid(fd) or "?"
                os.close(fd)
                raise OutputError(f"{run_dir}: in use by another training (pid {pid}, see "
                                  f"{lock}); wait for it to end or stop it first") from None
            try:        # still the file at that path, not one a finishing run just removed?
                if os.path.samestat(os.fstat(fd), os.stat(lock)):
                    break
            except FileNotFoundError:
                pass
            os.close(fd)
        old = read_pid(fd)
        if old:
            log(f"note: {lock}: taking over the lock of process {old}, which is gone")
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        _HELD_LOCKS[str(lock)] = fd
        return lock, created
    except OSError as error:
        raise OutputError(f"{run_dir}: cannot write there ({error.strerror or error})") from None


def release_run_dir(lock: Path, created: bool) -> None:
    """Remove our lock; remove the folder too if we made it and nothing was written."""
    fd = _HELD_LOCKS.pop(str(lock), None)
    if fd is None:
        return
    try:
        lock.unlink()           # while still holding it: a waiting claim then sees a new file
        if created and not any(lock.parent.iterdir()):
            lock.parent.rmdir()
    except OSError:
        pass
    finally:
        os.close(fd)


# --- checkpoints
class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and the problem."""


# Settings that left Config, at the values that mean "off": a checkpoint that holds one at
# another value was trained with what this file no longer does (experiments.RobustConfig's
# perturbations; the experiments in docs/removed_experiments.md).
FORMER_SETTINGS = {"k_f": 0.0, "k_u": 0.0, "fb_gate": 0.0, "observe_ff": False,
                   "hold_feet": False, "planted_tol": 0.05, "anchor_feet": True,
                   "start_noise_deg": 0.0, "ff_noise_deg": 0.0, "ff_shift": 0.0,
                   "ff_leg_deg": 0.0, "ff_posture_deg": 0.0, "ff_yaw_deg": 0.0,
                   "ff_arms_deg": 0.0, "push_impulse": 0.0, "push_interval": 2.0,
                   "mass_scale_min": 1.0, "mass_scale_max": 1.0, "friction_scale_min": 1.0,
                   "friction_scale_max": 1.0}
POLICY_KEYS = ("format", "config", "agent", "obs_mean", "obs_var", "obs_count", "step",
               "wall_seconds")
TRAINING_KEYS = POLICY_KEYS + ("optimizer", "iteration", "numpy_rng", "torch_rng")


def save_checkpoint(path: Path, state: dict) -> None:
    """torch.save through atomic_path: an interrupted or failed write (a full disk) never
    destroys the last good checkpoint."""
    import torch
    try:
        with atomic_path(path) as tmp:
            torch.save(state, tmp)
    except OutputError:                        # (not a regular file there)
        raise
    except (OSError, RuntimeError) as error:   # torch reports a full disk as RuntimeError
        detail = getattr(error, "strerror", None) or "is the disk full? torch: " + \
            str(error).strip().splitlines()[-1][:100]
        raise OutputError(f"{path}: could not save the checkpoint ({detail}); the file there "
                          f"before, if any, is unchanged") from None


def load_checkpoint(path: str | os.PathLike, for_training: bool = False,
                    config_class=Config) -> dict:
    """A checkpoint (a .pt file, or a run folder's checkpoint.pt), checked through and
    through: its config is a valid Config, its networks have the shapes that config makes,
    every number is finite. for_training: it must also hold what resuming needs (an
    exported policy holds only what acting needs). Anything wrong: one CheckpointError
    naming the file and the problem."""
    import torch
    path = Path(path)
    if path.is_dir():
        others = sorted(p.name for p in path.glob("*.pt"))
        path = path / "checkpoint.pt"
        if not path.is_file() and others:
            raise CheckpointError(f"{path}: no such checkpoint file; the folder holds "
                                  f"{', '.join(others)}: give that file")
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    fail = lambda problem: CheckpointError(f"{path}: {problem}")  # noqa: E731
    if not zipfile.is_zipfile(path):    # torch.save writes a zip archive
        what = "the file is empty" if path.stat().st_size == 0 else \
            "not a file written by torch.save, which writes a zip archive"
        raise fail(f"not a readable checkpoint ({what})")
    try:
        with zipfile.ZipFile(path) as archive:    # torch's reader checks no CRC: this does
            damaged = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError):
        damaged = None                           # (torch.load below says what is wrong)
    if damaged:
        raise fail(f"damaged: the stored checksum of {damaged} does not match its bytes "
                   f"(a changed bit); expected a checkpoint as torch.save wrote it")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many kinds for a damaged or foreign file
        # weights_only refuses any pickled object but tensors and plain data; its message
        # suggests loading without that protection, which would run the file's code: no
        detail = f"{type(error).__name__}: {first_line(error) or 'empty or cut short'}"
        if "weights_only" in str(error) or "Weights only" in str(error):
            detail = "it holds Python objects other than tensors and plain data; refused " \
                     "unread, as no checkpoint of this project holds any"
        raise fail(f"not a readable checkpoint ({detail})") from None
    if not isinstance(state, dict) or state.get("format") != "instruction-learning-1":
        raise fail("not a checkpoint of this project (expected a dict with format "
                   "'instruction-learning-1')")
    missing = [k for k in (TRAINING_KEYS if for_training else POLICY_KEYS) if k not in state]
    if missing:
        raise fail(f"checkpoint is missing {missing}")
    if not isinstance(state["config"], dict):
        raise fail(f"its config is not a table of settings (found "
                   f"{type(state['config']).__name__})")
    try:
        cfg = config_from_checkpoint(state, config_class)
    except (TypeError, ValueError) as error:
        raise fail(f"its config is invalid: {error}") from None
    known = {f.name for f in dataclasses.fields(config_class)}
    foreign = {k: v for k, v in state["config"].items()
               if k not in known and k != "torch_threads"        # (now threads: any value)
               and FORMER_SETTINGS.get(k, not v) != v}
    if for_training and foreign:     # resumed without them, the run would change unseen
        raise fail(f"it was trained with settings this program does not have ("
                   f"{', '.join(f'{k} {v!r}' for k, v in foreign.items())}): a run of the "
                   f"robustness variant resumes with `python experiments.py train --resume "
                   f"RUN_DIR`; removed experiments are at commit 047cf1b "
                   f"(docs/removed_experiments.md)")
    if not isinstance(state["agent"], dict):
        raise fail("its 'agent' is not a table of network weights")
    shape = lambda x: tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__  # noqa
    expected, found = make_agent(cfg).state_dict(), state["agent"]
    for key in expected:
        if key not in found:
            raise fail(f"network weight {key!r} is missing")
        if shape(found[key]) != tuple(expected[key].shape):
            raise fail(f"network weight {key!r} has shape {shape(found[key])}, expected "
                       f"{tuple(expected[key].shape)} for its config")
        if not torch.isfinite(found[key]).all():
            raise fail(f"network weight {key!r} holds NaN or infinite values")
    extra = sorted(set(found) - set(expected))
    if extra:
        raise fail(f"unexpected network weights {extra} for its config")
    for key in ("obs_mean", "obs_var"):
        value = state[key]
        if shape(value) != (cfg.obs_size,):
            raise fail(f"{key} has shape {shape(value)}, expected ({cfg.obs_size},) (the "
                       f"observation size of its config)")
        if not torch.isfinite(value).all() or (key == "obs_var" and (value < 0).any()):
            raise fail(f"{key} holds NaN, infinite{' or negative' * (key == 'obs_var')} values")
    for key in ("step", "obs_count", "wall_seconds") + (("iteration",) if for_training else ()):
        value, whole = state[key], key in ("step", "iteration")
        if isinstance(value, bool) or not isinstance(
                value, numbers.Integral if whole else numbers.Real) or \
                not 0 <= value < 2 ** 53:                     # (NaN, inf and 10**30 fail)
            raise fail(f"{key} must be a {'whole ' * whole}number from 0 to 2^53, got "
                       f"{value!r:.40}")
    return state


def _restore(agent, optimizer, norm: RunningNorm, state: dict) -> None:
    """Networks, optimiser and observation statistics from a checkpoint (load_checkpoint
    has checked the networks; a damaged optimiser state is only found here)."""
    agent.load_state_dict(state["agent"])
    if optimizer is not None:
        try:
            optimizer.load_state_dict(state["optimizer"])
        except (KeyError, TypeError, ValueError, RuntimeError) as error:
            raise CheckpointError(f"its optimizer state does not fit the networks "
                                  f"({type(error).__name__}: {error})") from None
    norm.mean, norm.var = state["obs_mean"].numpy(), state["obs_var"].numpy()
    norm.count = float(state["obs_count"])


def config_from_checkpoint(state: dict, config_class=Config, **overrides) -> Config:
    """The checkpoint's settings as a config_class (settings it does not know are left out)."""
    known = {f.name for f in dataclasses.fields(config_class)}
    values = {k: v for k, v in state["config"].items() if k in known}
    values.update(overrides)
    return config_class(**values)


# =============================================================================================
# 14. Command line
# =============================================================================================

# Exit codes: 0 done; 2 bad input, or a place that cannot be written (one line, nothing
# written); 3 training failed (an update crashed or made NaN; its last good checkpoint is
# kept); 128 + the signal's number when interrupted: 130 Ctrl-C (SIGINT), 143 SIGTERM
# (training saves its checkpoint first).
EXIT_BAD_INPUT, EXIT_TRAINING_FAILED, EXIT_INTERRUPTED = 2, 3, 130


def exit_code(row: dict) -> int:
    """A training's exit code from its last metrics row: 0, or 128 + the signal's number."""
    import signal
    return 128 + signal.Signals[row["interrupted"]] if row.get("interrupted") else 0


def _learning_command(args: argparse.Namespace, argv: list[str],
                      parser: argparse.ArgumentParser) -> int:
    """Train (default), resume or evaluate."""
    if args.eval and args.resume:
        parser.error("give only one of --eval and --resume")
    # the options of one mode only: refused elsewhere rather than silently ignored
    mode = "--eval" if args.eval else "--resume" if args.resume else "training"
    flags = {a.split("=")[0] for a in argv if a.startswith("--")}
    for flag, used_by in (("--json", "--eval"), ("--episodes", "--eval")):
        if flag in flags and used_by != mode:
            parser.error(f"{flag} is an option of {used_by} only; {mode} does not use it")
    given = given_settings(argv)
    overrides = {k: getattr(args, k) for k in given - {"motions", "clips"}}
    try:
        check_device(Config(**overrides))    # validate the flags given before any work
    except ValueError as error:
        parser.error(str(error))
    unused = sorted(given - set(EVALUATION_SETTINGS)) + (["run_dir"] if args.run_dir else [])
    if args.eval and unused:
        parser.error(f"--eval plays a policy as it was trained; {_flags(unused)} "
                     f"{'is a setting' if len(unused) == 1 else 'are settings'} of training, "
                     f"which it does not use")
    if args.eval:
        if args.episodes < 1:
            parser.error(f"--episodes must be at least 1, got {args.episodes}")
        if args.json:
            check_output(args.json, "--json", inputs=[args.eval])
        motion_paths(args.motions, args.clips)      # a clear error before loading anything
        checkpoint = None if args.eval.lower() == "none" else args.eval
        evaluate(checkpoint, args.motions, args.clips, args.episodes, overrides, args.json)
        return 0
    if args.resume:
        other = sorted(given - set(RESUME_OVERRIDES)) + \
            (["run_dir"] if args.run_dir else [])
        if other:
            parser.error(f"--resume continues the run with its own config; only "
                         f"{_flags(RESUME_OVERRIDES)} may be given with it, not {_flags(other)}")
        return exit_code(train(Config(), args.resume, resume=True, resume_overrides=overrides))
    if "rehearse_share" in given and "rehearse" not in given and \
            not PRESETS.get(args.preset, {}).get("rehearse"):
        parser.error("--rehearse-share is the share of --rehearse's motions: give --rehearse too")
    try:
        cfg = config_from_args(args, Config, argv)
    except ValueError as error:
        parser.error(str(error))
    names = list(motion_paths(cfg.motions, cfg.clips))   # a clear error before training
    if cfg.init_from:
        load_checkpoint(_resolve_file(cfg.init_from))
    unknown = sorted(set(cfg.curriculum.split(",")) - set(names)) if cfg.curriculum else []
    if unknown:
        parser.error(f"--curriculum: {unknown} are not among the motions {names}")
    label = "all" if cfg.motions == "all" else "+".join(names[:3]) + \
        (f"+{len(names) - 3}" if len(names) > 3 else "")
    run_dir = args.run_dir or str(HERE / "runs" / (label + "-" + time.strftime("%Y%m%d-%H%M%S")))
    print(f"training {cfg.motions} for {cfg.steps:,} steps with {cfg.num_envs} copies; "
          f"run folder {run_dir}")
    if cfg.preset != "paper":
        print(f"preset {cfg.preset} (this project's recipe, not the paper's): "
              f"{describe_preset(cfg.preset)}")
    return exit_code(train(cfg, run_dir))


def _flags(names) -> str:
    return ", ".join("--" + k.replace("_", "-") for k in names)


# The settings that change how a trained policy plays (--eval, experiments.py play): the
# others are training's, refused there rather than ignored.
EVALUATION_SETTINGS = ("k_b", "k_k", "max_angle_deg", "max_pos_err", "switch_window",
                       "hold_pelvis", "max_episode_steps", "control_dt", "physics_dt",
                       "action_clip", "motions", "clips", "prepare_clips", "backend", "device",
                       "threads")

# The tools around the method are experiments.py's commands (python experiments.py COMMAND).
EXPERIMENT_COMMANDS = ("clips", "convert", "bench", "backends", "drives", "show", "play",
                       "figures", "ablation", "leaveout", "robustness", "progress", "bar",
                       "export")


def main(argv: list[str] | None = None) -> int:
    import signal
    signal.signal(signal.SIGINT, signal.default_int_handler)     # (the import-time one: off)
    try:
        return _main(argv)
    except KeyboardInterrupt:    # Ctrl-C outside training (which stops by itself, saved)
        print("interrupted (Ctrl-C); nothing was written", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Interrupted as stop:  # Ctrl-C or SIGTERM while a training was starting
        return interrupted_exit(stop)


def interrupted_exit(stop: Interrupted) -> int:
    """One line for a training interrupted while it started; 128 + the signal's number."""
    import signal
    print(f"interrupted ({stop}) before training began; nothing was written", file=sys.stderr)
    return 128 + signal.Signals[str(stop)]


def _unknown_flag(parser: argparse.ArgumentParser, argv: list[str]) -> str | None:
    """The first --flag the parser does not know (argparse's message would list it with the
    values after it)."""
    known = {option for action in parser._actions for option in action.option_strings}
    return next((a.split("=")[0] for a in argv
                 if a.startswith("--") and a.split("=")[0] not in known), None)


def _lab_command(argv: list[str]) -> str | None:
    """What to type instead when argv asks this file for one of experiments.py's tools."""
    if argv and argv[0] in EXPERIMENT_COMMANDS:
        return f"{argv[0]} is a command of experiments.py: python experiments.py {argv[0]} ..."
    if "--play" in argv or any(a.startswith("--play=") for a in argv):
        return ("watching a policy is experiments.py's: python experiments.py play "
                "CHECKPOINT --motion NAME [--video PATH.gif]")
    return None


def _main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(
        prog="instruction_learning.py", allow_abbrev=False,   # --step is not --steps
        description="Instruction learning for Unitree H1 whole-body motion (Xu et al.).")
    parser.epilog = ("Train: instruction_learning.py --motions all [--steps N] [--run-dir DIR]; "
                     "resume: --resume RUN_DIR; evaluate: --eval CHECKPOINT [--motions ...] "
                     "[--episodes E] [--json PATH]. Every constant of the method is a flag "
                     "(below). The tools (" + ", ".join(EXPERIMENT_COMMANDS) + ") are "
                     "experiments.py's: python experiments.py COMMAND --help.")
    mode = parser.add_argument_group("what to do (default: train)")
    mode.add_argument("--run-dir", metavar="DIR", help="training: where the config, metrics and "
                      "checkpoints go (default: runs/<motions>-<date-time>)")
    mode.add_argument("--resume", metavar="RUN_DIR", help="continue the training run in RUN_DIR "
                      "from its checkpoint (its config is used)")
    mode.add_argument("--eval", metavar="CHECKPOINT", help="evaluate a checkpoint (a .pt file or "
                      "a run folder; 'none' for no policy, u_nn = 0) on --motions, which may "
                      "also be paths of clips")
    mode.add_argument("--episodes", type=int, default=10, help="evaluation episodes per motion")
    mode.add_argument("--json", metavar="PATH", help="evaluation: also write the table as JSON")
    add_config_flags(parser)
    one_line_errors(parser)
    if _lab_command(argv):
        parser.error(_lab_command(argv))
    unknown = _unknown_flag(parser, argv)
    if unknown:
        parser.error(f"unknown option {unknown}")
    args = parser.parse_args(argv)
    if not argv:
        parser.print_help()
        return 0
    try:
        return _learning_command(args, argv, parser)
    except (MotionFileError, CheckpointError, OutputError, BackendError) as error:
        print(f"error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except TrainingError as error:
        print(f"error: {error}", file=sys.stderr)
        return EXIT_TRAINING_FAILED


def exit_with(main) -> None:
    """sys.exit(main()) for a script (this one, experiments.py): once main has ended, argparse's
    SystemExit for --help or a bad flag included, a Ctrl-C is ignored: the interpreter's
    shutdown has nothing left to stop (unhandled, it would die by the signal)."""
    import signal
    try:
        code = main()
    except SystemExit as done:
        code = done.code
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.exit(code)


if __name__ == "__main__":
    exit_with(main)
