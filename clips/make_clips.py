"""Author the motion clips as AMASS-format SMPL+H files from readable keyframes.

    python clips/make_clips.py            # writes clips/<name>_poses.npz (the paper's seven),
                                          # clips/library/<name>.npz (the motion library) and
                                          # clips/straight/<name>_up4cm.npz (all of them
                                          # standing straighter-legged)
    python clips/make_clips.py --check    # regenerate in memory and compare with the files

The paper's motions come from AMASS (KIT, subject 572), which needs a registration we do not
have. These files are SYNTHETIC STAND-INS with the same names, layout and frame rate (100 Hz),
made here from the keyframes in clips/keyframes.toml. They go through exactly the pipeline a
real AMASS file goes through (instruction_learning.load_amass -> retarget). To use the real
captures instead, put the KIT files (e.g. KIT/572/golf_drive01_poses.npz) in a folder and pass
it with --clips.

How a motion is described (see keyframes.toml): keyframes give, at chosen times, the pelvis
pose, the bend and twist of the spine, the head, and where the hands are (in the chest frame:
x forward, y left, z up, metres; both hands together for a golf club). The feet stay planted
where the motion puts them; a foot can be lifted (left_foot_lift, right_foot_lift) and put
down elsewhere (a step). Between keys every value is interpolated smoothly (cubic Hermite
with Catmull-Rom tangents), except the feet's, which ease from key to key and stand still at
every key (a Catmull-Rom foot would slide on the floor before and after a step);
oscillations (strumming, bowing, waving) are added on top with a smooth start and end. Each frame, the legs and arms are posed by two-bone inverse kinematics so
that the feet stay on their marks and the hands reach their targets, the elbows and knees
bending only about their hinge axes, and the result is written as SMPL joint rotations
(axis-angle, each joint in its parent's frame), exactly as AMASS stores them.

Authoring is done in H1's axes (x forward, y left, z up, the person facing +x); a SMPL joint's
world rotation is then W C, with C = instruction_learning.SMPL_TO_H1.
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import instruction_learning as il  # noqa: E402

HERE = Path(__file__).resolve().parent
KEYFRAMES = HERE / "keyframes.toml"      # the paper's seven motions -> clips/
LIBRARY = HERE / "library.toml"          # the motion library -> clips/library/
SETS = ((KEYFRAMES, HERE), (LIBRARY, HERE / "library"))
# Every motion of both sets once more, standing straighter: the pelvis STRAIGHT_RAISE higher at
# every key (NAME_up4cm.npz in clips/straight/). Our neutral pelvis height bends H1's knees
# about 35 degrees; real people (and the real H2O clips) stand with the knees nearly straight.
# 4 cm is as far as the legs reach with the feet still flat on the floor in every motion.
STRAIGHT_RAISE, STRAIGHT = 0.04, HERE / "straight"
FPS = 100.0
C = il.SMPL_TO_H1
J = {name: i for i, name in enumerate(il.SMPL_JOINTS)}
OFF = il.SMPL_REST_OFFSETS @ C.T            # rest offsets in H1 axes
LIBRARY_NOTE = ("SYNTHETIC, not motion capture: authored from keyframes by clips/make_clips.py "
                "(clips/library.toml) for the instruction-learning project's motion library, "
                "in the AMASS SMPL+H layout.")
STAND_IN_NOTE = ("SYNTHETIC STAND-IN, not motion capture: authored from keyframes by "
                 "clips/make_clips.py (clips/keyframes.toml) for the instruction-learning "
                 "project, in the AMASS SMPL+H layout of the KIT file of the same name.")

# Every track and its value when a motion does not set it (neutral standing).
DEFAULTS = {
    "pelvis_height": 0.90,          # m, pelvis joint above the floor
    "pelvis_shift": [0.0, 0.0],     # m, x forward, y left (weight shift)
    "pelvis_turn": 0.0,             # deg, about z (+ = to the left)
    "pelvis_tilt": 0.0,             # deg, forward pitch
    "pelvis_roll": 0.0,             # deg, about x (+ = rolled to the right, left hip up)
    "spine_flex": 0.0,              # deg, forward bend of the spine (over 3 joints)
    "spine_twist": 0.0,             # deg, shoulders turned left relative to the pelvis
    "spine_side": 0.0,              # deg, side bend (+ = towards the right)
    "head_tilt": 0.0,               # deg, head towards the right shoulder (+) / left (-)
    "head_turn": 0.0,               # deg, looking left (+)
    "head_nod": 0.0,                # deg, looking down (+)
    "left_hand": [0.08, 0.19, -0.30],   # m, chest frame, arms hanging down
    "right_hand": [0.08, -0.19, -0.30],
    "left_elbow_pole": [-0.2, 0.6, -1.0],   # where the elbow points, chest frame
    "right_elbow_pole": [-0.2, -0.6, -1.0],
    "left_foot": [0.0, 0.12, 5.0],  # ankle x, y (m) and foot yaw (deg), world
    "right_foot": [0.0, -0.12, -5.0],
    "left_foot_lift": 0.0,          # m, the ankle raised above its standing height
    "right_foot_lift": 0.0,
}
EASED = ("left_foot", "right_foot", "left_foot_lift", "right_foot_lift")
ANKLE_HEIGHT = 0.08   # m, SMPL ankle joint above the floor with the foot flat


# ------------------------------------------------------------------------------ tracks

def hermite(times: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Smooth interpolation through (times, values): cubic Hermite with Catmull-Rom tangents,
    zero slope at the first and last key. values (K, D) -> (len(t), D)."""
    if len(times) == 1:
        return np.repeat(values[:1], len(t), axis=0)
    slopes = np.zeros_like(values)
    slopes[1:-1] = (values[2:] - values[:-2]) / (times[2:] - times[:-2])[:, None]
    i = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
    h = times[i + 1] - times[i]
    s = np.clip((t - times[i]) / h, 0.0, 1.0)[:, None]
    h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
    h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
    return h00 * values[i] + h10 * h[:, None] * slopes[i] + h01 * values[i + 1] \
        + h11 * h[:, None] * slopes[i + 1]


def ease(times: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """From key to key with a smoothstep, still at every key (the feet: planted between
    steps). values (K, D) -> (len(t), D)."""
    if len(times) == 1:
        return np.repeat(values[:1], len(t), axis=0)
    i = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
    s = np.clip((t - times[i]) / (times[i + 1] - times[i]), 0.0, 1.0)[:, None]
    return values[i] + (3 * s**2 - 2 * s**3) * (values[i + 1] - values[i])


def envelope(t: np.ndarray, start: float, end: float, ramp: float = 0.4) -> np.ndarray:
    """0 outside [start, end], 1 inside, with smooth (cosine) ramps of `ramp` seconds."""
    up = np.clip((t - start) / ramp, 0, 1)
    down = np.clip((end - t) / ramp, 0, 1)
    return (0.5 - 0.5 * np.cos(np.pi * np.minimum(up, down)))


def build_tracks(spec: dict, t: np.ndarray) -> dict[str, np.ndarray]:
    keys = spec.get("key", [])
    tracks = {}
    for name, default in DEFAULTS.items():
        if name in spec:                      # a motion-wide constant
            default = spec[name]
        pts = [(k["t"], k[name]) for k in keys if name in k]
        if not pts or pts[0][0] > 0:
            pts.insert(0, (0.0, default))
        times = np.array([p[0] for p in pts], dtype=float)
        values = np.array([np.atleast_1d(p[1]) for p in pts], dtype=float)
        tracks[name] = (ease if name in EASED else hermite)(times, values, t)
    # Golf: both hands on one club. "hands" moves their midpoint; "grip" (chest frame, m) is
    # the fixed offset from the right hand to the left hand along the grip.
    if any("hands" in k for k in keys):
        times = np.array([k["t"] for k in keys if "hands" in k], dtype=float)
        mid = hermite(times, np.array([k["hands"] for k in keys if "hands" in k], float), t)
        grip = np.asarray(spec.get("grip", [0.0, 0.0, 0.0]), dtype=float)
        tracks["left_hand"], tracks["right_hand"] = mid + grip / 2, mid - grip / 2
    for osc in spec.get("oscillate", []):
        track = tracks[osc["track"]]
        axis = np.atleast_1d(np.asarray(osc.get("axis", [1.0]), dtype=float))
        phase = np.radians(osc.get("phase", 0.0))
        wave = osc["amplitude"] * np.sin(2 * np.pi * osc["frequency"] * (t - osc["start"]) + phase)
        track += (wave * envelope(t, osc["start"], osc["end"], osc.get("ramp", 0.4)))[:, None] \
            * axis
    return tracks


# ------------------------------------------------------------------------------ kinematics

def normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def frame(bone: np.ndarray, hinge: np.ndarray) -> np.ndarray:
    """An orthonormal frame (..., 3, 3) with columns bone, hinge (made orthogonal), bone x hinge."""
    b = normalize(bone)
    h = normalize(hinge - np.sum(hinge * b, -1, keepdims=True) * b)
    return np.stack([b, h, np.cross(b, h)], axis=-1)


def aligned(bone, hinge, rest_bone, rest_hinge) -> np.ndarray:
    """The world rotation W of a limb segment that carries its rest bone direction to `bone`
    and its rest hinge axis to `hinge`: W = F(bone, hinge) F(rest)^T."""
    rest = frame(np.broadcast_to(rest_bone, np.shape(bone)), np.broadcast_to(rest_hinge, np.shape(bone)))
    return frame(bone, hinge) @ np.swapaxes(rest, -1, -2)


def two_bone_ik(root, target, a, b, pole):
    """Middle-joint position of a two-segment limb (lengths a, b) from root towards target,
    bending towards `pole`. The reach is clamped just short of straight."""
    d = target - root
    dist = np.linalg.norm(d, axis=-1, keepdims=True)
    u = d / dist
    L = np.clip(dist, abs(a - b) + 1e-3, 0.995 * (a + b))
    cos_root = np.clip((a * a + L * L - b * b) / (2 * a * L), -1, 1)
    p = pole - np.sum(pole * u, -1, keepdims=True) * u
    p = normalize(p)
    joint = root + a * (cos_root * u + np.sqrt(1 - cos_root**2) * p)
    return joint, root + L * u, u


def split_rotation(R: np.ndarray, parts: int) -> np.ndarray:
    """R^(1/parts): the same axis, a fraction of the angle."""
    return il.axis_angle_to_matrix(il.matrix_to_axis_angle(R) / parts)


def solve_pose(tr: dict[str, np.ndarray], T: int):
    """SMPL local rotations (T, 22, 3, 3) and the pelvis joint position (T, 3)."""
    deg = np.radians
    W = np.zeros((T, 22, 3, 3))
    p = np.zeros((T, 22, 3))
    W[:, 0] = il.rot("z", deg(tr["pelvis_turn"][:, 0])) @ il.rot("y", deg(tr["pelvis_tilt"][:, 0])) \
        @ il.rot("x", deg(tr["pelvis_roll"][:, 0]))
    p[:, 0] = np.concatenate([tr["pelvis_shift"], tr["pelvis_height"]], axis=1)
    pos = lambda j, parent: p[:, parent] + (W[:, parent] @ OFF[j])  # noqa: E731
    # The pelvis no higher than both legs reach: where a leg would have to stretch past
    # straight to its ankle target, lower the pelvis until it just reaches (a raised variant
    # would otherwise lift a planted foot off the floor).
    for side in ("left", "right"):
        hip, knee, ankle = (J[f"{side}_{n}"] for n in ("hip", "knee", "ankle"))
        reach = 0.995 * (np.linalg.norm(OFF[knee]) + np.linalg.norm(OFF[ankle]))
        target = np.concatenate([tr[f"{side}_foot"][:, :2],
                                 ANKLE_HEIGHT + tr[f"{side}_foot_lift"]], axis=1)
        d = pos(hip, 0) - target
        over = np.linalg.norm(d, axis=1) > reach
        if over.any():
            highest = target[over, 2] + np.sqrt(np.maximum(reach**2 - np.sum(d[over, :2]**2, 1), 0))
            p[over, 0, 2] -= d[over, 2] + target[over, 2] - highest

    # spine: the total bend/twist split evenly over spine1-3; neck and head share the head's
    spine = il.rot("z", deg(tr["spine_twist"][:, 0])) @ il.rot("y", deg(tr["spine_flex"][:, 0])) \
        @ il.rot("x", deg(tr["spine_side"][:, 0]))
    third = split_rotation(spine, 3)
    for j in ("spine1", "spine2", "spine3"):
        parent = il.SMPL_PARENTS[J[j]]
        W[:, J[j]], p[:, J[j]] = W[:, parent] @ third, pos(J[j], parent)
    head = il.rot("z", deg(tr["head_turn"][:, 0])) @ il.rot("y", deg(tr["head_nod"][:, 0])) \
        @ il.rot("x", deg(tr["head_tilt"][:, 0]))
    half = split_rotation(head, 2)
    for j in ("neck", "head"):
        parent = il.SMPL_PARENTS[J[j]]
        W[:, J[j]], p[:, J[j]] = W[:, parent] @ half, pos(J[j], parent)
    chest, chest_pos = W[:, J["spine3"]], p[:, J["spine3"]]

    # arms: collars follow the chest; shoulder and elbow by IK to the hand target
    for side in ("left", "right"):
        sign = 1.0 if side == "left" else -1.0
        col, sh, el, wr = (J[f"{side}_{n}"] for n in ("collar", "shoulder", "elbow", "wrist"))
        W[:, col], p[:, col] = chest, pos(col, J["spine3"])
        p[:, sh] = pos(sh, col)
        hand = chest_pos + (chest @ tr[f"{side}_hand"][..., None])[..., 0]
        pole = (chest @ tr[f"{side}_elbow_pole"][..., None])[..., 0]
        a, b = np.linalg.norm(OFF[el]), np.linalg.norm(OFF[wr])
        elbow, reached, u = two_bone_ik(p[:, sh], hand, a, b, pole)
        hinge = np.cross(u, -pole)            # the elbow's hinge axis, world
        rest_hinge = np.array([0.0, 0.0, -sign])   # SMPL's elbow flexion axis, H1 axes
        W[:, sh] = aligned(elbow - p[:, sh], hinge, OFF[el], rest_hinge)
        W[:, el] = aligned(reached - elbow, hinge, OFF[wr], rest_hinge)
        W[:, wr] = W[:, el]
        p[:, el], p[:, wr] = elbow, reached

    # legs: hips, knees by IK to the planted ankle; feet flat on the floor
    for side in ("left", "right"):
        hip, knee, ankle, foot = (J[f"{side}_{n}"] for n in ("hip", "knee", "ankle", "foot"))
        p[:, hip] = pos(hip, 0)
        x, y, yaw = tr[f"{side}_foot"].T
        target = np.stack([x, y, ANKLE_HEIGHT + tr[f"{side}_foot_lift"][:, 0]], axis=1)
        facing = np.stack([np.cos(deg(yaw)), np.sin(deg(yaw)), np.zeros(T)], axis=1)
        a, b = np.linalg.norm(OFF[knee]), np.linalg.norm(OFF[ankle])
        knee_pos, reached, u = two_bone_ik(p[:, hip], target, a, b, facing)
        hinge = np.cross(u, -facing)
        rest_hinge = np.array([0.0, 1.0, 0.0])     # SMPL's knee flexion axis (+x), H1 axes
        W[:, hip] = aligned(knee_pos - p[:, hip], hinge, OFF[knee], rest_hinge)
        W[:, knee] = aligned(reached - knee_pos, hinge, OFF[ankle], rest_hinge)
        W[:, ankle] = il.rot("z", deg(yaw))
        W[:, foot] = W[:, ankle]
        p[:, knee], p[:, ankle] = knee_pos, reached

    # local SMPL rotations: R_j = G_parent^T G_j with G = W C
    G = W @ C
    local = np.empty_like(G)
    local[:, 0] = G[:, 0]
    for j in range(1, 22):
        local[:, j] = np.swapaxes(G[:, il.SMPL_PARENTS[j]], -1, -2) @ G[:, j]
    return local, p[:, 0]


def continuous(aa: np.ndarray) -> np.ndarray:
    """Axis-angle vectors (T, J, 3) made continuous in time: a rotation by angle a about u is
    also one by a - 2 pi about u; near a = pi the shortest form flips its axis from one frame
    to the next, so keep whichever form is closer to the previous frame."""
    out = aa.copy()
    for t in range(1, len(out)):
        angle = np.linalg.norm(out[t], axis=-1, keepdims=True)
        other = out[t] - 2 * np.pi * out[t] / np.maximum(angle, 1e-12)
        closer = np.linalg.norm(other - out[t - 1], axis=-1) < np.linalg.norm(out[t] - out[t - 1], axis=-1)
        out[t][closer] = other[closer]
    return out


def author(name: str, spec: dict, note: str | None = None) -> dict[str, np.ndarray]:
    """The AMASS SMPL+H arrays of one motion (note: its stand_in_note, default by its set)."""
    T = int(round(spec["duration"] * FPS)) + 1
    t = np.arange(T) / FPS
    local, pelvis = solve_pose(build_tracks(spec, t), T)
    poses = np.zeros((T, 156))
    aa = il.matrix_to_axis_angle(local.reshape(-1, 3, 3)).reshape(T, 22, 3)
    poses[:, :66] = continuous(aa).reshape(T, 66)
    trans = pelvis - il.SMPL_REST_OFFSETS[0]      # pelvis = trans + J0 (J0 not rotated)
    return {"poses": poses, "trans": trans, "betas": np.zeros(16), "dmpls": np.zeros((T, 8)),
            "gender": np.array("neutral"), "mocap_framerate": np.array(FPS),
            "stand_in_note": np.array(note or (
                (LIBRARY_NOTE + f" Family: {spec['family']}." if "family" in spec
                 else STAND_IN_NOTE) + " " + spec.get("description", "")))}


def raise_pelvis(spec: dict, metres: float) -> dict:
    """The same motion with the pelvis `metres` higher throughout (at every key and in the
    motion's default): straighter legs, as real people stand (the neutral 0.90 m bends
    H1's knees about 35 degrees; the real H2O clips stand with the knees straight)."""
    spec = {**spec, "pelvis_height": spec.get("pelvis_height", DEFAULTS["pelvis_height"]) + metres}
    spec["key"] = [{**k, "pelvis_height": k["pelvis_height"] + metres} if "pelvis_height" in k
                   else dict(k) for k in spec.get("key", [])]
    return spec


def variant_name(name: str, metres: float) -> str:
    return f"{name}_up{100 * metres:.0f}cm"


def variant_note(name: str, spec: dict, metres: float) -> str:
    """The note of a raised-pelvis variant: synthetic, what it is a variant of, its family."""
    family = spec.get("family") or next(il.PAPER_FAMILY[motion] for motion, prefix in
                                        il.MOTIONS.items() if name.startswith(prefix))
    return (f"SYNTHETIC, not motion capture: {name} (clips/make_clips.py) with the pelvis "
            f"{100 * metres:.0f} cm higher at every key, standing straighter-legged. "
            f"Family: {family}. " + spec.get("description", ""))


def load_specs(path: Path = KEYFRAMES) -> dict[str, dict]:
    with open(path, "rb") as f:
        return tomllib.load(f)


def all_specs() -> dict[str, tuple[dict, Path, str | None]]:
    """Every motion of both sets and its straighter-legged variant:
    {name: (spec, file it is written to, note or None for its set's)}."""
    out = {}
    for keyframes, folder in SETS:
        for name, spec in load_specs(keyframes).items():
            if name in out:
                raise ValueError(f"{name} is in both {KEYFRAMES.name} and {LIBRARY.name}")
            out[name] = (spec, folder / f"{name}.npz", None)
    for name, (spec, _, _) in list(out.items()):
        variant = variant_name(name, STRAIGHT_RAISE)
        out[variant] = (raise_pelvis(spec, STRAIGHT_RAISE), STRAIGHT / f"{variant}.npz",
                        variant_note(name, spec, STRAIGHT_RAISE))
    return out


def write(arrays: dict, path: Path) -> None:
    tmp = path.with_name(path.name + ".partial")   # not *.npz: never taken for a clip
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    tmp.replace(path)


# Floating point differs in the last bits between CPUs (AMD and Intel numpy kernels: ~1e-14
# rad seen); a clip is "the same" within 1e-9, far below anything a motion could show.
SAME_TOLERANCE = 1e-9


def same_values(stored: np.ndarray, made: np.ndarray) -> bool:
    """Whether a stored array is what the keyframes make: numbers within SAME_TOLERANCE,
    text exactly."""
    if np.issubdtype(np.asarray(made).dtype, np.number):
        return stored.shape == np.shape(made) and np.allclose(stored, made, rtol=0,
                                                              atol=SAME_TOLERANCE)
    return np.array_equal(stored, made)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true",
                        help="regenerate in memory and compare with the files in clips/")
    parser.add_argument("--only", help="comma-separated motion names (default: all)")
    parser.add_argument("--raise-pelvis", type=float, default=0.0, metavar="M",
                        help="write variants with the pelvis M metres higher throughout "
                        "(straighter legs), named NAME_up<cm>cm, into --out")
    parser.add_argument("--out", metavar="DIR", help="folder for the --raise-pelvis variants")
    args = parser.parse_args(argv)
    if args.raise_pelvis and not args.out:
        parser.error("--raise-pelvis writes variants: give --out DIR (clips/ keeps the originals)")
    specs = all_specs()
    names = args.only.split(",") if args.only else list(specs)
    unknown = [n for n in names if n not in specs]
    if unknown:
        parser.error(f"unknown motion(s) {unknown}; the keyframe files have {list(specs)}")
    bad = 0
    for name in names:
        spec, path, note = specs[name]
        if args.raise_pelvis:
            note = variant_note(name, spec, args.raise_pelvis)
            spec = raise_pelvis(spec, args.raise_pelvis)
            path = Path(args.out) / f"{variant_name(name, args.raise_pelvis)}.npz"
        arrays = author(name, spec, note)
        path.parent.mkdir(parents=True, exist_ok=True)
        if args.check:
            if not path.exists():
                print(f"{path.name}: missing")
                bad += 1
                continue
            with np.load(path, allow_pickle=False) as npz:
                same = all(same_values(npz[k], v) for k, v in arrays.items())
            print(f"{path.name}: {'the same' if same else 'DIFFERS from its keyframes'}")
            bad += not same
        else:
            write(arrays, path)
            print(f"wrote {path.name}: {len(arrays['poses'])} frames, "
                  f"{(len(arrays['poses']) - 1) / FPS:.1f} s at {FPS:.0f} Hz")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
