"""Behaviour tests for instruction_learning.py: each equation on known inputs, the robot model,
the environment's bookkeeping, and the command line. Run: python -m pytest -q"""

import json
import subprocess
import sys

import mujoco
import numpy as np
import pytest

import instruction_learning as il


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
    ahead = il.measure_joint_tracking(cfg, aim_ahead=True)
    behind = il.measure_joint_tracking(cfg, aim_ahead=False)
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
    assert il.OBS_NAMES[:8] == ["roll", "pitch", "lin_vel_x", "lin_vel_y", "lin_vel_z",
                                "ang_vel_x", "ang_vel_y", "ang_vel_z"]
    np.testing.assert_allclose(obs[0, 0:2], [roll, pitch], atol=1e-12)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, q)
    np.testing.assert_allclose(obs[0, 2:5], R.reshape(3, 3).T @ [1.0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(obs[0, 5:8], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(obs[0, 8:27], np.arange(19) * 0.01)
    np.testing.assert_allclose(obs[0, 27:46], -np.arange(19) * 0.1)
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
        errors.append(obs[:, 8:27] - u_ff)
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


def test_environment_reward_is_one_at_a_perfect_match():
    env = small_env(num_envs=1, switch_window=0, hold_pelvis=False)
    u_ff, p_ref, q_ref = env.reference(env.step_count + 1)
    angle = il.quat_angle_deg(q_ref, q_ref)
    assert il.reward(angle, np.linalg.norm(p_ref - p_ref, axis=1), 0.01, 1.0)[0] == 1.0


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
    np.testing.assert_allclose(obs[0], env.start_obs[0])   # and obs is the fresh start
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

def test_config_rejects_inconsistent_timesteps():
    with pytest.raises(ValueError, match="whole multiple"):
        il.Config(control_dt=0.02, physics_dt=0.003)
    with pytest.raises(ValueError, match="k_k must be in"):
        il.Config(k_k=1.0)


def test_every_config_field_is_a_command_line_flag():
    import argparse
    parser = argparse.ArgumentParser()
    il.add_config_flags(parser)
    args = parser.parse_args(["--k-b", "10", "--hold-pelvis", "false", "--switch-window", "5"])
    cfg = il.config_from_args(args)
    assert cfg.k_b == 10.0 and cfg.hold_pelvis is False and cfg.switch_window == 5
    assert cfg.k_k == il.Config().k_k


def run_cli(*args, timeout=300):
    return subprocess.run([sys.executable, "instruction_learning.py", *args],
                          capture_output=True, text=True, timeout=timeout)


def test_cli_rejects_a_wrong_flag_with_a_clear_message():
    result = run_cli("bench", "--k-b", "thirty")
    assert result.returncode == 2
    assert "--k-b" in result.stderr and "invalid float value" in result.stderr
    result = run_cli("bench", "--physics-dt", "0.003")
    assert result.returncode == 2 and "whole multiple" in result.stderr
    assert "Traceback" not in result.stderr


def test_bench_writes_its_figures_as_json(tmp_path):
    path = tmp_path / "bench.json"
    result = run_cli("bench", "--steps", "100", "--num-envs", "8", "--json", str(path))
    assert result.returncode == 0, result.stderr
    figures = json.loads(path.read_text())
    for key in ("physics_steps_per_s", "env_steps_per_s", "ratio"):
        assert figures[key] > 0
    assert figures["ratio"] == pytest.approx(
        figures["env_steps_per_s"] / figures["physics_steps_per_s"], rel=0.5)
    assert "ratio env / physics" in result.stdout
    assert not list(tmp_path.glob("*.tmp"))   # written atomically
