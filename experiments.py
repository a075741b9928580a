"""Experiments around instruction learning: everything that is not the method itself.

instruction_learning.py is the method (the environment, Eqs. 1-6, the curriculum, PPO,
training and evaluation); this file holds the tools that study it, each using the method only
through its public functions:
  - robustness (RobustEnv): training with perturbed feedforward, pushes, masses and frictions
    (`train`, the recipe of shipped/starter), and the largest push and the mass and friction
    ranges each motion withstands (`robustness`)
  - watching a policy (play) and a clip (show, render_clip), the paper's Figs. 3, 5, 6
  - the ablation: what instruction learning buys (a k_b sweep, pure RL; not in the paper)
  - leave-out evaluation on motion families never trained on
  - the clips report (how well each clip was retargeted or prepared), a clip's conversion to a
    .clip.npz, the joint-drive check and the benchmark; export of a policy for shipping

Run `python experiments.py --help`. The arrow points one way: this file imports
instruction_learning.py, never the reverse.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
import json
import os
import sys
import tempfile
import time
from pathlib import Path

if __name__ == "__main__":   # Ctrl-C while the libraries below load: one line, no traceback
    import signal
    signal.signal(signal.SIGINT, lambda *_: os._exit(
        print("interrupted (Ctrl-C); nothing was written", file=sys.stderr) or 130))

import mujoco
import numpy as np

from instruction_learning import (  # noqa: F401  (the method's public functions)
    CLIPS_DIR, CheckpointError, Clip, Config, InstructionEnv, JOINT_NAMES, MOTIONS,
    MotionFileError, NUM_JOINTS, OBS_JOINT_POS, OBS_SIZE, OutputError, PAPER_FAMILY,
    PLANTED_TOL, POLICY_KEYS, RESUME_OVERRIDES, SCENE_XML, add_config_flags, anchor_planted_feet,
    EXIT_BAD_INPUT, EXIT_INTERRUPTED, EXIT_TRAINING_FAILED, TrainingError,
    in_interval, BackendError, check_device, exit_code, read_evals, Interrupted, one_line_errors,
    failure_start_weights, interrupted_exit, exit_with,
    EVALUATION_SETTINGS,
    append_jsonl, atomic_path, check_clip_length, check_output, collect_rollout,
    config_from_args, evaluate, save_clip,
    evaluate_clip, find_motion, given_settings, h1_kinematics, load_checkpoint, load_model,
    load_motion, load_motions, load_policy, mean_action, motion_paths, pose_h1, ppo_update,
    prepare_clip, read_jsonl, read_metrics, repair_jsonl, sample_clip, save_checkpoint,
    setting, standing_feet, tracking_trace, train, train_one_update, training_run, use_bf16,
    write_json_atomic,
)


# =============================================================================================
# 1. Robustness (ours, not the paper's): a variant of the environment that perturbs it
# =============================================================================================
# What a stabiliser should withstand, to train it (the recipe of shipped/starter: `python
# experiments.py train ... --ff-yaw-deg 15 --ff-arms-deg 45 --ff-posture-deg 25 --push-impulse
# 5`) and to test it (`robustness`). Training-only: evaluation plays InstructionEnv, where none
# of this exists (a policy is judged on the motion as given).

@dataclass
class RobustConfig(Config):
    """Config with the perturbations of RobustEnv (all off by default)."""
    ff_posture_deg: float = setting(0.0, "[0, 90]", "u_ff stood straighter or more bent by d in "
                                    "[-x, x] deg per episode (POSTURE_DIRECTION)")
    ff_yaw_deg: float = setting(0.0, "[0, 90]", "each hip yaw of u_ff turned by its own y in "
                                "[-x, x] deg per episode (feet turned in or out)")
    ff_arms_deg: float = setting(0.0, "[0, 180]", "a smooth random motion of up to this, deg, "
                                 "added to u_ff of the torso and arms per episode")
    push_impulse: float = setting(0.0, "[0, 1000]", "horizontal push of the pelvis, N s, in a "
                                  "random direction over one control step")
    push_interval: float = setting(2.0, "(0, 3600]", "seconds between two pushes of a copy")
    mass_scale_min: float = setting(1.0, "(0, 10]", "each copy's masses and inertias scaled "
                                    "by U[min, max], drawn at every PPO update")
    mass_scale_max: float = setting(1.0, "(0, 10]", "see mass_scale_min")
    friction_scale_min: float = setting(1.0, "(0, 10]", "each copy's sliding friction scaled "
                                        "by U[min, max], drawn at every PPO update")
    friction_scale_max: float = setting(1.0, "(0, 10]", "see friction_scale_min")

    def __post_init__(self):
        super().__post_init__()
        for name in ("mass_scale", "friction_scale"):
            lo, hi = getattr(self, name + "_min"), getattr(self, name + "_max")
            if not lo <= hi:
                raise ValueError(f"{name}_min/max must satisfy 0 < min <= max, got {lo}, {hi}")


# ff_posture_deg: one degree of "stand more bent" -- knees +1, hip and ankle pitches -1/2 each.
# H1's hip, knee and ankle pitch about parallel axes, so the foot's pitch (their sum plus the
# pelvis's) is unchanged and, with thigh and shank of equal length, the ankle stays under the hip.
POSTURE_DIRECTION = np.array([{"hip_pitch": -0.5, "knee": 1.0, "ankle": -0.5}.get(
    name.removeprefix("left_").removeprefix("right_"), 0.0) for name in JOINT_NAMES])
HIP_YAWS = [JOINT_NAMES.index("left_hip_yaw"), JOINT_NAMES.index("right_hip_yaw")]
# ff_arms_deg: the joints it moves (the upper body: a stance stays balanced) and the frequency
# range of its two sines per joint, Hz (people move their arms at about 0.2-1 Hz in the clips).
UPPER_BODY = np.array([JOINT_NAMES.index(n) for n in JOINT_NAMES
                       if n == "torso" or "shoulder" in n or "elbow" in n])
ARMS_HZ = (0.1, 1.0)


class RobustEnv(InstructionEnv):
    """InstructionEnv with RobustConfig's perturbations: per episode a posture, hip-yaw and
    upper-body offset added to u_ff; pushes of the pelvis; per copy a mass and friction
    scale, drawn again every PPO update (every buffer_size / num_envs steps)."""
    config_class = RobustConfig

    def __init__(self, cfg: RobustConfig, clips=None):
        n = cfg.num_envs       # (before InstructionEnv.__init__, whose last act is a reset)
        self.ff_offset = np.zeros((n, NUM_JOINTS))        # posture and hip yaw offsets, rad
        self.arms_amp = np.zeros((n, NUM_JOINTS))         # ff_arms: amplitude, rad
        self.arms_hz = np.zeros((n, NUM_JOINTS, 2))       # ... and two frequencies, Hz
        self.push_step = np.zeros(n, dtype=np.int64)      # episode step of the next push
        self.random_dynamics = (cfg.mass_scale_min, cfg.mass_scale_max, cfg.friction_scale_min,
                                cfg.friction_scale_max) != (1.0, 1.0, 1.0, 1.0)
        self.mass_scale = self.friction_scale = None
        self.steps_taken = 0
        super().__init__(cfg, clips)

    def sample_dynamics(self) -> None:
        """Each copy's mass and friction scale: masses and inertias scaled together (the same
        shape, another density), the sliding friction of every geom."""
        cfg = self.cfg
        mass = self.rng.uniform(cfg.mass_scale_min, cfg.mass_scale_max, self.n)
        friction = self.rng.uniform(cfg.friction_scale_min, cfg.friction_scale_max, self.n)
        self.batch.expand("body_mass")[:] = mass[:, None] * self.model.body_mass
        self.batch.expand("body_inertia")[:] = mass[:, None, None] * self.model.body_inertia
        self.batch.expand("geom_friction")[:, :, 0] = friction[:, None] * \
            self.model.geom_friction[:, 0]
        self.batch.set_const()          # derived constants (subtree masses, ...) follow
        self.mass_scale, self.friction_scale = mass, friction

    def _reset(self, ids=None) -> None:
        cfg = self.cfg
        if self.random_dynamics and self.mass_scale is None:
            self.sample_dynamics()      # the first draw, before the first episodes
        super()._reset(ids)
        ids = self.all_ids if ids is None else np.asarray(ids)
        if cfg.ff_posture_deg:    # knees d, hips and ankles -d/2: pitches still sum to 0
            d = np.radians(cfg.ff_posture_deg) * self.rng.uniform(-1, 1, len(ids))
            self.ff_offset[ids] = d[:, None] * POSTURE_DIRECTION
        if cfg.ff_yaw_deg:        # the real clips' hip yaws stand 10-20 deg from ours
            self.ff_offset[np.ix_(ids, HIP_YAWS)] = np.radians(cfg.ff_yaw_deg) * \
                self.rng.uniform(-1, 1, (len(ids), 2))
        if cfg.ff_arms_deg:       # up to the amplitude on each upper-body joint
            self.arms_amp[ids] = 0.0
            self.arms_amp[np.ix_(ids, UPPER_BODY)] = np.radians(cfg.ff_arms_deg) * \
                self.rng.uniform(0, 1, (len(ids), len(UPPER_BODY)))
            self.arms_hz[ids] = self.rng.uniform(*ARMS_HZ, (len(ids), NUM_JOINTS, 2))
        if cfg.push_impulse:
            every = max(1, int(round(cfg.push_interval / cfg.control_dt)))
            self.push_step[ids] = cfg.switch_window + self.rng.integers(1, every + 1, len(ids))

    def feedforward(self, k: np.ndarray) -> np.ndarray:
        cfg = self.cfg
        u_ff = super().feedforward(k)
        if cfg.ff_posture_deg or cfg.ff_yaw_deg:
            u_ff = u_ff + self.ff_offset
        if cfg.ff_arms_deg:   # the mean of two sines, 0 at the episode start: no jump there
            t = ((k - self.start_step) * cfg.control_dt)[:, None, None]
            u_ff = u_ff + self.arms_amp * np.sin(2 * np.pi * self.arms_hz * t).mean(-1)
        return u_ff

    def step(self, u_nn: np.ndarray):
        cfg = self.cfg
        per_update = cfg.buffer_size // cfg.num_envs
        ranged = cfg.mass_scale_min < cfg.mass_scale_max or \
            cfg.friction_scale_min < cfg.friction_scale_max
        if ranged and self.steps_taken and self.steps_taken % per_update == 0:
            self.sample_dynamics()      # new masses and frictions for each PPO update after
            # the first (whose are drawn with the first episodes)
        self.steps_taken += 1
        if cfg.push_impulse:  # F = J / control_dt over this step, horizontal
            xfrc, pelvis = self.batch.bind("xfrc_applied"), self.model.body("pelvis").id
            xfrc[:, pelvis, :] = 0.0
            pushed = np.flatnonzero(self.step_count + 1 - self.start_step == self.push_step)
            if len(pushed):
                angle = self.rng.uniform(0, 2 * np.pi, len(pushed))
                force = cfg.push_impulse / cfg.control_dt
                xfrc[pushed, pelvis, 0] = force * np.cos(angle)
                xfrc[pushed, pelvis, 1] = force * np.sin(angle)
                self.push_step[pushed] += max(1, int(round(cfg.push_interval / cfg.control_dt)))
        return super().step(u_nn)


def robust_config(cfg: Config, **change) -> RobustConfig:
    """A Config (a checkpoint's, say) as a RobustConfig, with changes."""
    return RobustConfig(**{**dataclasses.asdict(cfg), **change})


# =============================================================================================
# 2. Watching a policy, the paper's figures, what each motion withstands, export
# =============================================================================================

def export_policy(checkpoint: str | os.PathLike, path: str | os.PathLike) -> None:
    """A checkpoint without the optimiser and random states: what evaluating and playing
    need, a third of the size (the project ships its policy this way)."""
    state = load_checkpoint(checkpoint)
    save_checkpoint(Path(path), {k: state[k] for k in POLICY_KEYS})



def robustness(checkpoint: str | None, motions: str, clips_dir: str, episodes: int,
               pushes: list[float], masses: list[float], frictions: list[float],
               min_completed: float = 0.9, overrides: dict | None = None,
               json_path: str | None = None, log=print) -> dict:
    """What each motion withstands, for a policy and for pure replay (k_b = 0): the largest
    push (N s, every push_interval seconds, random horizontal directions) and the ranges of
    body mass and friction scale (around 1, contiguous) in which at least min_completed of
    `episodes` evaluation episodes play the clip to the end. Returns {motion: {who: row}}."""
    players = {"replay": (None, None, RobustConfig(**{**(overrides or {}), "k_b": 0.0}))}
    if checkpoint is not None:
        agent, norm, cfg = load_policy(checkpoint)
        players = {"policy": (agent, norm, robust_config(cfg, **(overrides or {}))), **players}
    clips = load_motions(dataclasses.replace(players["replay"][2], clips=clips_dir), motions)
    need = int(np.ceil(min_completed * episodes - 1e-9))

    def completes(cfg, clip, agent, norm, **change) -> bool:
        return evaluate_clip(dataclasses.replace(cfg, **change), clip, agent, norm,
                             episodes, env_class=RobustEnv)["completed"] >= need

    def widest(values, ok) -> list:   # the contiguous run of passing values around 1.0
        values = sorted(values)
        passed = [ok(v) for v in values]
        i = int(np.argmin(np.abs(np.array(values) - 1.0)))
        if not passed[i]:
            return [None, None]
        lo = hi = i
        while lo > 0 and passed[lo - 1]:
            lo -= 1
        while hi < len(values) - 1 and passed[hi + 1]:
            hi += 1
        return [values[lo], values[hi]]

    report = {}
    log(f"{'motion':28s} {'who':7s} {'largest push (N s)':>18s} {'mass scale':>12s} "
        f"{'friction scale':>15s}")
    for name, clip in clips.items():
        report[name] = {}
        for who, (agent, norm, cfg) in players.items():
            largest = None     # the largest impulse below the first that fails
            for j in sorted(pushes):
                if not completes(cfg, clip, agent, norm, push_impulse=j):
                    break
                largest = j
            row = {"largest_push_Ns": largest,
                   "mass_scale": widest(masses, lambda v: completes(
                       cfg, clip, agent, norm, mass_scale_min=v, mass_scale_max=v)),
                   "friction_scale": widest(frictions, lambda v: completes(
                       cfg, clip, agent, norm, friction_scale_min=v, friction_scale_max=v))}
            report[name][who] = row
            text = lambda r: "fails" if r[0] is None else f"{r[0]:g}-{r[1]:g}"  # noqa: E731
            log(f"{name:28s} {who:7s} {'fails' if largest is None else f'{largest:g}':>18s} "
                f"{text(row['mass_scale']):>12s} {text(row['friction_scale']):>15s}")
    result = {"checkpoint": checkpoint, "episodes": episodes, "min_completed": min_completed,
              "push_interval_s": players["replay"][2].push_interval, "pushes_Ns": pushes,
              "mass_scales": masses, "friction_scales": frictions, "motions": report}
    if json_path:
        write_json_atomic(json_path, result)
    return result


def play(checkpoint: str, target: str, clips_dir: str, video: str | None, overrides: dict,
         fps: float = 25.0, width: int = 320, height: int = 240, log=print,
         frames_path: str | None = None) -> None:
    """Run the policy on one clip with physics: the MuJoCo viewer where a display exists, or
    a GIF with --video and/or 8 frames as one picture with frames_path (headless,
    MUJOCO_GL=egl)."""
    agent, norm, cfg = load_policy(checkpoint)
    cfg = dataclasses.replace(cfg, **{"threads": 1, **overrides, "num_envs": 1,
                                       "clips": clips_dir})      # one copy, whatever was given
    paths = motion_paths(target, clips_dir)
    if len(paths) != 1:
        raise MotionFileError(f"--motion: {target!r} holds {len(paths)} clips; give one")
    (name, path), = paths.items()
    clip = load_motions(cfg, target)[name]
    env = InstructionEnv(cfg, clip)
    obs = env.reset()
    every = max(1, int(round(1.0 / (fps * cfg.control_dt))))
    frames, viewer, renderer = [], None, None
    data = mujoco.MjData(env.model)       # a copy of copy 0's pose, to draw
    if video is None and frames_path is None:
        from mujoco import viewer as mujoco_viewer   # (a plain `import mujoco.viewer` here
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise CheckpointError("no display for the MuJoCo viewer: give --video PATH.gif "
                                  "to record headless (with MUJOCO_GL=egl)")
        viewer = mujoco_viewer.launch_passive(env.model, data)   # would shadow `mujoco`)
    else:
        renderer = make_renderer(env.model, height, width)
        camera = tracking_camera()
    k = 0
    while True:
        obs, _, term, trunc, info = env.step(mean_action(agent, norm, obs, cfg.action_clip))
        k += 1
        if not (term[0] or trunc[0]):        # (a finished copy has been reset already)
            data.qpos[:] = env.qpos[0]
            mujoco.mj_kinematics(env.model, data)
        if renderer is not None and k % every == 0:
            camera.lookat[:] = [data.qpos[0], data.qpos[1], LOOKAT_HEIGHT]
            renderer.update_scene(data, camera)
            frames.append(renderer.render().copy())
        if viewer is not None:
            viewer.sync()
            time.sleep(cfg.control_dt)
        if term[0] or trunc[0]:
            log(f"{path.name}: {'completed' if trunc[0] else 'terminated'} after {k} steps "
                f"({k * cfg.control_dt:.1f} s)")
            break
    if renderer is not None:
        renderer.close()
        if video:
            write_gif(frames, video, 1.0 / (every * cfg.control_dt))
            log(f"wrote {video}")
        if frames_path:
            import imageio.v3 as iio
            with atomic_path(frames_path, suffix=".png") as tmp:
                iio.imwrite(tmp, contact_sheet(frames, 8, 4))
            log(f"wrote {frames_path}")


def play_beside_replay(checkpoint: str, target: str, clips_dir: str, path: str | os.PathLike,
                       fps: float = 8.0, width: int = 200, height: int = 200,
                       log=print) -> dict:
    """Pure replay (left) and the policy (right) on the same clip from the same start, with
    physics, side by side in one GIF. Both are copies of one environment: the replay copy is
    given u_nn = 0, so its filtered feedback u_fb stays 0 and u_total = u_ff (Eq. 4). A copy
    whose episode ends (Eq. 6) is held at its last pose, dimmed. Returns, per side, the step
    its episode ended at and how ("completed" or "terminated")."""
    agent, norm, cfg = load_policy(checkpoint)
    cfg = dataclasses.replace(cfg, threads=1, num_envs=2, clips=clips_dir, random_start=0.0)
    clips = load_motions(cfg, target)
    if len(clips) != 1:
        raise MotionFileError(f"{target!r} holds {len(clips)} clips; give one")
    env = InstructionEnv(cfg, next(iter(clips.values())))
    obs = env.reset()
    every = max(1, int(round(1.0 / (fps * cfg.control_dt))))
    datas = [mujoco.MjData(env.model) for _ in range(2)]
    for i in range(2):
        datas[i].qpos[:] = env.qpos[i]
        mujoco.mj_kinematics(env.model, datas[i])
    ended: list[tuple[int, str] | None] = [None, None]
    frames, camera, k = [], tracking_camera(), 0
    with make_renderer(env.model, height, width) as renderer:
        while None in ended:
            u_nn = mean_action(agent, norm, obs, cfg.action_clip)
            u_nn[0] = 0.0                                  # copy 0: replay
            obs, _, term, trunc, _ = env.step(u_nn)
            k += 1
            for i in range(2):
                if ended[i] is None and (term[i] or trunc[i]):   # (already reset: keep the
                    ended[i] = (k, "completed" if trunc[i] else "terminated")   # last pose)
                elif ended[i] is None:
                    datas[i].qpos[:] = env.qpos[i]
                    mujoco.mj_kinematics(env.model, datas[i])
            if k % every == 0 or None not in ended:
                tiles = []
                for i in range(2):
                    camera.lookat[:] = [datas[i].qpos[0], datas[i].qpos[1], 0.85]
                    renderer.update_scene(datas[i], camera)
                    tile = renderer.render().copy()
                    tiles.append(tile // 2 if ended[i] else tile)
                frames.append(_label(np.concatenate(tiles, axis=1),
                                     {0: "replay", width: "policy"}))
    write_gif(frames, path, 1.0 / (every * cfg.control_dt))
    result = {side: {"steps": ended[i][0], "outcome": ended[i][1]}
              for i, side in enumerate(("replay", "policy"))}
    log(f"replay {result['replay']['outcome']} after {result['replay']['steps']} steps, "
        f"policy {result['policy']['outcome']} after {result['policy']['steps']}: wrote {path}")
    return result


def pelvis_error_parts(checkpoint: str | None, motions: str, clips_dir: str,
                       replay: bool = False, log=print) -> dict:
    """Where a pelvis position error comes from: one episode per motion from the clip's start
    (mean action; replay, or no checkpoint: pure replay, with the checkpoint's clip settings
    where one is given), its error vectors e = p_b - p_ref split into
    a constant offset (their mean, by axis: x forward, y left, z up, in the world frame) and
    the sway about it (RMS of e minus the offset), plus the mean feedback k_b u_fb (deg) of
    the joints the policy moves most, and how far each foot has moved after the first
    second (a policy that re-places its feet does it then). mean |e| is what --eval reports."""
    agent, norm, cfg = load_policy(checkpoint) if checkpoint else (None, None, Config())
    if replay or agent is None:
        agent, cfg = None, dataclasses.replace(cfg, k_b=0.0)
    cfg = dataclasses.replace(cfg, threads=1, num_envs=1, clips=clips_dir, random_start=0.0)
    results = {}
    for name, clip in load_motions(cfg, motions).items():
        env = InstructionEnv(cfg, clip)
        obs, errors, feedback, ended = env.reset(), [], [], False
        data = mujoco.MjData(env.model)

        feet = [env.model.body(f"{side}_ankle_link").id for side in ("left", "right")]

        def feet_xy():                      # the ankles of the state reached
            data.qpos[:] = env.qpos[0]
            mujoco.mj_kinematics(env.model, data)
            return data.xpos[feet, :2].copy()
        feet_start, feet_moved = feet_xy(), None
        while not ended:
            u_nn = np.zeros((1, NUM_JOINTS)) if agent is None \
                else mean_action(agent, norm, obs, cfg.action_clip)
            obs, _, term, trunc, _ = env.step(u_nn)
            ended = bool(term[0] or trunc[0])
            if not ended:                   # (an ended copy has been reset already)
                errors.append(env.qpos[0, 0:3] - env.reference(env.step_count)[1][0])
                feedback.append(cfg.k_b * env.u_fb[0])
                if len(errors) == round(1.0 / cfg.control_dt):
                    feet_moved = np.linalg.norm(feet_xy() - feet_start, axis=1)
        e, fb = np.array(errors), np.array(feedback)
        offset = e.mean(axis=0)
        biggest = np.argsort(-np.abs(fb.mean(axis=0)))[:3]
        results[name] = {
            "completed": bool(trunc[0]), "steps": len(e) + 1,
            "pos_err_mean": float(np.linalg.norm(e, axis=1).mean()),
            "offset": offset.tolist(), "offset_norm": float(np.linalg.norm(offset)),
            "sway_rms": float(np.sqrt(((e - offset) ** 2).sum(axis=1).mean())),
            "feedback_mean_deg": {JOINT_NAMES[j]: float(fb[:, j].mean()) for j in biggest},
            "feet_moved_1s_m": None if feet_moved is None else feet_moved.tolist()}
        r = results[name]
        log(f"{name:12s} {'completed' if r['completed'] else 'fell':9s} mean |e| "
            f"{r['pos_err_mean']:.3f} m = offset {r['offset_norm']:.3f} m (x {offset[0]:+.3f} "
            f"y {offset[1]:+.3f} z {offset[2]:+.3f}) + sway {r['sway_rms']:.3f} m rms; "
            f"feedback " + ", ".join(f"{j} {v:+.1f}" for j, v in r["feedback_mean_deg"].items())
            + ("" if feet_moved is None else
               f"; feet moved in 1 s: left {feet_moved[0]:.3f}, right {feet_moved[1]:.3f} m"))
    return results


def leg_posture(motions: str, clips_dir: str, log=print) -> dict:
    """How a motion set stands: per clip (prepared as training prepares it), the mean over
    its frames of each leg's hip yaw (toes turned out: left > 0, right < 0), hip roll and
    knee, degrees. A policy sees these angles (Eq. 2) and meets only the postures it trained on."""
    joints = [f"{side}_{j}" for j in ("hip_yaw", "hip_roll", "knee") for side in ("left", "right")]
    rows = {}
    for name, clip in load_motions(Config(clips=clips_dir), motions).items():
        mean = np.degrees(clip.joints.mean(axis=0))
        rows[name] = {j: float(mean[JOINT_NAMES.index(j)]) for j in joints}
        log(f"{name:30s} " + " ".join(f"{j} {v:+5.1f}" for j, v in rows[name].items()))
    return rows


def training_progress(run_dir: str | os.PathLike, every: int = 2_000_000) -> dict:
    """Per motion of a --mix-motions run, from its metrics' `by_motion`: the training episodes
    that ended in each stretch of `every` steps and how many completed. Returns {"ends": the
    stretches' last steps, "motions": {name: [[episodes, completed] per stretch]}}. Training
    episodes carry the run's perturbations and half start late (random_start): a learning
    curve per motion, not an evaluation."""
    if not (Path(run_dir) / "metrics.jsonl").is_file():
        raise FileNotFoundError(f"{run_dir}: no metrics.jsonl there (expected a training run "
                                "folder)")
    rows = [r for r in read_metrics(run_dir) if "by_motion" in r]
    if not rows:
        raise ValueError(f"{run_dir}: its metrics have no per-motion counts (by_motion): "
                          "only runs with --mix-motions true log them")
    stretch = lambda step: (step - 1) // every       # noqa: E731
    count = stretch(rows[-1]["step"]) + 1
    motions: dict[str, list] = {}
    for row in rows:
        k = stretch(row["step"])
        for name, (ended, completed) in row["by_motion"].items():
            per = motions.setdefault(name, [[0, 0] for _ in range(count)])
            per[k][0] += ended
            per[k][1] += completed
    ends = [min((k + 1) * every, rows[-1]["step"]) for k in range(count)]
    return {"ends": ends, "motions": dict(sorted(motions.items()))}


def print_progress(progress: dict, log=print) -> None:
    """The share of each motion's training episodes that completed, per stretch of steps."""
    log(f"{'motion':38s}" + "".join(f"{e / 1e6:>7.1f}M" for e in progress["ends"]))
    for name, per in progress["motions"].items():
        log(f"{name:38s}" + "".join(f"{c / n:>8.0%}" if n else f"{'-':>8s}" for n, c in per))
    log("(share of the training episodes that completed, in the stretch of steps ending there)")


def time_to_bar(run_dirs: list[str], log=print, last: bool = False) -> list[dict]:
    """Per run folder evaluated during training (--eval-every): when it first met the bar
    (step, wall time) and that evaluation per motion (completed, mean errors), or the last
    evaluation where it never did (last=True: the last evaluation of every run, where it
    ended); printed as a Markdown table, one row per run (e.g. per seed) and a column per
    motion. Returns the rows."""
    rows = []
    for run_dir in run_dirs:
        path = Path(run_dir) / "evals.jsonl"
        if not path.is_file():
            raise FileNotFoundError(f"{run_dir}: no evals.jsonl there (expected a run trained "
                                    f"with --eval-every)")
        evals = read_evals(run_dir)       # (rows of another kind, torn or edited: skipped)
        if not evals:
            raise FileNotFoundError(f"{path}: holds no evaluation of a training run yet (the "
                                    f"rows --eval-every writes)")
        try:
            config = json.loads((Path(run_dir) / "config.json").read_text())
        except (OSError, ValueError):
            config = None
        if not isinstance(config, dict):
            raise FileNotFoundError(f"{Path(run_dir) / 'config.json'}: missing or not a "
                                    f"table of settings; the bar a run was judged by is there")
        at_bar = next((e for e in evals if e["at_bar"]), None)
        shown = evals[-1] if last else at_bar or evals[-1]
        rows.append({"run": str(run_dir), "seed": config.get("seed"),
                     "preset": config.get("preset", "paper"), "at_bar": at_bar is not None,
                     "first_at_bar_step": at_bar["step"] if at_bar else None,
                     "bar_pos_err": config.get("bar_pos_err", Config.bar_pos_err),
                     "bar_rot_err_deg": config.get("bar_rot_err_deg", Config.bar_rot_err_deg),
                     "step": shown["step"], "wall_seconds": shown["wall_seconds"],
                     "episodes": shown["episodes"], "motions": shown["motions"]})
    names = list(dict.fromkeys(n for row in rows for n in row["motions"]))   # every run's
    log(f"| run | seed | {'ever ' * last}at the bar | bar (m, deg) | steps | wall time (min) | "
        + " | ".join(names) + " |")
    log("|---|---|---|---|---|---|" + "---|" * len(names))
    for row in rows:
        cells = [_motion_cell(row["motions"].get(n), row["episodes"]) for n in names]
        ever = f"yes, {row['first_at_bar_step']:,}" if last and row["at_bar"] else \
            "yes" if row["at_bar"] else "no" if last else "not yet"
        log(f"| {row['run']} | {row['seed']} | {ever} | {row['bar_pos_err']:g}, "
            f"{row['bar_rot_err_deg']:g} | {row['step']:,} | {row['wall_seconds'] / 60:.1f} | "
            + " | ".join(cells) + " |")
    log("(per motion: completed, mean position and orientation error, " +
        ("at the last evaluation; 'ever at the bar': at the step of the first evaluation "
         "where every motion met it)" if last else
         "at the first evaluation at the bar, else at the last one)"))
    return rows


def _motion_cell(m, episodes: int) -> str:
    """One motion of an evals.jsonl row as `bar` shows it ('-': not evaluated; '?': damaged)."""
    if m is None:
        return "-"
    try:
        return (f"{int(m['completed'])}/{episodes}, {float(m['pos_err_mean']):.3f} m, "
                f"{float(m['rot_err_mean_deg']):.1f} deg")
    except (KeyError, TypeError, ValueError):
        return "?"


def _label(frame: np.ndarray, labels: dict[int, str]) -> np.ndarray:
    """The frame with each text written at the top left of the tile at its x offset."""
    from PIL import Image, ImageDraw
    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    for x, text in labels.items():
        draw.text((x + 6, 4), text, fill=(255, 255, 255))
    return np.asarray(image)


def paper_figures(run_dir: str | os.PathLike, checkpoint: str | os.PathLike | None,
                  out_dir: str | os.PathLike, episodes: int = 5, log=print,
                  motions: str | None = None, clips_dir: str | None = None) -> dict:
    """Figs. 3, 5 and 6 of the paper, drawn with matplotlib into out_dir:
    fig3_cumulative_reward.png: mean episode reward over training, motion switches marked;
    fig5_tracking_error.png: average and max pelvis position and orientation error per task;
    fig6_error_over_time.png: position and orientation error over time, guitar and violin
    (the paper's choice: its smallest and largest error), or for another motion set the
    motions with the smallest and the largest mean position error.
    motions / clips_dir: the motions of Figs. 5 and 6 (default: the run's own; a policy
    trained on a large library is drawn on the paper's seven with motions="all").
    Returns the evaluation used for Fig. 5."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    checkpoint = checkpoint or Path(run_dir) / "checkpoint.pt"

    def save(fig, name):
        with atomic_path(out_dir / (name + ".png"), suffix=".png") as tmp:
            fig.savefig(tmp, dpi=90)
        plt.close(fig)
        log(f"wrote {out_dir / (name + '.png')}")

    agent, norm, cfg = load_policy(checkpoint)
    cfg = dataclasses.replace(cfg, clips=clips_dir or cfg.clips)
    clips = load_motions(cfg, motions)
    names = list(clips)
    rows = [r for r in read_metrics(run_dir)
            if isinstance(r.get("episode_reward"), (int, float))]
    fig, ax = plt.subplots(figsize=(10, 4))
    steps = np.array([r["step"] for r in rows])
    ax.plot(steps / 1e6, [r["episode_reward"] for r in rows], lw=1)
    palette = plt.cm.tab10.colors if len(names) <= 10 else plt.cm.tab20.colors
    colours = {name: palette[i % len(palette)] for i, name in enumerate(names)}
    mixed = all(r.get("motion") not in colours for r in rows)   # --mix-motions: no switches
    for i, r in enumerate(rows):               # a line at each slot, in its motion's colour
        if r.get("motion") in colours and (i == 0 or r["motion"] != rows[i - 1].get("motion")
                                           or r.get("slot") != rows[i - 1].get("slot")):
            ax.axvline(r["step"] / 1e6, color=colours[r["motion"]], lw=0.8, alpha=0.8)
    ax.set_xlabel("environment steps (millions)")
    ax.set_ylabel("mean episode reward")
    if mixed:
        ax.set_title("Fig. 3: cumulative reward during training (motions mixed in every "
                     "update: no switches)")
    else:
        for name, colour in colours.items():
            ax.plot([], [], color=colour, label=name)
        ax.set_title("Fig. 3: cumulative reward during training (lines: motion switches)")
        ax.legend(fontsize=7, ncol=min(len(names), 7), loc="lower right")
    fig.tight_layout()
    save(fig, "fig3_cumulative_reward")

    evaluation = {name: evaluate_clip(cfg, clip, agent, norm, episodes)
                  for name, clip in clips.items()}
    fig, axes = plt.subplots(1, 2, figsize=(max(11, 0.6 * len(names)), 4))
    x = np.arange(len(names))
    for ax, key, unit in ((axes[0], "pos_err", "m"), (axes[1], "rot_err", "deg")):
        suffix = "" if unit == "m" else "_deg"
        ax.bar(x - 0.2, [evaluation[n][f"{key}_mean{suffix}"] for n in names], 0.4,
               label="average error")
        ax.bar(x + 0.2, [evaluation[n][f"{key}_max{suffix}"] for n in names], 0.4,
               label="max error")
        ax.set_xticks(x, names, rotation=30, fontsize=8)
        ax.set_ylabel(f"pelvis {'position' if unit == 'm' else 'orientation'} error ({unit})")
        ax.legend(fontsize=8)
    fig.suptitle(f"Fig. 5: motion tracking error ({episodes} episodes per task, mean action)")
    fig.tight_layout()
    save(fig, "fig5_tracking_error")

    fig, axes = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    by_error = sorted(names, key=lambda n: evaluation[n]["pos_err_mean"])
    shown = ("guitar", "violin") if {"guitar", "violin"} <= set(names) else \
        tuple(dict.fromkeys([by_error[0], by_error[-1]]))
    for name in shown:
        trace = tracking_trace(cfg, clips[name], agent, norm)
        axes[0].plot(trace["time"], trace["pos_err"], label=name)
        axes[1].plot(trace["time"], trace["rot_err_deg"], label=name)
    axes[0].set_ylabel("position error (m)")
    axes[1].set_ylabel("rotation error (deg)")
    axes[1].set_xlabel("time (s)")
    axes[0].legend()
    fig.suptitle("Fig. 6: tracking error over time")
    fig.tight_layout()
    save(fig, "fig6_error_over_time")
    state = load_checkpoint(checkpoint)
    if state.get("sampling") and any(sum(f) for f in state["sampling"]["failures"]):
        start_distribution_figure(state, out_dir / "start_distribution.png", log)
    return evaluation


def start_distribution(state: dict) -> dict[str, np.ndarray]:
    """A --failure-sampling run's checkpoint: per motion, the probability of each second of
    the clip as the start of a random-start episode, as the run draws it now (1 - share
    uniform over the frames, share by il.failure_start_weights of its averaged failures)."""
    share = state["config"].get("failure_sampling", 0.0)
    out = {}
    for name, failures in zip(state["sampling"]["motions"], state["sampling"]["failures"]):
        failures = np.array(failures, dtype=float)
        uniform = np.full(len(failures), 1.0 / len(failures))
        weights = failure_start_weights(failures)
        out[name] = uniform if weights is None else (1 - share) * uniform + share * weights
    return out


def start_distribution_figure(state: dict, path: str | os.PathLike, log=print) -> None:
    """The drawn start distribution over each clip (bars, per second) and where the training
    episodes fail (dots): the curriculum adapting to the policy (issue 35)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    drawn = start_distribution(state)
    failing = [n for n, f in zip(state["sampling"]["motions"], state["sampling"]["failures"])
               if sum(f)] or list(drawn)
    shown = failing[:8]
    fig, axes = plt.subplots(len(shown), 1, figsize=(8, 1.6 * len(shown) + 0.6), squeeze=False)
    for ax, name in zip(axes[:, 0], shown):
        i = state["sampling"]["motions"].index(name)
        p = drawn[name]
        ax.bar(np.arange(len(p)), p, width=0.9, align="edge", label="start drawn")
        f = np.array(state["sampling"]["failures"][i])
        if f.max() > 0:
            ax.plot(np.arange(len(f)) + 0.5, f / f.max() * p.max(), "o", color="C3",
                    label="failures (scaled)")
        ax.set_ylabel(name, fontsize=8)
    axes[-1, 0].set_xlabel("second of the clip")
    axes[0, 0].legend(fontsize=7, loc="upper right")
    fig.suptitle(f"Random starts at step {state['step']:,}: where the training episodes fail")
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)
    log(f"wrote {path}")


# =============================================================================================
# 3. What instruction learning buys: the ablation (not in the paper)
# =============================================================================================
# The paper says the feedforward "significantly" speeds up training but never trains without
# it. Here every variant trains on one motion with the same seed and step budget and is
# evaluated every `eval_every` steps (10 mean-action episodes, evaluate_clip):
#   kb0:   k_b = 0, pure replay of the feedforward. The policy's output is multiplied by 0, so
#          training cannot change it: evaluated once, drawn as a flat line.
#   kb10, kb30 (the paper), kb60: instruction learning with that k_b (degrees).
#   no_ff: no feedforward, u_total = k_b u_fb: the policy outputs the whole joint target, with
#          k_b the largest |u_ff| of the clip rounded up to 10 degrees (so it can reach every
#          pose of the motion), the clip phase observed (else nothing tells it where in the
#          motion it is) and a DeepMimic-style joint term in the reward (else nothing asks for
#          the motion): r = 1 - k_r angle - k_p |dp| + w_j exp(-k_j sum_i (theta_i - u_ff,i)^2).
# Criterion: at least 9 of 10 evaluation episodes complete the clip with a mean pelvis
# position error under 0.1 m.

@dataclass
class AblationConfig(Config):
    """Config with the settings of the ablation's variants (not the paper's method)."""
    feedforward: bool = setting(True, "", "add u_ff in Eq. (4); false: u_total = k_b u_fb, "
                                "the policy outputs the whole joint target (pure RL)")
    joint_reward_weight: float = setting(0.0, "[0, inf)", "w_j of a DeepMimic-style term added "
                                         "to Eq. (5): w_j exp(-k_j sum_i (theta_i - u_ff,i)^2)")
    joint_reward_scale: float = setting(2.0, "[0, inf)", "k_j of that term, per rad^2 "
                                        "(DeepMimic: 2)")
    observe_phase: bool = setting(False, "", "append the clip phase k / K in [0, 1] to the "
                                  "observation (47 values)")

    @property
    def obs_size(self) -> int:
        return super().obs_size + int(self.observe_phase)


class AblationEnv(InstructionEnv):
    """InstructionEnv with the variants' three changes, each off by default: no feedforward
    in Eq. (4) (u_ff = 0, so u_total = k_b u_fb), a joint-
    tracking term in the reward, and the clip phase k / K in the observation. (Evaluation
    still measures the joints against the clip's angles, env.reference.)"""
    config_class = AblationConfig

    def feedforward(self, k: np.ndarray) -> np.ndarray:
        u_ff = super().feedforward(k)
        return u_ff if self.cfg.feedforward else np.zeros_like(u_ff)

    def observation(self) -> np.ndarray:
        return self._with_phase(super().observation())

    def _with_phase(self, obs: np.ndarray) -> np.ndarray:
        if not self.cfg.observe_phase:
            return obs
        return np.hstack([obs, (self.step_count / self.episode_steps)[:, None]])

    def step(self, u_nn: np.ndarray):
        cfg = self.cfg
        k_next = self.step_count + 1
        phase = k_next / self.episode_steps             # the episodes' phases before any reset
        u_ff = self.reference(k_next)[0]                # the motion's joint angles, always
        obs, rew, term, trunc, info = super().step(u_nn)
        if cfg.joint_reward_weight:   # Eq. (5) with w_j exp(-k_j |theta - u_ff|^2) in r_body
            theta = info["final_obs"][:, OBS_JOINT_POS]
            r_body = -cfg.k_r * info["angle_deg"] - cfg.k_p * info["pos_err"] + \
                cfg.joint_reward_weight * np.exp(-cfg.joint_reward_scale *
                                                 np.sum((theta - u_ff) ** 2, axis=1))
            rew = 1.0 + np.where(info["in_window"], 0.0, r_body)
            rew[info["fault"]] = 0.0
        if cfg.observe_phase:
            info["final_obs"] = np.hstack([info["final_obs"], phase[:, None]])
            obs = self._with_phase(obs)
        return obs, rew, term, trunc, info


ABLATION_VARIANTS = ("kb0", "kb10", "kb30", "kb60", "no_ff")
ABLATION_LABELS = {"kb0": "k_b = 0 (replay)", "kb10": "k_b = 10", "kb30": "k_b = 30 (paper)",
                   "kb60": "k_b = 60", "no_ff": "no feedforward (pure RL)"}


def ablation_config(base: Config, variant: str, motion: str, clip: Clip, seed: int,
                    steps: int) -> AblationConfig:
    """The training config of one ablation run."""
    if not isinstance(base, AblationConfig):
        base = AblationConfig(**dataclasses.asdict(base))
    cfg = dataclasses.replace(base, motions=motion, seed=seed, steps=steps)
    if variant == "no_ff":
        k_b = float(np.ceil(np.degrees(np.abs(clip.joints)).max() / 10.0) * 10.0)
        return dataclasses.replace(cfg, feedforward=False, k_b=k_b, observe_phase=True,
                                   joint_reward_weight=base.joint_reward_weight or 1.0)
    if variant not in ABLATION_VARIANTS:
        raise ValueError(f"unknown ablation variant {variant!r}; expected one of "
                         f"{', '.join(ABLATION_VARIANTS)}")
    return dataclasses.replace(cfg, k_b=float(variant[2:]))


def config_differences(state: dict, cfg) -> dict:
    """The settings in which a checkpoint's run differs from cfg, {name: (then, now)}, leaving
    out those a run may change on the way (threads, checkpoints, the planned curriculum)."""
    ignore = ("threads", "torch_threads", "checkpoint_every", "curriculum")  # (torch_threads: old)
    return {k: (v, getattr(cfg, k)) for k, v in state["config"].items()
            if k not in ignore and hasattr(cfg, k) and v != getattr(cfg, k)}


def ablation_run(cfg: Config, clip: Clip, run_dir: Path, eval_every: int, episodes: int = 10,
                 log=print) -> bool:
    """Train one variant (resuming if run_dir holds a checkpoint) and evaluate it every
    eval_every steps into run_dir/evals.jsonl. Returns whether the run is complete (False:
    training was interrupted by Ctrl-C or SIGTERM)."""
    evals_path = run_dir / "evals.jsonl"
    resume = (run_dir / "checkpoint.pt").is_file()
    if resume:
        state = load_checkpoint(run_dir, True, AblationConfig)
        # a folder left by another experiment (another budget, say) is not resumed as this one
        differ = config_differences(state, cfg)
        if differ:
            raise CheckpointError(f"{run_dir}: holds a run with another config (checkpoint vs "
                                  f"now: {differ}); delete it or use another --run-dir")
        # evaluations after the checkpoint are of a policy about to be retrained
        repair_jsonl(evals_path, int(state["step"]), log)
    done = read_jsonl(evals_path)

    def evaluate_now(step: int, agent=None, norm=None) -> None:
        last = done[-1]["step"] if done else None
        if not (last is None or step >= last + eval_every or (step >= cfg.steps and step != last)):
            return
        result = evaluate_clip(dataclasses.replace(cfg, random_start=0.0), clip, agent,
                               norm, episodes, env_class=AblationEnv)
        row = {"step": step, **{k: result[k] for k in (
            "completed", "episodes", "mean_length", "clip_steps", "pos_err_mean",
            "rot_err_mean_deg", "joint_dev_mean_deg")}}
        done.append(row)
        append_jsonl(evals_path, row)

    if cfg.k_b == 0:            # replay: nothing to learn, evaluate once
        if not done:
            run_dir.mkdir(parents=True, exist_ok=True)
            write_json_atomic(run_dir / "config.json", dataclasses.asdict(cfg))
            evaluate_now(0, None, None)
        return True

    def finished() -> bool:
        return (run_dir / "metrics.jsonl").is_file() and \
            (read_metrics(run_dir) or [{"step": 0}])[-1]["step"] >= cfg.steps
    if not finished():       # train's loop, evaluating before the first update and after each
        tagged = lambda msg: log(f"  [{run_dir.parent.parent.name}/{run_dir.parent.name}/"  # noqa
                                 f"{run_dir.name}] {msg}")
        with training_run(cfg, run_dir, resume, tagged, env_class=AblationEnv) as run:
            evaluate_now(run.step, run.agent, run.norm)
            while run.step < cfg.steps and not run.stop:
                train_one_update(run, tagged)
                evaluate_now(run.step, run.agent, run.norm)
    return finished()


ABLATION_EVAL_EVERY = 100_000     # steps between two evaluations of a variant (--eval-every)


def steps_to_criterion(evals: list[dict], completed: int = 9, pos_err: float = 0.1):
    """The first evaluated step meeting the criterion, or None."""
    for row in evals:
        if row["completed"] >= completed and row["pos_err_mean"] < pos_err:
            return row["step"]
    return None


def ablation(base: Config, variants: list[str], seeds: list[int], steps: int,
             eval_every: int, run_dir: str | os.PathLike, log=print) -> dict:
    """Train every motion of base.motions x variant x seed into
    run_dir/<motion>/<variant>/seed<k>/, then write run_dir/ablation.json (the table) and
    run_dir/ablation.png (the learning curves). Interrupted? Run it again: finished runs are
    kept, unfinished ones resume from their checkpoints."""
    run_dir = Path(run_dir)
    paths = motion_paths(base.motions, base.clips)
    clips = load_motions(base)
    for motion in clips:
        spec = motion if motion in MOTIONS else str(paths[motion])   # what each run trains on
        for variant in variants:
            for seed in seeds:
                cfg = ablation_config(base, variant, spec, clips[motion], seed, steps)
                folder = run_dir / motion / variant / f"seed{seed}"
                log(f"ablation: {motion} {variant} seed {seed} ({steps:,} steps)")
                if not ablation_run(cfg, clips[motion], folder, eval_every, log=log):
                    log("ablation interrupted: run the same command again to resume")
                    return ablation_report(run_dir, log=log)
    return ablation_report(run_dir, log=log)


def ablation_report(run_dir: str | os.PathLike, completed: int = 9, pos_err: float = 0.1,
                    out_dir: str | os.PathLike | None = None, log=print) -> dict:
    """The table and the figure of whatever runs run_dir holds, written to out_dir (default
    run_dir) as ablation.json and ablation.png."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    run_dir = Path(run_dir)
    table = {}
    for folder in sorted(run_dir.glob("*/*/seed*")):
        evals = read_jsonl(folder / "evals.jsonl")
        if not evals:
            continue
        cfg = json.loads((folder / "config.json").read_text())
        motion, variant, seed = folder.parent.parent.name, folder.parent.name, folder.name
        metrics = read_metrics(folder) if (folder / "metrics.jsonl").is_file() else []
        table.setdefault(motion, {}).setdefault(variant, {})[seed] = {
            "k_b": cfg["k_b"], "feedforward": cfg["feedforward"],
            "joint_reward_weight": cfg["joint_reward_weight"], "budget": cfg["steps"],
            "trained_steps": metrics[-1]["step"] if metrics else 0,
            "steps_to_criterion": steps_to_criterion(evals, completed, pos_err),
            "final": evals[-1], "evals": evals,
            "train_curve": [(m["step"], m["episode_length"]) for m in metrics]}
    if not table:
        raise FileNotFoundError(f"{run_dir}: no ablation runs (expected "
                                f"<motion>/<variant>/seed<k>/evals.jsonl)")
    log(f"criterion: >= {completed}/10 episodes complete with mean pelvis error < {pos_err} m")
    log(f"{'motion':8s} {'variant':26s} {'k_b':>5s} {'seeds':>5s} {'steps to criterion':>28s} "
        f"{'final: done, pos err (m), joint dev (deg)':>42s}")
    for motion, variants in table.items():
        for variant in sorted(variants, key=ABLATION_VARIANTS.index):
            runs = variants[variant]
            hits = [r["steps_to_criterion"] for r in runs.values()]
            budget = max(r["budget"] for r in runs.values())
            hit_text = ", ".join("never" if h is None else f"{h:,}" for h in hits)
            final = ", ".join(f"{r['final']['completed']}/10 {r['final']['pos_err_mean']:.3f} "
                              f"{r['final']['joint_dev_mean_deg']:.1f}" for r in runs.values())
            k_b = next(iter(runs.values()))["k_b"]
            short = [r["trained_steps"] for r in runs.values()
                     if variant != "kb0" and r["trained_steps"] < r["budget"]]
            log(f"{motion:8s} {ABLATION_LABELS[variant]:26s} {k_b:5.0f} {len(runs):5d} "
                f"{hit_text:>28s} {final:>42s}" + (
                    "   (replay: nothing to train)" if variant == "kb0" else
                    f"   (never: not within {budget:,})" if None in hits else "")
                + (f"   UNFINISHED: {', '.join(f'{n:,}' for n in short)} steps so far"
                   if short else ""))

    # Learning curves: one column per motion; training episode length (with exploration
    # noise), evaluation episodes completed, evaluation pelvis error, evaluation joint
    # deviation from the reference (the criterion does not look at the joints: a robot that
    # stands still near the reference pelvis would pass it). Mean over seeds, each seed faint.
    motions = list(table)
    metrics = ((1, "completed"), (2, "pos_err_mean"), (3, "joint_dev_mean_deg"))
    fig, axes = plt.subplots(4, len(motions), figsize=(5.5 * len(motions), 11), squeeze=False,
                             sharex="col")
    colours = dict(zip(ABLATION_VARIANTS, ("0.5", "tab:orange", "tab:blue", "tab:green",
                                           "tab:red")))
    for col, motion in enumerate(motions):
        budget = max(r["budget"] for v in table[motion].values() for r in v.values())
        for variant in sorted(table[motion], key=ABLATION_VARIANTS.index):
            runs, c = table[motion][variant], colours[variant]
            label = ABLATION_LABELS[variant]
            if variant == "kb0":     # evaluated once: the replay does not change
                e = next(iter(runs.values()))["final"]
                for row, key in metrics:
                    axes[row, col].axhline(e[key], color=c, ls="--", label=label)
                axes[0, col].axhline(e["mean_length"], color=c, ls="--", label=label)
                continue
            for r in runs.values():
                x = [s for s, _ in r["train_curve"]]
                axes[0, col].plot(x, [n for _, n in r["train_curve"]], color=c, alpha=0.3, lw=0.8)
                s = [e["step"] for e in r["evals"]]
                for row, key in metrics:
                    axes[row, col].plot(s, [e[key] for e in r["evals"]], color=c, alpha=0.3,
                                        lw=0.8)
            # the mean over seeds, at the evaluation steps all seeds share
            common = sorted(set.intersection(*[{e["step"] for e in r["evals"]}
                                               for r in runs.values()]))
            for row, key in metrics:
                mean = [np.mean([next(e[key] for e in r["evals"] if e["step"] == s)
                                 for r in runs.values()]) for s in common]
                axes[row, col].plot(common, mean, color=c, marker="o", ms=3,
                                    label=f"{label} ({len(runs)} seed{'s' * (len(runs) > 1)})")
            steps_ = sorted(set.intersection(*[{s for s, _ in r["train_curve"]}
                                               for r in runs.values()]))
            curves = [dict(r["train_curve"]) for r in runs.values()]
            axes[0, col].plot(steps_, [np.mean([cv[s] or 0 for cv in curves]) for s in steps_],
                              color=c, label=label)
        clip_steps = next(iter(next(iter(table[motion].values())).values()))["final"]["clip_steps"]
        axes[0, col].axhline(clip_steps, color="k", lw=0.5)
        axes[0, col].set_title(f"{motion} (budget {budget:,} steps)")
        axes[0, col].set_ylabel("training episode length (steps)")
        axes[1, col].set_ylabel("evaluation: episodes completed (of 10)")
        axes[1, col].axhline(completed, color="k", lw=0.5, ls=":")
        axes[1, col].set_ylim(-0.3, 10.3)
        axes[2, col].set_ylabel("evaluation: mean pelvis error (m)")
        axes[2, col].axhline(pos_err, color="k", lw=0.5, ls=":")
        axes[2, col].set_ylim(0, 0.3)
        axes[3, col].set_ylabel("evaluation: mean |joint - u_ff| (deg)")
        axes[3, col].set_ylim(bottom=0)
        axes[3, col].set_xlabel("environment steps")
        axes[1, col].legend(fontsize=7)
    fig.suptitle("Instruction learning against pure RL and a k_b sweep (same seeds and budget)")
    fig.tight_layout()
    out_dir = Path(out_dir or run_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with atomic_path(out_dir / "ablation.png", suffix=".png") as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)
    summary = {m: {v: {s: {k: r[k] for k in ("k_b", "feedforward", "joint_reward_weight",
                                              "budget", "trained_steps", "steps_to_criterion",
                                              "final")}
                       for s, r in runs.items()} for v, runs in vs.items()}
               for m, vs in table.items()}
    summary["criterion"] = {"completed_of_10": completed, "pos_err_mean_below_m": pos_err}
    write_json_atomic(out_dir / "ablation.json", summary)
    log(f"wrote {out_dir / 'ablation.json'} and {out_dir / 'ablation.png'}")
    return summary


# --- leave-out evaluation: does one policy stabilise motions it never trained on?
# The feedforward carries the motion and the observation holds no reference, so the policy
# could be a general stabiliser. Test it as a k-fold over motion families: train on every
# family but one, then play the held-out family (and any extra clips, e.g. the real ones)
# with the policy and with pure replay. Folds are families, not random motions, so the test
# motions are really new (no near-copy of them was trained on).

def motion_family(name: str, path: Path) -> str:
    """What kind of motion a clip is: the paper's seven by name (swing, instrument, wave) or by
    their file names (the real clips' "guitar_right15_poses"), a library clip by the 'Family:
    X.' of its note (clips/library.toml), any other clip is a family of its own (its name)."""
    if name in PAPER_FAMILY:
        return PAPER_FAMILY[name]
    for short, prefix in MOTIONS.items():
        if name.startswith(prefix):
            return PAPER_FAMILY[short]
    if path.is_file() and path.suffix == ".npz" and not path.name.endswith(".clip.npz"):
        with np.load(path, allow_pickle=False) as npz:
            note = str(npz["stand_in_note"]) if "stand_in_note" in npz.files else ""
        if "Family: " in note:
            return note.split("Family: ", 1)[1].split(".", 1)[0]
    return name


def motion_families(motions: str, clips_dir: str | os.PathLike) -> dict[str, list[str]]:
    """{family: its motions} of a motion set, in order of first appearance."""
    families: dict[str, list[str]] = {}
    for name, path in motion_paths(motions, clips_dir).items():
        families.setdefault(motion_family(name, path), []).append(name)
    return families


def family_folds(motions: str, clips_dir: str | os.PathLike) -> list[list[str]]:
    """One leave-out fold per motion family of a motion set, in order of first appearance."""
    return list(motion_families(motions, clips_dir).values())


def expand_folds(folds: list[list[str]], motions: str,
                 clips_dir: str | os.PathLike) -> list[list[str]]:
    """Folds given by motion names or family names (a family stands for all its motions in
    the set): "reach,twist;bend,squat" -> two folds of the library's motions."""
    families = motion_families(motions, clips_dir)
    return [[m for entry in fold for m in families.get(entry, [entry])] for fold in folds]


def leave_out(base: Config, folds: list[list[str]], run_dir: str | os.PathLike,
              also: str = "", episodes: int = 10, log=print) -> dict | None:
    """Train one run per fold on base.motions minus that fold (run_dir/fold<k>/, resumable:
    finished runs are kept, unfinished ones resume), then evaluate its policy and pure replay
    on the fold's motions and on `also` (a motion set never trained on). Writes and returns
    run_dir/leaveout.json; None if training was interrupted (run the command again)."""
    run_dir = Path(run_dir)
    paths = motion_paths(base.motions, base.clips)
    unknown = sorted({m for fold in folds for m in fold} - set(paths))
    if unknown:
        raise MotionFileError(f"--folds: {unknown} are not among the motions {list(paths)}")
    spec = lambda names: ",".join(n if n in MOTIONS else str(paths[n]) for n in names)  # noqa
    report = {"motions": list(paths), "also": also, "episodes": episodes, "folds": []}
    for k, fold in enumerate(folds, start=1):
        folder = run_dir / f"fold{k}"
        cfg = dataclasses.replace(base, motions=spec([n for n in paths if n not in fold]),
                                  curriculum="")
        log(f"leave-out fold {k}/{len(folds)}: held out {', '.join(fold)}; "
            f"training on {len(paths) - len(fold)} motions ({cfg.steps:,} steps)")
        resume = (folder / "checkpoint.pt").is_file()
        if resume:      # a fold run trained with other settings is not this fold's (ablation too)
            state = load_checkpoint(folder)
            differ = config_differences(state, cfg)
            if differ:
                raise CheckpointError(f"{folder}: holds a run with other settings (checkpoint "
                                      f"vs now: {differ}); delete it or give another --run-dir")
        done = resume and state["step"] >= cfg.steps
        if not done:
            last = train(cfg, folder, resume=resume, log=lambda m: log(f"  [fold{k}] {m}"),
                         env_class=RobustEnv)
            if last.get("step", 0) < cfg.steps:
                log("leave-out interrupted: run the same command again to resume")
                return None
        tests = spec(fold) + ("," + also if also else "")
        policy = evaluate(str(folder / "checkpoint.pt"), tests, base.clips, episodes, {},
                          log=lambda m: None)
        replay = evaluate(None, tests, base.clips, episodes,
                          {"k_b": 0.0, "prepare_clips": base.prepare_clips},
                          log=lambda m: None)
        rows = {name: {who: {key: r["motions"][name][key] for key in (
            "completed", "episodes", "pos_err_mean", "rot_err_mean_deg")}
            for who, r in (("policy", policy), ("replay", replay))}
            for name in policy["motions"]}
        report["folds"].append({"held_out": fold, "run": str(folder), "results": rows})
    log(f"{'fold':5s} {'motion':28s} {'policy done':>11s} {'pos err':>8s} "
        f"{'replay done':>11s} {'pos err':>8s}")
    totals = {"policy": 0, "replay": 0}
    for k, fold in enumerate(report["folds"], start=1):
        for name, row in fold["results"].items():
            p, r = row["policy"], row["replay"]
            log(f"{k:<5d} {name:28s} {p['completed']:>6d}/{p['episodes']:<4d} "
                f"{p['pos_err_mean']:8.3f} {r['completed']:>6d}/{r['episodes']:<4d} "
                f"{r['pos_err_mean']:8.3f}")
            for who in totals:
                totals[who] += row[who]["completed"]
    report["completed_total"] = totals
    log(f"completed in all: policy {totals['policy']}, replay {totals['replay']}")
    # By family: the held-out motions, and (apart) the `also` set, once per fold's policy.
    where = {**paths, **(motion_paths(also, base.clips) if also else {})}
    families: dict[str, dict] = {}
    for fold in report["folds"]:
        for name, row in fold["results"].items():
            key = motion_family(name, where[name]) + ("" if name in fold["held_out"]
                                                     else " (also)")
            entry = families.setdefault(key, {"episodes": 0, "policy": 0, "replay": 0})
            entry["episodes"] += row["policy"]["episodes"]
            for who in ("policy", "replay"):
                entry[who] += row[who]["completed"]
    report["families"] = families
    log(f"{'family':24s} {'episodes':>8s} {'policy done':>11s} {'replay done':>11s}")
    for key, entry in families.items():
        log(f"{key:24s} {entry['episodes']:8d} {entry['policy']:11d} {entry['replay']:11d}")
    write_json_atomic(run_dir / "leaveout.json", report)
    log(f"wrote {run_dir / 'leaveout.json'}")
    return report


# =============================================================================================
# 4. The clips report, the joint-drive check, the benchmark, and seeing a clip
# =============================================================================================

def one_foot_support(clip: Clip, model: mujoco.MjModel,
                     planted_tol: float = PLANTED_TOL) -> tuple[float, float]:
    """Where a clip stands on one foot (standing_feet), how far beside that foot's centre
    line its centre of mass is, sideways. H1 has no ankle roll, and its foot touches the
    floor on the centre line at the heel and on a toe bar 8.8 cm wide (h1/h1.xml), so
    sideways it can carry the weight only within about 2 cm of that line: a clip that asks
    for more falls sideways whatever the joints do, unless the policy moves the weight.
    Returns the share of frames on one foot and the largest sideways offset (m)."""
    _, lowest = h1_kinematics(clip.joints, clip.pelvis_pos, clip.pelvis_quat, model)
    planted = standing_feet(lowest, planted_tol)
    one = np.flatnonzero(planted.sum(axis=1) == 1)
    data = mujoco.MjData(model)
    feet = [(model.body(f"{side}_ankle_link").id, model.site(f"{side}_foot").id)
            for side in ("left", "right")]
    beside = 0.0
    for t in one:
        pose_h1(model, data, clip.pelvis_pos[t], clip.pelvis_quat[t], clip.joints[t], com=True)
        body, site = feet[int(np.argmax(planted[t]))]
        sideways = data.xmat[body].reshape(3, 3)[:, 1]            # the foot's y axis
        beside = max(beside, abs((data.subtree_com[1] - data.site_xpos[site])[:2]
                                 @ sideways[:2]) / max(np.hypot(*sideways[:2]), 1e-9))
    return len(one) / max(len(clip.time), 1), float(beside)


def clips_report(motions: str, clips_dir: str | os.PathLike = CLIPS_DIR,
                 planted_tol: float = PLANTED_TOL, json_path: str | None = None) -> dict:
    """`clips`: each motion's clip as training plays it, and how good it is (a row per motion):
    AMASS files, the retargeting's report; imported H1 clips, where their soles are and what
    prepare_clip moves; both, how much they stand on one foot (one_foot_support)."""
    model = load_model()
    paths = motion_paths(motions, clips_dir)
    report = {}
    print(f"{'motion':11s} {'clip':34s} {'frames':>6s} {'s':>5s} {'keypoint err (m)':>16s} "
          f"{'clamped':>8s} {'foot slide (m)':>14s} {'balance shift (m)':>17s} "
          f"{'one foot':>8s} {'CoM beside it':>13s}")
    for name, path in paths.items():
        clip, rep = load_motion(path, model)
        row = {"path": str(path), "frames": len(clip.time), "seconds": clip.duration}
        notes, played = "", clip                     # played: as the environment plays it
        if rep is not None:
            row.update(dataclasses.asdict(rep))
            columns = f"{rep.mean_keypoint_error:16.3f} {rep.clamped_fraction:8.1%} " \
                f"{rep.foot_slide:14.3f} {rep.balance_shift_max:17.3f}"
        else:     # an imported H1 clip: where its soles are, what prepare_clip moves
            _, lowest = h1_kinematics(clip.joints, clip.pelvis_pos, clip.pelvis_quat, model)
            row["lower_sole_min"], row["lower_sole_max"] = (
                float(f(lowest.min(axis=1))) for f in (np.min, np.max))
            _, row["feet_turn_deg"], row["feet_slide_m"] = anchor_planted_feet(
                clip, standing_feet(lowest, planted_tol), model)
            played, row["balance_shift_max"] = prepare_clip(clip, model, planted_tol)
            for key, c in (("", played), ("_data", clip)):     # the largest step per frame
                row["pelvis_step_max" + key] = float(np.linalg.norm(
                    np.diff(c.pelvis_pos, axis=0), axis=1).max())
                row["joint_step_max" + key] = float(np.abs(np.diff(c.joints, axis=0)).max())
            columns = f"{'(H1 clip)':>16s} {'':8s} {row['feet_slide_m']:14.3f} " \
                f"{row['balance_shift_max']:17.3f}"
            notes = f"  lower sole {100 * row['lower_sole_min']:+.1f} to " \
                f"{100 * row['lower_sole_max']:+.1f} cm, standing feet turn " \
                f"{row['feet_turn_deg']:.0f} deg; largest step per frame prepared (data): " \
                f"pelvis {100 * row['pelvis_step_max']:.1f} " \
                f"({100 * row['pelvis_step_max_data']:.1f}) cm, joint " \
                f"{row['joint_step_max']:.2f} ({row['joint_step_max_data']:.2f}) rad"
        row["one_foot_share"], row["one_foot_com_beside_max"] = one_foot_support(
            played, model, planted_tol)
        report[name] = row
        print(f"{name:11s} {path.name:34s} {len(clip.time):6d} {clip.duration:5.1f} "
              f"{columns} {row['one_foot_share']:8.0%} "
              f"{100 * row['one_foot_com_beside_max']:10.1f} cm{notes}")
    print("keypoint err: mean distance between H1's and the (scaled) human's knees, ankles, "
          "elbows and hands, relative to the middle of the hips; H1 clips: how far and "
          "how much the standing feet slide and turn on the floor, the pelvis shift of "
          "prepare_clip, the height of the lower sole above the floor, and the largest "
          "pelvis and joint step from one frame to the next, prepared and in the data; "
          "one foot: the share of frames on one foot, and how far beside that foot's "
          "centre line the centre of mass is there, sideways, at most (H1's foot carries "
          "it within ~2 cm: one_foot_support)")
    if json_path:
        write_json_atomic(json_path, report)
    return report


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


def bench(cfg: Config, steps: int = 1000, json_path: str | None = None,
          train_updates: int = 3) -> dict:
    """Throughput, in control steps per second summed over the copies.

    env: InstructionEnv.step with random actions (Eqs. 3-6, physics, resets).
    physics: the same model and substeps, mujoco.batch.Batch.step only (what the environment
        uses), replaying exactly the states the environment stepped from, so both do the same
        physics work (random actions make the robots flail and fall: more contacts than
        standing). ratio = env / physics: the share of time that is physics.
    For comparison, the other two ways to step many copies replay the same states: a Python
    loop of mj_step over one MjData per copy (one thread), and mujoco.rollout's thread pool
    (backend batch only: with --backend warp, physics is MuJoCo Warp on --device)."""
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
        env.batch = recorder = _RecordingBatch(batch)
        env_steps()
        env.batch, recorded = batch, recorder.states
        phys.append(n * k / _seconds(physics, recorded))
    phys, envs = np.array(phys[1:]), np.array(envs[1:])
    results = {"physics_steps_per_s": float(np.median(phys)),
               "env_steps_per_s": float(np.median(envs)),
               "ratio": float(np.median(envs / phys)),
               "num_envs": n, "substeps": sub, "physics_dt": cfg.physics_dt,
               "threads": nthread, "control_steps_per_round": k, "rounds": rounds}
    del env, batch
    if cfg.backend == "warp":
        results.update(backend="warp", device=cfg.device)
    else:
        results.update(_cpu_comparisons(cfg, model, recorded, k))


    # The training loop: a real training run for a few PPO updates (the first one, which
    # pays for warming up, is left out), its time split into physics, the rest of the
    # environment step, policy inference and the PPO update.
    if train_updates > 0:
        clock = {"physics": 0.0, "env": 0.0, "collect": 0.0, "update": 0.0}
        per_update = cfg.buffer_size // cfg.num_envs * cfg.num_envs
        tcfg = dataclasses.replace(cfg, steps=(train_updates + 1) * per_update,
                                   checkpoint_every=10**12)
        with tempfile.TemporaryDirectory() as tmp, \
                training_run(tcfg, Path(tmp) / "run", log=lambda *a: None) as run:
            run.env.batch = _TimedBatch(run.env.batch, clock)      # physics, timed around
            run.env.step = _timed(run.env.step, clock, "env")       # the environment's step
            for i in range(train_updates + 1):
                if i == 1:           # the first update pays for warming up: left out
                    clock.update(physics=0.0, env=0.0, collect=0.0, update=0.0)
                    first, tic = run.step, time.perf_counter()
                rollout = _timed(collect_rollout, clock, "collect")(run)
                _timed(ppo_update, clock, "update")(run, rollout)
            samples, wall = run.step - first, time.perf_counter() - tic
        results.update({
            "train_updates": train_updates, "train_samples": samples,
            "train_steps_per_s": samples / wall,
            "seconds_physics": clock["physics"],
            "seconds_env_other": clock["env"] - clock["physics"],
            "seconds_policy": clock["collect"] - clock["env"],
            "seconds_update": clock["update"],
            "projected_12M_hours": 12e6 / (samples / wall) / 3600,
            "train_to_physics_ratio": samples / wall / results["physics_steps_per_s"]})
        results.update(training_bounds(cfg, results["physics_steps_per_s"]))
        # how close the loop comes to doing nothing but the two costs it cannot avoid
        results["bounds_to_loop_ratio"] = (results["bound_physics_12M_hours"] +
                                           results["bound_update_12M_hours"]) / \
            results["projected_12M_hours"]

    warp = cfg.backend == "warp"
    print(f"H1 benchmark: {n} copies, {sub} physics substeps of {cfg.physics_dt} s per "
          f"{cfg.control_dt} s control step, " +
          (f"MuJoCo Warp on {cfg.device}" if warp else f"{nthread} threads") +
          f", random actions, median of {rounds} rounds of {k} control steps")
    print(f"  physics only ({'WarpBatch' if warp else 'Batch'}.step)"
          f"{' ' * (7 - 4 * warp)}{results['physics_steps_per_s']:10.0f} control steps/s")
    print(f"  environment (Eqs. 2-6, resets)  {results['env_steps_per_s']:10.0f} control steps/s")
    print(f"  ratio env / physics             {results['ratio']:10.2f}")
    if not warp:
        print(f"  for comparison, the same physics stepped by a Python loop of mj_step (1 "
              f"thread): {results['mj_step_loop_1thread_steps_per_s']:.0f}; by mujoco.rollout "
              f"({nthread} threads): {results['rollout_steps_per_s']:.0f} control steps/s")
    if train_updates > 0:
        r = results
        print(f"  training loop ({r['train_updates']} PPO updates, {r['train_samples']} samples): "
              f"{r['train_steps_per_s']:.0f} steps/s; of its time physics "
              f"{r['seconds_physics']:.1f} s, rest of the env step {r['seconds_env_other']:.1f} s, "
              f"policy and the rest of the rollout {r['seconds_policy']:.1f} s, PPO update "
              f"{r['seconds_update']:.1f} s; "
              f"projected 12 M steps: {r['projected_12M_hours']:.2f} h")
        print(f"  training / physics throughput {r['train_to_physics_ratio']:.2f}; lower bounds "
              f"on 12 M steps: physics alone {r['bound_physics_12M_hours']:.2f} h, the PPO "
              f"update's arithmetic ({r['update_mflop_per_sample']:.2f} MFLOP per sample and "
              f"epoch, {r['precision']} products at {r['matmul_gflop_per_s']:.0f} GFLOP/s) "
              f"{r['bound_update_12M_hours']:.2f} h; the loop runs at "
              f"{r['bounds_to_loop_ratio']:.2f} of their sum")
    if json_path:
        write_json_atomic(json_path, results)
        print(f"  written to {json_path}")
    return results


def _cpu_comparisons(cfg: Config, model, recorded: list, k: int) -> dict:
    """The recorded states stepped the two other ways on the CPU: a Python loop of mj_step
    (one thread) and mujoco.rollout's thread pool."""
    from mujoco import rollout
    n, sub, nthread = cfg.num_envs, cfg.substeps, cfg.threads or os.cpu_count()
    integration, full = mujoco.mjtState.mjSTATE_INTEGRATION, mujoco.mjtState.mjSTATE_FULLPHYSICS
    datas = [mujoco.MjData(model) for _ in range(max(n, nthread))]
    results = {}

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
    return results


def backend_differences(cfg: Config, clip: Clip, steps: int = 50, checkpoint: str | None = None,
                        other: str = "warp") -> dict:
    """Play `clip` `steps` control steps on the batch backend and on `other` (the device of
    cfg.device), each with its own copies from the same start: pure replay (checkpoint None,
    k_b as given) or a policy acting on each backend's own observations (a closed loop). The
    largest difference of qpos, qvel, the observation, the pelvis errors of Eqs. (5)-(6) and
    the reward over all copies and steps, and how many steps the terminations disagreed on."""
    agent = norm = None
    if checkpoint:
        agent, norm, pcfg = load_policy(checkpoint)
        cfg = dataclasses.replace(pcfg, num_envs=cfg.num_envs, threads=cfg.threads,
                                  device=cfg.device)
    envs = [InstructionEnv(dataclasses.replace(cfg, backend=b), clip) for b in ("batch", other)]
    obs = [e.reset() for e in envs]
    act = (lambda o: np.zeros((len(o), NUM_JOINTS))) if agent is None else \
        (lambda o: mean_action(agent, norm, o, cfg.action_clip))
    worst = dict.fromkeys(("qpos", "qvel", "obs", "pos_err", "angle_deg", "reward"), 0.0)
    disagree = 0
    for _ in range(steps):
        (b, w) = [e.step(act(o)) for e, o in zip(envs, obs)]
        obs = [b[0], w[0]]
        for name, x, y in (("qpos", envs[0].qpos, envs[1].qpos),
                           ("qvel", envs[0].qvel, envs[1].qvel), ("obs", b[0], w[0]),
                           ("pos_err", b[4]["pos_err"], w[4]["pos_err"]),
                           ("angle_deg", b[4]["angle_deg"], w[4]["angle_deg"]),
                           ("reward", b[1], w[1])):
            worst[name] = max(worst[name], float(np.abs(x - y).max()))
        disagree += int((b[2] != w[2]).any())
    return {**worst, "termination_disagreements": disagree, "steps": steps,
            "copies": cfg.num_envs, "motion": clip.name, "policy": checkpoint or "replay"}


def _timed(fn, clock: dict, key: str):
    """fn, adding the seconds each call takes to clock[key]."""
    def timed(*args, **kwargs):
        tic = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            clock[key] += time.perf_counter() - tic
    return timed


class _TimedBatch:
    """A Batch whose step() adds its seconds to clock["physics"]."""

    def __init__(self, batch, clock: dict):
        self.batch, self.step = batch, _timed(batch.step, clock, "physics")

    def __getattr__(self, name):
        return getattr(self.batch, name)


class _RecordingBatch:
    """A Batch that keeps a copy of the state before every step: the benchmark replays them."""

    def __init__(self, batch):
        self.batch, self.states = batch, []

    def __getattr__(self, name):
        return getattr(self.batch, name)

    def step(self, **kwargs):
        self.states.append(self.batch.state.copy())
        self.batch.step(**kwargs)


def training_bounds(cfg: Config, physics_steps_per_s: float) -> dict:
    """Two lower bounds on the wall time of 12 M training steps: physics alone, and the PPO
    update's arithmetic, cfg.epochs passes of forward + backward through both networks over
    the samples the update uses (whole minibatches: the remainder of a rollout is left out)
    at the best rate this machine multiplies a 2048 x 512 by a 512 x 512 matrix (in the
    actor's precision; the best of 5 rounds, as a @ b and as nn.Linear's x @ W^T, so that a
    slow round does not loosen the bound). Forward: 2 in out FLOP per layer and sample;
    backward: twice that (weight and input gradients), less the first layer's input
    gradient, which nothing needs."""
    import torch
    bf16 = use_bf16(cfg)
    flop = 0.0
    for sizes in ([cfg.obs_size, 512, 512, 512, NUM_JOINTS], [cfg.obs_size, 128, 128, 1]):
        forward = sum(2 * a * b for a, b in zip(sizes[:-1], sizes[1:]))
        flop += 3 * forward - 2 * sizes[0] * sizes[1]
    per_update = cfg.buffer_size // cfg.num_envs * cfg.num_envs
    used = per_update // cfg.minibatch_size * cfg.minibatch_size / per_update
    torch.set_num_threads(cfg.threads or os.cpu_count())
    dtype = torch.bfloat16 if bf16 else torch.float32
    a, b = torch.randn(cfg.minibatch_size, 512, dtype=dtype), torch.randn(512, 512, dtype=dtype)
    reps, seconds = 100, []
    for product in (lambda: a @ b, lambda: a @ b.t()) * 5:
        product()
        seconds.append(_seconds(lambda: [product() for _ in range(reps)]))
    rate = 2 * cfg.minibatch_size * 512 * 512 * reps / min(seconds)
    bounds = {"precision": "bf16" if bf16 else "fp32", "matmul_gflop_per_s": rate / 1e9,
              "update_mflop_per_sample": flop / 1e6, "update_samples_used": used,
              "bound_physics_12M_hours": 12e6 / physics_steps_per_s / 3600,
              "bound_update_12M_hours": 12e6 * used * cfg.epochs * flop / rate / 3600}
    return bounds


def _seconds(fn, *args) -> float:
    start = time.perf_counter()
    fn(*args)
    return time.perf_counter() - start


# The camera that follows the robot: distance (m) and elevation (deg), and the height (m) of
# the point it looks at, above the pelvis's place on the floor.
CAMERA_DISTANCE, CAMERA_ELEVATION, LOOKAT_HEIGHT = 2.8, -10.0, 0.85


def tracking_camera(azimuth: float = 150.0) -> mujoco.MjvCamera:
    """A free camera CAMERA_DISTANCE from the robot, slightly above; set its lookat each frame."""
    camera = mujoco.MjvCamera()
    camera.distance, camera.azimuth, camera.elevation = CAMERA_DISTANCE, azimuth, CAMERA_ELEVATION
    return camera


def make_renderer(model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
    """An offscreen renderer, or one clear error where OpenGL is missing."""
    most = (model.vis.global_.offwidth, model.vis.global_.offheight)
    if width > most[0] or height > most[1]:     # (mujoco would blame the framebuffer)
        raise OutputError(f"cannot render {width} x {height} pixels: the model's offscreen "
                          f"framebuffer is {most[0]} x {most[1]} (--width, --height at most "
                          f"that)")
    try:
        return mujoco.Renderer(model, height, width)
    except Exception as error:   # mujoco.FatalError, or an ImportError from the GL backend
        raise OutputError(f"cannot render: no OpenGL context ({str(error)[:120]}); on a "
                          f"machine without a display set MUJOCO_GL=egl (or osmesa)") from None


def render_clip(clip: Clip, path: str | os.PathLike | None = None, fps: float = 25.0,
                width: int = 320, height: int = 240, seconds: float | None = None,
                azimuth: float = 150.0) -> list[np.ndarray]:
    """Play a clip kinematically on H1 (no physics: each frame is posed from the clip) and
    return the rendered frames; with a path ending .gif, also write them as an animated GIF.
    Headless rendering needs MUJOCO_GL=egl (or osmesa)."""
    model = load_model()
    data = mujoco.MjData(model)
    duration = clip.duration if seconds is None else min(seconds, clip.duration)
    times = np.arange(0.0, duration + 1e-9, 1.0 / fps)
    joints, pos, quat = sample_clip(clip, times)
    camera = tracking_camera(azimuth)
    frames = []
    with make_renderer(model, height, width) as renderer:
        for k in range(len(times)):
            pose_h1(model, data, pos[k], quat[k], joints[k])
            camera.lookat[:] = [pos[k, 0], pos[k, 1], LOOKAT_HEIGHT]
            renderer.update_scene(data, camera)
            frames.append(renderer.render().copy())
    if path is not None:
        write_gif(frames, path, fps)
    return frames


def write_gif(frames: list[np.ndarray], path: str | os.PathLike, fps: float,
              colors: int = 64) -> None:
    """An animated GIF with one palette of `colors` for all frames and no dithering: the
    dither noise of per-frame palettes makes rendered scenes 2-3x larger."""
    from PIL import Image         # (Pillow comes with matplotlib and imageio)
    path = Path(path)
    if path.suffix.lower() != ".gif":
        raise ValueError(f"{path}: videos are written as GIF; give a path ending in .gif")
    rgb = [np.ascontiguousarray(f[..., :3]) for f in frames]
    sample = np.concatenate(rgb[::max(1, len(rgb) // 8)], axis=0)   # ~8 frames make the palette
    palette = Image.fromarray(sample).quantize(colors=colors, dither=Image.Dither.NONE)
    images = [Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE) for f in rgb]
    with atomic_path(path, suffix=".gif") as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                       duration=round(1000.0 / fps), loop=0)


def contact_sheet(frames: list[np.ndarray], count: int = 6, columns: int = 3) -> np.ndarray:
    """`count` evenly spaced frames in a grid of `columns`, as one image."""
    picks = np.linspace(0, len(frames) - 1, count).round().astype(int)
    tiles = [frames[i] for i in picks] + [np.zeros_like(frames[0])] * (-count % columns)
    rows = [np.concatenate(tiles[r:r + columns], axis=1) for r in range(0, len(tiles), columns)]
    return np.concatenate(rows, axis=0)


def plot_joints(clip: Clip, path: str | os.PathLike) -> None:
    """The 19 joint trajectories of a clip (degrees), one panel per body part, with H1's
    joint limits dashed."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    model = load_model()
    groups = {"left leg": range(0, 5), "right leg": range(5, 10), "torso": range(10, 11),
              "left arm": range(11, 15), "right arm": range(15, 19)}
    fig, axes = plt.subplots(len(groups), 1, figsize=(9, 11), sharex=True)
    for ax, (title, idx) in zip(axes, groups.items()):
        for i in idx:
            line, = ax.plot(clip.time, np.degrees(clip.joints[:, i]), label=JOINT_NAMES[i])
            for limit in model.jnt_range[i + 1]:
                ax.axhline(np.degrees(limit), color=line.get_color(), ls=":", lw=0.8)
        ax.set_title(title, fontsize=9)
        ax.set_ylabel("deg")
        ax.legend(fontsize=7, loc="upper right", ncol=2)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(f"{clip.name}: H1 joint angles (dotted: joint limits)")
    fig.tight_layout()
    with atomic_path(path, suffix=Path(path).suffix) as tmp:
        fig.savefig(tmp, dpi=80)
    plt.close(fig)



# =============================================================================================
# Command line: python experiments.py COMMAND
# =============================================================================================

def _check_number(parser: argparse.ArgumentParser, flag: str, value, interval: str) -> None:
    """A numeric option: finite and in its interval ("(0, 1000]"), or one line and exit 2."""
    if value is not None and not (np.isfinite(value) and in_interval(value, interval)):
        parser.error(f"{flag} must be a finite number in {interval}, got {value}")


ROBUST_RANGES = {f.name: f.metadata["range"] for f in dataclasses.fields(RobustConfig)
                 if "range" in f.metadata}


def _train_command(args: argparse.Namespace, argv: list[str],
                   parser: argparse.ArgumentParser) -> int:
    """Training with the robustness variant (RobustEnv): as `python instruction_learning.py`
    trains, with RobustConfig's perturbations as flags."""
    given = given_settings(argv, RobustConfig)
    overrides = {k: getattr(args, k) for k in given}
    if args.resume:
        other = sorted(given - set(RESUME_OVERRIDES)) + (["run_dir"] if args.run_dir else [])
        if other:
            parser.error(f"--resume continues the run with its own config; only "
                         f"{', '.join('--' + k.replace('_', '-') for k in RESUME_OVERRIDES)} "
                         f"may be given with it, not "
                         f"{', '.join('--' + k.replace('_', '-') for k in other)}")
        return exit_code(train(RobustConfig(), args.resume, resume=True,
                                resume_overrides=overrides, env_class=RobustEnv))
    try:
        cfg = config_from_args(args, RobustConfig, argv)
    except ValueError as error:
        parser.error(str(error))
    motion_paths(cfg.motions, cfg.clips)       # a clear error before training
    if cfg.init_from:
        load_checkpoint(cfg.init_from)
    run_dir = args.run_dir or str(Path("runs") / ("robust-" + time.strftime("%Y%m%d-%H%M%S")))
    print(f"training {cfg.motions} with the robustness variant for {cfg.steps:,} steps; "
          f"run folder {run_dir}")
    return exit_code(train(cfg, run_dir, env_class=RobustEnv))


def _convert_command(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    """An AMASS file or an H2O folder as a .clip.npz (retargeted, or read, once)."""
    if not args.output.endswith(".clip.npz"):
        parser.error(f"the output must end in .clip.npz, got {args.output}")
    check_output(args.output, "output", inputs=[args.input])
    clip, rep = load_motion(args.input, load_model())
    check_clip_length(clip, Config.control_dt, args.input)
    save_clip(clip, args.output, source=str(args.input))
    print(f"wrote {args.output}: {len(clip.time)} frames, {clip.duration:.2f} s")
    if rep is not None:
        print(f"retargeting: mean keypoint error {rep.mean_keypoint_error:.3f} m, "
              f"{rep.clamped_fraction:.1%} of joint values clamped, stance-foot slide "
              f"{rep.foot_slide:.3f} m")
    return 0


def _run(args: argparse.Namespace, argv: list[str], parser: argparse.ArgumentParser) -> int:
    for flag, interval in (("fps", "(0, 1000]"), ("width", "[16, inf)"),
                           ("height", "[16, inf)"), ("seconds", "(0, inf)"),
                           ("azimuth", "[-360, 360]"), ("frequency", "(0, 25]"),
                           ("amplitude", "(0, 3.2]"), ("episodes", "[1, inf)"),
                           ("push_interval", "(0, 3600]"), ("every", "[1, inf)"),
                           ("control_steps", "[10, inf)"), ("train_updates", "[0, inf)"),
                           ("min_completed", "(0, 1]")):
        _check_number(parser, "--" + flag.replace("_", "-"), getattr(args, flag, None),
                      interval)
    if args.command == "clips":
        _check_number(parser, "--planted-tol", args.planted_tol, "(0, 1]")
        if args.json:
            check_output(args.json, "--json")
        clips_report(args.motions, args.clips, args.planted_tol, args.json)
        return 0
    if args.command == "convert":
        return _convert_command(args, parser)
    if args.command == "show":
        if not (args.video or args.frames or args.plot):
            parser.error("nothing to do: give --video PATH.gif, --frames PATH.png or "
                         "--plot PATH.png")
        framebuffer = load_model().vis.global_        # the largest picture it can render
        _check_number(parser, "--width", args.width, f"[16, {framebuffer.offwidth}]")
        _check_number(parser, "--height", args.height, f"[16, {framebuffer.offheight}]")
        for option in ("video", "frames", "plot"):
            target = getattr(args, option)
            wanted = ".gif" if option == "video" else ".png"
            if target and not target.lower().endswith(wanted):
                parser.error(f"--{option} must end in {wanted}, got {target}")
            if target:
                check_output(target, "--" + option)
        path = find_motion(args.motion, args.clips) if args.motion in MOTIONS else Path(args.motion)
        clip, _ = load_motion(path)
        print(f"{path}: {len(clip.time)} frames, {clip.duration:.2f} s")
        if args.plot:
            plot_joints(clip, args.plot)
            print(f"wrote {args.plot}")
        if args.video or args.frames:
            start = time.perf_counter()
            frames = render_clip(clip, args.video, args.fps, args.width, args.height,
                                 args.seconds, args.azimuth)
            print(f"rendered {len(frames)} frames in {time.perf_counter() - start:.1f} s")
            if args.video:
                print(f"wrote {args.video}")
            if args.frames:
                import imageio.v3 as iio
                with atomic_path(args.frames, suffix=".png") as tmp:
                    iio.imwrite(tmp, contact_sheet(frames, 8, 4))
                print(f"wrote {args.frames}")
        return 0
    if args.command == "progress":
        if args.every < 1:
            parser.error(f"--every must be positive, got {args.every}")
        try:                              # (bad input, not a place it cannot write)
            progress = training_progress(args.run_dir, args.every)
        except (FileNotFoundError, ValueError) as error:
            parser.error(str(error))
        print_progress(progress)
        return 0
    if args.command == "bar":
        if args.json:
            check_output(args.json, "--json")
        try:                              # (bad input, not a place it cannot write)
            rows = time_to_bar(args.run_dirs, last=args.last)
        except (FileNotFoundError, json.JSONDecodeError, KeyError) as error:
            parser.error(f"{error}")
        if args.json:
            write_json_atomic(args.json, rows)
        return 0
    if args.command == "export":
        check_output(args.output, "output", inputs=[args.checkpoint])
        export_policy(args.checkpoint, args.output)
        print(f"wrote {args.output}")
        return 0
    if args.command == "robustness":
        try:
            values = {k: [float(x) for x in getattr(args, k).split(",")]
                      for k in ("pushes", "masses", "frictions")}
        except ValueError:
            parser.error("--pushes, --masses, --frictions: expected comma-separated numbers")
        if args.episodes < 1 or not 0 < args.min_completed <= 1:
            parser.error("--episodes must be >= 1 and --min-completed in (0, 1]")
        # each value as the Config setting it becomes (push_impulse, mass_scale_*, ...) allows
        ranges = {k: ROBUST_RANGES[name] for k, name in (
            ("pushes", "push_impulse"), ("masses", "mass_scale_max"),
            ("frictions", "friction_scale_max"))}
        if not all(np.isfinite(v) and in_interval(v, ranges[k])
                   for k, vs in values.items() for v in vs):
            parser.error(f"--pushes must be finite numbers in {ranges['pushes']} N s, --masses "
                         f"and --frictions finite scales in {ranges['masses']}")
        if args.json:
            check_output(args.json, "--json")
        motion_paths(args.motions, args.clips)
        checkpoint = None if args.checkpoint.lower() == "none" else args.checkpoint
        robustness(checkpoint, args.motions, args.clips, args.episodes, values["pushes"],
                   values["masses"], values["frictions"], args.min_completed,
                   {"push_interval": args.push_interval}, args.json)
        return 0
    if args.command == "figures":
        if not (Path(args.run) / "metrics.jsonl").is_file():
            parser.error(f"{args.run}: not a training run folder (no metrics.jsonl)")
        if Path(args.out).exists() and not Path(args.out).is_dir():
            parser.error(f"--out {args.out}: is a file; expected a folder for the figures")
        for name in ("fig3_cumulative_reward", "fig5_tracking_error", "fig6_error_over_time"):
            check_output(Path(args.out) / (name + ".png"), "--out")
        paper_figures(args.run, args.checkpoint, args.out, args.episodes,
                      motions=args.motions, clips_dir=args.clips)
        return 0
    if args.command == "play":
        unused = sorted(given_settings(argv) - set(EVALUATION_SETTINGS))
        if unused:
            parser.error(f"play plays a policy as it was trained; "
                         f"{', '.join('--' + k.replace('_', '-') for k in unused)}: settings of "
                         f"training, which it does not use")
        overrides = {k: getattr(args, k) for k in given_settings(argv) - {"motions", "clips"}}
        try:
            Config(**overrides)
        except ValueError as error:
            parser.error(str(error))
        for option, wanted in (("video", ".gif"), ("frames", ".png")):
            target = getattr(args, option)
            if target and not target.lower().endswith(wanted):
                parser.error(f"--{option} must end in {wanted}, got {target}")
            if target:
                check_output(target, "--" + option)
        play(args.checkpoint, args.motion, args.clips, args.video, overrides, fps=args.fps,
             frames_path=args.frames)
        return 0
    if args.command == "train":
        return _train_command(args, argv, parser)
    try:
        cfg = config_from_args(args, {"ablation": AblationConfig, "leaveout": RobustConfig}.get(
            args.command, Config), argv)
    except ValueError as error:
        parser.error(str(error))
    if args.command == "leaveout":
        folds = [[m.strip() for m in fold.split(",") if m.strip()]
                 for fold in args.folds.split(";") if fold.strip()]
        if not folds or args.episodes < 1:
            parser.error("--folds needs at least one family and --episodes must be >= 1")
        try:
            if args.folds.strip() == "families":
                folds = family_folds(cfg.motions, cfg.clips)
                print("folds by family: " + "; ".join(",".join(f) for f in folds))
            else:
                folds = expand_folds(folds, cfg.motions, cfg.clips)
            leave_out(cfg, folds, args.run_dir, args.also, args.episodes)
        except (MotionFileError, CheckpointError, OutputError) as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
        return 0
    if args.command == "ablation":
        variants = [v.strip() for v in args.variants.split(",") if v.strip()]
        unknown = [v for v in variants if v not in ABLATION_VARIANTS]
        if unknown or not variants:
            parser.error(f"--variants: unknown {unknown or variants}; expected a comma-separated "
                         f"subset of {', '.join(ABLATION_VARIANTS)}")
        try:
            seeds = [int(x) for x in args.seeds.split(",")]
        except ValueError:
            parser.error(f"--seeds: expected comma-separated integers, got {args.seeds!r}")
        # the ablation evaluates its own way (10 episodes, evals.jsonl per variant) every
        # --eval-every steps, 100,000 unless given
        if "eval_every" not in given_settings(argv):
            cfg = dataclasses.replace(cfg, eval_every=ABLATION_EVAL_EVERY)
        if cfg.eval_every < 1:
            parser.error(f"--eval-every must be positive, got {cfg.eval_every}")
        try:
            if args.report_only:
                ablation_report(args.run_dir)
            else:
                ablation(cfg, variants, seeds, cfg.steps, cfg.eval_every, args.run_dir)
        except (FileNotFoundError, MotionFileError, CheckpointError, OutputError) as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
    elif args.command == "bench":
        if args.control_steps < 10:
            parser.error(f"--control-steps must be at least 10, got {args.control_steps}")
        check_device(cfg)             # (a BackendError is one line: main)
        if args.json:
            try:
                check_output(args.json, "--json")
            except OutputError as error:
                print(f"error: {error}", file=sys.stderr)
                return 2
        bench(cfg, steps=args.control_steps, json_path=args.json,
              train_updates=args.train_updates)
    elif args.command == "backends":
        check_device(dataclasses.replace(cfg, backend="warp"))
        if args.json:
            check_output(args.json, "--json")
        clips = load_motions(cfg)     # names, paths and folders, as for training
        print(f"batch against warp ({cfg.device}), {args.seconds:g} s of each motion, "
              f"{cfg.num_envs} copies; largest differences over copies and steps:")
        print(f"{'motion':<14}{'policy':<22}{'qpos':>9}{'qvel':>9}{'obs':>9}{'pos err m':>11}"
              f"{'rot err deg':>12}{'reward':>9}  terminations")
        rows = []
        for motion, clip in clips.items():
            for policy in (None, args.policy) if args.policy else (None,):
                r = backend_differences(cfg, clip, int(round(args.seconds / cfg.control_dt)),
                                        policy)
                rows.append(r)
                differ = r["termination_disagreements"]
                print(f"{motion:<14}{Path(r['policy']).name if policy else 'replay':<22}"
                      f"{r['qpos']:9.1e}{r['qvel']:9.1e}{r['obs']:9.1e}{r['pos_err']:11.1e}"
                      f"{r['angle_deg']:12.2e}{r['reward']:9.1e}  "
                      f"{f'differ on {differ} steps' if differ else 'alike'}")
        if args.json:
            write_json_atomic(args.json, rows)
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

    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="experiments.py", allow_abbrev=False,
        description="Experiments around instruction learning: the clips report, clip "
                    "conversion, the benchmark, "
                    "the drive check, kinematic playback, watching a policy, the paper's "
                    "figures, the ablation, leave-out and robustness evaluation, export.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    p = sub.add_parser("clips", allow_abbrev=False,
                       help="find the motion clips, retarget them to H1 and report "
                       "the retargeting's quality")
    p.add_argument("--clips", default=str(CLIPS_DIR), metavar="DIR",
                   help="folder of clips: AMASS .npz files, H2O folders or .clip.npz "
                        "(default: the project's clips/)")
    p.add_argument("--motions", default="all", help="as for training: 'all', motion names "
                   "(" + ", ".join(MOTIONS) + "), clip paths and folders, comma-separated")
    p.add_argument("--planted-tol", type=float, default=PLANTED_TOL,
                   help="H1 clips: prepare_clip's planted-foot tolerance (m)")
    p.add_argument("--json", metavar="PATH", help="also write the report as JSON to PATH")

    p = sub.add_parser("convert", allow_abbrev=False,
                       help="convert an AMASS file or an H2O folder into the "
                       "project's clip format (.clip.npz, H1 joint angles and pelvis pose)")
    p.add_argument("input", help="AMASS *_poses.npz / *_stageii.npz, or an H2O clip folder")
    p.add_argument("output", help="output path, ending in .clip.npz")

    p = sub.add_parser("bench", allow_abbrev=False,
                       help="physics and environment throughput")
    p.add_argument("--control-steps", type=int, default=1000,
                   help="control steps to time per case")
    p.add_argument("--train-updates", type=int, default=3,
                   help="PPO updates of a real training run to time (0: skip)")
    p.add_argument("--json", metavar="PATH", help="also write the figures as JSON to PATH")
    add_config_flags(p)

    p = sub.add_parser("backends", allow_abbrev=False,
                       help="step --motions on the batch and the warp backend from the same "
                       "start and print the largest differences (needs mujoco-warp)")
    p.add_argument("--seconds", type=float, default=1.0, help="seconds of each motion")
    p.add_argument("--policy", metavar="CHECKPOINT", help="also play this policy in closed "
                   "loop on both (default: replay only)")
    p.add_argument("--json", metavar="PATH", help="also write the rows as JSON to PATH")
    add_config_flags(p)

    p = sub.add_parser("drives", allow_abbrev=False,
                       help="measure how well the joint servos track a moving target")
    p.add_argument("--frequency", type=float, default=1.0, help="sine frequency, Hz")
    p.add_argument("--amplitude", type=float, default=0.5, help="sine amplitude, rad")
    add_config_flags(p)

    p = sub.add_parser("show", allow_abbrev=False,
                       help="play a clip kinematically on H1 (no physics): GIF video, "
                       "frames and a plot of the 19 joint angles")
    p.add_argument("motion", help="a motion name (" + ", ".join(MOTIONS) + ") or the path of "
                   "an AMASS .npz, an H2O folder or a .clip.npz")
    p.add_argument("--clips", default=str(CLIPS_DIR), metavar="DIR",
                   help="where motion names are looked up (default: clips/)")
    p.add_argument("--video", metavar="PATH.gif", help="write an animated GIF")
    p.add_argument("--frames", metavar="PATH.png", help="write 8 evenly spaced frames as one image")
    p.add_argument("--plot", metavar="PATH.png", help="plot the 19 joint trajectories")
    p.add_argument("--seconds", type=float, default=None, help="only the first SECONDS")
    p.add_argument("--fps", type=float, default=20.0, help="video frame rate")
    p.add_argument("--width", type=int, default=320, help="video width in pixels")
    p.add_argument("--height", type=int, default=240, help="video height in pixels")
    p.add_argument("--azimuth", type=float, default=150.0, help="camera azimuth, degrees")

    p = sub.add_parser("play", allow_abbrev=False,
                       help="run a checkpoint on a motion with "
                       "physics, in the viewer or into --video")
    p.add_argument("checkpoint", help="a checkpoint .pt or a run folder")
    p.add_argument("--motion", required=True, help="the motion (name or clip path)")
    p.add_argument("--video", metavar="PATH.gif", help="record a GIF instead of opening the "
                   "viewer")
    p.add_argument("--frames", metavar="PATH.png", help="write 8 evenly spaced frames as one "
                   "picture")
    p.add_argument("--fps", type=float, default=25.0, help="frames recorded per second")
    add_config_flags(p)

    p = sub.add_parser("figures", allow_abbrev=False,
                       help="draw the paper's Figs. 3, 5 and 6 from a run folder "
                       "and a checkpoint")
    p.add_argument("run", help="the training run folder (metrics.jsonl)")
    p.add_argument("--checkpoint", help="checkpoint to evaluate (default: RUN/checkpoint.pt)")
    p.add_argument("--out", default="figures", help="output folder (default: figures/)")
    p.add_argument("--episodes", type=int, default=5, help="evaluation episodes per task")
    p.add_argument("--motions", help="motions of Figs. 5 and 6 (default: the run's own), as "
                   "for training: names, clip paths, folders")
    p.add_argument("--clips", metavar="DIR", help="where motion names are looked up "
                   "(default: the run's)")

    p = sub.add_parser("ablation", allow_abbrev=False,
                       help="what instruction learning buys: train each variant "
                       "(k_b sweep, no feedforward) with the same seed and budget, evaluate as "
                       "it learns, then tabulate and plot (docs/ablation.md)")
    p.add_argument("--variants", default=",".join(ABLATION_VARIANTS),
                   help="comma-separated subset of " + ", ".join(ABLATION_VARIANTS))
    p.add_argument("--seeds", default="1", help="comma-separated seeds, one run each")
    p.add_argument("--run-dir", default="runs/ablation", help="where the runs, ablation.json "
                   "and ablation.png go (default: runs/ablation)")
    p.add_argument("--report-only", action="store_true",
                   help="train nothing: tabulate and plot the runs RUN_DIR holds")
    add_config_flags(p, AblationConfig)
    p.set_defaults(motions="guitar,golf", steps=1_000_000)   # the budget of each run

    p = sub.add_parser("leaveout", allow_abbrev=False,
                       help="k-fold over motion families: train on all but one "
                       "family, play the held-out one (and --also) with the policy and replay")
    p.add_argument("--folds", default="families", help="the held-out families: 'families' "
                   "(one fold per family of the motions: the paper's seven as swings, "
                   "instruments, waves; library clips by their family), or motion or family "
                   "names separated by ',' within a fold and ';' between folds "
                   "(e.g. 'reach,twist;bend,squat')")
    p.add_argument("--also", default="", help="a motion set never trained on, evaluated with "
                   "every fold (e.g. the folder of the real clips)")
    p.add_argument("--episodes", type=int, default=10, help="evaluation episodes per motion")
    p.add_argument("--run-dir", default="runs/leaveout", help="where the runs and "
                   "leaveout.json go")
    add_config_flags(p, RobustConfig)

    p = sub.add_parser("train", allow_abbrev=False,
                       help="train as instruction_learning.py does, in the robustness variant "
                       "(RobustEnv): perturbed u_ff, pushes, masses and frictions as flags "
                       "(the recipe of shipped/starter)")
    p.add_argument("--run-dir", metavar="DIR", help="where the config, metrics and "
                   "checkpoints go (default: runs/robust-<date-time>)")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR")
    add_config_flags(p, RobustConfig)

    p = sub.add_parser("robustness", allow_abbrev=False,
                       help="what each motion withstands, with the policy and "
                       "with pure replay: the largest push, the mass and friction ranges")
    p.add_argument("checkpoint", help="a checkpoint .pt or a run folder ('none': replay only)")
    p.add_argument("--motions", default="all", help="as for training: names, clip paths, "
                   "folders")
    p.add_argument("--clips", default=Config.clips, metavar="DIR",
                   help="where motion names are looked up")
    p.add_argument("--episodes", type=int, default=10, help="episodes per setting")
    p.add_argument("--pushes", default="0,5,10,15,20,30,40,60",
                   help="push impulses to try (N s), comma-separated")
    p.add_argument("--push-interval", type=float, default=RobustConfig.push_interval,
                   help="seconds between pushes")
    p.add_argument("--masses", default="0.6,0.7,0.8,0.9,1.0,1.1,1.2,1.3,1.5",
                   help="body mass scales to try")
    p.add_argument("--frictions", default="0.1,0.2,0.3,0.5,0.7,1.0,1.5,2.0",
                   help="friction scales to try")
    p.add_argument("--min-completed", type=float, default=0.9,
                   help="a setting passes when at least this share of episodes completes")
    p.add_argument("--json", metavar="PATH", help="also write the table as JSON")

    p = sub.add_parser("progress", allow_abbrev=False,
                       help="per motion of a --mix-motions run: the share of its training "
                       "episodes that completed, per stretch of steps")
    p.add_argument("run_dir", help="a run folder")
    p.add_argument("--every", type=int, default=2_000_000, help="steps per stretch")

    p = sub.add_parser("bar", allow_abbrev=False,
                       help="time to result: when each run evaluated during training "
                       "(--eval-every) first met the bar (ours), with that evaluation per "
                       "motion; a Markdown table, a row per run (e.g. per seed)")
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run folders")
    p.add_argument("--last", action="store_true", help="show every run's last evaluation "
                   "(where it ended) instead of its first at the bar")
    p.add_argument("--json", metavar="PATH", help="also write the rows as JSON")

    p = sub.add_parser("export", allow_abbrev=False,
                       help="write a checkpoint's policy alone (no optimiser), "
                       "for shipping")
    p.add_argument("checkpoint", help="a checkpoint .pt or a run folder")
    p.add_argument("output", help="output .pt path")

    argv = sys.argv[1:] if argv is None else argv
    import signal
    signal.signal(signal.SIGINT, signal.default_int_handler)     # (the import-time one: off)
    one_line_errors(parser)
    args = parser.parse_args(argv)
    try:
        return _run(args, argv, parser)
    except (MotionFileError, CheckpointError, OutputError, BackendError) as error:
        print(f"error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except TrainingError as error:        # (the ablation's and leave-out's trainings)
        print(f"error: {error}", file=sys.stderr)
        return EXIT_TRAINING_FAILED
    except KeyboardInterrupt:             # Ctrl-C outside a training (which saves and stops)
        print("interrupted (Ctrl-C)", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Interrupted as stop:           # Ctrl-C or SIGTERM while a training was starting
        return interrupted_exit(stop)


if __name__ == "__main__":
    exit_with(main)
