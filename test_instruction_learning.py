"""Behaviour tests for instruction_learning.py: each equation on known inputs, the robot model,
the environment's bookkeeping, and the command line. Run: python -m pytest -q"""

import dataclasses
import json
import os
import re
import subprocess
import sys

import mujoco
import numpy as np
import pytest

import experiments as ex
import instruction_learning as il

# Timeouts in this file only catch a hung run; they are not speed tests. The 2-core machines
# this runs on differ up to 5-fold in speed (a Warp training test: 3 min on one, 18 on
# another), so every limit is a fast machine's generous estimate times HANG.
HANG = 5


@pytest.fixture(autouse=True, scope="session")
def _own_clip_cache(tmp_path_factory):
    """The suite prepares its clips afresh into a cache of its own (the commands it runs too),
    never reading one a user's runs left."""
    folder = str(tmp_path_factory.mktemp("clip_cache"))
    il.CLIP_CACHE, saved = folder, os.environ.get("INSTRUCTION_LEARNING_CACHE")
    os.environ["INSTRUCTION_LEARNING_CACHE"] = folder
    yield
    if saved is None:
        os.environ.pop("INSTRUCTION_LEARNING_CACHE")
    else:
        os.environ["INSTRUCTION_LEARNING_CACHE"] = saved


def small_env(clips=None, num_envs=4, **overrides) -> il.InstructionEnv:
    return il.InstructionEnv(il.Config(num_envs=num_envs, threads=1, **overrides), clips)


def quat_about(axis, angle_rad):
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle_rad / 2)], np.sin(angle_rad / 2) * axis])


# ------------------------------------------------------------------------------ the robot

def test_joint_names_and_order_match_the_model():
    model = il.load_model()
    hinge_names = [model.joint(i).name for i in range(1, model.njnt)]
    assert tuple(hinge_names) == il.JOINT_NAMES
    assert tuple(model.actuator(i).name for i in range(model.nu)) == il.JOINT_NAMES
    for i in range(model.nu):  # actuator i drives joint i (qpos index 7 + i)
        assert model.actuator_trnid[i, 0] == i + 1
        assert model.jnt_qposadr[i + 1] == 7 + i
    assert model.nq == 26 and model.nv == 25 and model.nu == 19


def test_total_mass_within_two_percent_of_h1():
    model = il.load_model()
    assert abs(model.body_subtreemass[model.body("pelvis").id] - 51.4) / 51.4 < 0.02


TABLE_1_RANGES = {  # paper Table 1(b), rad
    "hip_yaw": (-0.43, 0.43), "hip_roll": (-0.43, 0.43), "hip_pitch": (-3.14, 2.53),
    "knee": (-0.26, 2.05), "ankle": (-0.87, 0.52), "torso": (-2.35, 2.35),
    "shoulder_pitch": (-2.87, 2.87), "elbow": (-1.25, 2.61),
    "right_shoulder_roll": (-3.11, 0.34), "left_shoulder_roll": (-0.34, 3.11),
    "right_shoulder_yaw": (-4.45, 1.3), "left_shoulder_yaw": (-1.3, 4.45),
}
TABLE_1_TORQUES = {"hip": 220, "knee": 360, "ankle": 59, "torso": 220, "shoulder": 75, "elbow": 75}


def _table_value(table, joint):
    for key in sorted(table, key=len, reverse=True):  # most specific key first
        if joint.endswith(key) or key in joint:
            return table[key]
    raise KeyError(joint)


def test_joint_ranges_are_table_1():
    model = il.load_model()
    for i, name in enumerate(il.JOINT_NAMES):
        np.testing.assert_allclose(model.jnt_range[i + 1], _table_value(TABLE_1_RANGES, name))
        # servo targets are clamped to the same range
        np.testing.assert_allclose(model.actuator_ctrlrange[i], model.jnt_range[i + 1])


def test_torque_limits_are_what_mujoco_enforces():
    """Command every joint far beyond its range: the servo torque saturates exactly at the
    paper's Table 1 limit and never exceeds it."""
    model = il.load_model()
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.keyframe("stand").id)
    limits = np.array([_table_value(TABLE_1_TORQUES, n) for n in il.JOINT_NAMES], dtype=float)
    np.testing.assert_allclose(model.actuator_forcerange[:, 1], limits)
    # a target at the far end of the range, from a pose at the other end: a huge error
    lo, hi = model.jnt_range[1:, 0], model.jnt_range[1:, 1]
    data.qpos[7:] = lo
    data.ctrl[:] = hi
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.actuator_force, limits)
    for _ in range(20):
        mujoco.mj_step(model, data)
        assert np.all(np.abs(data.actuator_force) <= limits + 1e-9)


def test_standing_keyframe_has_soles_on_the_floor():
    model = il.load_model()
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.keyframe("stand").id)
    mujoco.mj_forward(model, data)
    floor = model.geom("floor").id
    soles = {model.geom(n).id for side in ("left", "right") for n in
             (f"{side}_heel", f"{side}_sole", f"{side}_toe")}
    touching = {c.geom2 if c.geom1 == floor else c.geom1 for c in data.contact[:data.ncon]}
    assert touching == soles                       # all six sole capsules, nothing else
    assert np.all(np.abs(data.contact.dist[:data.ncon]) < 0.003)


def test_joints_track_a_moving_target_within_three_degrees():
    cfg = il.Config()
    ahead = ex.measure_joint_tracking(cfg, aim_ahead=True)
    behind = ex.measure_joint_tracking(cfg, aim_ahead=False)
    assert max(ahead.values()) < 3.0 and max(behind.values()) < 3.0
    assert max(ahead.values()) < max(behind.values())  # aiming at the step's end removes lag


# ------------------------------------------------------------------------------ clips

def test_sample_clip_interpolates_angles_positions_and_orientations():
    clip = il.Clip("two", np.array([0.0, 1.0]), np.stack([np.zeros(19), np.ones(19)]),
                   np.array([[0, 0, 1.0], [1, 0, 1.0]]),
                   np.stack([quat_about([0, 0, 1], 0.0), quat_about([0, 0, 1], 1.0)]))
    joints, pos, quat = il.sample_clip(clip, np.array([0.25, 2.0]))
    np.testing.assert_allclose(joints[0], 0.25)
    np.testing.assert_allclose(pos[0], [0.25, 0, 1.0])
    np.testing.assert_allclose(quat[0], quat_about([0, 0, 1], 0.25), atol=1e-12)  # slerp
    np.testing.assert_allclose(joints[1], 1.0)  # clamped to the clip's end


def test_resampling_to_the_control_step_keeps_duration_and_values():
    t = np.arange(0, 301) / 100.0  # 3 s at 100 Hz
    joints = np.sin(t)[:, None] * np.ones(19)
    clip = il.Clip("sine", t, joints, np.zeros((301, 3)), np.tile([1.0, 0, 0, 0], (301, 1)))
    fast = il.resample_clip(clip, 0.02)
    assert abs(fast.duration - clip.duration) < 0.02
    np.testing.assert_allclose(np.diff(fast.time), 0.02)
    np.testing.assert_allclose(fast.joints[:, 0], np.sin(fast.time), atol=1e-4)


@pytest.mark.parametrize("change, message", [
    (dict(joints=np.zeros((3, 18))), "joints has shape"),
    (dict(time=np.array([0.0, 0.2, 0.1])), "time must start at 0 and increase"),
    (dict(pelvis_pos=np.full((3, 3), np.nan)), "NaN"),
])
def test_malformed_clip_is_rejected_with_a_clear_message(change, message):
    fields = dict(name="bad", time=np.array([0.0, 0.1, 0.2]), joints=np.zeros((3, 19)),
                  pelvis_pos=np.zeros((3, 3)), pelvis_quat=np.tile([1.0, 0, 0, 0], (3, 1)))
    fields.update(change)
    with pytest.raises(ValueError, match=message):
        il.Clip(**fields)


# ------------------------------------------------------------------------------ Eq. (2)

def test_observation_size_order_and_known_values():
    env = small_env(num_envs=1)
    roll, pitch, yaw = 0.2, -0.1, 1.3
    # R = Rz(yaw) Ry(pitch) Rx(roll) as a quaternion product
    q = np.zeros(4)
    qz, qy, qx = quat_about([0, 0, 1], yaw), quat_about([0, 1, 0], pitch), quat_about([1, 0, 0], roll)
    tmp = np.zeros(4)
    mujoco.mju_mulQuat(tmp, qz, qy)
    mujoco.mju_mulQuat(q, tmp, qx)
    qpos = np.zeros((1, 26))
    qpos[0, 3:7] = q
    qpos[0, 7:] = np.arange(19) * 0.01
    qvel = np.zeros((1, 25))
    qvel[0, 0:3] = [1.0, 0.0, 0.0]          # world-frame linear velocity along x
    qvel[0, 3:6] = [0.1, 0.2, 0.3]          # body-frame angular velocity
    qvel[0, 6:] = -np.arange(19) * 0.1
    obs = il.observe(qpos, qvel)
    assert obs.shape == (1, 46) == (1, il.OBS_SIZE) and len(il.OBS_NAMES) == 46
    names = np.array(il.OBS_NAMES)
    assert list(names[il.OBS_JOINT_POS]) == [f"q_{n}" for n in il.JOINT_NAMES]
    assert list(names[il.OBS_JOINT_VEL]) == [f"qdot_{n}" for n in il.JOINT_NAMES]
    assert list(names[il.OBS_ROLL_PITCH]) == ["roll", "pitch"]
    assert names[il.OBS_LIN_VEL][0] == "lin_vel_x" and names[il.OBS_ANG_VEL][0] == "ang_vel_x"
    assert il.OBS_NAMES[:8] == ["roll", "pitch", "lin_vel_x", "lin_vel_y", "lin_vel_z",
                                "ang_vel_x", "ang_vel_y", "ang_vel_z"]
    np.testing.assert_allclose(obs[0, 0:2], [roll, pitch], atol=1e-12)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, q)
    np.testing.assert_allclose(obs[0, 2:5], R.reshape(3, 3).T @ [1.0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(obs[0, 5:8], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(obs[0, il.OBS_JOINT_POS], np.arange(19) * 0.01)
    np.testing.assert_allclose(obs[0, il.OBS_JOINT_VEL], -np.arange(19) * 0.1)
    del env


def test_environment_observation_reads_a_rolled_pelvis_back():
    """Reset, roll the simulated pelvis by 10 degrees, step with k_b = 0: roll comes back."""
    env = small_env(num_envs=1, k_b=0.0, switch_window=0, hold_pelvis=False)
    env.qpos[0, 3:7] = quat_about([1, 0, 0], np.radians(10))
    obs, *_ = env.step(np.zeros((1, 19)))
    assert abs(obs[0, 0] - np.radians(10)) < np.radians(1.0)   # 20 ms later, still ~10 deg
    assert abs(obs[0, 1]) < np.radians(1.0)


# ------------------------------------------------------------------------------ Eqs. (3)-(4)

def test_feedback_filter_recurrence():
    k_k = 0.9
    u = np.full((1, 19), 0.5)
    u_fb = np.zeros((1, 19))
    for n in range(1, 11):
        u_fb = il.feedback_filter(u_fb, u, k_k)
        np.testing.assert_allclose(u_fb, 0.5 * (1 - k_k ** n))   # closed form of Eq. (3)
    # the network output is clipped to [-1, 1] first
    np.testing.assert_allclose(il.feedback_filter(np.zeros(2), np.array([5.0, -7.0]), 0.0),
                               [1.0, -1.0])


def test_joint_targets_use_k_b_in_degrees():
    u_ff = np.full(19, 0.1)
    np.testing.assert_allclose(il.joint_targets(np.ones(19), u_ff, 30.0), 0.1 + np.pi / 6)
    np.testing.assert_allclose(il.joint_targets(np.ones(19), u_ff, 0.0), u_ff)


def test_environment_applies_the_filter_and_gain():
    env = small_env(num_envs=2)
    u_nn = np.full((2, 19), 1.0)
    for n in range(1, 4):
        env.step(u_nn)
        np.testing.assert_allclose(env.u_fb, 1 - 0.9 ** n)
    u_ff, _, _ = env.reference(env.step_count)
    expected = np.clip(u_ff + np.radians(30.0) * env.u_fb, env.model.actuator_ctrlrange[:, 0],
                       env.model.actuator_ctrlrange[:, 1])
    np.testing.assert_allclose(np.clip(env.ctrl, *env.model.actuator_ctrlrange.T), expected)


def _waving_clip(seconds=1.0):
    """A clip whose arm joints move: to see that k_b = 0 replays it."""
    model = il.load_model()
    stand = model.keyframe("stand").qpos
    t = np.arange(0, seconds + 1e-9, 0.01)
    joints = np.tile(stand[7:], (len(t), 1))
    joints[:, il.JOINT_NAMES.index("left_elbow")] = 0.5 + 0.5 * np.sin(2 * np.pi * t)
    joints[:, il.JOINT_NAMES.index("right_shoulder_pitch")] = -0.3 * np.sin(2 * np.pi * t)
    return il.Clip("wave", t, joints, np.tile(stand[:3], (len(t), 1)),
                   np.tile(stand[3:7], (len(t), 1)))


def test_k_b_zero_replays_the_feedforward():
    env = small_env(num_envs=3, k_b=0.0, clips=_waving_clip())
    rng = np.random.default_rng(0)
    errors = []
    for _ in range(20):
        obs, *_ = env.step(rng.uniform(-1, 1, (3, 19)))   # the policy's output is ignored
        u_ff, _, _ = env.reference(env.step_count)
        np.testing.assert_array_equal(env.ctrl, u_ff)
        errors.append(obs[:, il.OBS_JOINT_POS] - u_ff)
    # and the arms follow it (the legs also carry the body, so look at the arms)
    arms = slice(11, 19)
    assert np.degrees(np.abs(np.array(errors)[5:, :, arms]).max()) < 3.0


# ------------------------------------------------------------------------------ Eq. (5)

def test_quaternion_angle():
    q = quat_about([0, 1, 0], np.radians(31))
    assert il.quat_angle_deg(q[None], np.array([[1.0, 0, 0, 0]]))[0] == pytest.approx(31)
    assert il.quat_angle_deg(-q[None], q[None])[0] == pytest.approx(0, abs=1e-5)  # q ~ -q


def test_reward_values():
    assert il.reward(np.array([0.0]), np.array([0.0]), 0.01, 1.0)[0] == 1.0   # perfect match
    # 10 degrees and 0.05 m off: 1 - 0.01 * 10 - 1 * 0.05
    assert il.reward(np.array([10.0]), np.array([0.05]), 0.01, 1.0)[0] == pytest.approx(0.85)
    # in the switching window only the alive term counts
    assert il.reward(np.array([10.0]), np.array([0.05]), 0.01, 1.0, np.array([True]))[0] == 1.0


def test_environment_reward_is_eq5_of_the_pelvis_error_after_the_step():
    env = small_env(num_envs=3, switch_window=0, hold_pelvis=False, k_r=0.02, k_p=2.0)
    rng = np.random.default_rng(0)
    for _ in range(5):
        _, p_ref, q_ref = env.reference(env.step_count + 1)   # the reference at the step's end
        _, rew, term, trunc, info = env.step(rng.uniform(-1, 1, (3, 19)))
        assert not (term | trunc).any()          # no reset: qpos is the state reached
        pos_err = np.linalg.norm(env.qpos[:, :3] - p_ref, axis=1)
        angle = il.quat_angle_deg(env.qpos[:, 3:7], q_ref)
        np.testing.assert_allclose(info["pos_err"], pos_err, atol=1e-12)
        np.testing.assert_allclose(info["angle_deg"], angle, atol=1e-9)
        np.testing.assert_allclose(rew, 1.0 - 0.02 * angle - 2.0 * pos_err, atol=1e-12)
    assert (pos_err > 1e-4).all() and (rew < 1.0).all()     # the robot moved: not a trivial 1


# ------------------------------------------------------------------------------ Eq. (6)

@pytest.mark.parametrize("angle, pos, expected", [
    (31.0, 0.0, True), (29.0, 0.0, False), (0.0, 0.31, True), (0.0, 0.29, False)])
def test_termination_thresholds(angle, pos, expected):
    assert il.terminated(np.array([angle]), np.array([pos]), 30.0, 0.3)[0] == expected


@pytest.mark.parametrize("tilt_deg, expected", [(31.0, True), (29.0, False)])
def test_environment_terminates_on_a_tilted_pelvis(tilt_deg, expected):
    env = small_env(num_envs=1, switch_window=0, hold_pelvis=False)
    env.qpos[0, 3:7] = quat_about([1, 0, 0], np.radians(tilt_deg))
    _, _, term, trunc, info = env.step(np.zeros((1, 19)))
    assert abs(info["angle_deg"][0] - tilt_deg) < 0.5
    assert term[0] == expected and not trunc[0]


def test_environment_terminates_on_a_displaced_pelvis():
    env = small_env(num_envs=2, switch_window=0, hold_pelvis=False)
    env.qpos[0, 0] += 0.31
    env.qpos[1, 0] += 0.29
    _, _, term, _, info = env.step(np.zeros((2, 19)))
    assert list(term) == [True, False]
    assert env.step_count[0] == 0 and env.step_count[1] == 1   # copy 0 was reset


def test_switching_window_gives_alive_reward_and_no_termination():
    env = small_env(num_envs=1, switch_window=3, hold_pelvis=False)
    env.qpos[0, 0] += 0.5                   # far beyond the 0.3 m threshold
    for k in range(3):                      # steps 1..3: in the window
        _, r, term, _, info = env.step(np.zeros((1, 19)))
        assert info["in_window"][0] and r[0] == 1.0 and not term[0]
    _, r, term, _, info = env.step(np.zeros((1, 19)))   # step 4: checked
    assert not info["in_window"][0] and term[0]


def test_hold_pelvis_keeps_the_pelvis_at_the_reference_in_the_window():
    held = small_env(num_envs=1, switch_window=10, hold_pelvis=True, k_b=30.0)
    free = small_env(num_envs=1, switch_window=10, hold_pelvis=False, k_b=30.0)
    shake = np.tile([1.0, -1.0], (1, 10))[:, :19]
    for _ in range(10):
        _, _, _, _, info_held = held.step(shake)
        _, _, _, _, info_free = free.step(shake)
    assert info_held["pos_err"][0] < 0.01
    assert info_free["pos_err"][0] > 2 * info_held["pos_err"][0]
    held.step(shake)                         # after the window the weld is off
    assert held.eq_active[0, 0] == 0


# ------------------------------------------------------------------------------ episodes

def test_truncation_at_the_clip_end_bootstraps():
    clip = il.standing_clip(duration=0.2)     # 10 control steps
    env = small_env(num_envs=1, clips=clip, k_b=0.0)
    for k in range(1, 11):
        obs, _, term, trunc, info = env.step(np.zeros((1, 19)))
        if term[0]:
            pytest.fail("standing replay should not fall within 0.2 s")
    assert trunc[0] and not term[0]
    assert not np.allclose(info["final_obs"][0], obs[0])   # final_obs is the pre-reset state
    fresh = small_env(num_envs=1, clips=clip, k_b=0.0).observation()
    np.testing.assert_allclose(obs[0], fresh[0])            # and obs is the fresh start
    assert env.step_count[0] == 0


def test_step_cap_truncates():
    env = small_env(num_envs=1, max_episode_steps=5, k_b=0.0)
    truncs = [env.step(np.zeros((1, 19)))[3][0] for _ in range(5)]
    assert truncs == [False] * 4 + [True]


def test_reset_puts_the_robot_at_the_clips_first_frame():
    clip = _waving_clip()
    env = small_env(num_envs=2, clips=clip)
    env.step(np.ones((2, 19)))
    env.reset()
    np.testing.assert_allclose(env.qpos[:, 7:], np.tile(clip.joints[0], (2, 1)))
    np.testing.assert_allclose(env.qpos[:, 0:3], np.tile(clip.pelvis_pos[0], (2, 1)))
    np.testing.assert_array_equal(env.qvel, 0.0)
    np.testing.assert_array_equal(env.u_fb, 0.0)


def test_motion_switch_takes_effect_at_the_next_episode():
    env = small_env(num_envs=2, clips=[il.standing_clip(), _waving_clip()], switch_window=0,
                    hold_pelvis=False)
    env.set_clip(1)
    env.qpos[0, 0] += 1.0                     # copy 0 terminates now, copy 1 goes on
    env.step(np.zeros((2, 19)))
    assert list(env.clip_id) == [1, 0]
    with pytest.raises(IndexError, match="clip index 5 out of range"):
        env.set_clip(5)


def test_a_nan_state_is_reset_and_counted():
    env = small_env(num_envs=3)
    for _ in range(3):
        env.step(np.zeros((3, 19)))
    env.qpos[1, 8] = np.nan
    obs, r, term, trunc, info = env.step(np.zeros((3, 19)))
    assert env.faults == 1 and list(info["fault"]) == [False, True, False]
    assert term[1] and r[1] == 0.0 and np.all(np.isfinite(obs))
    assert env.step_count[1] == 0 and env.step_count[0] == 4
    obs, *_ = env.step(np.zeros((3, 19)))     # and the run goes on
    assert np.all(np.isfinite(obs))


@pytest.mark.slow
def test_same_seed_gives_the_same_rollout():
    def rollout(seed):
        env = small_env(num_envs=4, seed=seed)
        rng = np.random.default_rng(seed)
        out = [env.step(rng.uniform(-1, 1, (4, 19)))[0] for _ in range(60)]
        return np.array(out)
    a, b, c = rollout(3), rollout(3), rollout(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_thread_count_does_not_change_the_result():
    def rollout(threads):
        env = il.InstructionEnv(il.Config(num_envs=6, threads=threads))
        rng = np.random.default_rng(0)
        return np.array([env.step(rng.uniform(-1, 1, (6, 19)))[0] for _ in range(30)])
    np.testing.assert_array_equal(rollout(1), rollout(2))


# ------------------------------------------------------------------------------ config, CLI

@pytest.mark.parametrize("settings, message", [
    (dict(control_dt=0.02, physics_dt=0.003), "whole multiple"),
    (dict(physics_dt=0.0), r"physics_dt \(--physics-dt\) must be in \(0, 1\], got 0.0"),
    (dict(k_k=1.0), r"k_k \(--k-k\) must be in \[0, 1\), got 1.0"),
    (dict(k_b=-30.0), r"k_b \(--k-b\) must be in \[0, 360\], got -30.0"),
    (dict(k_b=float("nan")), r"k_b \(--k-b\) must be a finite number, got nan"),
    (dict(k_b=float("inf")), r"k_b \(--k-b\) must be a finite number, got inf"),
    (dict(num_envs=2.5), r"num_envs \(--num-envs\) must be a whole number, got 2.5"),
    (dict(steps=True), r"steps \(--steps\) must be a whole number, got True"),
    (dict(hold_pelvis="yes"), r"hold_pelvis \(--hold-pelvis\) must be true or false"),
    (dict(motions=3), r"motions \(--motions\) must be text, got 3"),
    (dict(seed=-1), r"seed \(--seed\) must be in \[0, inf\)"),
    (dict(gamma=1.5), r"gamma \(--gamma\) must be in \[0, 1\]"),
    (dict(max_angle_deg=0.0), r"max_angle_deg \(--max-angle-deg\) must be in \(0, 180\]"),
])
def test_config_refuses_bad_values_naming_the_setting(settings, message):
    with pytest.raises(ValueError, match=message):
        il.Config(**settings)
    with pytest.raises(ValueError, match=message):   # replace() checks the same way
        dataclasses.replace(il.Config(), **settings)


def test_config_ranges_name_real_settings_and_hold_the_defaults():
    names = {f.name for f in dataclasses.fields(il.Config)}
    assert set(il.CONFIG_RANGES) <= names
    for name, interval in il.CONFIG_RANGES.items():
        assert il.in_interval(getattr(il.Config(), name), interval), name
    assert il.in_interval(0.0, "[0, 1)") and not il.in_interval(1.0, "[0, 1)")
    assert not il.in_interval(0.0, "(0, 1]") and il.in_interval(1.0, "(0, 1]")
    assert il.Config(k_b=np.float64(20.0), seed=np.int64(3)).seed == 3   # numpy numbers pass


def test_every_config_field_is_a_command_line_flag():
    import argparse
    parser = argparse.ArgumentParser()
    il.add_config_flags(parser)
    args = parser.parse_args(["--k-b", "10", "--hold-pelvis", "false", "--switch-window", "5"])
    cfg = il.config_from_args(args)
    assert cfg.k_b == 10.0 and cfg.hold_pelvis is False and cfg.switch_window == 5
    assert cfg.k_k == il.Config().k_k


def run_cli(*args, timeout=300 * HANG):
    """The command line: the method's, or the lab's for one of its commands (bench, bar...)."""
    program = "experiments.py" if args and args[0] in il.EXPERIMENT_COMMANDS + ("train",) \
        else "instruction_learning.py"
    return subprocess.run([sys.executable, program, *args],
                          capture_output=True, text=True, timeout=timeout)


def test_the_method_points_to_the_lab_for_its_commands(capsys):
    """instruction_learning.py never imports experiments.py: asked for one of the lab's
    commands (or the old --play), it names the command to type, in one line."""
    for argv, expected in ((["bench"], "python experiments.py bench"),
                           (["--play", "x.pt", "--motion", "golf"], "python experiments.py play")):
        with pytest.raises(SystemExit) as stop:
            il.main(argv)
        assert stop.value.code == 2
        assert expected in capsys.readouterr().err
    source = Path(il.__file__).read_text()
    assert not re.search(r"^\s*(import|from)\s+experiments\b", source, re.M)


@pytest.mark.slow
def test_cli_rejects_a_wrong_flag_with_a_clear_message():
    result = run_cli("bench", "--k-b", "thirty")
    assert result.returncode == 2
    assert "--k-b" in result.stderr and "invalid float value" in result.stderr
    result = run_cli("bench", "--physics-dt", "0.003")
    assert result.returncode == 2 and "whole multiple" in result.stderr
    assert "Traceback" not in result.stderr
    for mode in ([], ["--eval", "none"]):        # training and evaluation, before any work
        result = run_cli(*mode, "--motions", "golf,dance_that_is_not_here")
        assert result.returncode == 2 and "Traceback" not in result.stderr
        assert "'dance_that_is_not_here' is neither 'all', a motion name" in result.stderr


def ablation_env(num_envs=2, **overrides):
    return ex.AblationEnv(ex.AblationConfig(num_envs=num_envs, threads=1, **overrides))


def test_without_feedforward_the_target_is_the_feedback_alone():
    env = ablation_env(feedforward=False, k_b=90.0)
    u_nn = np.full((2, il.NUM_JOINTS), 0.5)
    env.step(u_nn)
    # Eq. (4) with u_ff = 0: k_b u_fb, u_fb = (1 - k_k) u_nn after one step from 0
    expected = np.radians(90.0) * (1 - env.cfg.k_k) * 0.5
    lo, hi = env.model.actuator_ctrlrange.T
    assert np.allclose(env.ctrl, np.clip(expected, lo, hi))
    env = small_env(num_envs=2, k_b=0.0)
    u_ff, _, _ = env.reference(env.step_count + 1)
    env.step(u_nn)
    assert np.allclose(env.ctrl, np.clip(u_ff, lo, hi))      # with it, k_b = 0 replays u_ff


def test_the_phase_observation_counts_through_the_clip():
    env = ablation_env(observe_phase=True, max_episode_steps=4, switch_window=0)
    obs = env.reset()
    assert obs.shape == (2, il.OBS_SIZE + 1) == (2, env.cfg.obs_size) and (obs[:, -1] == 0).all()
    for k in range(1, 4):
        obs, _, term, trunc, info = env.step(np.zeros((2, il.NUM_JOINTS)))
        assert np.allclose(obs[~(term | trunc), -1], k / 4)
    obs, _, _, trunc, info = env.step(np.zeros((2, il.NUM_JOINTS)))
    assert trunc.all() and np.allclose(info["final_obs"][:, -1], 1.0)
    assert (obs[:, -1] == 0).all()                            # the next episode starts at 0
    agent = il.make_agent(env.cfg)
    assert agent["actor"][0].in_features == agent["critic"][0].in_features == il.OBS_SIZE + 1


def test_the_ablations_joint_reward_adds_the_tracking_term_to_eq5():
    env = ablation_env(num_envs=3, switch_window=0, hold_pelvis=False, joint_reward_weight=0.5,
                       joint_reward_scale=2.0)
    plain = small_env(num_envs=3, switch_window=0, hold_pelvis=False)
    rng = np.random.default_rng(1)
    for _ in range(4):
        u_ff, _, _ = env.reference(env.step_count + 1)
        u_nn = rng.uniform(-1, 1, (3, 19))
        _, rew, term, trunc, info = env.step(u_nn)
        _, rew_plain, *_ = plain.step(u_nn)          # the same physics without the term
        assert not (term | trunc).any()
        theta = env.qpos[:, 7:]
        np.testing.assert_allclose(rew, rew_plain + 0.5 * np.exp(-2.0 * np.sum(
            (theta - u_ff) ** 2, axis=1)), atol=1e-12)
    assert il.Config().obs_size == il.OBS_SIZE and not hasattr(il.Config(), "observe_phase")


def test_bf16_actor_is_close_to_float32_and_precision_is_checked():
    import torch
    agent = il.make_agent(il.Config())
    with torch.no_grad():
        agent["actor"][-1].weight.normal_(0, 0.05)      # outputs of order 1, not 0.01
        x = torch.randn(256, il.OBS_SIZE)
        full, half = il.actor_mean(agent, x, False), il.actor_mean(agent, x, True)
    assert half.dtype == torch.float32
    assert 0 < (half - full).abs().max() < 0.02 * full.abs().max()  # 8-bit mantissa products
    assert il.use_bf16(il.Config(precision="fp32")) is False
    assert il.use_bf16(il.Config(precision="bf16")) is True
    with pytest.raises(ValueError, match=r"precision \(--precision\) must be one of auto, bf16, fp32"):
        il.Config(precision="fp16")


@pytest.mark.slow
def test_ablation_configs_and_the_criterion():
    clip, _ = il.load_motion(il.find_motion("golf"))
    base = il.Config()
    cfg = ex.ablation_config(base, "no_ff", "golf", clip, 3, 5000)
    top = np.degrees(np.abs(clip.joints)).max()
    assert cfg.k_b >= top and cfg.k_b - top < 10 and cfg.k_b % 10 == 0
    assert (cfg.feedforward, cfg.observe_phase, cfg.joint_reward_weight) == (False, True, 1.0)
    assert (cfg.motions, cfg.seed, cfg.steps) == ("golf", 3, 5000)
    cfg = ex.ablation_config(base, "kb60", "golf", clip, 1, 5000)
    assert cfg.k_b == 60.0 and cfg.feedforward and cfg.joint_reward_weight == 0.0
    rows = [{"step": 0, "completed": 10, "pos_err_mean": 0.2},
            {"step": 10, "completed": 8, "pos_err_mean": 0.05},
            {"step": 20, "completed": 9, "pos_err_mean": 0.09}]
    assert ex.steps_to_criterion(rows) == 20
    assert ex.steps_to_criterion(rows[:2]) is None
    assert ex.steps_to_criterion(rows, completed=8) == 10


@pytest.mark.slow
def test_ablation_command_trains_evaluates_resumes_and_reports(tmp_path):
    out = tmp_path / "abl"
    args = ("ablation", "--motions", "guitar", "--variants", "kb0,kb30,no_ff", "--steps", "4000",
            "--eval-every", "2000", "--buffer-size", "960", "--minibatch-size", "480",
            "--num-envs", "8", "--run-dir", str(out))
    result = run_cli(*args, timeout=600 * HANG)
    assert result.returncode == 0, result.stderr
    table = json.loads((out / "ablation.json").read_text())
    runs = table["guitar"]
    assert set(runs) == {"kb0", "kb30", "no_ff"}
    # the feedforward alone plays guitar: replay meets the criterion before any training
    assert runs["kb0"]["seed1"]["steps_to_criterion"] == 0
    assert runs["no_ff"]["seed1"]["k_b"] >= 80 and runs["no_ff"]["seed1"]["feedforward"] is False
    evals = [json.loads(x) for x in (out / "guitar/kb30/seed1/evals.jsonl").read_text().splitlines()]
    assert [e["step"] for e in evals] == [0, 2880, 4800]   # updates of 960 steps
    assert (out / "ablation.png").stat().st_size > 10_000
    assert "steps to criterion" in result.stdout
    lines = (out / "guitar/kb30/seed1/metrics.jsonl").read_text()
    result = run_cli(*args, timeout=600 * HANG)           # everything finished: nothing retrains
    assert result.returncode == 0, result.stderr
    assert (out / "guitar/kb30/seed1/metrics.jsonl").read_text() == lines
    # the same folder with another budget is another experiment: refused, not resumed
    result = run_cli(*[("8000" if a == "4000" else a) for a in args], timeout=600 * HANG)
    assert result.returncode == 2 and "holds a run with another config" in result.stderr
    assert "'steps': (4000, 8000)" in result.stderr
    result = run_cli("ablation", "--report-only", "--run-dir", str(tmp_path / "none"))
    assert result.returncode == 2 and "no ablation runs" in result.stderr
    result = run_cli("ablation", "--variants", "kb20")
    assert result.returncode == 2 and "kb20" in result.stderr and "no_ff" in result.stderr


@pytest.mark.slow
def test_bench_writes_its_figures_as_json(tmp_path):
    path = tmp_path / "bench.json"
    result = run_cli("bench", "--control-steps", "100", "--num-envs", "8", "--json", str(path),
                     "--train-updates", "2", "--buffer-size", "960", "--minibatch-size", "480")
    assert result.returncode == 0, result.stderr
    figures = json.loads(path.read_text())
    for key in ("physics_steps_per_s", "env_steps_per_s", "ratio", "train_steps_per_s",
                "seconds_physics", "seconds_env_other", "seconds_policy", "seconds_update",
                "projected_12M_hours", "train_to_physics_ratio", "bound_physics_12M_hours",
                "bound_update_12M_hours", "matmul_gflop_per_s"):
        assert figures[key] > 0, key
    assert figures["train_to_physics_ratio"] == pytest.approx(
        figures["train_steps_per_s"] / figures["physics_steps_per_s"])
    # the update's arithmetic: (3 x forward - the first layer's input gradient) per epoch
    actor = 2 * (46 * 512 + 512 * 512 * 2 + 512 * 19)
    critic = 2 * (46 * 128 + 128 * 128 + 128)
    assert figures["update_mflop_per_sample"] == pytest.approx(
        (3 * actor - 2 * 46 * 512 + 3 * critic - 2 * 46 * 128) / 1e6)
    assert figures["train_updates"] == 2 and figures["train_samples"] == 2 * 960
    # the time split, measured around the calls, adds up to the updates' wall time
    parts = sum(figures[k] for k in ("seconds_physics", "seconds_env_other", "seconds_policy",
                                     "seconds_update"))
    assert parts == pytest.approx(figures["train_samples"] / figures["train_steps_per_s"],
                                  rel=0.02)
    assert figures["projected_12M_hours"] == pytest.approx(
        12e6 / figures["train_steps_per_s"] / 3600)
    # the update uses whole minibatches: 960 // 480 * 480 of 960 samples
    assert figures["update_samples_used"] == 1.0
    assert figures["bound_update_12M_hours"] == pytest.approx(
        12e6 * 3 * figures["update_mflop_per_sample"] * 1e6 /
        (figures["matmul_gflop_per_s"] * 1e9) / 3600)
    assert figures["bounds_to_loop_ratio"] == pytest.approx(
        (figures["bound_physics_12M_hours"] + figures["bound_update_12M_hours"]) /
        figures["projected_12M_hours"])
    assert "of their sum" in result.stdout
    assert 0 < figures["ratio"] < 1.2     # the environment does the physics and more
    assert "ratio env / physics" in result.stdout
    assert not list(tmp_path.glob("*.tmp"))   # written atomically


# ============================================================================== motion pipeline

from pathlib import Path

REAL_CLIPS = Path(__file__).resolve().parent.parent / "shared" / "real_clips"
ORIGINAL_SECONDS = {"golf": 6.9, "tennis": 6.1, "guitar": 9.7, "violin": 11.6,
                    "wave_both": 11.2, "wave_left": 9.9, "wave_right": 11.4}


def write_amass(path, T=5, **overrides):
    fields = dict(poses=np.zeros((T, 156)), trans=np.tile([0, 0, 0.9], (T, 1)),
                  betas=np.zeros(16), gender=np.array("neutral"),
                  mocap_framerate=np.array(100.0))
    fields.update(overrides)
    fields = {k: v for k, v in fields.items() if v is not None}
    np.savez(path, **fields)
    return path


FACING_X = il.matrix_to_axis_angle(il.SMPL_TO_H1[None])[0]   # SMPL root facing +x, upright


def human(pose: dict, T=2) -> il.HumanMotion:
    body = np.zeros((T, 21, 3))
    for name, aa in pose.items():
        body[:, il.SMPL_JOINTS.index(name) - 1] = aa
    return il.HumanMotion("test", 30.0, np.tile(FACING_X, (T, 1)), body,
                          np.tile([0.0, 0.0, 0.95], (T, 1)))


def angles(motion) -> dict:
    q, _ = il.retarget_angles(motion)
    return dict(zip(il.JOINT_NAMES, q[0]))


ARMS_DOWN = {"left_shoulder": [0, 0, -np.pi / 2], "right_shoulder": [0, 0, np.pi / 2]}


# ------------------------------------------------------------------------------ AMASS reader

def test_amass_reader_reads_smpl_h_and_smpl_x(tmp_path):
    poses = np.random.default_rng(0).normal(0, 0.1, (4, 156))
    m = il.load_amass(write_amass(tmp_path / "a_poses.npz", T=4, poses=poses))
    assert m.num_frames == 4 and m.fps == 100.0
    np.testing.assert_array_equal(m.root_orient, poses[:, :3])
    np.testing.assert_array_equal(m.body_pose.reshape(4, 63), poses[:, 3:66])
    x = np.random.default_rng(1).normal(0, 0.1, (4, 165))
    path = write_amass(tmp_path / "b_stageii.npz", T=4, poses=x, mocap_framerate=None,
                       mocap_frame_rate=np.array(120.0), root_orient=x[:, :3],
                       pose_body=x[:, 3:66])
    m = il.load_amass(path)
    assert m.fps == 120.0
    np.testing.assert_array_equal(m.body_pose.reshape(4, 63), x[:, 3:66])


@pytest.mark.parametrize("overrides, message", [
    (dict(poses=None), r"missing key\(s\) \['poses'\]"),
    (dict(mocap_framerate=None), "missing frame rate"),
    (dict(mocap_framerate=np.array(0.0)), "must be a number from 1 to 1000"),
    (dict(mocap_framerate=np.array(1e300)), "must be a number from 1 to 1000"),
    (dict(mocap_framerate=np.array(1e-300)), "must be a number from 1 to 1000"),
    (dict(poses=np.zeros((5, 10))), r"'poses' has shape \(5, 10\)"),
    (dict(poses=np.zeros((0, 156)), trans=np.zeros((0, 3))), r"has 0 frame\(s\)"),
    (dict(poses=np.zeros((1, 156)), trans=np.zeros((1, 3))), r"has 1 frame\(s\); a motion "
     "needs at least 2"),
    (dict(trans=np.zeros((4, 3))), r"'trans' has shape \(4, 3\), expected \(5, 3\)"),
    (dict(poses=np.full((5, 156), np.nan)), "NaN or infinite values \\(first at frame 1"),
])
def test_amass_reader_errors_name_the_file_and_the_problem(tmp_path, overrides, message):
    path = write_amass(tmp_path / "bad_poses.npz", **overrides)
    with pytest.raises(il.MotionFileError, match=message) as error:
        il.load_amass(path)
    assert str(path) in str(error.value)


def test_amass_reader_rejects_a_file_that_is_not_npz(tmp_path):
    path = tmp_path / "text_poses.npz"
    path.write_text("hello")
    with pytest.raises(il.MotionFileError, match=r"not an .npz file \(an .npz is a zip"):
        il.load_amass(path)
    with pytest.raises(il.MotionFileError, match=r"not an .npz file"):
        il.load_clip_file(path)
    with pytest.raises(il.MotionFileError, match="no such file"):
        il.load_amass(tmp_path / "missing_poses.npz")


# ------------------------------------------------------------------------------ SMPL skeleton

def test_rest_pose_forward_kinematics_gives_the_bone_lengths():
    m = il.HumanMotion("rest", 30.0, np.zeros((1, 3)), np.zeros((1, 21, 3)), np.zeros((1, 3)))
    p, G = il.smpl_forward_kinematics(m)
    for j in range(1, 22):
        bone = np.linalg.norm(p[0, j] - p[0, il.SMPL_PARENTS[j]])
        assert bone == pytest.approx(np.linalg.norm(il.SMPL_REST_OFFSETS[j]))
    J = il.SMPL_JOINTS.index
    assert np.linalg.norm(p[0, J("left_knee")] - p[0, J("left_hip")]) == pytest.approx(0.3768, abs=1e-3)
    np.testing.assert_allclose(p[0, 0], il.SMPL_REST_OFFSETS[0])   # pelvis = trans + J0
    np.testing.assert_allclose(G[0], np.tile(np.eye(3), (22, 1, 1)))


def test_forward_kinematics_rotates_children_about_the_parent():
    m = human({"left_elbow": [0, -np.pi / 2, 0]})     # T-pose, left forearm bent forward
    p, _ = il.smpl_forward_kinematics(m)
    J = il.SMPL_JOINTS.index
    forearm = p[0, J("left_wrist")] - p[0, J("left_elbow")]
    assert forearm[0] > 0.2 and abs(forearm[2]) < 0.05   # points forward (+x world)


# ------------------------------------------------------------------------------ retargeting

def test_arms_down_map_to_h1_zero_shoulders_and_straight_elbows():
    a = angles(human(ARMS_DOWN))
    for side in ("left", "right"):
        for joint in ("shoulder_pitch", "shoulder_roll", "shoulder_yaw"):
            assert abs(a[f"{side}_{joint}"]) < 1e-6
        # H1's zero pose has the forearm pointing forward (a 90 degree bend): a straight
        # human arm is H1 elbow = +90 degrees.
        assert a[f"{side}_elbow"] == pytest.approx(np.pi / 2, abs=1e-6)
    for name in il.JOINT_NAMES[:11]:       # legs and torso at zero
        assert abs(a[name]) < 1e-6


def test_elbow_flexed_90_degrees_is_h1_elbow_zero():
    a = angles(human({**ARMS_DOWN, "left_elbow": [0, -np.pi / 2, 0]}))
    assert abs(np.degrees(a["left_elbow"])) < 2.0        # forearm forward: H1's zero pose
    assert np.degrees(a["right_elbow"]) == pytest.approx(90.0, abs=1e-4)
    a = angles(human({**ARMS_DOWN, "left_elbow": [0, -np.radians(45), 0]}))
    assert np.degrees(a["left_elbow"]) == pytest.approx(45.0, abs=2.0)


def test_hip_abduction_maps_to_hip_roll_and_flexion_to_hip_pitch():
    a = angles(human({"left_hip": [0, 0, 0.3], "right_hip": [0, 0, -0.2]}))
    assert a["left_hip_roll"] == pytest.approx(0.3) and a["right_hip_roll"] == pytest.approx(-0.2)
    assert abs(a["left_hip_pitch"]) < 1e-9 and abs(a["left_hip_yaw"]) < 1e-9
    a = angles(human({"left_hip": [-0.5, 0, 0], "left_knee": [0.8, 0, 0],
                      "left_ankle": [-0.3, 0, 0]}))
    assert a["left_hip_pitch"] == pytest.approx(-0.5)    # thigh forward: negative, as H1's
    assert a["left_knee"] == pytest.approx(0.8)
    assert a["left_ankle"] == pytest.approx(-0.3)
    a = angles(human({"spine1": [0, 0.1, 0], "spine2": [0, 0.1, 0], "spine3": [0, 0.1, 0]}))
    assert a["torso"] == pytest.approx(0.3, abs=1e-6)


def test_retargeted_limbs_point_where_the_humans_do():
    """Random arm and leg poses: H1's upper arms, forearms, thighs and shanks, by MuJoCo's
    forward kinematics, point along the human's (up to the few degrees by which SMPL's rest
    bones are not straight)."""
    rng = np.random.default_rng(1)
    T = 40
    pose = {"left_shoulder": [0, 0, -1.2] + rng.uniform(-0.3, 0.3, (T, 3)),
            "right_shoulder": [0, 0, 1.2] + rng.uniform(-0.3, 0.3, (T, 3)),
            "left_elbow": np.stack([0 * np.ones(T), -rng.uniform(0.2, 1.4, T), 0 * np.ones(T)], 1),
            "left_hip": rng.uniform(-0.25, 0.25, (T, 3)),
            "left_knee": np.stack([rng.uniform(0.2, 1.0, T), np.zeros(T), np.zeros(T)], 1)}
    m = human(pose, T=T)
    p, _ = il.smpl_forward_kinematics(m)
    q, pelvis = il.retarget_angles(m)
    assert np.all((q >= il.load_model().jnt_range[1:, 0]) & (q <= il.load_model().jnt_range[1:, 1]))
    model = il.load_model()
    data = mujoco.MjData(model)
    J = il.SMPL_JOINTS.index
    site = lambda n: data.site_xpos[model.site(n).id]  # noqa: E731

    def angle(a, b):
        return np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))
    for t in range(T):
        data.qpos[3:7], data.qpos[7:] = il.quat_from_matrix(pelvis[t:t + 1])[0], q[t]
        mujoco.mj_kinematics(model, data)
        hip = data.xpos[model.body("left_hip_pitch_link").id]
        pairs = [(site("left_elbow") - site("left_shoulder"), p[t, J("left_elbow")] - p[t, J("left_shoulder")]),
                 (site("left_hand") - site("left_elbow"), p[t, J("left_wrist")] - p[t, J("left_elbow")]),
                 (site("right_elbow") - site("right_shoulder"), p[t, J("right_elbow")] - p[t, J("right_shoulder")]),
                 (site("left_knee") - hip, p[t, J("left_knee")] - p[t, J("left_hip")]),
                 (site("left_ankle") - site("left_knee"), p[t, J("left_ankle")] - p[t, J("left_knee")])]
        for h1_bone, human_bone in pairs:
            assert angle(h1_bone, human_bone) < 11.0


def test_clamping_to_joint_limits():
    model = il.load_model()
    wild = np.full((1, 19), 10.0)
    np.testing.assert_allclose(il.clamp_to_joint_limits(wild, model)[0], model.jnt_range[1:, 1])
    np.testing.assert_allclose(il.clamp_to_joint_limits(-wild, model)[0], model.jnt_range[1:, 0])


def test_angles_past_180_degrees_stay_continuous_and_in_range():
    """atan2 wraps at +-180 degrees: the shoulder yaw 170, 179, -179, -170 is the arm turning
    on to 181 and 190 (within H1's left shoulder yaw range, -74.5 to 255 deg), not a jump to the
    opposite limit; a trajectory that lies outside the range as written but inside it one turn
    on is turned."""
    model = il.load_model()
    col = il.JOINT_NAMES.index
    q = np.zeros((4, 19))
    q[:, col("left_shoulder_yaw")] = np.radians([170, 179, -179, -170])
    q[:, col("right_shoulder_yaw")] = np.radians([-100, -110, -120, -130])  # range -255..74.5
    q[:, col("left_shoulder_roll")] = np.radians(-200)                       # = +160, range -19..178
    out = np.degrees(il.unwrap_joint_angles(q, model))
    np.testing.assert_allclose(out[:, col("left_shoulder_yaw")], [170, 179, 181, 190], atol=1e-9)
    np.testing.assert_allclose(out[:, col("right_shoulder_yaw")], [-100, -110, -120, -130], atol=1e-9)
    np.testing.assert_allclose(out[:, col("left_shoulder_roll")], 160, atol=1e-9)
    np.testing.assert_allclose(np.delete(out, [col("left_shoulder_yaw"), col("right_shoulder_yaw"),
                                               col("left_shoulder_roll")], axis=1), 0)


def test_arms_overhead_retarget_without_a_flip():
    """The library's overhead claps raise both arms past 180 degrees of shoulder pitch and yaw;
    before unwrap_joint_angles the clamp threw them to the opposite limits for a few frames (a
    329-degree jump of the target in one step). Now no joint target moves more than 12 degrees
    in a 20 ms step."""
    clip, _ = il.retarget(il.load_amass(Path(__file__).resolve().parent / "clips" / "library" / "overhead_claps.npz"))
    assert np.degrees(np.abs(np.diff(clip.joints, axis=0))).max() < 12.0


def test_pelvis_turn_beyond_the_hip_range_moves_into_the_torso():
    model = il.load_model()
    joints = np.zeros((1, 19))
    col = il.JOINT_NAMES.index
    joints[0, col("left_hip_yaw")] = joints[0, col("right_hip_yaw")] = -0.7   # pelvis turned 0.7 left
    pelvis = il.rot("z", np.array([0.7]))
    new, new_pelvis = il.shift_yaw_to_torso(joints, pelvis, model)
    assert new[0, col("left_hip_yaw")] == pytest.approx(-0.43)               # now within range
    assert new[0, col("torso")] == pytest.approx(0.27)
    torso_before = pelvis[0] @ il.rot("z", joints[0, col("torso")])
    torso_after = new_pelvis[0] @ il.rot("z", new[0, col("torso")])
    np.testing.assert_allclose(torso_after, torso_before, atol=1e-12)         # chest unchanged
    thigh_before = pelvis[0] @ il.rot("z", joints[0, col("left_hip_yaw")])
    thigh_after = new_pelvis[0] @ il.rot("z", new[0, col("left_hip_yaw")])
    np.testing.assert_allclose(thigh_after, thigh_before, atol=1e-12)         # legs unchanged


# ------------------------------------------------------------------------------ Eq. (1)

def test_eq1_printed_quaternion_map_disagrees_with_R_c_about_x_and_the_consistent_one_agrees():
    v = np.random.default_rng(0).normal(size=(3, 5))
    for axis, paper_ok in (([1, 0, 0], False), ([0, 1, 0], True), ([0, 0, 1], True)):
        q_wxyz = quat_about(axis, 1.0)
        q_xyzw = q_wxyz[[1, 2, 3, 0]]
        lhs = il.R_C @ il.quat_to_matrix(q_wxyz[None])[0] @ v          # R_c R(q) v
        for qmap, should_agree in ((il.quat_map_consistent, True), (il.quat_map_paper, paper_ok)):
            mapped = qmap(q_xyzw)
            rhs = il.quat_to_matrix(mapped[[3, 0, 1, 2]][None])[0] @ il.R_C @ v   # R(q') R_c v
            assert np.allclose(lhs, rhs) == should_agree, (axis, qmap.__name__)
    # the printed map's error grows with the angle about x: 1 rad of roll is badly wrong
    q = quat_about([1, 0, 0], 1.0)[[1, 2, 3, 0]]
    paper, good = il.quat_map_paper(q), il.quat_map_consistent(q)
    err = il.quat_angle_deg(paper[[3, 0, 1, 2]][None], good[[3, 0, 1, 2]][None])[0]
    assert err == pytest.approx(np.degrees(2.0), abs=1e-6)     # twice the roll angle


def test_clip_to_unity_converts_positions_and_degrees():
    clip = il.standing_clip(1.0)
    unity = il.clip_to_unity(clip)
    np.testing.assert_allclose(unity["pelvis_pos"][0], [-clip.pelvis_pos[0, 1], clip.pelvis_pos[0, 2],
                                                        clip.pelvis_pos[0, 0]])
    np.testing.assert_allclose(unity["joints_deg"], np.degrees(clip.joints))
    with pytest.raises(ValueError, match="quaternion_map must be one of"):
        il.clip_to_unity(clip, "nonsense")


# ------------------------------------------------------------------------------ H2O importer

def write_h2o(folder, T=6, fps="30", dof_columns=19):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    dof = rng.uniform(-0.2, 0.2, (T, dof_columns))
    q = np.tile([0.0, 0.0, 0.7071068, 0.7071068], (T, 1))     # x y z w: 90 deg yaw
    pos = np.tile([0.0, 0.0, 1.05], (T, 1))
    for name, arr in (("dof.csv", dof), ("root_rot.csv", q), ("root_trans_offset.csv", pos)):
        header = ",".join(str(i) for i in range(arr.shape[1]))
        np.savetxt(folder / name, arr, delimiter=",", header=header, comments="")
    if fps is not None:
        (folder / "fps.txt").write_text(fps)
    return dof


def test_h2o_importer_reads_a_folder(tmp_path):
    dof = write_h2o(tmp_path / "wave_left99_poses", T=6, fps="30")
    clip = il.load_h2o_folder(tmp_path / "wave_left99_poses")
    np.testing.assert_allclose(clip.joints, dof)
    assert len(clip.time) == 6 and clip.duration == pytest.approx(5 / 30)
    np.testing.assert_allclose(clip.pelvis_quat[0], quat_about([0, 0, 1], np.pi / 2), atol=1e-6)
    write_h2o(tmp_path / "no_fps", fps=None)
    assert il.load_h2o_folder(tmp_path / "no_fps").duration == pytest.approx(5 / 30)  # 30 fps


@pytest.mark.parametrize("make, message", [
    (lambda f: write_h2o(f, dof_columns=18), "has 18 columns, expected 19"),
    (lambda f: (write_h2o(f), (f / "root_rot.csv").unlink()), "root_rot.csv: missing"),
    (lambda f: (write_h2o(f), (f / "fps.txt").write_text("fast")), "expected a number"),
    (lambda f: (write_h2o(f), (f / "dof.csv").write_text("0,1\n")), "no data rows"),
])
def test_h2o_importer_errors(tmp_path, make, message):
    folder = tmp_path / "clip"
    make(folder)
    with pytest.raises(il.MotionFileError, match=message):
        il.load_h2o_folder(folder)


def test_h2o_importer_mismatched_lengths(tmp_path):
    write_h2o(tmp_path / "clip", T=6)
    rows = (tmp_path / "clip" / "dof.csv").read_text().splitlines()
    (tmp_path / "clip" / "dof.csv").write_text("\n".join(rows[:-1]) + "\n")
    with pytest.raises(il.MotionFileError, match="different numbers of frames"):
        il.load_h2o_folder(tmp_path / "clip")


@pytest.mark.skipif(not REAL_CLIPS.is_dir(), reason="../shared/real_clips is not here")
def test_real_h2o_clips_import_and_play():
    for name in il.MOTIONS:
        path = il.find_motion(name, REAL_CLIPS)
        clip, report = il.load_motion(path, dt=0.02)
        assert report is None and clip.duration > 5.0
        assert np.abs(clip.pelvis_pos[:, 2] - 1.05).max() < 0.05     # H1 pelvis height
    env = il.InstructionEnv(il.Config(num_envs=2, threads=1, k_b=0.0),
                            il.load_motion(il.find_motion("guitar", REAL_CLIPS))[0])
    for _ in range(20):
        obs, *_ = env.step(np.zeros((2, 19)))
    assert np.all(np.isfinite(obs)) and env.faults == 0


# ------------------------------------------------------------------------------ clip files

def test_clip_file_roundtrip_and_errors(tmp_path):
    clip = _waving_clip()
    il.save_clip(clip, tmp_path / "wave.clip.npz", source="test")
    back = il.load_clip_file(tmp_path / "wave.clip.npz")
    np.testing.assert_array_equal(back.joints, clip.joints)
    np.testing.assert_allclose(back.pelvis_quat, clip.pelvis_quat)
    (tmp_path / "broken.clip.npz").write_bytes(b"not a zip")
    with pytest.raises(il.MotionFileError, match=r"broken.clip.npz: not an .npz file"):
        il.load_motion(tmp_path / "broken.clip.npz")
    with pytest.raises(il.MotionFileError, match="no such file or folder"):
        il.load_motion(tmp_path / "nothing.bvh")
    assert not list(tmp_path.glob("*.tmp*"))


def test_a_motion_read_twice_is_a_fresh_copy_and_a_changed_file_is_read_again(tmp_path):
    path = tmp_path / "wave.clip.npz"
    il.save_clip(_waving_clip(), path, source="test")
    first, _ = il.load_motion(path)
    first.joints[:] = 0.0                          # the caller's copy, not the cache's
    again, _ = il.load_motion(path)
    assert np.abs(again.joints).max() > 0.1
    changed = _waving_clip()
    changed.joints[:, 0] += 0.05
    il.save_clip(changed, path, source="test")     # a new file (new mtime, rename)
    os.utime(path, ns=(1, 1))                      # (even where the clock is coarse)
    np.testing.assert_allclose(il.load_motion(path)[0].joints, changed.joints)


def _forget_in_process(path):
    """As a new process would: the in-process cache no longer holds path."""
    for key in [k for k in il._LOADED if k[0] == str(path.resolve())]:
        del il._LOADED[key]


def test_a_prepared_clip_is_kept_on_disk_and_read_back_the_same(tmp_path, monkeypatch):
    monkeypatch.setattr(il, "CLIP_CACHE", str(tmp_path / "cache"))
    path = tmp_path / "punches.npz"
    path.write_bytes((LIBRARY / "punches.npz").read_bytes())
    first, report = il.load_motion(path, dt=0.02)
    cached = list((tmp_path / "cache").glob("punches-*.prepared"))
    assert len(cached) == 1 and not list((tmp_path / "cache").glob("*.tmp"))
    _forget_in_process(path)
    read_motion = il._read_motion

    def prepared_again(*args):
        raise AssertionError("the clip was retargeted again")
    monkeypatch.setattr(il, "_read_motion", prepared_again)
    again, report_again = il.load_motion(path, dt=0.02)
    for key in ("time", "joints", "pelvis_pos", "pelvis_quat"):
        np.testing.assert_array_equal(getattr(again, key), getattr(first, key))
    assert again.name == first.name and report_again == report
    # a damaged cache file is prepared again and replaced
    monkeypatch.setattr(il, "_read_motion", read_motion)
    cached[0].write_bytes(b"half a file")
    _forget_in_process(path)
    np.testing.assert_array_equal(il.load_motion(path, dt=0.02)[0].joints, first.joints)
    with np.load(cached[0]) as data:
        np.testing.assert_array_equal(data["joints"], first.joints)
    # other settings, other bytes, edited retargeting code: another cache file
    settings = (0.02, False)
    other = tmp_path / "other" / "punches.npz"
    other.parent.mkdir()
    other.write_bytes((LIBRARY / "reach_forward.npz").read_bytes())
    assert il._cache_file(path, settings) == cached[0]
    assert il._cache_file(path, (None,) + settings[1:]) != cached[0]
    assert il._cache_file(other, settings) != cached[0]
    monkeypatch.setattr(il, "_code_version", lambda: "an edited section 11")
    assert il._cache_file(path, settings) != cached[0]


def test_clips_prepared_side_by_side_are_those_prepared_one_by_one(tmp_path, monkeypatch):
    """A motion set not yet in the clip cache is prepared by one worker process per core
    (issue 36: a fresh fine-tune's 66 rehearsed clips); the clips are the same as one process
    makes them, and a malformed file among them gets its own message from load_motions."""
    folder = tmp_path / "motions"
    folder.mkdir()
    for name in ("punches", "reach_forward", "march"):
        (folder / f"{name}.npz").write_bytes((LIBRARY / f"{name}.npz").read_bytes())
    monkeypatch.setattr(il, "CLIP_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(il, "usable_cores", lambda: 2)
    said = []
    cfg = il.Config(motions=str(folder))
    side_by_side = il.load_motions(cfg, log=said.append)
    assert said and said[0].startswith("preparing 3 clips on 2 cores")
    assert len(list((tmp_path / "cache").glob("*.prepared"))) == 3   # the workers wrote them
    for path in folder.iterdir():
        _forget_in_process(path)
    monkeypatch.setattr(il, "CLIP_CACHE", "")                        # one by one, no cache
    one_by_one = il.load_motions(cfg, log=said.append)
    assert said[1].startswith("prepared 3 clips in ")
    assert len(said) == 2 and list(side_by_side) == list(one_by_one)
    for name, clip in one_by_one.items():
        for key in ("time", "joints", "pelvis_pos", "pelvis_quat"):
            np.testing.assert_array_equal(getattr(side_by_side[name], key), getattr(clip, key))
    # a file no worker can read: the caller's own message, naming it
    (folder / "broken.npz").write_bytes(b"not a zip file")
    monkeypatch.setattr(il, "CLIP_CACHE", str(tmp_path / "cache2"))
    with pytest.raises(il.MotionFileError, match="broken.npz"):
        il.load_motions(cfg, log=said.append)


def test_the_clip_cache_s_corners_are_a_cache_s(tmp_path, monkeypatch):
    """Issue 34: an entry of any kind that is not a plain file is passed over (one warning);
    a quoted tilde is the home folder; a cache in the clips folder is not read as clips; a
    long name is cached; the key covers the preamble and MuJoCo's version."""
    clips = tmp_path / "clips"
    clips.mkdir()
    path = clips / ("w" * 240 + ".clip.npz")
    il.save_clip(_waving_clip(), path, source="test")
    monkeypatch.setattr(il, "CLIP_CACHE", str(clips))            # the cache in the clips folder
    il.load_motion(path)
    entry, = [p for p in clips.iterdir() if p != path]
    assert entry.suffix == ".prepared" and len(entry.name) < 120
    assert list(il.motion_paths(str(clips))) == [path.name.removesuffix(".clip.npz")]
    for kind in ("folder", "dangling symlink", "fifo"):
        entry.unlink() if not entry.is_dir() or entry.is_symlink() else entry.rmdir()
        {"folder": entry.mkdir, "fifo": lambda: os.mkfifo(entry),
         "dangling symlink": lambda: entry.symlink_to(tmp_path / "gone")}[kind]()
        _forget_in_process(path)
        monkeypatch.setattr(il, "_CACHE_WARNED", [])
        with pytest.warns(UserWarning, match="is not a regular file"):
            np.testing.assert_allclose(il.load_motion(path)[0].joints, _waving_clip().joints)
    entry.unlink()
    monkeypatch.setenv("INSTRUCTION_LEARNING_CACHE", "~/some cache")
    code = "import instruction_learning as il; print(il.CLIP_CACHE)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=Path(il.__file__).parent).stdout.strip()
    assert out == str(Path.home() / "some cache")
    il._code_version.cache_clear()
    source = Path(il.__file__).read_text()
    preamble = source[:source.index("# 1. Configuration")]
    assert "JOINT_NAMES = (" in preamble
    monkeypatch.setattr(il.mujoco, "__version__", "0.0.0")
    key = il._code_version()
    il._code_version.cache_clear()
    monkeypatch.undo()
    assert il._code_version() != key              # another MuJoCo: another key
    # an entry of another code version is removed when the next one is written
    old = clips / "old-0123456789abcdef01234567.prepared"
    old.write_bytes(b"from another version")
    monkeypatch.setattr(il, "CLIP_CACHE", str(clips))
    monkeypatch.setattr(il, "_PRUNED", [])
    _forget_in_process(path)
    il.load_motion(path)
    assert not old.exists() and len(list(clips.glob("*.prepared"))) == 1


def test_a_clip_cache_that_cannot_be_written_is_skipped_with_a_warning(tmp_path, monkeypatch):
    path = tmp_path / "wave.clip.npz"
    il.save_clip(_waving_clip(), path, source="test")
    monkeypatch.setattr(il, "CLIP_CACHE", "/dev/full/cache")    # /dev/full is no folder
    monkeypatch.setattr(il, "_CACHE_WARNED", [])
    with pytest.warns(UserWarning, match=r"clip cache /dev/full/cache: not written") as said:
        clip, _ = il.load_motion(path)
        for other in ("b", "c"):                           # one warning per process, not per clip
            il.save_clip(_waving_clip(), tmp_path / f"{other}.clip.npz", source="test")
            il.load_motion(tmp_path / f"{other}.clip.npz")
    assert len([w for w in said if "clip cache" in str(w.message)]) == 1
    for other in ("b", "c"):
        (tmp_path / f"{other}.clip.npz").unlink()
    np.testing.assert_allclose(clip.joints, _waving_clip().joints)
    monkeypatch.setattr(il, "CLIP_CACHE", "")                  # off: nothing written anywhere
    _forget_in_process(path)
    assert il.load_motion(path)[0].name == clip.name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["wave.clip.npz"]


def test_the_seven_motions_are_found_by_name():
    paths = {name: il.find_motion(name) for name in il.MOTIONS}
    assert paths["golf"].name == "golf_drive01_poses.npz"
    assert paths["wave_left"].name == "wave_left16_poses.npz"
    assert il.parse_motions("all") == list(il.MOTIONS)
    assert il.parse_motions("guitar, golf") == ["guitar", "golf"]
    with pytest.raises(ValueError, match="unknown motion"):
        il.parse_motions("golf,dance")


# ------------------------------------------------------------------------------ the seven clips

@pytest.fixture(scope="module")
def shipped():
    """Each shipped clip: the human motion, its forward kinematics, and the H1 clip."""
    out = {}
    for name in il.MOTIONS:
        m = il.load_amass(il.find_motion(name))
        p, _ = il.smpl_forward_kinematics(m)
        clip, report = il.retarget(m, dt=None)
        out[name] = (m, p, clip, report)
    return out


@pytest.mark.slow
def test_shipped_clips_regenerate_from_their_keyframes():
    """The seven and the motion library: every file is what its keyframes give (to 1e-9)."""
    sys.path.insert(0, str(Path(il.__file__).parent / "clips"))
    import make_clips
    specs = make_clips.load_specs()
    assert set(specs) == {il.find_motion(n).name.removesuffix(".npz") for n in il.MOTIONS}
    everything = make_clips.all_specs()
    for folder in (LIBRARY, STRAIGHT):                             # no stray files
        assert set(p.name for _, p, _ in everything.values() if p.parent == folder) == \
            set(p.name for p in folder.glob("*.npz"))
    for name, (spec, path, note) in everything.items():
        arrays = make_clips.author(name, spec, note)
        with np.load(path, allow_pickle=False) as npz:
            for key, value in arrays.items():      # the same up to the last bits (the CPU's)
                assert make_clips.same_values(npz[key], value), f"{name}: {key}"
    assert not make_clips.same_values(np.zeros(3), np.full(3, 1e-6))   # but not a real change


@pytest.mark.slow
def test_raise_pelvis_writes_a_straighter_legged_variant(tmp_path):
    """make_clips --raise-pelvis 0.05: the same motion with the pelvis 5 cm higher at every
    key, so H1's knees bend less (the real H2O clips stand straight-legged); clips/ is left
    alone and the variant goes where --out says."""
    sys.path.insert(0, str(Path(il.__file__).parent / "clips"))
    import make_clips
    with pytest.raises(SystemExit):                       # a variant needs --out
        make_clips.main(["--only", "punches", "--raise-pelvis", "0.05"])
    assert make_clips.main(["--only", "punches", "--raise-pelvis", "0.05",
                            "--out", str(tmp_path)]) == 0
    knee = il.JOINT_NAMES.index("left_knee")
    low, _ = il.load_motion(LIBRARY / "punches.npz")
    high, _ = il.load_motion(tmp_path / "punches_up5cm.npz")
    assert high.pelvis_pos[:, 2].mean() > low.pelvis_pos[:, 2].mean() + 0.02
    assert np.degrees(low.joints[:, knee].mean()) > 25 > np.degrees(high.joints[:, knee].mean())


@pytest.mark.slow
def test_straight_set_stands_every_motion_straighter_with_the_feet_where_they_were():
    """clips/straight/NAME_up4cm: each of the seven and of the library once more, the pelvis
    up to 4 cm higher (no higher than the legs reach), so H1's knees bend less; the ankles
    take exactly the original's path (planted feet stay on the floor) and the family is kept."""
    sys.path.insert(0, str(Path(il.__file__).parent / "clips"))
    import make_clips
    J = il.SMPL_JOINTS.index
    knees = [J("left_knee") - 1, J("right_knee") - 1]              # body_pose has no pelvis
    everything = make_clips.all_specs()
    originals = {n: p for n, (_, p, _) in everything.items() if p.parent != STRAIGHT}
    assert {f"{n}_up4cm.npz" for n in originals} == {p.name for p in STRAIGHT.glob("*.npz")}
    for name, path in originals.items():
        variant = STRAIGHT / f"{name}_up4cm.npz"
        ankles = [J("left_ankle"), J("right_ankle")]
        low, high = (il.smpl_forward_kinematics(il.load_amass(f))[0] for f in (path, variant))
        np.testing.assert_allclose(high[:, ankles], low[:, ankles], atol=1e-6, err_msg=name)
        up = high[:, 0, 2] - low[:, 0, 2]
        assert up.min() > -1e-9 and up.max() < 0.04 + 1e-9 and up.mean() > 0.01, name
        bent, straight = (np.linalg.norm(il.load_amass(f).body_pose[:, knees], axis=-1).mean()
                          for f in (path, variant))        # the SMPL knees' bend, rad
        assert np.degrees(bent - straight) > 5, name
        assert "SYNTHETIC" in il.load_amass(variant).source
        assert ex.motion_family(name, path) == ex.motion_family(variant.stem, variant) or \
            ex.motion_family(variant.stem, variant) == il.PAPER_FAMILY[
                next(k for k, v in il.MOTIONS.items() if name.startswith(v))]


@pytest.mark.slow
def test_shipped_clips_are_marked_as_synthetic_and_have_the_right_durations(shipped):
    for name, (m, p, clip, report) in shipped.items():
        assert "SYNTHETIC STAND-IN" in m.source
        assert m.fps == 100.0
        assert abs(clip.duration - ORIGINAL_SECONDS[name]) / ORIGINAL_SECONDS[name] < 0.15


@pytest.mark.slow
def test_shipped_human_motions_keep_the_feet_planted_and_move_smoothly(shipped):
    J = il.SMPL_JOINTS.index
    for name, (m, p, clip, report) in shipped.items():
        for side in ("left", "right"):
            ankle = p[:, J(f"{side}_ankle")]
            assert np.linalg.norm(ankle[:, :2] - ankle[0, :2], axis=1).max() < 0.01, name
            assert np.ptp(ankle[:, 2]) < 0.01, name
        R = il.axis_angle_to_matrix(np.concatenate([m.root_orient[:, None], m.body_pose], 1))
        turn = np.arccos(np.clip((np.trace(np.swapaxes(R[:-1], -1, -2) @ R[1:], axis1=-2,
                                           axis2=-1) - 1) / 2, -1, 1))  # frame-to-frame angle
        assert turn.max() < 0.3, (name, turn.max())   # rad per 10 ms: no jumps
        assert np.abs(np.diff(m.body_pose, axis=0)).max() < 0.3   # axis-angle kept continuous
        # within a human range: each joint's rotation from the rest pose, degrees
        rest_angle = np.degrees(np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2,
                                                  -1, 1)))
        limits = {"knee": 140, "elbow": 150, "spine": 30, "neck": 30, "head": 30, "hip": 90,
                  "ankle": 45, "collar": 1, "wrist": 1, "foot": 1, "shoulder": 180}
        for j, joint in enumerate(il.SMPL_JOINTS[1:], start=1):
            limit = next(v for k, v in limits.items() if k in joint)
            assert rest_angle[:, j].max() <= limit, (name, joint, rest_angle[:, j].max())


@pytest.mark.slow
def test_feet_rest_on_the_floor_after_retargeting(shipped):
    for name, (m, p, clip, report) in shipped.items():
        _, lowest = il.h1_kinematics(clip.joints, clip.pelvis_pos, clip.pelvis_quat)
        np.testing.assert_allclose(lowest.min(axis=1), 0.0, atol=1e-9)   # lower foot on it
        assert report.mean_keypoint_error < 0.2, name


def _chest_yaw(m):
    _, G = il.smpl_forward_kinematics(m)
    chest = G[:, il.SMPL_JOINTS.index("spine3")] @ il.SMPL_TO_H1.T
    return np.degrees(np.unwrap(np.arctan2(chest[:, 1, 0], chest[:, 0, 0])))


@pytest.mark.slow
def test_golf_drive_is_a_golf_drive(shipped):
    m, p, clip, _ = shipped["golf"]
    J = il.SMPL_JOINTS.index
    yaw = _chest_yaw(m)
    assert yaw.min() < -60 and yaw.max() > 60        # backswing and follow-through turns
    hands = (p[:, J("left_wrist")] + p[:, J("right_wrist")]) / 2
    assert np.linalg.norm(p[:, J("left_wrist")] - p[:, J("right_wrist")], axis=1).max() < 0.08
    top = np.argmin(yaw)
    assert hands[top, 2] > p[top, J("right_shoulder")].max() - 0.01 or \
        hands[top, 2] > p[top, J("right_shoulder"), 2]        # hands above the right shoulder
    assert hands[top, 1] < p[top, 0, 1]                       # ... on the right
    finish = np.argmax(yaw)
    assert hands[finish, 2] > p[finish, J("left_shoulder"), 2] and hands[finish, 1] > p[finish, 0, 1]
    down = np.argmin(np.abs(yaw[top:finish])) + top           # impact: yaw crosses 0
    assert (down - top) / m.fps < 0.5                          # a fast downswing
    pelvis = p[:, 0]
    assert np.ptp(pelvis[:, 1]) > 0.08                         # the weight shifts


@pytest.mark.slow
def test_tennis_forehand_rotates_the_trunk_and_shifts_the_weight(shipped):
    m, p, _, _ = shipped["tennis"]
    J = il.SMPL_JOINTS.index
    assert np.ptp(_chest_yaw(m)) > 45
    assert np.ptp(p[:, 0, 1]) > 0.1                           # weight transfer, side to side
    hand = p[:, J("left_wrist")]
    assert np.ptp(hand[:, 1]) > 0.6 and hand[:, 2].max() > p[:, J("right_shoulder"), 2].max() - 0.1


def _dominant_frequency(signal, fps):
    signal = signal - signal.mean()
    spectrum = np.abs(np.fft.rfft(signal))
    freqs = np.fft.rfftfreq(len(signal), 1 / fps)
    return freqs[np.argmax(spectrum[1:]) + 1]


@pytest.mark.slow
def test_guitar_strums_at_two_to_four_hertz(shipped):
    m, p, _, _ = shipped["guitar"]
    J = il.SMPL_JOINTS.index
    playing = slice(int(2 * m.fps), int(8 * m.fps))
    strum = p[playing, J("right_wrist"), 2]
    assert np.ptp(strum) >= 0.10
    assert 2.0 <= _dominant_frequency(strum, m.fps) <= 4.0
    neck = p[playing, J("left_wrist")] - p[playing, 0]
    assert neck[:, 1].min() > 0.3                              # out to the left
    chest = p[playing, J("spine3"), 2]
    assert np.all(np.abs(p[playing, J("left_wrist"), 2] - chest) < 0.25)   # at chest height


@pytest.mark.slow
def test_violin_bows_at_least_30_cm_with_the_left_arm_raised(shipped):
    m, p, _, _ = shipped["violin"]
    J = il.SMPL_JOINTS.index
    playing = slice(int(2 * m.fps), int(10 * m.fps))
    bow = p[playing, J("right_wrist")]
    assert np.linalg.norm(bow.max(axis=0) - bow.min(axis=0)) >= 0.30
    left = p[playing, J("left_wrist")]
    assert np.all(left[:, 2] > p[playing, J("left_shoulder"), 2] - 0.1)   # raised
    assert np.all(left[:, 0] - p[playing, 0, 0] > 0.25)                   # forward
    assert np.ptp(_chest_yaw(m)[playing]) > 5                             # trunk sway


@pytest.mark.slow
@pytest.mark.parametrize("name, sides", [("wave_both", ("left", "right")),
                                         ("wave_left", ("left",)), ("wave_right", ("right",))])
def test_waves_raise_the_named_arms_and_wave_at_one_to_three_hertz(shipped, name, sides):
    m, p, _, _ = shipped[name]
    J = il.SMPL_JOINTS.index
    waving = slice(int(2 * m.fps), int(8 * m.fps))
    for side in ("left", "right"):
        hand, shoulder = p[waving, J(f"{side}_wrist")], p[waving, J(f"{side}_shoulder")]
        if side in sides:
            assert np.all(hand[:, 2] > shoulder[:, 2])
            assert 1.0 <= _dominant_frequency(hand[:, 1], m.fps) <= 3.0
            assert np.ptp(hand[:, 1]) > 0.1
        else:
            assert np.all(hand[:, 2] < shoulder[:, 2] - 0.2)   # the other arm hangs


# ------------------------------------------------------------------------------ the library

LIBRARY = Path(il.__file__).parent / "clips" / "library"
STRAIGHT = Path(il.__file__).parent / "clips" / "straight"


@pytest.fixture(scope="module")
def library():
    """Each library motion: the human motion, its joint positions and world rotations, and
    its family (from the file's note)."""
    out = {}
    for path in sorted(LIBRARY.glob("*.npz")):
        m = il.load_amass(path)
        p, G = il.smpl_forward_kinematics(m)
        out[m.name] = (m, p, G, m.source.split("Family: ")[1].split(".")[0])
    return out


@pytest.mark.slow
def test_the_library_has_twenty_motions_in_families_all_marked_synthetic(library):
    assert len(library) >= 20
    families = {family for *_, family in library.values()}
    assert len(families) >= 7 and all(
        sum(f == family for *_, f in library.values()) >= 2 for family in families)
    for name, (m, *_ ) in library.items():
        assert m.source.startswith("SYNTHETIC, not motion capture") and m.fps == 100.0, name
    assert not set(library) & {il.find_motion(n).name.removesuffix(".npz") for n in il.MOTIONS}


@pytest.mark.slow
def test_library_feet_stand_still_on_the_floor_and_the_body_stays_clear_of_itself(library):
    """A foot moves only while lifted; joints stay in a human range; no jumps; the hands never
    pass through each other or into the trunk."""
    J = il.SMPL_JOINTS.index
    limits = {"knee": 140, "elbow": 150, "spine": 30, "neck": 35, "head": 35, "hip": 120,
              "ankle": 45, "collar": 1, "wrist": 1, "foot": 1, "shoulder": 180}
    for name, (m, p, G, _) in library.items():
        ankles = p[:, [J("left_ankle"), J("right_ankle")]]
        lift = ankles[:, :, 2] - ankles[:, :, 2].min()
        down = (lift[1:] < 0.002) & (lift[:-1] < 0.002)
        speed = np.linalg.norm(np.diff(ankles[:, :, :2], axis=0), axis=-1) * m.fps
        assert speed[down].max(initial=0) < 0.01, name                  # no sliding
        assert (lift < 0.002).any(axis=1).all(), name                   # never both up
        R = il.axis_angle_to_matrix(np.concatenate([m.root_orient[:, None], m.body_pose], 1))
        step = np.arccos(np.clip((np.trace(np.swapaxes(R[:-1], -1, -2) @ R[1:], axis1=-2,
                                           axis2=-1) - 1) / 2, -1, 1))
        assert step.max() < 0.3, name
        angle = np.degrees(np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))
        for j, joint in enumerate(il.SMPL_JOINTS[1:], start=1):
            limit = next(v for k, v in limits.items() if k in joint)
            assert angle[:, j].max() <= limit, (name, joint, angle[:, j].max())
        wrists = p[:, [J("left_wrist"), J("right_wrist")]]
        assert np.linalg.norm(wrists[:, 0] - wrists[:, 1], axis=1).min() > 0.05, name
        base, top = p[:, 0], p[:, J("neck")]                            # the trunk's axis
        axis = top - base
        for w in (wrists[:, 0], wrists[:, 1]):
            s = np.clip(np.sum((w - base) * axis, 1) / np.sum(axis * axis, 1), 0, 1)
            assert np.linalg.norm(w - base - s[:, None] * axis, axis=1).min() > 0.10, name
        pelvis_axes = G[:, 0] @ il.SMPL_TO_H1.T         # legs never cross: the left ankle
        left = np.sum((ankles[:, 0] - ankles[:, 1]) * pelvis_axes[:, :, 1], axis=1)
        assert left.min() > 0.1, name                   # stays left of the right one


def _yaw(G, joint):
    R = G[:, il.SMPL_JOINTS.index(joint)] @ il.SMPL_TO_H1.T
    return np.degrees(np.unwrap(np.arctan2(R[:, 1, 0], R[:, 0, 0])))


def _trunk_lean(p):
    """Forward (+) and sideways (+ left) lean of the pelvis-to-neck line, degrees."""
    trunk = p[:, il.SMPL_JOINTS.index("neck")] - p[:, 0]
    return (np.degrees(np.arctan2(trunk[:, 0], trunk[:, 2])),
            np.degrees(np.arctan2(trunk[:, 1], trunk[:, 2])))


def _peaks(signal, above):
    """How many separate times signal rises above `above`."""
    high = signal > above
    return int(np.sum(high[1:] & ~high[:-1]) + high[0])


def _lifted_seconds(lift, fps, height):
    """The longest time (s) lift stays above height."""
    best = run = 0
    for up in lift > height:
        run = run + 1 if up else 0
        best = max(best, run)
    return best / fps


def _library_property(name, m, p, G):
    """The property that makes each library motion what it is (True when it holds)."""
    J = il.SMPL_JOINTS.index
    lw, rw = p[:, J("left_wrist")], p[:, J("right_wrist")]
    pelvis, head = p[:, 0], p[:, J("head")]
    forward, side = _trunk_lean(p)
    ankles = p[:, [J("left_ankle"), J("right_ankle")]]
    lift = ankles[:, :, 2] - ankles[:, :, 2].min()
    drop = pelvis[0, 2] - pelvis[:, 2]
    fps = m.fps
    checks = {
        "reach_high": lambda: _peaks(np.minimum(lw[:, 2], rw[:, 2]) - head[:, 2], 0.2) == 3,
        "reach_low": lambda: _peaks(p[:, J("left_knee"), 2] - lw[:, 2], 0.0) == 2 and
        drop.max() > 0.25,                               # the hands below the knees, twice
        "reach_side": lambda: (lw - pelvis)[:, 1].max() > 0.6 and (rw - pelvis)[:, 1].min() < -0.6
        and side.max() > 8 and side.min() < -8,
        "reach_forward": lambda: _peaks(np.minimum((lw - pelvis)[:, 0], (rw - pelvis)[:, 0]),
                                        0.5) == 3,
        "bend_forward": lambda: _peaks(forward, 35) == 2,
        "bend_side": lambda: _peaks(side, 10) == 2 and _peaks(-side, 10) == 2,
        "lean_back": lambda: _peaks(-forward, 18) == 2,
        "knee_bends": lambda: _peaks(drop, 0.25) == 3,
        "squat_hold": lambda: _lifted_seconds(drop, fps, 0.18) > 2.5,
        "squat_reach": lambda: _peaks(drop, 0.15) == 2 and
        _peaks(np.minimum(lw[:, 2], rw[:, 2]) - head[:, 2], 0.2) == 2,
        "trunk_turns": lambda: _peaks(_yaw(G, "spine3"), 50) == 2 and
        _peaks(-_yaw(G, "spine3"), 50) == 2,
        "twist_arms_out": lambda: np.ptp(_yaw(G, "spine3") - _yaw(G, "pelvis")) > 80 and
        np.ptp(_yaw(G, "pelvis")) < 1 and np.linalg.norm(lw - rw, axis=1).max() > 1.2,
        "look_around": lambda: np.ptp(_yaw(G, "head")) > 150,
        "weight_shift": lambda: _peaks(pelvis[:, 1], 0.1) == 2 and _peaks(-pelvis[:, 1], 0.1) == 2
        and lift.max() < 0.002,
        "step_side": lambda: np.ptp(ankles[:, 0, 1]) > 0.15 and lift[:, 0].max() > 0.05 and
        _peaks(lift[:, 0], 0.03) == 2 and lift[:, 1].max() < 0.002,
        "step_forward": lambda: np.ptp(ankles[:, 1, 0]) > 0.2 and _peaks(lift[:, 1], 0.05) == 2
        and lift[:, 0].max() < 0.002,
        "march": lambda: _peaks(lift[:, 0], 0.08) == 2 and _peaks(lift[:, 1], 0.08) == 2,
        "stand_left_leg": lambda: _lifted_seconds(lift[:, 1], fps, 0.12) > 2.5 and
        lift[:, 0].max() < 0.002,
        "stand_right_leg": lambda: _lifted_seconds(lift[:, 0], fps, 0.12) > 2.5 and
        lift[:, 1].max() < 0.002,
        "knee_raises": lambda: all(_peaks(p[:, J(f"{s}_knee"), 2] - p[:, J(f"{s}_hip"), 2],
                                          -0.15) == 2 for s in ("left", "right")),
        "punches": lambda: all(_peaks(w[:, 0] - pelvis[:, 0], 0.3) >= 8 for w in (lw, rw)) and
        1.8 <= _dominant_frequency((lw - pelvis)[150:550, 0], fps) <= 2.5,
        "arm_circles": lambda: all(np.ptp(w[150:550, a]) > 0.25 for w in (lw, rw) for a in (0, 2))
        and 1.2 <= _dominant_frequency(lw[150:550, 2], fps) <= 1.8,
        "overhead_claps": lambda: _peaks((np.linalg.norm(lw - rw, axis=1) < 0.12) &
                                         (lw[:, 2] > head[:, 2] + 0.2), 0.5) == 3,
        "throw": lambda: (np.linalg.norm(np.diff(rw, axis=0), axis=1) * fps).max() > 3.0 and
        np.ptp(_yaw(G, "spine3")) > 80 and np.ptp(pelvis[:, 0]) > 0.1,
        "twist_punch": lambda: np.ptp(_yaw(G, "spine3")) > 90 and
        _peaks(np.maximum((lw - pelvis)[:, 0], (rw - pelvis)[:, 0]), 0.35) >= 6,
        "lunge_reach": lambda: np.ptp(ankles[:, 0, 0]) > 0.25 and drop.max() > 0.08 and
        np.minimum(lw[:, 2], rw[:, 2]).max() > p[:, J("left_shoulder"), 2].max(),
    }
    assert name in checks, f"{name}: the library motion has no property test"
    return checks[name]()


@pytest.mark.slow
def test_each_library_motion_does_what_its_name_says(library):
    failed = [name for name, (m, p, G, _) in library.items() if not _library_property(name, m, p, G)]
    assert not failed


# ------------------------------------------------------------------------------ commands

@pytest.mark.slow
def test_clips_command_reports_every_motion(tmp_path):
    result = run_cli("clips", "--json", str(tmp_path / "clips.json"))
    assert result.returncode == 0, result.stderr
    report = json.loads((tmp_path / "clips.json").read_text())
    assert list(report) == list(il.MOTIONS)
    assert all(0 < r["mean_keypoint_error"] < 0.2 for r in report.values())
    # an H1 clip: where its soles are and its largest steps per frame, data and prepared
    clip = il.load_motion(il.find_motion("wave_left"), dt=None)[0]
    clip = il.Clip("w", clip.time[:60], clip.joints[:60], clip.pelvis_pos[:60],
                   clip.pelvis_quat[:60])
    clip.pelvis_pos[30:, 0] += 0.05                      # a 5 cm jump of the pelvis at frame 30
    il.save_clip(clip, tmp_path / "w.clip.npz")
    result = run_cli("clips", "--motions", str(tmp_path / "w.clip.npz"),
                     "--json", str(tmp_path / "h1.json"))
    assert result.returncode == 0, result.stderr
    row = json.loads((tmp_path / "h1.json").read_text())["w"]
    assert row["pelvis_step_max_data"] == pytest.approx(0.05, abs=0.005)
    assert row["joint_step_max_data"] == pytest.approx(np.abs(np.diff(clip.joints, axis=0)).max())
    assert 0 < row["pelvis_step_max"] and "largest step per frame" in result.stdout


@pytest.mark.slow
def test_show_command_writes_a_gif_and_a_plot(tmp_path):
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    result = subprocess.run([sys.executable, "experiments.py", "show", "wave_left",
                             "--video", str(tmp_path / "w.gif"), "--plot", str(tmp_path / "w.png"),
                             "--seconds", "0.3", "--fps", "10", "--width", "96", "--height", "72"],
                            capture_output=True, text=True, timeout=300 * HANG, env=env)
    assert result.returncode == 0, result.stderr
    import imageio.v3 as iio
    frames = iio.imread(tmp_path / "w.gif", index=None)
    assert frames.shape[0] == 4 and frames.shape[1:3] == (72, 96)
    assert (tmp_path / "w.png").stat().st_size > 10000
    assert frames.std() > 5        # not a blank image


@pytest.mark.slow
def test_convert_command_and_its_errors(tmp_path):
    out = tmp_path / "golf.clip.npz"
    result = run_cli("convert", "clips/golf_drive01_poses.npz", str(out))
    assert result.returncode == 0, result.stderr
    assert "mean keypoint error" in result.stdout
    clip = il.load_clip_file(out)
    assert clip.duration == pytest.approx(6.9)
    result = run_cli("convert", str(tmp_path / "missing_poses.npz"), str(tmp_path / "x.clip.npz"))
    assert result.returncode == 2 and "no such file" in result.stderr
    assert "Traceback" not in result.stderr
    result = run_cli("convert", "clips/golf_drive01_poses.npz", str(tmp_path / "x.npz"))
    assert result.returncode == 2 and "must end in .clip.npz" in result.stderr


# ============================================================================== PPO, curriculum, training

import signal
import time as _time

import torch


def test_gae_on_a_hand_computed_example():
    gamma, lam = 0.9, 0.5
    rewards = np.array([[1.0], [1.0], [1.0]])
    values = np.array([[0.5], [0.6], [0.7]])
    # step 1 terminates (no future); step 2 continues into V = 2 (end of rollout)
    next_values = np.array([[0.6], [0.0], [2.0]])
    dones = np.array([[0.0], [1.0], [0.0]])
    adv, ret = il.gae(rewards, values, next_values, dones, gamma, lam)
    d2 = 1 + 0.9 * 2.0 - 0.7            # 2.1
    d1 = 1 + 0.0 - 0.6                  # 0.4, terminal: the chain stops here
    d0 = 1 + 0.9 * 0.6 - 0.5            # 1.04
    np.testing.assert_allclose(adv[:, 0], [d0 + 0.45 * d1, d1, d2])
    np.testing.assert_allclose(ret, adv + values)


def test_gae_bootstraps_a_truncated_episode_from_its_final_value():
    # a truncated step carries V(final obs) in next_values, but the chain still stops
    adv, _ = il.gae(np.array([[1.0], [0.0]]), np.array([[0.0], [5.0]]),
                    np.array([[3.0], [0.0]]), np.array([[1.0], [0.0]]), 0.5, 1.0)
    assert adv[0, 0] == pytest.approx(1 + 0.5 * 3.0)


def test_clipped_surrogate():
    ratio = torch.tensor([0.5, 1.0, 1.1, 1.5, 1.5, 0.5])
    adv = torch.tensor([1.0, 1.0, 1.0, 1.0, -1.0, -1.0])
    out = il.clipped_surrogate(ratio, adv, 0.2)
    # A > 0: min(rA, clip(r)A); A < 0: the pessimistic (lower) one
    np.testing.assert_allclose(out.numpy(), [0.5, 1.0, 1.1, 1.2, -1.5, -0.8])
    ratio.requires_grad_(True)
    il.clipped_surrogate(ratio, adv, 0.2).sum().backward()
    # no gradient where clipping is active: r > 1 + eps with A > 0, r < 1 - eps with A < 0
    np.testing.assert_allclose(ratio.grad.numpy(), [1, 1, 1, 0, -1, 0])


@pytest.mark.slow
def test_ppo_loss_runs_and_its_parts_have_the_right_sign():
    cfg = il.Config()
    agent = il.make_agent(cfg)
    obs = torch.randn(64, il.OBS_SIZE)
    with torch.no_grad():
        dist, value = il.policy(agent, obs)
        actions = dist.sample()
        logp = dist.log_prob(actions).sum(-1)
    loss, info = il.ppo_loss(agent, obs, actions, logp, torch.randn(64), value + 1.0, 0.2,
                             0.005, 0.5)
    assert info["value_loss"] == pytest.approx(0.5, rel=1e-4)       # (V - (V + 1))^2 / 2
    assert info["clip_fraction"] == 0.0                             # same policy: ratio 1
    assert info["entropy"] == pytest.approx(19 * (0.5 + 0.5 * np.log(2 * np.pi)), rel=1e-4)
    loss.backward()
    # the sign of the policy term: a step down the loss makes the actions with a positive
    # advantage more likely and those with a negative one less likely
    advantages = torch.where(torch.arange(64) < 32, 1.0, -1.0)
    optimizer = torch.optim.SGD(agent.parameters(), lr=1e-3)
    loss, _ = il.ppo_loss(agent, obs, actions, logp, advantages, value, 0.2, 0.0, 0.0)
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    with torch.no_grad():
        change = il.policy(agent, obs)[0].log_prob(actions).sum(-1) - logp
    assert change[:32].mean() > 0 > change[32:].mean()
    # and of the entropy bonus: with no advantage, a step widens the policy
    loss, before = il.ppo_loss(agent, obs, actions, logp, torch.zeros(64), value, 0.2, 1.0, 0.0)
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    after = il.ppo_loss(agent, obs, actions, logp, torch.zeros(64), value, 0.2, 1.0, 0.0)[1]
    assert after["entropy"] > before["entropy"]


def test_network_sizes_are_the_papers():
    agent = il.make_agent(il.Config())
    actor = [m for m in agent["actor"] if isinstance(m, torch.nn.Linear)]
    critic = [m for m in agent["critic"] if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in actor] == [(46, 512), (512, 512),
                                                              (512, 512), (512, 19)]
    assert [(m.in_features, m.out_features) for m in critic] == [(46, 128), (128, 128), (128, 1)]


def test_running_normaliser_matches_the_batch_statistics():
    rng = np.random.default_rng(0)
    data = rng.normal(3.0, 2.0, (1000, 5))
    norm = il.RunningNorm(5)
    for chunk in np.split(data, 10):
        norm.update(chunk)
    np.testing.assert_allclose(norm.mean, data.mean(0), rtol=1e-4)
    np.testing.assert_allclose(norm.var, data.var(0), rtol=1e-3)
    z = norm(data)
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-3)
    assert np.abs(norm(np.full((1, 5), 1e6))).max() == 5.0          # clipped at +-5


def test_schedule_decays_linearly():
    assert il.schedule(3e-4, 0.0, 0.0) == 3e-4
    assert il.schedule(3e-4, 0.0, 0.5) == pytest.approx(1.5e-4)
    assert il.schedule(0.2, 0.1, 2.0) == pytest.approx(0.1)


def test_curriculum_of_the_paper():
    cur = il.make_curriculum(il.Config())
    assert cur.slots == il.CURRICULUM and not cur.scaled
    assert cur.phase2_start == 10_000_000
    assert cur.slot_steps == (360_000, 36_000)   # 300 s and 30 s at 0.02 s, x 24 copies
    slot = lambda step: il.curriculum_slot(cur, step)  # noqa: E731
    assert slot(0) == (0, "golf", 1)
    assert slot(359_999) == (0, "golf", 1) and slot(360_000) == (1, "golf", 1)
    assert slot(720_000) == (2, "tennis", 1)
    assert slot(4 * 360_000) == (4, "guitar", 1)
    assert slot(12 * 360_000) == (12, "wave_right", 1)
    assert slot(13 * 360_000) == (0, "golf", 1)               # a 4.68 M-step cycle
    assert slot(10_000_000) == (0, "golf", 2)                 # phase 2 starts by itself
    assert slot(10_000_000 + 5 * 36_000) == (5, "violin", 2)


def test_curriculum_subsets_keep_the_pattern_and_short_runs_are_scaled():
    cur = il.make_curriculum(il.Config(motions="guitar,golf"))
    assert cur.slots == ("golf", "golf", "guitar", "golf", "golf")
    short = il.make_curriculum(il.Config(steps=1_200_000))
    assert short.scaled
    assert short.slot_steps[0] * 13 <= 1_000_000 and short.slot_steps[1] * 13 <= 200_000
    seen = {il.curriculum_slot(short, s)[1] for s in range(0, 1_000_000, 1000)}
    assert seen == set(il.MOTIONS)                            # every motion visited


def train_cli(*args, **kw):
    program = "experiments.py" if args and args[0] in il.EXPERIMENT_COMMANDS + ("train",) \
        else "instruction_learning.py"                                     # (as run_cli)
    return subprocess.Popen([sys.executable, program, *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)


SMALL = ["--buffer-size", "960", "--minibatch-size", "480", "--num-envs", "8"]


@pytest.mark.slow
def test_mix_motions_gives_each_copy_its_own_motion_by_the_curriculum_weights(tmp_path):
    """With mix_motions, every episode start draws a clip with the slot weights, and the
    feedforward and the reference each copy gets are its own clip's."""
    stand = il.standing_clip(duration=3.0)
    crouch = il.Clip("crouch", stand.time, stand.joints + 0.05, stand.pelvis_pos - [0, 0, 0.02],
                     stand.pelvis_quat)
    env = small_env([stand, crouch], num_envs=400)
    env.motion_weights = np.array([0.25, 0.75])
    env.reset()
    assert abs((env.clip_id == 1).mean() - 0.75) < 0.08 and not env._one_clip
    ff, p_ref, _ = env.reference(np.zeros(400, dtype=np.int64))
    np.testing.assert_allclose(p_ref[:, 2], np.where(env.clip_id == 1, crouch.pelvis_pos[0, 2],
                                                     stand.pelvis_pos[0, 2]))
    np.testing.assert_allclose(env.qpos[:, 7:], ff, atol=1e-12)     # each starts on its own
    # train: the weights come from the curriculum, the log says so, metrics say 'mixed'
    lines = []
    cfg = il.Config(motions="wave_left,guitar", curriculum="wave_left,guitar,guitar",
                    mix_motions=True, steps=4096, buffer_size=2048, minibatch_size=512,
                    num_envs=8, threads=1, checkpoint_every=10**9)
    il.train(cfg, tmp_path / "run", log=lines.append)
    assert any("wave_left 1/3, guitar 2/3" in line for line in lines)
    metrics = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert {m["motion"] for m in metrics} == {"mixed"}
    # per motion, the episodes each update ended and completed: every episode counted once
    ended = [n for m in metrics for n in m["by_motion"].values()]
    assert {k for m in metrics for k in m["by_motion"]} == {"wave_left", "guitar"}
    assert sum(n[0] for n in ended) == metrics[-1]["episodes"] > 0
    assert all(0 <= n[1] <= n[0] for n in ended)
    # ... and the progress command adds them up per stretch of steps
    import experiments as ex
    progress = ex.training_progress(tmp_path / "run", every=2048)
    assert progress["ends"][-1] == metrics[-1]["step"]
    assert sum(n for per in progress["motions"].values() for n, _ in per) == sum(
        n[0] for n in ended)
    result = run_cli("progress", str(tmp_path / "run"), "--every", "2048")
    assert result.returncode == 0 and result.stdout.splitlines()[1].startswith("guitar"), \
        result.stdout + result.stderr
    result = run_cli("progress", "shipped")           # a run without per-motion counts
    assert result.returncode == 2 and "only runs with --mix-motions true" in result.stderr
    result = run_cli("progress", str(tmp_path / "nosuch"))
    assert result.returncode == 2 and "no metrics.jsonl there" in result.stderr
    # the paper's figures of a mixed run: no motion switches to mark, the figures drawn
    logged = []
    evaluation = ex.paper_figures(tmp_path / "run", None, tmp_path / "fig", episodes=1,
                                  log=logged.append)
    assert set(evaluation) == {"wave_left", "guitar"} and len(logged) == 3
    assert all((tmp_path / "fig" / f"{n}.png").stat().st_size > 10_000 for n in (
        "fig3_cumulative_reward", "fig5_tracking_error", "fig6_error_over_time"))


@pytest.mark.slow
def test_interrupt_saves_a_checkpoint_and_resume_continues(tmp_path):
    run = tmp_path / "run"
    proc = train_cli("--motions", "wave_left", "--steps", "200000", "--run-dir", str(run),
                     *SMALL)
    lines = []
    for line in proc.stdout:               # wait until training is under way
        lines.append(line)
        if line.startswith("step"):
            break
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=120 * HANG)
    assert proc.returncode == 130, "".join(lines) + out      # 128 + SIGINT: not finished
    assert "checkpoint saved (interrupted by SIGINT)" in out
    state = il.load_checkpoint(run / "checkpoint.pt")
    stopped_at = state["step"]
    assert 0 < stopped_at < 200_000
    metrics = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert metrics[-1]["step"] == stopped_at
    # an update logged after the last checkpoint (a run killed between the two) is redone
    with open(run / "metrics.jsonl", "a") as f:
        f.write(json.dumps({**metrics[-1], "step": stopped_at + 1}) + "\n")
    # only how it uses the machine may change on resume, not what it learns
    refused = run_cli("--resume", str(run), "--k-b", "10")
    assert refused.returncode == 2 and "--resume continues the run with its own config" in \
        refused.stderr and "--k-b" in refused.stderr
    # resume with a budget just above where it stopped (--steps extends a run): it continues
    proc = train_cli("--resume", str(run), "--threads", "1",
                     "--steps", str(stopped_at + 2000))
    out, _ = proc.communicate(timeout=300 * HANG)
    assert proc.returncode == 0, out
    assert f"applied --threads 0 -> 1, --steps 200000 -> " \
           f"{stopped_at + 2000}" in out
    assert f"resuming {run} at step {stopped_at:,}" in out
    assert il.load_checkpoint(run)["config"]["threads"] == 1
    metrics = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert metrics[-1]["step"] > stopped_at
    steps = [m["step"] for m in metrics]
    assert steps == sorted(set(steps))          # the stale line is gone, nothing repeats
    assert il.load_checkpoint(run)["step"] == metrics[-1]["step"]


@pytest.mark.slow
def test_a_corrupt_or_foreign_checkpoint_gets_a_clear_error(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00garbage")
    result = run_cli("--eval", str(bad))
    assert result.returncode == 2 and "not a readable checkpoint" in result.stderr
    assert "Traceback" not in result.stderr
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    result = run_cli("--eval", str(tmp_path / "foreign.pt"))
    assert result.returncode == 2 and "not a checkpoint of this project" in result.stderr
    result = run_cli("--eval", str(tmp_path / "missing.pt"))
    assert result.returncode == 2 and "no such checkpoint" in result.stderr


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A two-update training run on wave_left: a real checkpoint and metrics to work on."""
    run = tmp_path_factory.mktemp("tiny") / "run"
    proc = train_cli("--motions", "wave_left", "--steps", "2000", "--run-dir", str(run), *SMALL)
    out, _ = proc.communicate(timeout=300 * HANG)
    assert proc.returncode == 0, out
    return run


@pytest.mark.slow
def test_evaluation_json_schema(tmp_path, tiny_run):
    run = tiny_run
    path = tmp_path / "eval.json"
    result = run_cli("--eval", str(run / "checkpoint.pt"), "--motions", "wave_left",
                     "--episodes", "2", "--json", str(path))
    assert result.returncode == 0, result.stderr
    report = json.loads(path.read_text())
    assert report["checkpoint"] == str(run / "checkpoint.pt")
    row = report["motions"]["wave_left"]
    for key in ("episodes", "completed", "pos_err_mean", "pos_err_max", "rot_err_mean_deg",
                "rot_err_max_deg", "joint_dev_mean_deg"):
        assert key in row
    assert row["episodes"] == 2 and 0 <= row["completed"] <= 2
    assert 0 <= row["pos_err_mean"] <= row["pos_err_max"]


@pytest.mark.slow
def test_a_short_training_run_makes_episodes_longer(tmp_path):
    """A couple of minutes of PPO on golf: the robot stays up measurably longer than at
    the start, when it is replaying the feedforward with exploration noise. The initial
    exploration noise is e^-1 of the default: at the default, the first ~400 000 steps on golf
    alone mostly widen the policy (its entropy rises) and the episode length barely moves
    (README, the ablation's curves); with less noise the gain shows within 160 000 steps
    (x 1.14-1.16 over seeds 3 and 4)."""
    run = tmp_path / "run"
    proc = train_cli("--motions", "golf", "--steps", "160000", "--run-dir", str(run),
                     "--seed", "3", "--init-log-std", "-1")
    out, _ = proc.communicate(timeout=900 * HANG)
    assert proc.returncode == 0, out
    metrics = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    first, last = metrics[0]["episode_length"], np.mean([m["episode_length"] for m in metrics[-2:]])
    assert last > 1.05 * first, (first, last)


# ============================================================================== physics backends
# --backend warp steps the copies with MuJoCo Warp (optional: requirements-warp.txt). These
# tests step the same clips, states and actions through both backends and compare.
try:
    import mujoco_warp  # noqa: F401
    HAVE_WARP = True
except ImportError:
    HAVE_WARP = False
needs_warp = pytest.mark.skipif(not HAVE_WARP, reason="mujoco-warp is not installed "
                                "(pip install -r requirements-warp.txt)")

# Tolerances, Warp (float32) against Batch (float64), the same model and solver settings.
# From one identical state, a control step agrees to float32's resolution (~1e-7 rad in the
# joint angles, ~1e-5 rad/s in the velocities). The first step after a reset can differ by
# more: prepare_clip stands the soles exactly on the floor (distance 1e-17 m), where float32
# rounding decides whether a sole touches in the first substep (Batch: not on wave_left,
# Warp: yes), a few 1e-4 rad on the ankle, carried along after that. The orientation error
# itself is only resolved to ~0.03 deg in float32 (the arccos of a quaternion product near
# 1). Under a feedback policy the two feed back into the actions: a closed loop, looser.
REPLAY_TOL = {"qpos": 2e-3, "qvel": 5e-2, "pos_err": 1e-3, "angle_deg": 0.1, "reward": 3e-3}
POLICY_TOL = {"qpos": 0.1, "qvel": 3.0, "pos_err": 0.02, "angle_deg": 5.0, "reward": 0.05}


@pytest.mark.slow
@needs_warp
@pytest.mark.parametrize("motion", ["golf", "wave_left"])
def test_warp_and_batch_agree_on_a_replayed_clip(motion):
    """1 s (50 control steps, 200 physics steps) of pure replay: qpos, qvel, the observation,
    the reward and the termination of every copy agree to REPLAY_TOL
    (experiments.backend_differences, `experiments.py backends` prints the same)."""
    cfg = il.Config(num_envs=3, threads=1, k_b=0.0)
    worst = ex.backend_differences(cfg, il.load_motions(cfg, motion)[motion], 50)
    assert worst["termination_disagreements"] == 0
    for name, tol in {**REPLAY_TOL, "obs": REPLAY_TOL["qvel"]}.items():
        assert worst[name] <= tol, (name, worst[name], tol)


@pytest.mark.slow
@needs_warp
@pytest.mark.parametrize("motion", ["golf", "wave_left"])
def test_warp_and_batch_agree_under_the_shipped_policy(motion):
    """1 s of the shipped policy in closed loop on both backends (each acts on its own
    observations): the same terminations, differences within POLICY_TOL."""
    cfg = il.Config(num_envs=3, threads=1)
    worst = ex.backend_differences(cfg, il.load_motions(cfg, motion)[motion], 50,
                                   str(Path(il.__file__).parent / "shipped" / "policy.pt"))
    assert worst["termination_disagreements"] == 0
    for name, tol in {**POLICY_TOL, "obs": POLICY_TOL["qvel"]}.items():
        assert worst[name] <= tol, (name, worst[name], tol)


@pytest.mark.slow
@needs_warp
def test_warp_steps_per_copy_masses_frictions_and_pushes_as_batch_does():
    """Random dynamics (per-copy masses, inertias, frictions: expand + set_const) and pushes
    (xfrc_applied): one control step from the same state on both backends agrees to float32,
    and the copies' differences (heavy against light) are far larger than that."""
    cfg = ex.RobustConfig(num_envs=4, threads=1, motions="wave_left", mass_scale_min=0.6,
                          mass_scale_max=1.4, friction_scale_min=0.3, friction_scale_max=1.5,
                          push_impulse=30.0, push_interval=0.1, k_b=0.0, switch_window=0)
    clip = il.load_motions(cfg)["wave_left"]
    b, w = (ex.RobustEnv(dataclasses.replace(cfg, backend=x), clip)
            for x in ("batch", "warp"))
    np.testing.assert_array_equal(b.mass_scale, w.mass_scale)     # the same draws
    np.testing.assert_allclose(w.batch.expanded("body_mass").sum(axis=1),
                               w.mass_scale * w.model.body_mass.sum())
    b.reset(), w.reset()
    zero = np.zeros((4, 19))
    for _ in range(3):                # past the first contact (see REPLAY_TOL)
        b.step(zero)
    pushed_spread = []
    for _ in range(8):                # 0.16 s: pushes every 0.1 s
        w.batch.state[:] = b.batch.state
        w.step_count[:], w.push_step[:], w.u_fb[:] = b.step_count, b.push_step, b.u_fb
        w.steps_taken = b.steps_taken                            # (masses drawn anew alike)
        w.rng.bit_generator.state = b.rng.bit_generator.state    # the same push directions
        b.step(zero), w.step(zero)
        assert np.abs(b.qvel - w.qvel).max() < 1e-3
        assert np.abs(b.qpos - w.qpos).max() < 1e-4
        pushed_spread.append(np.ptp(b.qvel[:, :2], axis=0).max())
    assert max(pushed_spread) > 0.1       # copies do differ (pushes, masses): a real check


@pytest.mark.slow
@needs_warp
def test_a_world_whose_constraints_overflow_counts_as_a_warning():
    """Warp cannot grow its buffers: a world with more constraint rows than njmax is counted
    in `warning` (as MuJoCo counts mjWARN_CNSTRFULL), so the environment resets it as a
    fault instead of stepping on with forces left out."""
    model = il.load_model()
    from warp_backend import WarpBatch
    few, enough = WarpBatch(model, 2, njmax=2), WarpBatch(model, 2)
    for batch in (few, enough):
        batch.state[:, batch._views["qpos"]] = model.qpos0      # a robot in the floor
        batch.state[:, batch._views["qpos"].start + 2] = 0.5
        batch.step(1)
    assert (few.warning[:, :, 1].sum(axis=1) == 1).all()
    assert enough.warning.sum() == 0


def test_backend_warp_without_mujoco_warp_says_what_to_install(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "mujoco_warp", None)      # as if not installed
    assert il.main(["--motions", "wave_left", "--steps", "1000", "--backend", "warp"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install -r requirements-warp.txt" in err[0], err
    with pytest.raises(il.BackendError, match="requirements-warp.txt"):
        il.InstructionEnv(il.Config(num_envs=1, backend="warp"))


def test_backend_and_device_are_checked(capsys):
    with pytest.raises(ValueError, match=r"backend \(--backend\) must be one of batch, warp"):
        il.Config(backend="jax")
    with pytest.raises(ValueError, match=r"device \(--device\) must be cpu, cuda or cuda:N"):
        il.Config(device="gpu")
    if not torch.cuda.is_available():      # this torch (the CPU build): one clear line
        assert il.main(["--motions", "wave_left", "--device", "cuda"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "torch has no CUDA GPU" in err[0], err


@pytest.mark.slow
@needs_warp
def test_a_short_training_run_on_warp_trains_saves_and_evaluates(tmp_path):
    """--backend warp --device cpu end to end: two PPO updates, a checkpoint that says warp,
    then --eval --backend warp plays it. (That training improves is the batch backend's test,
    test_a_short_training_run_makes_episodes_longer; that the two backends step alike, in
    replay and under a policy, the equivalence tests above.)"""
    run = tmp_path / "run"
    proc = train_cli("--motions", "golf", "--steps", "9600", "--buffer-size", "4800",
                     "--minibatch-size", "480", "--run-dir", str(run), "--seed", "3",
                     "--backend", "warp")
    out, _ = proc.communicate(timeout=900 * HANG)
    assert proc.returncode == 0, out
    assert json.loads((run / "config.json").read_text())["backend"] == "warp"
    metrics = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in metrics] == [4800, 9600]
    assert all(np.isfinite(m["policy_loss"]) and np.isfinite(m["value_loss"]) for m in metrics)
    done = run_cli("--eval", str(run / "checkpoint.pt"), "--motions", "golf", "--episodes", "2",
                   "--backend", "warp", "--json", str(tmp_path / "eval.json"), timeout=600 * HANG)
    assert done.returncode == 0, done.stdout + done.stderr
    assert json.loads((tmp_path / "eval.json").read_text())["motions"]["golf"]["episodes"] == 2


# ============================================================================== notebooks

NOTEBOOKS = Path(__file__).resolve().parent / "notebooks"


@pytest.mark.slow
@pytest.mark.parametrize("path", sorted(NOTEBOOKS.glob("*.ipynb")), ids=lambda p: p.name)
def test_notebook_runs_top_to_bottom(path):
    import nbformat
    from nbclient import NotebookClient
    nb = nbformat.read(path, as_version=4)
    start = _time.perf_counter()
    NotebookClient(nb, timeout=600 * HANG, kernel_name="python3",
                   resources={"metadata": {"path": str(path.parent)}}).execute()
    # each notebook runs in under 3 minutes on the 2-core EPYC with AVX512-BF16 (a class
    # period's budget; the slowest, 6, takes about 2 min there); slower 2-core machines get
    # HANG times that
    assert _time.perf_counter() - start < 180 * HANG
    assert path.stat().st_size < 2_000_000        # and stays small


@pytest.mark.slow
def test_pelvis_error_parts_splits_the_error_and_sees_the_policy_re_place_its_feet():
    """Replay keeps the feet where they stand (a few mm from the servos' give); the shipped
    generalist widens its stance in the first second (its hip rolls spread the legs), the
    move behind the constant pelvis offset of its quiet motions."""
    replay = ex.pelvis_error_parts(None, "violin", "clips", log=lambda *a: None)["violin"]
    policy = ex.pelvis_error_parts("shipped/generalist/policy.pt", "violin", "clips",
                                   log=lambda *a: None)["violin"]
    for r in (replay, policy):
        assert r["completed"] and r["offset_norm"] <= r["pos_err_mean"] + 1e-12
        # mean |e| <= |offset| + rms sway (the triangle inequality, then Jensen's)
        assert r["pos_err_mean"] <= r["offset_norm"] + r["sway_rms"] + 1e-12
    assert max(replay["feet_moved_1s_m"]) < 0.01
    assert min(policy["feet_moved_1s_m"]) > 0.05
    assert policy["feedback_mean_deg"]["left_hip_roll"] > 5 > -5 > \
        policy["feedback_mean_deg"]["right_hip_roll"]


@pytest.mark.slow
def test_shipped_generalist_plays_golf_and_tennis_by_path_within_the_bar(tmp_path):
    """The generalist (shipped/generalist/) evaluated on clips given by path: golf and tennis
    10/10 within 0.10 m and 10 degrees mean error, as its eval.json says (to 1 cm: other
    CPUs round differently and ten seconds of physics amplify it), and `play` by path."""
    path = tmp_path / "eval.json"
    result = run_cli("--eval", "shipped/generalist/policy.pt", "--motions",
                     "clips/golf_drive01_poses.npz,clips/tennis_forehand_left01_poses.npz",
                     "--episodes", "10", "--json", str(path))
    assert result.returncode == 0, result.stderr
    rows = json.loads(path.read_text())["motions"]
    shipped = json.loads(Path("shipped/generalist/eval.json").read_text())["motions"]
    for name, stem in (("golf", "golf_drive01_poses"), ("tennis", "tennis_forehand_left01_poses")):
        row = rows[stem]                     # a motion given by path is named by its file
        assert row["completed"] == 10 == shipped[name]["completed"]
        assert row["pos_err_mean"] <= 0.10 and row["rot_err_mean_deg"] <= 10
        assert abs(row["pos_err_mean"] - shipped[name]["pos_err_mean"]) < 0.01
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    video = tmp_path / "reach.gif"
    result = subprocess.run([sys.executable, "experiments.py", "play",
                             "shipped/generalist/policy.pt", "--motion",
                             "clips/library/reach_high.npz", "--video", str(video),
                             "--max-episode-steps", "10"],
                            capture_output=True, text=True, timeout=300 * HANG, env=env)
    assert result.returncode == 0, result.stderr
    assert video.stat().st_size > 1000


@pytest.mark.slow
def test_replay_beside_the_policy_same_start_one_gif(tmp_path):
    import imageio.v3 as iio
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))  # (before mujoco loads)
    gif = tmp_path / "golf.gif"
    code = ("import json, experiments as ex; print(json.dumps(ex.play_beside_replay("
            f"'shipped/policy.pt', 'golf', 'clips', {str(gif)!r}, fps=1, width=64, height=48,"
            " log=lambda *a: None)))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300 * HANG, env=env, cwd=Path(__file__).resolve().parent)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    # pure replay falls on golf (as --eval none --k-b 0 says), the shipped policy plays it
    assert result["replay"]["outcome"] == "terminated" and result["policy"] == {
        "steps": 345, "outcome": "completed"}
    frames = iio.imread(gif, index=None)
    assert frames.shape[1:3] == (48, 128) and len(frames) == 345 // 50 + 1
    # the replay side is dimmed once its episode has ended (step 300: replay has, the policy
    # not yet), and both in the last frame
    assert frames[-2][:, :64].mean() < 0.7 * frames[0][:, :64].mean()
    assert frames[-2][:, 64:].mean() > 0.8 * frames[0][:, 64:].mean()
    assert frames[-1][:, 64:].mean() < 0.7 * frames[0][:, 64:].mean()


@pytest.mark.slow
def test_play_writes_a_video_of_the_policy(tmp_path, tiny_run):
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    video = tmp_path / "play.gif"
    result = subprocess.run([sys.executable, "experiments.py", "play",
                             str(tiny_run / "checkpoint.pt"), "--motion", "wave_left",
                             "--video", str(video), "--max-episode-steps", "10",
                             "--threads", "1"],
                            capture_output=True, text=True, timeout=300 * HANG, env=env)
    assert result.returncode == 0, result.stderr
    import imageio.v3 as iio
    frames = iio.imread(video, index=None)
    assert 1 <= len(frames) <= 10 and frames.std() > 5
    # the method's command line points to the lab's command, in one line
    result = run_cli("--play", str(tiny_run / "checkpoint.pt"))
    assert result.returncode == 2 and "python experiments.py play" in result.stderr
    assert len(result.stderr.strip().splitlines()) <= 2        # (argparse's usage + error)


@pytest.mark.slow
def test_figures_command_draws_figs_3_5_and_6(tmp_path, tiny_run):
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    result = subprocess.run([sys.executable, "experiments.py", "figures", str(tiny_run),
                             "--out", str(tmp_path / "fig"), "--episodes", "1"],
                            capture_output=True, text=True, timeout=600 * HANG, env=env)
    assert result.returncode == 0, result.stderr
    for name in ("fig3_cumulative_reward", "fig5_tracking_error", "fig6_error_over_time"):
        assert (tmp_path / "fig" / f"{name}.png").stat().st_size > 10_000
    result = run_cli("figures", str(tmp_path))
    assert result.returncode == 2 and "not a training run folder" in result.stderr
    result = run_cli("figures", str(tiny_run), "--motions", "golf,nosuch",
                     "--out", str(tmp_path / "fig2"))
    assert result.returncode == 2 and "'nosuch' is neither" in result.stderr


@pytest.mark.slow
def test_training_on_a_folder_of_h2o_clips(tmp_path):
    folder = tmp_path / "h2o"
    write_h2o(folder / "guitar_right99_poses", T=90)
    run = tmp_path / "run"
    proc = train_cli("--motions", "guitar", "--clips", str(folder), "--steps", "1000",
                     "--run-dir", str(run), *SMALL)
    out, _ = proc.communicate(timeout=300 * HANG)
    assert proc.returncode == 0, out
    result = run_cli("--motions", "golf", "--clips", str(folder), "--steps", "1000",
                     "--run-dir", str(tmp_path / "run2"))
    assert result.returncode == 2 and "no clip for motion 'golf'" in result.stderr


# ============================================================================== any motion set

def test_curriculum_pattern_generalises_the_papers_thirteen_slots():
    # the rule, applied to the paper's seven with golf and tennis hard, is the paper's table
    assert il.curriculum_pattern(list(il.MOTIONS), {"golf", "tennis"}) == il.CURRICULUM
    assert il.curriculum_pattern(["golf", "guitar"], {"golf"}) == \
        ("golf", "golf", "guitar", "golf", "golf")            # = the paper's, restricted
    assert il.curriculum_pattern(["a", "b", "c"], set()) == ("a", "b", "c")
    assert il.curriculum_pattern(["a", "b", "c"], {"c"}) == ("c", "c", "a", "c", "c", "b")
    cur = il.make_curriculum(il.Config(motions="x,y", curriculum="x,x,y"))
    assert cur.slots == ("x", "x", "y")


def test_curriculum_plan_judges_the_motions_by_unperturbed_replay():
    """Which motions count as hard comes from plain replay, whatever the run trains with:
    a stand is easy even for a run that pushes every 0.2 s with 1000 N s."""
    clips = {"stand": _prepared_stand(seconds=1.0)}
    cfg = ex.RobustConfig(push_impulse=1000.0, push_interval=0.2, ff_posture_deg=15.0,
                          threads=1)
    lines = []
    assert il.plan_curriculum(cfg, clips, log=lines.append) == ("stand",)
    assert "cannot play none" in lines[0]
    assert not il.evaluate_clip(dataclasses.replace(cfg, k_b=0.0), clips["stand"], episodes=1,
                                env_class=ex.RobustEnv)["completed"]   # pushed, it falls


@pytest.mark.slow
def test_motion_paths_mixes_names_files_and_folders(tmp_path):
    folder = tmp_path / "mine"
    write_h2o(folder / "dance01", T=20)
    il.save_clip(_waving_clip(), folder / "wave_mine.clip.npz")
    (folder / "notes.txt").write_text("not a clip")
    amass = il.find_motion("guitar")
    paths = il.motion_paths(f"golf,{folder},{amass}")
    assert list(paths) == ["golf", "dance01", "wave_mine", "guitar_right15_poses"]
    assert paths["dance01"] == folder / "dance01"
    assert list(il.motion_paths("all")) == list(il.MOTIONS)
    assert list(il.motion_paths(f"{folder / 'dance01'},{folder}")) == ["dance01", "wave_mine"]
    with pytest.raises(il.MotionFileError, match="neither 'all', a motion name"):
        il.motion_paths("golf,dance")
    (tmp_path / "empty").mkdir()
    with pytest.raises(il.MotionFileError, match="no clips in this folder"):
        il.motion_paths(str(tmp_path / "empty"))
    write_h2o(tmp_path / "other" / "dance01", T=20)
    with pytest.raises(il.MotionFileError, match="two clips are named 'dance01'"):
        il.motion_paths(f"{folder},{tmp_path / 'other'}")
    clips = il.load_motions(il.Config(motions=str(folder)))
    assert [c.name for c in clips.values()] == ["dance01", "wave_mine"]


def test_random_start_begins_episodes_mid_clip_with_the_clips_velocities():
    clip = _waving_clip(seconds=2.0)
    env = small_env(num_envs=16, clips=clip, random_start=1.0, k_b=0.0)
    k = env.step_count.copy()
    assert (k > 0).sum() >= 12 and k.max() < 100                 # mid-clip, never the end
    assert (env.start_step == k).all() and (env.episode_steps == 100).all()
    i = int(np.argmax(k))
    ref = env.refs[0]
    np.testing.assert_allclose(env.qpos[i, 7:], ref[k[i], :19])
    np.testing.assert_allclose(env.qvel[i, 6:], (ref[k[i] + 1, :19] - ref[k[i] - 1, :19]) / 0.04)
    _, _, _, _, info = env.step(np.zeros((16, 19)))
    assert info["in_window"].all()               # the window counts from each episode's start
    # evaluation always starts at the first frame
    cfg = il.Config(k_b=0.0, threads=1)
    assert il.evaluate_clip(dataclasses.replace(cfg, random_start=1.0), clip, episodes=2) == \
        il.evaluate_clip(cfg, clip, episodes=2)


def _com_ahead_of_the_feet(model, clip, t=0):
    data = mujoco.MjData(model)
    data.qpos[:3], data.qpos[3:7], data.qpos[7:] = clip.pelvis_pos[t], clip.pelvis_quat[t], \
        clip.joints[t]
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    feet = np.mean([data.site_xpos[model.site(f"{s}_foot").id] for s in ("left", "right")], 0)
    tilt = [data.xmat[model.body(f"{s}_ankle_link").id][6] for s in ("left", "right")]
    return data.subtree_com[1][0] - feet[0], np.abs(tilt).max()


@pytest.mark.slow
def test_prepare_clip_puts_the_soles_flat_on_the_floor_and_the_com_over_the_feet():
    """A clip as the H2O data has it (soles above the floor, ankles never driven, the body
    leaning so the centre of mass is off the middle of the feet), made playable. Even the
    scene's own 'stand' keyframe falls when replayed (its centre of mass is 6-7 cm off the
    middle of the feet) and stands once prepared."""
    model = il.load_model()
    stand = il.standing_clip(duration=4.0)
    col = {n: i for i, n in enumerate(il.JOINT_NAMES)}
    cfg = il.Config(k_b=0.0, threads=1)
    for lean, lift in ((0.0, 0.0), (-0.15, 0.025), (0.1, 0.025)):
        joints = stand.joints.copy()
        if lean:
            for side in ("left", "right"):
                joints[:, col[f"{side}_ankle"]] = 0.0        # ankles not driven: feet tilt
                joints[:, col[f"{side}_hip_pitch"]] += lean   # lean back or forward
        raw = il.Clip("raw", stand.time, joints, stand.pelvis_pos + [0, 0, lift],
                      stand.pelvis_quat)
        prepared, shift = il.prepare_clip(raw, model)
        _, lowest = il.h1_kinematics(prepared.joints, prepared.pelvis_pos,
                                     prepared.pelvis_quat, model)
        np.testing.assert_allclose(lowest, 0.0, atol=0.003)              # both soles down
        before, _ = _com_ahead_of_the_feet(model, raw)
        after, tilt = _com_ahead_of_the_feet(model, prepared)
        assert tilt < 0.01 and abs(after) < 0.5 * abs(before)          # flat, CoM nearer
        assert 0.0 < shift <= 0.15
        assert il.evaluate_clip(cfg, raw, episodes=1)["mean_length"] < 100     # falls
        assert il.evaluate_clip(cfg, prepared, episodes=1)["completed"] == 1   # stands 4 s


@pytest.mark.slow
def test_balance_moves_the_weight_smoothly_when_a_foot_lifts():
    """One foot steps forward, the other lifts for a third of a second. Frame by frame, the
    centre of mass jumps from the middle of the feet to over the standing foot the frame the
    other lifts (a pelvis step of 7.5 cm in 1/30 s); with smooth, the weight moves over
    several frames, and the planted feet still end flat on the floor."""
    model = il.load_model()
    stand = il.standing_clip()
    T = 60
    col = {n: i for i, n in enumerate(il.JOINT_NAMES)}
    joints = np.tile(stand.joints[0], (T, 1))
    for side, sign in (("left", -1.0), ("right", 1.0)):       # left foot ahead, both flat
        joints[:, col[f"{side}_hip_pitch"]] += sign * 0.25
        joints[:, col[f"{side}_ankle"]] -= sign * 0.25
    lift = np.clip(np.minimum(np.arange(T) - T // 3, 2 * T // 3 - np.arange(T)) / 4.0, 0, 1)
    joints[:, col["right_knee"]] += 0.8 * lift
    joints[:, col["right_hip_pitch"]] -= 0.4 * lift
    clip = il.Clip("step", np.arange(T) / 30.0, joints, np.tile(stand.pelvis_pos[0], (T, 1)),
                   np.tile(stand.pelvis_quat[0], (T, 1)))
    _, lowest = il.h1_kinematics(clip.joints, clip.pelvis_pos, clip.pelvis_quat, model)
    planted = il.standing_feet(lowest, 0.05)
    assert planted[:, 0].all() and not planted[T // 2, 1]
    steps = {}
    for smooth in (0, 9):
        j, pos, shift = il.balance_over_feet(clip.joints, clip.pelvis_pos, clip.pelvis_quat,
                                             planted, model, smooth=smooth)
        steps[smooth] = np.abs(np.diff(pos[:, :2], axis=0)).max()
        _, low = il.h1_kinematics(j, pos, clip.pelvis_quat, model)
        height = low - low.min(axis=1, keepdims=True)
        # planted feet on the floor, away from a lift (next to one, the corrections are
        # averaged with the lifted frames', and a lifting foot is still 'planted' at 3 cm)
        steady = np.array([(planted[max(t - 8, 0):t + 9] == planted[t]).all() for t in range(T)])
        assert height[steady[:, None] & planted].max() < 0.005
        assert np.abs(np.diff(j, axis=0)).max() < 0.35          # no leg snaps to a new pose
    assert steps[0] > 0.05 and steps[9] < 0.3 * steps[0]


def test_one_foot_support_measures_the_weight_beside_the_standing_foot():
    """A third of the clip on the left foot with the pelvis left in the middle of the feet:
    the centre of mass is half the stance width (20 cm) beside the standing foot,
    which H1's foot (no ankle roll) cannot carry; standing on both feet, no frame counts."""
    model = il.load_model()
    stand = il.standing_clip(duration=3.0)
    T = len(stand.time)
    col = {n: i for i, n in enumerate(il.JOINT_NAMES)}
    joints = stand.joints.copy()
    up = (np.arange(T) >= T // 3) & (np.arange(T) < 2 * T // 3)
    joints[up, col["right_knee"]] += 0.8
    joints[up, col["right_hip_pitch"]] -= 0.4
    lift = il.Clip("lift", stand.time, joints, stand.pelvis_pos, stand.pelvis_quat)
    share, beside = ex.one_foot_support(lift, model)
    assert share == pytest.approx(up.mean(), abs=0.02)
    _, feet_xy = il.feet_yaw_and_position(stand, model)
    half_stance = np.linalg.norm(feet_xy[0, 0] - feet_xy[0, 1]) / 2
    assert 0.6 * half_stance < beside < 1.2 * half_stance
    assert ex.one_foot_support(stand, model) == (0.0, 0.0)


@pytest.mark.skipif(not REAL_CLIPS.is_dir(), reason="../shared/real_clips is not here")
def test_prepared_real_clips_stand_on_the_floor():
    model = il.load_model()
    for name in ("violin", "tennis"):
        raw, _ = il.load_motion(il.find_motion(name, REAL_CLIPS))
        clip, shift = il.prepare_clip(raw, model)
        _, lowest = il.h1_kinematics(clip.joints, clip.pelvis_pos, clip.pelvis_quat, model)
        np.testing.assert_allclose(lowest.min(axis=1), 0.0, atol=1e-9)
        assert shift <= 0.15                                  # the leg IK did not run away
        # and no frame jumps: frame by frame, tennis's pelvis stepped 14.7 cm in 1/30 s and
        # its right hip pitch 2.2 rad (the thigh swung up) where the left foot lifted
        assert np.abs(np.diff(clip.pelvis_pos, axis=0)).max() < 0.05
        assert np.abs(np.diff(clip.joints - raw.joints, axis=0)).max() < 0.35
    # golf's standing feet swivel 49-71 degrees in the data; anchored, 33-39
    raw, _ = il.load_motion(il.find_motion("golf", REAL_CLIPS))
    swivel = {anchor: np.degrees(np.ptp(il.feet_yaw_and_position(
        il.prepare_clip(raw, model, anchor_feet=anchor)[0], model)[0], axis=0)).max()
        for anchor in (False, True)}
    assert swivel[False] > 65 and swivel[True] < 45


def test_auto_precision_needs_bf16_in_hardware(monkeypatch):
    monkeypatch.setattr(il, "cpu_has_bf16", lambda: False)
    assert not il.use_bf16(il.Config(precision="auto"))
    assert il.use_bf16(il.Config(precision="bf16"))


@pytest.mark.slow
def test_training_on_a_mixed_motion_set_end_to_end(tmp_path):
    """--motions with a name, a folder (an H2O clip and a .clip.npz) and an AMASS file: the
    curriculum is built and printed, names come from the files, and train, resume, eval and
    figures all work."""
    folder = tmp_path / "mine"
    write_h2o(folder / "dance01", T=40)
    il.save_clip(_waving_clip(), folder / "wave_mine.clip.npz")
    amass = il.find_motion("guitar")
    run = tmp_path / "run"
    spec = f"golf,{folder},{amass}"
    proc = train_cli("--motions", spec, "--steps", "1500", "--run-dir", str(run),
                     "--slot-seconds", "1", "--fast-slot-seconds", "1", *SMALL)
    out, _ = proc.communicate(timeout=600 * HANG)
    assert proc.returncode == 0, out
    assert "pure replay cannot play" in out and "curriculum (" in out
    config = json.loads((run / "config.json").read_text())
    slots = config["curriculum"].split(",")
    assert set(slots) == {"golf", "dance01", "wave_mine", "guitar_right15_poses"}
    assert slots.count("golf") == 4                        # replay cannot play golf
    metrics = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert {m["motion"] for m in metrics} <= set(slots) and len({m["motion"] for m in metrics}) > 1
    state = il.load_checkpoint(run / "checkpoint.pt", for_training=True)
    state["config"]["steps"] = state["step"] + 1000
    il.save_checkpoint(run / "checkpoint.pt", state)
    proc = train_cli("--resume", str(run))
    out, _ = proc.communicate(timeout=300 * HANG)
    assert proc.returncode == 0 and "resuming" in out, out
    path = tmp_path / "eval.json"
    result = run_cli("--eval", str(run), "--motions", spec, "--episodes", "1",
                     "--json", str(path))
    assert result.returncode == 0, result.stderr
    assert list(json.loads(path.read_text())["motions"]) == \
        ["golf", "dance01", "wave_mine", "guitar_right15_poses"]
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    result = subprocess.run([sys.executable, "experiments.py", "figures", str(run),
                             "--out", str(tmp_path / "fig"), "--episodes", "1"],
                            capture_output=True, text=True, timeout=600 * HANG, env=env)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "fig" / "fig5_tracking_error.png").stat().st_size > 10_000


# ============================================================================== robustness

def _prepared_stand(seconds=2.0):
    return il.prepare_clip(il.standing_clip(duration=seconds))[0]


def robust_env(clips=None, num_envs=4, **overrides) -> "ex.RobustEnv":
    """experiments.py's robustness variant of the environment (its perturbations as given)."""
    return ex.RobustEnv(ex.RobustConfig(num_envs=num_envs, threads=1, **overrides), clips)


def test_the_method_has_no_training_perturbations():
    """The robustness settings are the variant's (experiments.RobustConfig), not the method's:
    a plain Config, and so every evaluation (InstructionEnv), knows none of them."""
    names = {f.name for f in dataclasses.fields(il.Config)}
    variant = {f.name for f in dataclasses.fields(ex.RobustConfig)} - names
    assert variant == {"ff_posture_deg", "ff_yaw_deg", "ff_arms_deg", "push_impulse",
                       "push_interval", "mass_scale_min", "mass_scale_max",
                       "friction_scale_min", "friction_scale_max"}
    assert not hasattr(small_env(num_envs=1), "push_step")


def test_a_push_changes_the_pelvis_velocity_by_impulse_over_mass():
    env = robust_env(num_envs=1, clips=_prepared_stand(), k_b=0.0, push_impulse=10.0,
                     push_interval=0.5)
    at = int(env.push_step[0])
    assert 4 <= at <= 4 + 25                        # after the window, within the interval
    velocity = []
    for _ in range(at + 1):
        env.step(np.zeros((1, 19)))
        velocity.append(env.qvel[0, :2].copy())
    change = np.linalg.norm(velocity[at - 1] - velocity[at - 2])
    assert change == pytest.approx(10.0 / 51.44, rel=0.3)       # J / m
    assert np.linalg.norm(velocity[at - 2] - velocity[at - 3]) < 0.02   # no push before
    assert env.push_step[0] == at + 25                           # the next one, 0.5 s later


def test_mass_and_friction_scales_are_per_copy():
    env = robust_env(num_envs=6, clips=_prepared_stand(), mass_scale_min=0.8,
                     mass_scale_max=1.2, friction_scale_min=0.5, friction_scale_max=0.5)
    masses = env.batch.expanded("body_mass").sum(axis=1)
    np.testing.assert_allclose(masses, env.mass_scale * env.model.body_mass.sum())
    assert 0.8 <= env.mass_scale.min() < env.mass_scale.max() <= 1.2
    np.testing.assert_allclose(env.batch.expanded("geom_friction")[:, :, 0],
                               0.5 * np.tile(env.model.geom_friction[:, 0], (6, 1)))
    with pytest.raises(ValueError, match="0 < min <= max"):
        ex.RobustConfig(mass_scale_min=1.2, mass_scale_max=1.0)


def test_feedforward_posture_offset_bends_knees_hips_and_ankles_together():
    """ff_posture_deg: per episode, d on both knees and -d/2 on hip and ankle pitches, the same
    at every step of the episode; the feet stay flat (H1's pitch axes are parallel)."""
    clip = _waving_clip(seconds=1.0)
    env = robust_env(num_envs=8, clips=clip, k_b=0.0, ff_posture_deg=20.0)
    d = np.degrees(env.ff_offset[:, il.JOINT_NAMES.index("left_knee")])
    assert np.abs(d).max() <= 20 and d.std() > 3                  # drawn per copy
    for _ in range(2):
        env.step(np.zeros((8, 19)))
        offset = np.degrees(env.ctrl - env.refs[0][env.step_count[0], :19])
        for side in ("left", "right"):
            J = lambda n: il.JOINT_NAMES.index(f"{side}_{n}")  # noqa: E731
            np.testing.assert_allclose(offset[:, J("knee")], d, atol=1e-6)
            np.testing.assert_allclose(offset[:, J("hip_pitch")], -d / 2, atol=1e-6)
            np.testing.assert_allclose(offset[:, J("ankle")], -d / 2, atol=1e-6)
        assert np.abs(offset[:, 10:]).max() < 1e-9                 # torso and arms untouched
    model, data = env.model, mujoco.MjData(env.model)
    pitch = []
    for deg in (0.0, 15.0, -15.0):
        data.qpos[3:7], data.qpos[7:] = [1, 0, 0, 0], np.radians(deg) * ex.POSTURE_DIRECTION
        mujoco.mj_kinematics(model, data)
        R = data.body("left_ankle_link").xmat.reshape(3, 3)
        pitch.append(np.degrees(np.arctan2(-R[2, 0], R[2, 2])))
    np.testing.assert_allclose(pitch, 0.0, atol=1e-6)


def test_feedforward_arm_motion_moves_the_upper_body_smoothly_from_zero():
    """ff_arms_deg: per episode, a random motion (the mean of two sines per joint, 0.1-1 Hz) of
    up to the amplitude on the torso and arms, 0 at the episode start; the legs untouched."""
    clip = _waving_clip(seconds=3.0)
    env = robust_env(num_envs=8, clips=clip, k_b=0.0, ff_arms_deg=30.0)
    offsets, steps = [], []
    for _ in range(100):
        k = env.step_count + 1
        offsets.append(np.degrees(env.feedforward(k) - env.refs[0][k, :19]))
        steps.append(k)
        env.step(np.zeros((8, 19)))
    offsets = np.array(offsets)                                # (steps, copies, joints)
    same_episode = (np.diff(steps, axis=0) == 1)[:, :, None]   # (a copy that fell restarts)
    legs = [i for i in range(19) if i not in ex.UPPER_BODY]
    assert np.abs(offsets[:, :, legs]).max() < 1e-9
    upper = offsets[:, :, ex.UPPER_BODY]
    assert np.abs(upper).max() <= 30 and upper.std() > 3         # moves, within the bound
    assert np.abs(upper[0]).max() < 30 * 2 * np.pi * 1.0 * 0.02 + 1e-9   # starts near 0
    assert same_episode.mean() > 0.9
    assert np.abs(np.diff(upper, axis=0) * same_episode).max() < 30 * 2 * np.pi * 0.02  # smooth
    assert upper[:, 0].std(0).std() > 0.5                        # each copy its own motion


def test_leg_posture_reads_how_a_clip_stands():
    rows = ex.leg_posture("guitar,violin", "clips", log=lambda *a: None)
    for row in rows.values():        # our neutral stance: knees bent ~35 deg, toes a little out
        assert 30 < row["left_knee"] < 40 and 30 < row["right_knee"] < 40
        assert 0 < row["left_hip_yaw"] < 5 and -5 < row["right_hip_yaw"] < 0


@pytest.mark.skipif(not REAL_CLIPS.is_dir(), reason="../shared/real_clips is not here")
def test_real_clips_stand_toes_in_where_ours_stand_toes_out():
    """What the generalist meets on the real clips and never trained on (docs/generalist.md)."""
    rows = ex.leg_posture("all", str(REAL_CLIPS), log=lambda *a: None)
    for name, row in rows.items():
        assert row["left_hip_yaw"] < -5 and row["right_hip_yaw"] > 5, name


def test_feedforward_hip_yaw_offset_turns_each_foot_by_its_own_constant():
    """ff_yaw_deg: per episode, each hip yaw of u_ff offset by its own constant in [-x, x]
    (the real clips' hip yaws stand 10-20 deg from ours); nothing else moves."""
    env = robust_env(num_envs=16, k_b=0.0, ff_yaw_deg=15.0)
    env.reset()
    k = env.step_count + 1
    offsets = np.degrees(env.feedforward(k) - env.reference(k)[0])      # (copies, joints)
    others = [i for i in range(19) if i not in ex.HIP_YAWS]
    assert np.abs(offsets[:, others]).max() < 1e-9
    yaws = offsets[:, ex.HIP_YAWS]
    assert np.abs(yaws).max() <= 15 and yaws.std() > 3
    assert np.corrcoef(yaws.T)[0, 1] < 0.9                    # left and right their own
    env.step(np.zeros((16, 19)))
    k = env.step_count + 1
    np.testing.assert_allclose(np.degrees(env.feedforward(k) - env.reference(k)[0])[
        :, ex.HIP_YAWS], yaws, atol=1e-9)                     # constant over the episode


@pytest.mark.slow
def test_robustness_command_sweeps_and_reports(tmp_path):
    path = tmp_path / "stand.clip.npz"
    il.save_clip(_prepared_stand(seconds=1.0), path)
    out = tmp_path / "robust.json"
    result = run_cli("robustness", "none", "--motions", str(path), "--episodes", "2",
                     "--pushes", "0,2,1000", "--push-interval", "0.2", "--masses", "0.9,1.0,1.1",
                     "--frictions", "1.0",
                     "--json", str(out))
    assert result.returncode == 0, result.stderr
    row = json.loads(out.read_text())["motions"]["stand"]["replay"]
    assert row["largest_push_Ns"] == 2 and row["mass_scale"] == [0.9, 1.1]
    assert row["friction_scale"] == [1.0, 1.0]
    result = run_cli("robustness", "none", "--pushes", "a,b")
    assert result.returncode == 2 and "comma-separated numbers" in result.stderr


@pytest.mark.slow
def test_evaluation_turns_the_training_perturbations_off(tiny_run, tmp_path):
    state = il.load_checkpoint(tiny_run / "checkpoint.pt")
    state["config"].update(push_impulse=50.0, ff_noise_deg=5.0, random_start=1.0,
                           mass_scale_min=0.5, mass_scale_max=0.5)
    il.save_checkpoint(tmp_path / "perturbed.pt", state)
    _, _, cfg = il.load_policy(tmp_path / "perturbed.pt")
    assert type(cfg) is il.Config and cfg.random_start == 0.0     # the variant's are left out
    assert cfg.k_b == state["config"]["k_b"]                     # the method's own settings stay
    # resuming it as a plain run would drop them unseen: refused, saying where it resumes
    state = il.load_checkpoint(tiny_run / "checkpoint.pt", for_training=True)
    state["config"].update(push_impulse=50.0)
    il.save_checkpoint(tmp_path / "robust.pt", state)
    with pytest.raises(il.CheckpointError, match="experiments.py train --resume"):
        il.load_checkpoint(tmp_path / "robust.pt", for_training=True)
    assert ex.RobustConfig(**state["config"]).push_impulse == 50.0   # the variant reads it
    state["config"].update(push_impulse=0.0, k_f=0.0, hold_feet=False)   # an old run: "off"
    il.save_checkpoint(tmp_path / "old.pt", state)
    il.load_checkpoint(tmp_path / "old.pt", for_training=True)


def test_leaveout_folds_by_family_hold_out_whole_kinds_of_motion(tmp_path):
    assert ex.family_folds("all", il.CLIPS_DIR) == [
        ["golf", "tennis"], ["guitar", "violin"], ["wave_both", "wave_left", "wave_right"]]
    folds = ex.family_folds(f"all,{LIBRARY}", il.CLIPS_DIR)
    assert sorted(len(f) for f in folds) == sorted(
        [2, 2, 3] + [len(v) for v in _families_of_library().values()])
    assert ["knee_raises", "stand_left_leg", "stand_right_leg"] in folds
    own = tmp_path / "dance.clip.npz"                 # a clip without a family: its own
    il.save_clip(il.standing_clip(duration=1.0), own)
    assert ex.family_folds(f"golf,{own}", il.CLIPS_DIR) == [["golf"], ["dance"]]
    # folds named by family (and motion) names, as --folds takes them
    assert ex.expand_folds([["one_leg", "golf"], ["wave"]], f"all,{LIBRARY}", il.CLIPS_DIR) == [
        ["knee_raises", "stand_left_leg", "stand_right_leg", "golf"],
        ["wave_both", "wave_left", "wave_right"]]
    # the paper's clips by their file names (the real clips' folders) are of their family
    assert ex.motion_family("guitar_right15_poses", Path("x/guitar_right15_poses")) == \
        "instrument"
    assert ex.motion_family("golf_drive01_poses", Path("golf_drive01_poses")) == "swing"
    # a straight-legged variant is held out with its original (it carries the family)
    fold, = ex.expand_folds([["swing", "one_leg"]], f"all,{LIBRARY},{STRAIGHT}", il.CLIPS_DIR)
    assert sorted(fold) == sorted(
        ["golf", "tennis", "golf_drive01_poses_up4cm", "tennis_forehand_left01_poses_up4cm"]
        + [f"{m}{up}" for m in ("knee_raises", "stand_left_leg", "stand_right_leg")
           for up in ("", "_up4cm")])


def _families_of_library():
    out = {}
    for path in sorted(LIBRARY.glob("*.npz")):
        out.setdefault(ex.motion_family(path.stem, path), []).append(path.stem)
    return out


@pytest.mark.slow
def test_leaveout_trains_per_fold_and_evaluates_the_held_out_motions(tmp_path):
    extra = tmp_path / "extra"
    il.save_clip(_prepared_stand(seconds=1.0), extra / "stand.clip.npz")
    run = tmp_path / "leaveout"
    args = ["leaveout", "--motions", "guitar,wave_left", "--folds", "guitar;wave_left",
            "--also", str(extra), "--steps", "1000", "--episodes", "1", "--run-dir", str(run),
            *SMALL]
    proc = train_cli(*args)
    out, _ = proc.communicate(timeout=600 * HANG)
    assert proc.returncode == 0, out
    report = json.loads((run / "leaveout.json").read_text())
    first, second = report["folds"]
    assert first["held_out"] == ["guitar"] and list(first["results"]) == ["guitar", "stand"]
    assert json.loads((run / "fold1" / "config.json").read_text())["motions"] == "wave_left"
    assert json.loads((run / "fold2" / "config.json").read_text())["motions"] == "guitar"
    assert first["results"]["guitar"]["replay"]["completed"] == 1      # replay plays guitar
    totals = report["completed_total"]
    assert totals["replay"] == sum(r["replay"]["completed"] for f in report["folds"]
                                   for r in f["results"].values())
    # by family: each held-out motion once, the `also` clip once per fold
    assert report["families"]["instrument"]["episodes"] == 1
    assert report["families"]["stand (also)"]["episodes"] == 2
    assert report["families"]["instrument"]["replay"] == 1
    proc = train_cli(*args)                      # again: finished folds are not retrained
    out, _ = proc.communicate(timeout=600 * HANG)
    assert proc.returncode == 0 and "resuming" not in out and "step " not in out, out
    result = run_cli("leaveout", "--motions", "guitar", "--folds", "golf")
    assert result.returncode == 2 and "not among the motions" in result.stderr


def test_anchor_planted_feet_takes_the_swivel_and_slide_out_of_standing_feet():
    """The H2O data turns H1's standing feet on the floor (its hip yaw is clipped at 25 deg)
    and lets them slide: a clip whose pelvis turns 40 deg and moves 0.2 m over standing feet
    becomes one whose feet stay put, with the turn in the waist."""
    model = il.load_model()
    stand = il.prepare_clip(il.standing_clip(duration=1.0))[0]
    T = 11
    t = np.linspace(0.0, 1.0, T)
    turn = np.radians(40.0) * t
    R = np.einsum("tij,jk->tik", np.stack([il.rot("z", a) for a in turn]),
                  il.quat_to_matrix(stand.pelvis_quat[:1])[0])
    pos = np.tile(stand.pelvis_pos[0], (T, 1)) + np.outer(t, [0.2, 0.0, 0.0])
    moving = il.Clip("swivel", t, np.tile(stand.joints[0], (T, 1)), pos, il.quat_from_matrix(R))
    yaw, xy = il.feet_yaw_and_position(moving, model)
    assert np.degrees(np.ptp(yaw, axis=0)).min() > 39                # the feet swivel ...
    anchored, most_turn, most_slide = il.anchor_planted_feet(moving, np.ones((T, 2), bool), model)
    yaw, xy = il.feet_yaw_and_position(anchored, model)
    assert np.degrees(np.ptp(yaw, axis=0)).max() < 0.5               # ... no longer
    assert np.linalg.norm(xy - xy[0], axis=-1).max() < 0.005
    assert most_turn == pytest.approx(40.0, abs=0.5) and most_slide > 0.15
    torso = il.JOINT_NAMES.index("torso")                             # the chest still turns
    np.testing.assert_allclose(anchored.joints[:, torso] - moving.joints[:, torso], turn,
                               atol=0.01)
    # a foot in the air may turn: nothing is taken out while neither foot stands
    free, most_turn, _ = il.anchor_planted_feet(moving, np.zeros((T, 2), bool), model)
    assert most_turn == 0.0 and np.allclose(free.pelvis_quat, moving.pelvis_quat)


# ------------------------------------------------------------------------------ when things go wrong
# Each bad input or fault: the exit code, one line naming the problem, and nothing on disk
# changed (the bytes of every file compared before and after).

def run_main(capsys, *args):
    """The command line in this process (no interpreter start-up): (exit code, stdout, stderr)."""
    lab = args and args[0] in il.EXPERIMENT_COMMANDS + ("train",)      # (as run_cli)
    try:
        rc = (ex.main if lab else il.main)([str(a) for a in args])
    except SystemExit as exit_:        # argparse's parser.error
        rc = exit_.code
    out, err = capsys.readouterr()
    return rc, out, err


def snapshot(folder):
    return {str(p.relative_to(folder)): p.read_bytes()
            for p in sorted(Path(folder).rglob("*")) if p.is_file()}


def copy_run(run, tmp_path):
    import shutil
    return Path(shutil.copytree(run, tmp_path / "run"))


def tiny_config(**overrides):
    return il.Config(**{**dict(motions="wave_left", steps=1000, buffer_size=960,
                               minibatch_size=480, num_envs=8, threads=1),
                        **overrides})


@pytest.mark.slow
def test_a_fresh_run_refuses_a_folder_that_holds_a_run(capsys, tmp_path, tiny_run):
    run = copy_run(tiny_run, tmp_path)
    before = snapshot(run)
    rc, _, err = run_main(capsys, "--motions", "wave_left", "--steps", "1000", "--run-dir", run,
                          *SMALL)
    assert rc == 2 and "already holds a training run (config.json, metrics.jsonl, checkpoint.pt)" in err
    assert f"--resume {run}" in err and len(err.strip().splitlines()) == 1
    assert snapshot(run) == before
    (run / "afile").write_text("x")
    for target, message in ((run / "afile", "is a file, not a run folder"),
                            (run / "afile" / "run", "cannot write there")):
        rc, _, err = run_main(capsys, "--motions", "wave_left", "--run-dir", target, *SMALL)
        assert rc == 2 and message in err and "Traceback" not in err
    assert not (run / "afile" / "run").exists()


@pytest.mark.slow
def test_a_run_folder_is_locked_while_its_run_lives(capsys, tmp_path, tiny_run):
    run = copy_run(tiny_run, tmp_path)
    held, _ = il.claim_run_dir(run, resume=True, log=lambda m: None)   # a live training
    before = snapshot(run)
    rc, _, err = run_main(capsys, "--resume", run)
    assert rc == 2 and f"in use by another training (pid {os.getpid()}" in err
    assert snapshot(run) == before
    il.release_run_dir(held, False)
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()                                  # a pid whose process has ended: a stale lock
    (run / il.RUN_LOCK).write_text(f"{gone.pid}\n")
    step = il.load_checkpoint(run)["step"]
    rc, out, err = run_main(capsys, "--resume", run, "--steps", step)   # nothing left to train
    assert rc == 0, err
    assert f"taking over the lock of process {gone.pid}, which is gone" in out
    assert not (run / il.RUN_LOCK).exists()      # released at the end
    # two trainings into one new folder at once: the second stops at once
    lock, created = il.claim_run_dir(tmp_path / "new", resume=False, log=lambda m: None)
    assert created and lock.read_text().split() == [str(os.getpid())]
    with pytest.raises(il.OutputError, match="in use by another training"):
        il.claim_run_dir(tmp_path / "new", resume=False, log=lambda m: None)
    il.release_run_dir(lock, created)
    assert not (tmp_path / "new").exists()       # made here, left empty: removed


@pytest.mark.slow
def test_resume_drops_a_torn_metrics_line_and_keeps_every_other(capsys, tmp_path, tiny_run):
    run = copy_run(tiny_run, tmp_path)
    text = (run / "metrics.jsonl").read_text()
    rows = text.splitlines()
    (run / "metrics.jsonl").write_text("\n".join(rows[:-1]) + "\n" + rows[-1][:40])  # a crash
    step = il.load_checkpoint(run)["step"]
    rc, out, err = run_main(capsys, "--resume", run, "--steps", step + 960)
    assert rc == 0, err
    assert "dropped 1 line(s) that do not parse" in out
    assert f"applied --steps {il.load_checkpoint(tiny_run)['config']['steps']} -> " \
           f"{step + 960}" in out
    lines = (run / "metrics.jsonl").read_text().splitlines()
    steps = [json.loads(line)["step"] for line in lines]          # every line parses
    assert steps == [json.loads(r)["step"] for r in rows[:-1]] + [step + 960]
    assert il.load_checkpoint(run)["step"] == step + 960
    il.append_jsonl(run / "x.jsonl", {"step": 1})
    assert (run / "x.jsonl").read_bytes() == b'{"step": 1}\n'


@pytest.mark.slow
def test_resume_flags_that_change_what_is_learned_are_refused(capsys, tmp_path, tiny_run):
    run = copy_run(tiny_run, tmp_path)
    before = snapshot(run)
    for flags, message in ((["--k-b", "0"], "not --k-b"), (["--motions", "golf"], "not --motions"),
                           (["--run-dir", tmp_path], "not --run-dir"),
                           (["--steps", "10"], "--steps 10 is below the step the run has "
                            "reached")):
        rc, _, err = run_main(capsys, "--resume", run, *flags)
        assert rc == 2 and message in err, err
        assert snapshot(run) == before


@pytest.mark.slow
def test_init_from_fine_tunes_a_new_run_from_a_checkpoint(capsys, tmp_path, tiny_run):
    """--init-from: a new run (its own config, a new schedule from step 0) that starts from
    a checkpoint's networks, optimiser and observation statistics, and says so."""
    start = il.load_checkpoint(tiny_run)
    run = tmp_path / "fine"
    rc, out, err = run_main(capsys, "--motions", "wave_left", "--init-from", tiny_run / "checkpoint.pt",
                            "--steps", "960", "--k-p", "5", "--max-pos-err", "0.2",
                            "--run-dir", run, *SMALL)
    assert rc == 0, err
    assert f"init: networks, optimiser and observation statistics from {tiny_run}" in out
    state = il.load_checkpoint(run)
    assert state["step"] == 960 and state["config"]["k_p"] == 5.0
    assert state["config"]["init_from"] == str(tiny_run / "checkpoint.pt")
    # the observation statistics went on from the checkpoint's: one more update's 960 samples
    assert state["obs_count"] == pytest.approx(start["obs_count"] + 960)
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [960]
    # it trained with a tighter termination; it is judged by the paper's Eq. (6)
    assert state["config"]["max_pos_err"] == 0.2 and il.load_policy(run)[2].max_pos_err == 0.3
    rc, _, err = run_main(capsys, "--motions", "wave_left", "--init-from", tmp_path / "no.pt",
                          "--run-dir", tmp_path / "run2", *SMALL)
    assert rc == 2 and "no such checkpoint" in err and not (tmp_path / "run2").exists()
    # a network of another observation size (a variant's, 65 values) is refused in one line
    other = il.load_checkpoint(tiny_run / "checkpoint.pt")
    other["agent"]["actor.0.weight"] = torch.zeros(512, 65)
    torch.save(other, tmp_path / "other.pt")
    rc, _, err = run_main(capsys, "--motions", "wave_left", "--init-from", tmp_path / "other.pt",
                          "--run-dir", tmp_path / "run3", *SMALL)
    assert rc == 2 and not (tmp_path / "run3").exists()
    assert err.strip().splitlines() == [f"error: {tmp_path / 'other.pt'}: network weight "
                                        f"'actor.0.weight' has shape (512, 65), expected "
                                        f"(512, 46) for its config"]


def write_h2o_with(folder, row, values):
    write_h2o(folder)
    lines = (folder / "root_rot.csv").read_text().splitlines()
    lines[row] = values                     # lines[0] is the header: data row k is lines[k]
    (folder / "root_rot.csv").write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("values, message", [
    ("0,0,0,0", r"root_rot.csv: data row 3 \(line 4\) is a zero quaternion"),
    ("0,nan,0,1", r"root_rot.csv: data row 3 \(line 4\), column 2: NaN or infinite value"),
])
def test_convert_train_and_eval_refuse_a_clip_with_a_bad_quaternion(capsys, tmp_path, values,
                                                                     message):
    folder = tmp_path / "clip"
    write_h2o_with(folder, 3, values)
    before = snapshot(tmp_path)
    for args in (["convert", folder, tmp_path / "out.clip.npz"],
                 ["--eval", "none", "--motions", folder, "--episodes", "1"],
                 ["--motions", folder, "--run-dir", tmp_path / "run", *SMALL]):
        rc, _, err = run_main(capsys, *args)
        assert rc == 2 and re.search(message, err) and "Traceback" not in err, (args, err)
        assert snapshot(tmp_path) == before
    assert not (tmp_path / "out.clip.npz").exists() and not (tmp_path / "run").exists()
    with pytest.raises(ValueError, match="pelvis_quat frame 2 is zero"):
        il.Clip("c", np.array([0.0, 1.0]), np.zeros((2, 19)), np.zeros((2, 3)),
                np.array([[1.0, 0, 0, 0], [0, 0, 0, 0]]))


def test_a_single_frame_clip_is_refused_everywhere(capsys, tmp_path):
    path = write_amass(tmp_path / "one_poses.npz", T=1)
    before = snapshot(tmp_path)
    for args in (["convert", path, tmp_path / "one.clip.npz"], ["clips", "--motions", path],
                 ["show", path, "--plot", tmp_path / "p.png"],
                 ["--eval", "none", "--motions", path, "--episodes", "1"],
                 ["--motions", path, "--run-dir", tmp_path / "run", *SMALL]):
        rc, _, err = run_main(capsys, *args)
        assert rc == 2 and "has 1 frame(s); a motion needs at least 2" in err, (args, err)
        assert str(path) in err and snapshot(tmp_path) == before


def damage(state, kind):
    import copy as copy_
    s = copy_.deepcopy(state)
    w = "actor.0.weight"
    if kind == "layer sizes":
        s["agent"][w] = torch.zeros(256, il.OBS_SIZE)
    elif kind == "missing weight":
        del s["agent"]["critic.0.bias"]
    elif kind == "observation size":        # a 47-input network (the ablation's phase)
        s["agent"][w] = torch.zeros(512, il.OBS_SIZE + 1)
    elif kind == "obs_mean length":
        s["obs_mean"] = torch.zeros(40)
    elif kind == "invalid config":
        s["config"]["k_k"] = 1.5
    elif kind == "config not a dict":
        s["config"] = [1, 2]
    elif kind == "NaN weights":
        s["agent"][w] = torch.full_like(s["agent"][w], float("nan"))
    return s


DAMAGE = {
    "layer sizes": r"network weight 'actor.0.weight' has shape \(256, 46\), expected \(512, 46\)",
    "missing weight": "network weight 'critic.0.bias' is missing",
    "observation size": r"'actor.0.weight' has shape \(512, 47\), expected \(512, 46\)",
    "obs_mean length": r"obs_mean has shape \(40,\), expected \(46,\)",
    "invalid config": r"its config is invalid: k_k \(--k-k\) must be in \[0, 1\), got 1.5",
    "config not a dict": "its config is not a table of settings",
    "NaN weights": "network weight 'actor.0.weight' holds NaN or infinite values",
}


@pytest.mark.slow
def test_a_damaged_checkpoint_gets_one_line_naming_the_file_and_the_problem(capsys, tmp_path,
                                                                            tiny_run):
    state = torch.load(tiny_run / "checkpoint.pt", weights_only=True)
    (tmp_path / "empty.pt").write_bytes(b"")
    cases = {"empty": re.escape("not a readable checkpoint (the file is empty)")}
    for kind, message in DAMAGE.items():
        torch.save(damage(state, kind), tmp_path / f"{kind}.pt")
        cases[kind] = message
    before = snapshot(tmp_path)
    for kind, message in cases.items():
        path = tmp_path / f"{kind}.pt"
        with pytest.raises(il.CheckpointError, match=message):
            il.load_checkpoint(path)
        rc, _, err = run_main(capsys, "--eval", path, "--motions", "wave_left", "--episodes", "1")
        assert rc == 2 and str(path) in err and re.search(message, err), (kind, err)
        assert len(err.strip().splitlines()) == 1
    for args in (["export", tmp_path / "NaN weights.pt", tmp_path / "out.pt"],
                 ["play", tmp_path / "layer sizes.pt", "--motion", "wave_left", "--video",
                  tmp_path / "v.gif"]):
        rc, _, err = run_main(capsys, *args)
        assert rc == 2 and "network weight 'actor.0.weight'" in err, err
    assert snapshot(tmp_path) == before
    run = tmp_path / "resume"
    run.mkdir()
    torch.save(damage(state, "invalid config"), run / "checkpoint.pt")
    before = snapshot(run)
    rc, _, err = run_main(capsys, "--resume", run)
    assert rc == 2 and "its config is invalid" in err and snapshot(run) == before


def test_invalid_values_are_refused_by_the_flags_before_any_work(capsys, tmp_path):
    for args, message in (
            (["--k-b", "-30"], r"k_b \(--k-b\) must be in \[0, 360\], got -30.0"),
            (["--k-b", "nan"], r"k_b \(--k-b\) must be a finite number, got nan"),
            (["--eval", "none", "--k-b", "inf"], "must be a finite number, got inf"),
            (["--physics-dt", "0"], r"physics_dt \(--physics-dt\) must be in \(0, 1\]"),
            (["--eval", "none", "--motions", ""], "an empty entry in ''")):
        rc, _, err = run_main(capsys, *args, *([] if "--eval" in args else
                                               ["--run-dir", tmp_path / "run"]))
        assert rc == 2 and re.search(message, err) and "Traceback" not in err, (args, err)
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_output_paths_are_checked_before_the_work(capsys, tmp_path, tiny_run):
    (tmp_path / "folder").mkdir()
    before = snapshot(tmp_path)
    for args, message in (
            (["--eval", "none", "--motions", "wave_left", "--json", tmp_path / "folder"],
             "--json .*folder: is a folder; expected a file path"),
            (["export", tiny_run, tmp_path / "folder"], "output .*folder: is a folder"),
            (["clips", "--motions", "wave_left", "--json", tmp_path / "folder"], "is a folder"),
            (["figures", tiny_run, "--out", tiny_run / "config.json"], "is a file; expected a "
             "folder")):
        rc, out, err = run_main(capsys, *args)
        assert rc == 2 and re.search(message, err), (args, err)
        assert "wave_left" not in out          # refused before any work was done
    assert snapshot(tmp_path) == before
    rc, out, err = run_main(capsys, "show", "wave_left", "--seconds", "0.1", "--plot",
                            tmp_path / "new" / "deeper" / "joints.png")
    assert rc == 0 and (tmp_path / "new" / "deeper" / "joints.png").is_file(), err  # created


@pytest.mark.slow
def test_a_full_disk_while_saving_keeps_the_last_checkpoint(tmp_path, monkeypatch):
    real_save, calls = torch.save, []

    def save(obj, f, *a, **k):       # the second save meets a full disk, as torch reports it
        calls.append(f)
        if len(calls) > 1:
            open(f, "wb").write(b"partial")
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 1 vs 2")
        return real_save(obj, f, *a, **k)
    monkeypatch.setattr(torch, "save", save)
    run = tmp_path / "run"
    lines = []
    with pytest.raises(il.OutputError, match=r"checkpoint.pt: could not save the checkpoint "
                       r"\(is the disk full\? torch: .*unexpected pos"):
        il.train(tiny_config(steps=5000, checkpoint_every=1000), run, log=lines.append)
    assert len(calls) == 2                        # no second try after the failure
    assert il.load_checkpoint(run, for_training=True)["step"] == 0     # the one at the start
    assert sorted(p.name for p in run.iterdir()) == ["checkpoint.pt", "config.json",
                                                     "metrics.jsonl"]   # no temp file, no lock
    assert not any("ETA -" in line for line in lines)
    assert any("it ends at step 5,760" in line for line in lines)
    assert all("/5,760" in line for line in lines if line.startswith("step "))  # the real end


# ------------------------------------------------------------------ time to result (ours)

def test_meets_bar_needs_every_episode_and_both_mean_errors_within_the_bar():
    cfg = il.Config()
    good = {"episodes": 10, "completed": 10, "pos_err_mean": 0.10, "rot_err_mean_deg": 10.0}
    assert il.meets_bar(good, cfg)                                    # the bar is inclusive
    assert not il.meets_bar({**good, "completed": 9}, cfg)
    assert not il.meets_bar({**good, "pos_err_mean": 0.101}, cfg)
    assert not il.meets_bar({**good, "rot_err_mean_deg": 10.01}, cfg)
    assert il.meets_bar({**good, "rot_err_mean_deg": 10.01}, il.Config(bar_rot_err_deg=11))


def test_presets_set_their_settings_and_flags_given_override_them():
    assert il.preset_config("paper") == il.Config()          # the paper: every default
    cls = il.preset_config("class")
    assert cls.preset == "class"
    for name, value in il.PRESETS["class"].items():
        assert getattr(cls, name) == value
    assert cls.stop_at_bar and cls.eval_every > 0 and cls.k_b == il.Config().k_b
    mine = il.preset_config("class", steps=1234, k_b=10.0)
    assert (mine.steps, mine.k_b, mine.mix_motions) == (1234, 10.0, True)
    with pytest.raises(ValueError,
                       match=r"--preset\) must be one of paper, class, finetune, got 'fast'"):
        il.preset_config("fast")
    with pytest.raises(ValueError, match=r"--preset\) must be one of"):
        il.Config(preset="fast")
    assert "--mix-motions true" in il.describe_preset("class")
    assert il.describe_preset("paper") == "the defaults"


@pytest.mark.slow
def test_help_lists_what_each_preset_sets_and_a_wrong_preset_is_one_line():
    result = run_cli("--help")
    text = " ".join(result.stdout.split())
    assert "class: --mix-motions true" in text.replace("- ", "-")
    result = run_cli("--preset", "fast", "--steps", "10")
    assert result.returncode == 2 and "must be one of paper, class, finetune, got 'fast'" in result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.slow
def test_evaluation_during_training_draws_nothing_from_the_run(tmp_path):
    """The same seed with and without eval_every trains the same networks."""
    plain = il.train(tiny_config(steps=1900), tmp_path / "plain", log=lambda *a: None)
    lines = []
    watched = il.train(tiny_config(steps=1900, eval_every=960, eval_episodes=2),
                       tmp_path / "watched", log=lines.append)
    keep = lambda row: {k: v for k, v in row.items() if k != "wall_seconds"}  # noqa: E731
    assert keep(plain) == keep(watched)
    a = il.load_checkpoint(tmp_path / "plain")["agent"]
    b = il.load_checkpoint(tmp_path / "watched")["agent"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    evals = il.read_jsonl(tmp_path / "watched" / "evals.jsonl")
    assert [e["step"] for e in evals] == [960, 1920]              # every 960 steps, and the end
    assert any(line.startswith("eval at step 960") for line in lines)
    assert any("wave_left" in line and "2/2" in line for line in lines)
    assert not (tmp_path / "plain" / "evals.jsonl").exists()


@pytest.mark.slow
def test_a_run_stops_at_the_bar_and_its_checkpoint_is_that_policy(tmp_path):
    """wave_left is played by replay, and so by the untrained policy (its mean action is small):
    the first evaluation meets the bar and the run ends there."""
    run = tmp_path / "run"
    proc = train_cli("--motions", "wave_left", "--steps", "100000", "--run-dir", str(run),
                     "--eval-every", "960", "--eval-episodes", "3", "--stop-at-bar", "true",
                     *SMALL)
    out, _ = proc.communicate(timeout=300 * HANG)
    assert proc.returncode == 0, out
    assert "at the bar at step 960 after" in out, out
    evals = il.read_jsonl(run / "evals.jsonl")
    assert len(evals) == 1 and evals[0]["at_bar"] and evals[0]["motions"]["wave_left"]["at_bar"]
    state = il.load_checkpoint(run)
    assert state["step"] == 960 and il.read_evals(run)[-1]["step"] == 960
    # the evaluation during training is --eval of that checkpoint, number for number
    report = il.evaluate(str(run / "checkpoint.pt"), "wave_left", "clips", 3, {},
                         log=lambda *a: None)["motions"]["wave_left"]
    for key in ("completed", "pos_err_mean", "rot_err_mean_deg", "pos_err_max"):
        assert report[key] == evals[0]["motions"]["wave_left"][key]
    # resumed, it is already there; with --stop-at-bar false it trains on
    proc = train_cli("--resume", str(run))
    out, _ = proc.communicate(timeout=300 * HANG)
    assert proc.returncode == 0 and "at the bar at step 960" in out, out
    assert il.load_checkpoint(run)["step"] == 960
    proc = train_cli("--resume", str(run), "--stop-at-bar", "false", "--steps", "1900")
    out, _ = proc.communicate(timeout=300 * HANG)
    assert proc.returncode == 0, out
    assert il.load_checkpoint(run)["step"] == 1920
    assert [e["step"] for e in il.read_jsonl(run / "evals.jsonl")] == [960, 1920]


def test_bar_command_tabulates_the_first_evaluation_at_the_bar(capsys, tmp_path):
    def motion(completed, pos, at):
        return {"completed": completed, "pos_err_mean": pos, "rot_err_mean_deg": 4.0,
                "pos_err_max": pos, "rot_err_max_deg": 5.0, "at_bar": at}
    for seed, rows in ((1, [(500, False), (1000, True), (1500, True)]), (2, [(500, False)])):
        run = tmp_path / f"s{seed}"
        run.mkdir()
        (run / "config.json").write_text(json.dumps({"seed": seed, "preset": "class"}))
        for step, at in rows:
            il.append_jsonl(run / "evals.jsonl", {
                "step": step, "wall_seconds": step * 0.6, "eval_seconds": 1.0, "episodes": 10,
                "at_bar": at, "motions": {"golf": motion(10 if at else 3, 0.05, at),
                                          "guitar": motion(10, 0.02, True)}})
    rc = ex.main(["bar", str(tmp_path / "s1"), str(tmp_path / "s2"), "--json",
                  str(tmp_path / "bar.json")])
    out = capsys.readouterr().out
    assert rc == 0
    assert f"| {tmp_path / 's1'} | 1 | yes | 0.1, 10 | 1,000 | 10.0 | 10/10, 0.050 m, 4.0 deg |" \
        in out
    assert f"| {tmp_path / 's2'} | 2 | not yet | 0.1, 10 | 500 | 5.0 | 3/10, 0.050 m, 4.0 deg |" \
        in out
    rows = json.loads((tmp_path / "bar.json").read_text())
    assert [r["step"] for r in rows] == [1000, 500] and rows[0]["at_bar"]
    # --last: where each run ended, and when it first met the bar
    assert ex.main(["bar", str(tmp_path / "s1"), str(tmp_path / "s2"), "--last"]) == 0
    out = capsys.readouterr().out
    assert f"| {tmp_path / 's1'} | 1 | yes, 1,000 | 0.1, 10 | 1,500 | 15.0 | 10/10, 0.050 m, " \
        "4.0 deg |" in out
    assert f"| {tmp_path / 's2'} | 2 | no | 0.1, 10 | 500 | 5.0 | 3/10, 0.050 m, 4.0 deg |" in out
    with pytest.raises(SystemExit) as stop:
        ex.main(["bar", str(tmp_path)])
    assert stop.value.code == 2
    assert "no evals.jsonl there (expected a run trained with --eval-every)" in \
        capsys.readouterr().err


# ------------------------------------------------------------------------------ issue 25: data loss
# A failed update, an output path that is not a file, an overflowing clip, the lock race.

def _failing_ppo_loss(monkeypatch, how):
    """ppo_loss that fails in the second update (an update has 6 minibatch steps here:
    3 epochs x 960 / 480): by raising in its first step, or by a NaN gradient in its last."""
    real, calls = il.ppo_loss, []

    def ppo_loss(*args, **kwargs):
        calls.append(1)
        loss, info = real(*args, **kwargs)
        if how == "raise" and len(calls) > 6:
            raise ValueError("Expected parameter loc to satisfy the constraint Real()")
        if how == "nan" and len(calls) == 12:
            loss = loss * float("nan")
        return loss, info
    monkeypatch.setattr(il, "ppo_loss", ppo_loss)


def test_1_an_update_with_a_non_finite_loss_or_weight_is_stopped_naming_both():
    from types import SimpleNamespace
    cfg = il.Config()
    run = SimpleNamespace(iteration=4, step=9600, agent=il.make_agent(cfg))
    il.check_update(run, [{"policy_loss": 0.1, "value_loss": 2.0}])       # all finite: fine
    with pytest.raises(il.TrainingError, match=r"update 5 \(step 9,600\): the value loss is "
                       r"nan"):
        il.check_update(run, [{"policy_loss": 0.1, "value_loss": float("nan")}])
    with torch.no_grad():
        run.agent.log_std.fill_(float("nan"))
    with pytest.raises(il.TrainingError, match=r"update 5 \(step 9,600\): network weight "
                       r"'log_std' holds NaN"):
        il.check_update(run, [{"policy_loss": 0.1}])


@pytest.mark.slow
@pytest.mark.parametrize("how, message", [
    ("raise", r"update 2 \(step 1,920\) failed \(ValueError: Expected parameter loc"),
    ("nan", r"update 2 \(step 1,920\): network weight '[\w.]+' holds NaN or infinite"),
])
def test_1_a_failed_update_keeps_the_last_good_checkpoint(capsys, tmp_path, monkeypatch, how,
                                                          message):
    _failing_ppo_loss(monkeypatch, how)
    run = tmp_path / "run"
    rc, out, err = run_main(capsys, "--motions", "wave_left", "--steps", 4000,
                            "--checkpoint-every", 960, "--run-dir", run, "--threads", 1,
                            *SMALL)
    assert rc == 3 and len(err.strip().splitlines()) == 1, err
    assert re.search(message, err) and "Traceback" not in err, err
    assert f"{run / 'checkpoint.pt'} keeps the last good checkpoint (step 960)" in err
    assert "checkpoint saved" not in out
    state = il.load_checkpoint(run, for_training=True)     # loadable, finite, the good one
    assert state["step"] == 960 and torch.isfinite(state["agent"]["log_std"]).all()
    assert not (run / il.RUN_LOCK).exists()
    # a learning rate that makes finite garbage (weights ~5e29) is refused before any work
    rc, _, err = run_main(capsys, "--learning-rate", "1e30", "--run-dir", tmp_path / "r2")
    assert rc == 2 and "learning_rate (--learning-rate) must be in (0, 1]" in err
    assert not (tmp_path / "r2").exists()


def test_2_outputs_that_are_not_regular_files_are_refused_before_any_work(capsys, tmp_path):
    target = tmp_path / "target.json"
    target.write_text("keep me")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    gif = tmp_path / "link.gif"
    gif.symlink_to(target)
    pt = tmp_path / "link.pt"
    pt.symlink_to(target)
    npz = tmp_path / "link.clip.npz"
    npz.symlink_to(target)
    (tmp_path / "figs").mkdir()
    (tmp_path / "figs" / "fig5_tracking_error.png").symlink_to(target)
    clip = tmp_path / "clip"
    write_h2o(clip)
    # not a regular file: a FIFO of the test's own, not the issue's /dev/full, which a
    # regression (as root) would replace by a JSON file for every later user of the machine
    pipe = tmp_path / "pipe.json"
    os.mkfifo(pipe)
    for args, message in (
            (["--eval", "none", "--motions", "wave_left", "--json", pipe],
             "--json .*pipe.json: is not a regular file"),
            (["--eval", "none", "--motions", "wave_left", "--json", link],
             "--json .*link.json: is a symbolic link"),
            (["play", "shipped/policy.pt", "--motion", "wave_left", "--video", gif],
             "--video .*link.gif: is a symbolic link"),
            (["export", "shipped/policy.pt", pt], "output .*link.pt: is a symbolic link"),
            (["convert", clip, npz], "output .*link.clip.npz: is a symbolic link"),
            (["figures", "shipped", "--out", tmp_path / "figs"],
             "fig5_tracking_error.png: is a symbolic link"),
            (["clips", "--motions", "wave_left", "--json", pipe], "not a regular file")):
        rc, out, err = run_main(capsys, *args)
        assert rc == 2 and re.search(message, err) and "Traceback" not in err, (args, err)
        assert "wave_left" not in out and "wrote" not in out       # before any work
    assert target.read_text() == "keep me" and link.is_symlink() and npz.is_symlink()
    assert pipe.is_fifo()
    with pytest.raises(il.OutputError, match="is a symbolic link"):
        il.write_json_atomic(link, {})                 # and below the command line too
    assert link.is_symlink() and target.read_text() == "keep me"


def test_3_convert_refuses_an_overflowing_quaternion_row(capsys, tmp_path):
    folder = tmp_path / "clip"
    write_h2o_with(folder, 3, "1e200,0,0,1e200")
    before = snapshot(tmp_path)
    for args in (["convert", folder, tmp_path / "out.clip.npz"],
                 ["--eval", "none", "--motions", folder, "--episodes", "1"]):
        rc, _, err = run_main(capsys, *args)
        assert rc == 2 and "Traceback" not in err, err
        assert re.search(r"root_rot.csv: data row 3 \(line 4\), column 1 holds 1e\+200; "
                         r"expected values within \+-1e\+06", err), err
    assert snapshot(tmp_path) == before
    with pytest.raises(ValueError, match=r"pelvis_quat frame 2 holds 1e\+200"):
        il.Clip("c", np.array([0.0, 1.0]), np.zeros((2, 19)), np.zeros((2, 3)),
                np.array([[1.0, 0, 0, 0], [1e200, 0, 0, 1e200]]))


def _claim_at_once(run_dir, start, results):
    """A child process: wait for the start signal, claim, report, hold the lock a moment."""
    start.wait()
    try:
        il.claim_run_dir(run_dir, resume=False, log=lambda m: None)
        results.put("claimed")
    except il.OutputError:
        results.put("refused")
    _time.sleep(0.2)          # still holding it while the others try


def test_4_concurrent_claims_of_one_run_folder_give_one_lock(tmp_path):
    import multiprocessing
    ctx = multiprocessing.get_context("fork")
    for trial in range(10):
        run_dir = tmp_path / f"run{trial}"
        if trial % 2:         # half the trials: a stale lock file (a gone process) is there
            run_dir.mkdir()
            (run_dir / il.RUN_LOCK).write_text("999999999\n")
        start, results = ctx.Event(), ctx.Queue()
        children = [ctx.Process(target=_claim_at_once, args=(run_dir, start, results))
                    for _ in range(4)]
        for child in children:
            child.start()
        start.set()
        outcomes = sorted(results.get(timeout=30) for _ in children)
        for child in children:
            child.join(timeout=30)
        assert outcomes == ["claimed", "refused", "refused", "refused"], (trial, outcomes)


def test_17_a_stale_lock_whose_pid_is_now_another_process_is_taken_over(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / il.RUN_LOCK).write_text("1\n")            # pid 1: alive, but not a training
    lines = []
    lock, created = il.claim_run_dir(run_dir, resume=False, log=lines.append)
    assert lines == [f"note: {lock}: taking over the lock of process 1, which is gone"]
    assert lock.read_text().split() == [str(os.getpid())]
    with pytest.raises(il.OutputError, match=f"in use by another training \\(pid "
                       f"{os.getpid()}"):
        il.claim_run_dir(run_dir, resume=False, log=lines.append)
    il.release_run_dir(lock, created)
    assert not lock.exists()


# ------------------------------------------------------------------------------ issue 25: rough edges

def test_5_ctrl_c_outside_training_is_one_line_and_interrupted_training_is_not_exit_0(
        capsys, tmp_path, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(il, "load_motions", interrupted)
    for args in (["--eval", "none", "--motions", "wave_left"],
                 ["clips", "--motions", "wave_left"]):
        monkeypatch.setattr(ex, "load_motion", interrupted)
        rc, _, err = run_main(capsys, *args)
        assert rc == 130 and err.strip().splitlines()[-1].startswith("interrupted"), err
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    monkeypatch.undo()
    # a training stopped by a signal says so in its last row: the command exits 128 + signal
    import signal as signal_

    def log(line):                          # Ctrl-C as soon as the first update is logged
        if line.startswith("step"):
            os.kill(os.getpid(), signal_.SIGINT)
    row = il.train(tiny_config(steps=4000), tmp_path / "run", log=log)
    assert row["interrupted"] == "SIGINT" and row["step"] == 960
    assert il.exit_code(row) == 130 and il.exit_code({"step": 4000}) == 0
    assert il.exit_code({"interrupted": "SIGTERM"}) == 143


def test_6_unreadable_checkpoints_get_our_message_never_torchs_advice(tmp_path):
    import zipfile as zipfile_
    (tmp_path / "random.pt").write_bytes(np.random.default_rng(0).bytes(1000))
    (tmp_path / "json.pt").write_text(json.dumps({"step": 1}))
    with zipfile_.ZipFile(tmp_path / "zip.pt", "w") as z:
        z.writestr("x/data.pkl", b"garbage")

    class Evil:                         # unpickling it would call os.getcwd (harmless here)
        def __reduce__(self):
            return os.getcwd, ()
    torch.save({"format": "instruction-learning-1", "config": Evil()}, tmp_path / "evil.pt")
    for name, message in (("random", "not a file written by torch.save"),
                          ("json", "not a file written by torch.save"),
                          ("zip", "not a readable checkpoint"),
                          ("evil", "holds Python objects other than tensors and plain data")):
        with pytest.raises(il.CheckpointError) as error:
            il.load_checkpoint(tmp_path / f"{name}.pt")
        text = str(error.value)
        assert message in text and str(tmp_path / f"{name}.pt") in text, text
        assert "weights_only" not in text and "Re-running" not in text, text


def test_7_non_finite_states_end_episodes_and_are_reported_as_such(tmp_path):
    cfg = il.Config(threads=1)
    clip = il.standing_clip(duration=1.0)
    agent, norm = il.make_agent(cfg), il.RunningNorm(cfg.obs_size)
    with torch.no_grad():              # huge finite weights: NaN actions
        for p in agent["actor"].parameters():
            p.mul_(1e30)
    r = il.evaluate_clip(cfg, clip, agent, norm, episodes=2)
    assert r["faults"] == 2 and r["completed"] == 0 and r["mean_length"] == 1
    assert np.isnan(r["pos_err_mean"]) and np.isnan(r["rot_err_max_deg"])   # not 0.000
    healthy = il.evaluate_clip(cfg, clip, None, None, episodes=1)
    assert healthy["faults"] == 0 and np.isfinite(healthy["pos_err_mean"])
    # the table says so too
    checkpoint = il.load_checkpoint("shipped/policy.pt")
    lines = []
    huge = dict(checkpoint, agent={k: v * 1e30 if k.startswith("actor") else v
                                   for k, v in checkpoint["agent"].items()})
    torch.save(huge, tmp_path / "huge.pt")        # finite: it passes load_checkpoint
    report = il.evaluate(str(tmp_path / "huge.pt"), "wave_left", "clips", 1, {},
                         tmp_path / "eval.json", log=lines.append)
    assert report["motions"]["wave_left"]["faults"] == 1
    assert json.loads((tmp_path / "eval.json").read_text())["motions"]["wave_left"][
        "faults"] == 1
    assert "nan" in lines[1] and "(1 ended in a non-finite state)" in lines[1]


def _short_h2o(folder, T=2, fps="100"):
    write_h2o(folder, T=T, fps=fps)
    return folder


@pytest.mark.parametrize("make, message", [
    (lambda d: _short_h2o(d / "short"), r"lasts 0.01 s, less than one control step \(0.02 s\)"),
    (lambda d: _clip_file(d, time=np.array(0.0)), r"time has shape \(\), expected \(T,\)"),
    (lambda d: _clip_file(d, time=np.arange(3) * 1e4), r"lasts 20000 s; expected at most 3600"),
    (lambda d: _clip_file(d, joints=np.full((3, 19), 1e6)), r"joints frame 1 holds 1e\+06; "
     r"expected values within \+-6.28319"),
    (lambda d: _clip_file(d, joints=np.zeros((3, 19)) + 1j), "joints must hold real numbers, "
     "got dtype complex128"),
    (lambda d: _raw_bytes_member(d), "member 'time' is not an array"),
    (lambda d: write_amass(d / "c_poses.npz", poses=np.zeros((5, 156)) + 0.1j),
     "'poses' must be real numbers, got dtype complex128"),
])
def test_8_clips_that_cannot_be_played_are_refused_when_read(capsys, tmp_path, make, message):
    path = make(tmp_path)
    before = snapshot(tmp_path)
    for args in (["--eval", "none", "--motions", path, "--episodes", "1"],
                 ["clips", "--motions", path]):
        if args[0] == "clips" and "control step" in message:
            continue          # (the clips report plays nothing: a short clip is no problem)
        rc, _, err = run_main(capsys, *args)
        assert rc == 2 and re.search(message, err) and "Traceback" not in err, (args, err)
        assert str(path) in err
    if path.is_dir():
        rc, _, err = run_main(capsys, "convert", path, tmp_path / "out.clip.npz")
        assert rc == 2 and re.search(message, err), err
    assert snapshot(tmp_path) == before


def _clip_file(folder, **change):
    T = 3
    fields = dict(time=np.arange(T) / 30, joints=np.zeros((T, 19)),
                  pelvis_pos=np.tile([0, 0, 1.0], (T, 1)),
                  pelvis_quat=np.tile([1.0, 0, 0, 0], (T, 1)), **{})
    fields.update(change)
    np.savez(folder / "bad.clip.npz", **fields)
    return folder / "bad.clip.npz"


def _raw_bytes_member(folder):
    import zipfile as zipfile_
    path = _clip_file(folder)
    with zipfile_.ZipFile(path) as z:
        members = {n: z.read(n) for n in z.namelist()}
    members["time.npy"] = b"raw bytes, not an array"      # np.load gives these as bytes
    with zipfile_.ZipFile(path, "w") as z:
        for n, data in members.items():
            z.writestr(n, data)
    return path


def test_8_a_header_less_h2o_csv_keeps_its_first_row(tmp_path):
    dof = write_h2o(tmp_path / "clip", T=6)
    for name in ("dof.csv", "root_rot.csv", "root_trans_offset.csv"):
        lines = (tmp_path / "clip" / name).read_text().splitlines()
        (tmp_path / "clip" / name).write_text("\n".join(lines[1:]) + "\n")    # no header
    clip = il.load_h2o_folder(tmp_path / "clip")
    assert len(clip.time) == 6
    np.testing.assert_allclose(clip.joints, dof)


@pytest.mark.parametrize("args, message", [
    (["--k-p", "1e30"], r"k_p \(--k-p\) must be in \[0, 1000\]"),
    (["train", "--mass-scale-max", "1e30"],
     r"mass_scale_max \(--mass-scale-max\) must be in \(0, 10\]"),
    (["train", "--push-impulse", "1e30"],
     r"push_impulse \(--push-impulse\) must be in \[0, 1000\]"),
    (["--entropy-beta", "1e30"], r"entropy_beta \(--entropy-beta\) must be in \[0, 1\]"),
    (["--learning-rate", "1e30"], r"learning_rate \(--learning-rate\) must be in \(0, 1\]"),
    (["robustness", "none", "--pushes", "1e30"], r"--pushes must be finite numbers in \[0, 1000\]"),
    (["clips", "--planted-tol", "nan"], r"--planted-tol must be a finite number in \(0, 1\]"),
    (["clips", "--planted-tol", "-1"], r"--planted-tol must be a finite number in \(0, 1\]"),
    (["drives", "--frequency", "nan"], r"--frequency must be a finite number in \(0, 25\]"),
])
def test_9_settings_have_upper_bounds(capsys, tmp_path, args, message):
    rc, out, err = run_main(capsys, *args, *(["--run-dir", tmp_path / "run"]
                                             if args[0].startswith("--k") else []))
    assert rc == 2 and re.search(message, err) and "Traceback" not in err, err
    assert not list(tmp_path.iterdir())


def test_10_a_full_disk_for_json_is_one_line_and_keeps_the_old_file(capsys, tmp_path,
                                                                    monkeypatch):
    import errno as errno_
    path = tmp_path / "eval.json"
    path.write_text("old")

    def full(*args, **kwargs):
        raise OSError(errno_.ENOSPC, "No space left on device")
    monkeypatch.setattr(json, "dump", full)
    with pytest.raises(il.OutputError, match=r"eval.json: could not write \(No space left"):
        il.write_json_atomic(path, {"a": 1})
    with pytest.raises(il.OutputError, match=r"config.json: could not write"):
        il.train(tiny_config(), tmp_path / "run", log=lambda m: None)
    assert path.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == \
        ["eval.json"]           # no temp file left, the new run folder removed with its lock


def test_11_options_of_another_mode_are_refused_not_ignored(capsys, tmp_path):
    for args, message in (
            (["--resume", "shipped", "--json", tmp_path / "x.json"],
             "--json is an option of --eval only; --resume does not use it"),
            (["--resume", "shipped", "--episodes", "3"], "--episodes is an option of --eval"),
            (["--motions", "wave_left", "--json", tmp_path / "x.json"],
             "--json is an option of --eval only; training does not use it")):
        rc, _, err = run_main(capsys, *args)
        assert rc == 2 and message in err, (args, err)
    assert not list(tmp_path.iterdir())


def test_12_an_unknown_flag_is_named(capsys):
    rc, _, err = run_main(capsys, "--frobnicate", "3")
    assert rc == 2 and "unknown option --frobnicate" in err and "invalid choice" not in err
    rc, _, err = run_main(capsys, "--eval", "none", "--frobnicate=3")
    assert rc == 2 and "unknown option --frobnicate" in err


def test_13_hand_damaged_metrics_rows_are_dropped_not_a_crash(tmp_path):
    path = tmp_path / "metrics.jsonl"
    good = [{"step": 960, "motion": "a"}, {"step": 1920}]
    path.write_text("\n".join([json.dumps(good[0]), '{"step": "abc"}', "[1, 2]",
                               '{"motion": "a"}', json.dumps(good[1]), '{"step": 2880}']) + "\n")
    assert il.read_metrics(tmp_path) == good + [{"step": 2880}]
    notes = []
    il.repair_jsonl(path, 1920, log=notes.append)
    assert [json.loads(x) for x in path.read_text().splitlines()] == good
    assert "dropped 3 line(s) that do not parse as rows" in notes[0]


@pytest.mark.parametrize("args, message", [
    (["show", "wave_left", "--plot", "P", "--fps", "0"], r"--fps must be a finite number"),
    (["show", "wave_left", "--plot", "P", "--fps", "nan"], r"--fps must be a finite number"),
    (["show", "wave_left", "--plot", "P", "--width", "0"], r"--width must be"),
    (["show", "wave_left", "--video", "V", "--width", "100000"],
     r"--width must be a finite number in \[16, 640\], got 100000"),
    (["show", "wave_left", "--plot", "P", "--seconds", "-1"], r"--seconds must be"),
    (["show", "wave_left", "--plot", "P", "--seconds", "nan"], r"--seconds must be"),
    (["play", "shipped/policy.pt", "--motion", "wave_left", "--video", "V", "--fps", "0"],
     r"--fps must be"),
    (["figures", "shipped", "--out", "F", "--episodes", "0"], r"--episodes must be"),
    (["robustness", "none", "--pushes", "nan"], r"--pushes must be finite numbers"),
    (["robustness", "none", "--masses", "inf"], r"--masses and --frictions finite"),
    (["robustness", "none", "--push-interval", "0"], r"--push-interval must be"),
    (["robustness", "none", "--push-interval", "nan"], r"--push-interval must be"),
])
def test_14_experiment_options_are_checked_before_any_work(capsys, tmp_path, args, message):
    places = {"P": tmp_path / "p.png", "V": tmp_path / "v.gif", "F": tmp_path / "figs"}
    rc, out, err = run_main(capsys, *[places.get(a, a) for a in args])
    assert rc == 2 and re.search(message, err) and "Traceback" not in err, err
    assert not list(tmp_path.iterdir()) and "wrote" not in out


def test_15_leaveout_refuses_a_fold_run_trained_with_other_settings(capsys, tmp_path):
    import shutil
    fold = tmp_path / "lo" / "fold1"
    fold.mkdir(parents=True)
    shutil.copy("shipped/policy.pt", fold / "checkpoint.pt")    # motions 'all', 12 M steps
    before = snapshot(tmp_path)
    rc, _, err = run_main(capsys, "leaveout", "--motions", "wave_left,guitar", "--folds",
                          "guitar", "--steps", "1000", "--run-dir", tmp_path / "lo")
    assert rc == 2 and "fold1: holds a run with other settings" in err, err
    assert "'motions': ('all', 'wave_left')" in err and snapshot(tmp_path) == before


def test_16_a_command_never_writes_over_its_own_input(capsys, tmp_path):
    import shutil
    policy = Path(shutil.copy("shipped/policy.pt", tmp_path / "p.pt"))
    clip = tmp_path / "w.clip.npz"
    il.save_clip(_waving_clip(), clip)
    before = snapshot(tmp_path)
    for args, message in (
            (["--eval", policy, "--json", policy], "--json .*p.pt: is this command's input"),
            (["export", policy, policy], "output .*p.pt: is this command's input"),
            (["convert", clip, clip], "output .*w.clip.npz: is this command's input")):
        rc, _, err = run_main(capsys, *args)
        assert rc == 2 and re.search(message, err), (args, err)
    assert snapshot(tmp_path) == before


# ------------------------------------------------------------------ fine-tuning (ours, issue 26)

def test_rehearse_needs_mixed_motions_and_own_needs_a_checkpoint():
    with pytest.raises(ValueError, match="rehearse .* needs --mix-motions true"):
        il.Config(rehearse="wave_left")
    with pytest.raises(ValueError, match="give --init-from CHECKPOINT"):
        il.Config(rehearse="own", mix_motions=True)
    with pytest.raises(ValueError, match=r"rehearse_share .* must be in \[0, 1\)"):
        il.Config(rehearse="wave_left", mix_motions=True, rehearse_share=1.0)
    ft = il.preset_config("finetune", motions="wave_left")
    assert ft.init_from.endswith("starter/policy.pt") and ft.rehearse == "own"
    assert ft.stop_at_bar and ft.eval_every > 0


def test_finetune_finds_the_shipped_generalist_and_its_clips_from_any_folder(tmp_path,
                                                                         monkeypatch):
    """The finetune preset names shipped/starter/policy.pt and that checkpoint names its
    clips relative to the repository: from another working folder both are found there."""
    monkeypatch.chdir(tmp_path)
    cfg = il.preset_config("finetune", motions="wave_left")
    assert il._resolve_file(cfg.init_from) == il.HERE / "shipped" / "starter" / "policy.pt"
    kept, files = il.rehearse_clips(cfg, {})
    assert "golf" in kept and "bend_forward" in kept and len(kept) > 30
    assert list(files) == list(kept) and all(Path(f).is_absolute() for f in files.values())
    assert il._resolve_file("no/such.pt") == Path("no/such.pt")  # the error names it as given


@pytest.mark.slow
def test_finetune_rehearses_the_checkpoints_motions_and_judges_only_the_new_ones(tmp_path,
                                                                                 tiny_run):
    """--rehearse own: the checkpoint's motion (wave_left) trained beside the new one
    (wave_right) with rehearse_share of the episodes; evaluations and the bar only the new."""
    cfg = tiny_config(motions="wave_right", init_from=str(tiny_run / "checkpoint.pt"),
                      rehearse="own", rehearse_share=0.25, mix_motions=True, steps=1900,
                      eval_every=960, eval_episodes=1)
    lines = []
    with il.training_run(cfg, tmp_path / "ft", log=lines.append) as run:
        assert run.motions == ["wave_right", "wave_left"]
        assert list(run.clips) == ["wave_right"]
        np.testing.assert_allclose(run.env.motion_weights, [0.75, 0.25])
        il.train_one_update(run, log=lines.append)
        row = il.evaluate_run(run, log=lines.append)
    assert list(row["motions"]) == ["wave_right"]
    assert "rehearse: 1 motion beside them (wave_left), 25% of the episodes" in lines
    assert any(line.startswith("init: networks") for line in lines)
    # a clip of the same name that is another motion is kept under its own name
    own = il.load_motions(tiny_config(motions="wave_left"))
    other = {"wave_left": dataclasses.replace(own["wave_left"],
                                              joints=own["wave_left"].joints + 0.01)}
    kept, _ = il.rehearse_clips(cfg, other)
    assert list(kept) == ["wave_left (kept)"]
    with pytest.raises(il.MotionFileError, match="nothing is left to rehearse"):
        il.rehearse_clips(cfg, own)                   # the run's own motion: not twice
    # the run folder keeps the rehearsal set: its resume needs no --init-from file
    saved = json.loads((tmp_path / "ft" / "rehearse.json").read_text())
    assert list(saved) == ["wave_left"] and Path(saved["wave_left"]).is_file()
    for name in ("checkpoint.pt", "config.json"):      # (tiny_run is the module's: copy it)
        (tmp_path / "gone" / name).parent.mkdir(exist_ok=True)
        (tmp_path / "gone" / name).write_bytes((tiny_run / name).read_bytes())
    state = il.load_checkpoint(tmp_path / "ft", for_training=True)
    state["config"]["init_from"] = str(tmp_path / "gone" / "checkpoint.pt")
    il.save_checkpoint(tmp_path / "ft" / "checkpoint.pt", state)
    (tmp_path / "gone" / "checkpoint.pt").unlink()
    lines = []
    il.train(il.Config(), tmp_path / "ft", resume=True, log=lines.append,
             resume_overrides={"steps": 2880})
    assert "rehearse: 1 motion beside them (wave_left), 25% of the episodes" in lines


@pytest.mark.slow
def test_a_fine_tune_evaluates_its_starting_policy_and_stops_there_if_it_plays_already(
        tmp_path, tiny_run):
    """Fine-tuning (--init-from) with --eval-every evaluates before the first update: a
    motion the checkpoint already plays (wave_right, near replay) is at the bar at step 0,
    no training; a run from scratch evaluates first after its first update, as before."""
    lines = []
    row = il.train(tiny_config(motions="wave_right", init_from=str(tiny_run / "checkpoint.pt"),
                               steps=1900, eval_every=960, eval_episodes=2, stop_at_bar=True),
                   tmp_path / "ft", log=lines.append)
    evals = il.read_jsonl(tmp_path / "ft" / "evals.jsonl")
    assert [e["step"] for e in evals] == [0] and evals[0]["at_bar"], evals
    assert any(line.startswith("at the bar at step 0 after") for line in lines), lines
    assert il.load_checkpoint(tmp_path / "ft")["step"] == 0 and row == {}
    il.train(tiny_config(motions="wave_right", steps=1900, eval_every=960, eval_episodes=2),
             tmp_path / "scratch", log=lambda *a: None)
    assert [e["step"] for e in il.read_jsonl(tmp_path / "scratch" / "evals.jsonl")] == [960, 1920]


# ============================================================================== fault probe 2026-12
# ../shared/reference/fault_probe_2026-12.md: B1-B5, the cases that lost or misreported a
# result, each a test that failed at 047cf1b.

def _evaluated_run(tmp_path, name="run", **overrides):
    """Two updates of wave_left (replay plays it at the bar), evaluated after each."""
    lines = []
    cfg = tiny_config(steps=1920, eval_every=960, eval_episodes=1, **overrides)
    il.train(cfg, tmp_path / name, log=lines.append)
    return tmp_path / name, lines


@pytest.mark.slow
def test_b1_the_closing_line_says_what_the_last_evaluation_says(tmp_path):
    run, lines = _evaluated_run(tmp_path)
    evals = il.read_jsonl(run / "evals.jsonl")
    assert [e["step"] for e in evals] == [960, 1920] and evals[-1]["at_bar"]
    assert lines[-2].startswith("at the bar at step 1,920"), lines[-3:]
    assert "the checkpoint is that policy (first at the bar at step 960" in lines[-2]
    assert il.load_checkpoint(run)["step"] == 1920


@pytest.mark.slow
def test_b2_b5_no_output_flag_may_name_a_run_folder_file(capsys, tmp_path):
    run, _ = _evaluated_run(tmp_path)
    before = snapshot(run)
    for args in (["bar", run, "--json", run / "evals.jsonl"],                      # B2
                 ["--eval", run, "--motions", "wave_left", "--episodes", "1",      # B5
                  "--json", run / "metrics.jsonl"],
                 ["--eval", "none", "--motions", "wave_left", "--episodes", "1",
                  "--json", run / "config.json"]):
        rc, out, err = run_main(capsys, *args)
        assert rc == 2 and "is a file of the training run in" in err, (args, err)
        assert len(err.strip().splitlines()) == 1 and "wave_left" not in out
    assert snapshot(run) == before
    rc, out, _ = run_main(capsys, "bar", run)
    assert rc == 0 and "1,920" not in out.splitlines()[2] and "| 0.1, 10 |" in out


@pytest.mark.slow
def test_b3_a_fresh_run_refuses_a_folder_holding_another_runs_evaluations(capsys, tmp_path):
    old, _ = _evaluated_run(tmp_path, "old")
    for name in ("evals.jsonl", "config.json"):
        folder = tmp_path / f"with_{name}"
        folder.mkdir()
        (folder / name).write_bytes((old / name).read_bytes())
        before = snapshot(folder)
        rc, _, err = run_main(capsys, "--motions", "wave_left", "--steps", "960",
                              "--run-dir", folder)
        assert rc == 2 and f"already holds a training run ({name})" in err, err
        assert snapshot(folder) == before


@pytest.mark.slow
def test_b4_a_resume_that_stops_at_the_bar_names_the_policy_it_saves(tmp_path):
    run, _ = _evaluated_run(tmp_path)
    lines = []
    il.train(il.Config(), run, resume=True, log=lines.append,
             resume_overrides={"stop_at_bar": True, "steps": 2880})
    step = il.load_checkpoint(run)["step"]
    said = [line for line in lines if "the checkpoint is that policy" in line]
    assert len(said) == 1 and said[0].startswith(f"at the bar at step {step:,}"), lines
    # a resume evaluates nothing twice: one row per evaluated step
    steps = [e["step"] for e in il.read_jsonl(run / "evals.jsonl")]
    assert len(steps) == len(set(steps))


# The rough edges of the same probe, a test of each kind's cause.

@pytest.mark.slow
def test_every_command_knows_its_inputs_and_ignores_none(capsys, tmp_path):
    """Kind 1: a flag the mode does not use is one line; an edited config.json is used where a
    resume may change it and refused elsewhere, with the flags that may be given."""
    for args, message in (
            (["--eval", "none", "--steps", "10"], "--steps is a setting of training"),
            (["--eval", "none", "--learning-rate", "0.1", "--run-dir", tmp_path / "r"],
             "--learning-rate, --run-dir are settings of training"),
            (["play", "shipped/policy.pt", "--motion", "golf", "--init-from", "x.pt"],
             "--init-from: settings of training"),
            (["--motions", "golf", "--rehearse-share", "0.3"], "give --rehearse too"),
            (["--motions", "golf", "--stop-at-bar", "true"], "it needs --eval-every N")):
        rc, _, err = run_main(capsys, *args)
        assert rc == 2 and message in err and len(err.strip().splitlines()) <= 2, (args, err)
    run, _ = _evaluated_run(tmp_path)
    config = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**config, "k_b": 10.0}))
    before = snapshot(run)
    rc, _, err = run_main(capsys, "--resume", run)
    assert rc == 2 and "differs from the run's checkpoint in k_b (30.0 there, 10.0 here)" in err
    assert "--steps" in err and snapshot(run) == before
    (run / "config.json").write_text(json.dumps({**config, "steps": 2880}))
    rc, out, err = run_main(capsys, "--resume", run)
    assert rc == 0 and "config.json's steps 2880 used" in out, err
    assert il.load_checkpoint(run)["step"] == 2880


def _damaged(tmp_path, name, change):
    state = il.load_checkpoint(Path("shipped/policy.pt"))
    change(state)
    il.save_checkpoint(tmp_path / name, state)
    return tmp_path / name


def test_damaged_or_odd_inputs_are_refused_where_they_are_read(capsys, tmp_path):
    """Kind 2: a flipped bit (torch checks no CRC), an absurd step, a 100 kHz clip, a folder
    holding policy.pt, '--motions .', malformed evaluation rows under bar: one line each."""
    path = tmp_path / "flipped.pt"
    data = bytearray(Path("shipped/policy.pt").read_bytes())
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))
    with pytest.raises(il.CheckpointError, match="checksum .* does not match"):
        il.load_checkpoint(path)
    with pytest.raises(il.CheckpointError, match=r"step must be a whole number from 0 to 2\^53"):
        il.load_checkpoint(_damaged(tmp_path, "huge.pt", lambda s: s.update(step=10 ** 30)))
    with pytest.raises(il.CheckpointError, match="the folder holds policy.pt: give that file"):
        il.load_checkpoint("shipped/starter")
    t = np.arange(300_000) / 100_000.0
    with pytest.raises(ValueError, match="expected at most 1000 frames per second"):
        il.Clip("fast", t, np.zeros((len(t), 19)), np.zeros((len(t), 3)),
                np.tile([1.0, 0, 0, 0], (len(t), 1)))
    folder = tmp_path / "my_h2o_clip"
    write_h2o(folder)
    here = os.getcwd()
    os.chdir(folder)
    try:
        assert list(il.motion_paths(".")) == ["my_h2o_clip"]
    finally:
        os.chdir(here)
    run = tmp_path / "ablation_like"
    run.mkdir()
    (run / "config.json").write_text("[1, 2]")
    il.append_jsonl(run / "evals.jsonl", {"step": 100, "completed": 9})    # an ablation's row
    (run / "evals.jsonl").write_text((run / "evals.jsonl").read_text() + '"a string"\n')
    rc, _, err = run_main(capsys, "bar", run)
    assert rc == 2 and "holds no evaluation of a training run" in err and "Traceback" not in err
    assert il.strict_json({"a": float("nan"), "b": [1.0, float("inf")]}) == \
        {"a": None, "b": [1.0, None]}
    il.write_json_atomic(tmp_path / "nan.json", {"pos_err_mean": float("nan")})
    assert json.loads((tmp_path / "nan.json").read_text(),
                      parse_constant=lambda c: pytest.fail(c)) == {"pos_err_mean": None}


def test_signals_at_any_moment_end_with_one_line_and_leave_nothing(tmp_path):
    """Kind 5: Ctrl-C while the libraries load; SIGTERM while a training prepares its clips."""
    import signal as signal_
    import time as time_
    proc = subprocess.Popen([sys.executable, "instruction_learning.py", "--help"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time_.sleep(0.5)                # (past the interpreter's start: importing the libraries)
    proc.send_signal(signal_.SIGINT)
    out, err = proc.communicate(timeout=60 * HANG)
    assert "Traceback" not in err and len(err.strip().splitlines()) <= 1, err
    assert proc.returncode in (0, 130)                  # (0: it had printed its help already)
    clip = tmp_path / "long.clip.npz"
    il.save_clip(_waving_clip(seconds=300.0), clip, source="test")   # (seconds to prepare)
    run = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "instruction_learning.py", "--motions", str(clip),
                             "--steps", "100000", "--run-dir", str(run), *SMALL],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, INSTRUCTION_LEARNING_CACHE=""))
    for _ in range(3000):                               # until the run folder is claimed
        if (run / "run.lock").exists():
            break
        time_.sleep(0.01)
    proc.send_signal(signal_.SIGTERM)
    out, err = proc.communicate(timeout=120 * HANG)
    assert proc.returncode == 143 and "Traceback" not in err, (out, err)
    if (run / "checkpoint.pt").is_file():               # (it had begun: saved, resumable)
        return
    assert err.strip().splitlines() == [
        "interrupted (SIGTERM) before training began; nothing was written"], err
    assert not run.exists()


@pytest.mark.slow
def test_messages_blame_what_was_given(capsys, tmp_path, monkeypatch):
    """Kind 4: a resumed warp run on a machine without MuJoCo Warp says which flags go on
    here; motions that come from --rehearse are blamed on --rehearse, not --motions."""
    il.train(tiny_config(steps=960), tmp_path / "run", log=lambda m: None)
    state = il.load_checkpoint(tmp_path / "run", for_training=True)
    state["config"]["backend"] = "warp"
    il.save_checkpoint(tmp_path / "run" / "checkpoint.pt", state)
    (tmp_path / "run" / "config.json").write_text(json.dumps(state["config"]))
    monkeypatch.setitem(sys.modules, "mujoco_warp", None)      # as if not installed
    rc, _, err = run_main(capsys, "--resume", tmp_path / "run")
    assert rc == 2 and "--backend batch --device cpu" in err and len(err.splitlines()) == 1
    rc, _, err = run_main(capsys, "--motions", "wave_left", "--mix-motions", "true",
                          "--rehearse", "no_such_motion", "--run-dir", tmp_path / "r2")
    assert rc == 2 and err.startswith("error: --rehearse: 'no_such_motion'"), err


# ============================================================================== issue 35
# Failure-driven sampling (ours): episode starts where training episodes fail.

def test_failure_sampling_draws_starts_before_the_failures_and_motions_that_fail():
    w = il.failure_start_weights(np.array([0.0, 0.0, 2.0, 0.0]))
    np.testing.assert_allclose(w, np.array([0.5, 1.0, 2.0, 0.0]) / 3.5)   # K = 1, 0.5, 0.25
    assert il.failure_start_weights(np.zeros(3)) is None                   # none: uniform
    np.testing.assert_allclose(il.mixed_motion_weights(np.array([0.5, 0.5]),
                                                       np.array([0.0, 1.0]), 0.5), [0.25, 0.75])
    np.testing.assert_array_equal(il.mixed_motion_weights(np.array([0.5, 0.5]), np.zeros(2),
                                                          0.5), [0.5, 0.5])
    # fine-tuning: the run's own motions (the first `own`) share their 60 % by failure; the
    # rehearsed ones keep theirs, however often they fail
    np.testing.assert_allclose(il.mixed_motion_weights(np.array([0.3, 0.3, 0.2, 0.2]),
                                                       np.array([0.0, 1.0, 1.0, 1.0]), 1.0, own=2),
                               [0.0, 0.6, 0.2, 0.2])
    assert il.Config().failure_sampling == 0.0          # off in the paper's method
    env = small_env(num_envs=64, random_start=1.0, failure_sampling=1.0)   # the 10 s stand
    env.start_weights[0] = np.eye(len(env.failures[0]))[3]                 # all on second 3
    env.reset()
    assert ((env.start_step >= 150) & (env.start_step < 200)).all()
    # a fall at step k counts in bin k * dt; an update folds it into the average
    term, trunc = np.zeros(64, bool), np.zeros(64, bool)
    term[:4], trunc[4:6] = True, True
    env.count_failures(term, trunc, np.full(64, 260))
    assert env.new_failures[0][5] == 4 and env.failed[0] == 4 and env.ended[0] == 6
    env.update_sampling(None)
    assert env.failures[0][5] == pytest.approx(il.FAILURE_EMA * 4)
    assert env.start_weights[0].argmax() == 5 and env.start_weights[0][3] > 0
    assert env.failure_rates[0] == pytest.approx(il.FAILURE_EMA * 4 / 6)
    plain = small_env(num_envs=4, random_start=1.0)     # off: no statistics kept
    plain.step(np.zeros((4, 19)))
    assert plain.ended.sum() == 0


@pytest.mark.slow
def test_failure_sampling_statistics_are_saved_and_survive_resume(tmp_path):
    lines = []
    cfg = tiny_config(motions="golf", steps=1920, random_start=0.5, failure_sampling=0.5,
                      init_log_std=0.5)             # (noisy: episodes fall)
    il.train(cfg, tmp_path / "run", log=lines.append)
    state = il.load_checkpoint(tmp_path / "run", for_training=True)
    failures = state["sampling"]["failures"]
    assert len(failures) == 1 and sum(failures[0]) > 0
    assert any("fails most: golf at" in line for line in lines)
    rows = il.read_metrics(tmp_path / "run")
    assert rows[-1]["fails_most"]["motion"] == "golf"
    drawn = ex.start_distribution(state)["golf"]
    assert drawn.sum() == pytest.approx(1.0) and drawn.max() > 1.0 / len(drawn)
    ex.start_distribution_figure(state, tmp_path / "starts.png", log=lambda m: None)
    assert (tmp_path / "starts.png").stat().st_size > 5000
    with il.training_run(il.Config(), tmp_path / "run", resume=True, log=lambda m: None,
                         resume_overrides={"steps": 2880}) as run:
        np.testing.assert_allclose(run.env.failures[0], failures[0])
        assert run.env.start_weights[0] is not None
        run.stop = "SIGINT"                          # (end it here)


# ============================================================================== issue 36

@pytest.mark.slow
@pytest.mark.parametrize("system, expected", [("Darwin", "None"), ("Windows", "None"),
                                              ("Linux", "egl")])
def test_every_notebook_s_first_cell_picks_the_renderer_of_its_platform(system, expected):
    """MUJOCO_GL=egl exists only on Linux (mujoco refuses it elsewhere): each notebook's first
    cell sets it only on a Linux without a display (this machine), else leaves MuJoCo's own."""
    cells = []
    for path in sorted((Path(il.__file__).parent / "notebooks").glob("*.ipynb")):
        first = next(c for c in json.loads(path.read_text())["cells"] if c["cell_type"] == "code")
        cells.append("".join(first["source"]))
    # (torch picks its own library files by platform.system(): loaded before the pretence;
    # mujoco, whose MUJOCO_GL check is what a Mac or Windows student meets, after it)
    code = ("import torch, matplotlib.pyplot\n"
            f"import platform; platform.system = lambda: {system!r}\n" +
            "\n".join(cells) + "\nimport os; print(os.environ.get('MUJOCO_GL'))")
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY")}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            cwd=Path(il.__file__).parent / "notebooks", env=env,
                            timeout=120 * HANG)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == expected
