"""The human → robot hand mapping: the hand frames, the robot's hand geometry, the targets.

:class:`HandGeometry` + :func:`hand_targets` — the human → Allegro mapping. The human palm
frame is re-expressed (:func:`human_hand_frames`) so that the human middle-finger MCP lands
on the robot's middle knuckle with the palm axes aligned; fingertip targets are **relative
to each finger's knuckle, scaled** by the robot/human finger-length ratio (the Allegro's
fingers are ~1.7× a human's; :func:`human_finger_lengths`, :func:`human_palm_length`); the
thumb maps to the Allegro thumb and the pinky is dropped (:data:`HUMAN_FINGER_OF_TIP`).
:class:`TargetConfig` says how contacts, clearances and the palm shape the targets (applied
by :func:`retarget.kinematic.build_reference`).

Units: m, rad; poses ``(x, y, z, qw, qx, qy, qz)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from retarget.kinematics_model import RobotKinematics, _se3_to_pose
from spider_deploy import geometry as geo
from spider_deploy.errors import ConfigError

__all__ = [
    "HUMAN_FINGER_OF_TIP",
    "HandGeometry",
    "TargetConfig",
    "hand_targets",
    "human_finger_lengths",
    "human_hand_frames",
    "human_palm_length",
]

#: Human fingers (Demo order thumb→pinky) feeding each robot fingertip (spec order).
HUMAN_FINGER_OF_TIP = {"index_tip": 1, "middle_tip": 2, "ring_tip": 3, "thumb_tip": 0}
#: MANO-21 index of each human finger's first joint (thumb CMC, finger MCPs).
_HUMAN_KNUCKLE = (1, 5, 9, 13, 17)


# Demo palm frame (x → fingers, y → pinky, z out of the palm) → the hand frame used here
# (x out of the palm, y → index, z → fingers): columns are the demo axes' images.
_DEMO_TO_HAND = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]]).T  # R_demo^hand


@dataclass(frozen=True, eq=False)
class HandGeometry:
    """The robot hand's frame and finger geometry, from forward kinematics at an open hand.

    The *hand frame* (robot and human alike): origin at the middle finger's knuckle, +x out
    of the palm (the side fingers flex to), +y toward the index finger, +z along the
    straight fingers.

    Attributes:
        palm_in_hand: (7,) pose of the robot's palm frame in the robot hand frame.
        knuckles: (n_tips, 3) each robot finger's knuckle in the hand frame (index, middle,
            ring: the proximal flexion joint; thumb: its second joint).
        finger_length: (n_tips,) knuckle → fingertip site chain length [m].
        tip_names: the fingertip sites, spec order.
    """

    palm_in_hand: np.ndarray
    knuckles: np.ndarray
    finger_length: np.ndarray
    tip_names: tuple[str, ...]

    @staticmethod
    def from_kinematics(kin: RobotKinematics) -> HandGeometry:
        spec = kin.spec
        q = kin.clip(np.asarray(spec.home, float).copy())
        hand_idx = kin.index(list(spec.hand.joint_names))
        qh = np.zeros(len(hand_idx))
        q[hand_idx] = np.clip(qh, kin.lower[hand_idx], kin.upper[hand_idx])
        kin.forward(q)
        jo = {n: kin.data.oMi[int(j)].translation.copy() for n, j in zip(kin.names, kin.joint_ids, strict=True)}
        knuck_joint = {"index_tip": "index_j1", "middle_tip": "middle_j1", "ring_tip": "ring_j1",
                       "thumb_tip": "thumb_j1"}
        tips = {n: kin.data.oMf[int(f)].translation.copy() for n, f in zip(kin.tip_names, kin.tip_fids, strict=True)}
        for t in kin.tip_names:
            if t not in knuck_joint or knuck_joint[t] not in jo:
                raise ConfigError(f"HandGeometry: no knuckle joint known for fingertip {t!r}")
        y = jo["index_j1"] - jo["ring_j1"]
        z = tips["middle_tip"] - jo["middle_j1"]
        x = np.cross(y, z)
        x /= np.linalg.norm(x)
        y /= np.linalg.norm(y)
        z = np.cross(x, y)
        R = np.stack([x, y, z], axis=1)
        o = jo["middle_j1"]
        hand_pose = np.concatenate([o, geo.matrix_to_quat(R)])
        inv = geo.pose_inverse(hand_pose)
        palm_world = _se3_to_pose(kin.data.oMf[kin.palm_fid])
        palm_in_hand = geo.pose_multiply(inv, palm_world)
        knuckles = np.array([geo.pose_apply(inv, jo[knuck_joint[t]]) for t in kin.tip_names])
        # Chain length knuckle → tip: joint origins of the finger after the knuckle, then the site.
        lengths = []
        for t in kin.tip_names:
            f = t[: -len("_tip")]
            chain = [jo[f"{f}_j{i}"] for i in (1, 2, 3) if f"{f}_j{i}" in jo] + [tips[t]]
            lengths.append(sum(np.linalg.norm(b - a) for a, b in zip(chain[:-1], chain[1:], strict=True)))
        return HandGeometry(palm_in_hand, knuckles, np.array(lengths), tuple(kin.tip_names))


def human_hand_frames(wrist_pose: np.ndarray, palm_length: np.ndarray | float) -> np.ndarray:
    """Human hand-frame poses (N, 7) from demo palm-frame wrist poses (N, 7).

    The origin moves from the wrist to the middle MCP (``palm_length`` [m] along the demo
    palm frame's +x) and the axes are re-labelled to the hand-frame convention of
    :class:`HandGeometry`.
    """
    wp = np.asarray(wrist_pose, float)
    R = geo.quat_to_matrix(wp[:, 3:]) @ _DEMO_TO_HAND
    o = wp[:, :3] + geo.quat_rotate(wp[:, 3:], np.stack([np.broadcast_to(palm_length, len(wp)),
                                                           np.zeros(len(wp)), np.zeros(len(wp))], 1))
    return np.concatenate([o, geo.quat_continuous(geo.matrix_to_quat(R))], axis=1)


def hand_targets(hand_frames: np.ndarray, fingertips: np.ndarray, geom: HandGeometry, *,
                 knuckles_h: np.ndarray | None = None, finger_length_h: np.ndarray | None = None,
                 contact: np.ndarray | None = None, contact_targets: np.ndarray | None = None,
                 scale: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Palm and fingertip targets for the robot from the human hand (one clock, N frames).

    Args:
        hand_frames: (N, 7) human hand-frame poses (:func:`human_hand_frames`).
        fingertips: (N, 5, 3) human fingertips, thumb→pinky.
        geom: the robot's :class:`HandGeometry`.
        knuckles_h: (N, 5, 3) human knuckles (thumb CMC, finger MCPs) in the world; without
            them every finger is scaled about the hand-frame origin.
        finger_length_h: (5,) human knuckle → tip chain lengths [m] (for the scale).
        contact: (N, n_tips) blend in [0, 1] into ``contact_targets`` (N, n_tips, 3).
        scale: (n_tips,) override of the robot/human finger-length ratios.

    Returns:
        palm (N, 7) robot palm-frame targets, tips (N, n_tips, 3).
    """
    hf = np.asarray(hand_frames, float)
    N = hf.shape[0]
    palm = geo.pose_multiply(hf, np.broadcast_to(geom.palm_in_hand, (N, 7)))
    palm[:, 3:] = geo.quat_continuous(palm[:, 3:])
    inv = geo.pose_inverse(hf)
    hum = [HUMAN_FINGER_OF_TIP[t] for t in geom.tip_names]
    tips_h = geo.pose_apply(inv[:, None], fingertips[:, hum])  # (N, n_tips, 3) in the hand frame
    if scale is None:
        if finger_length_h is None:
            raise ConfigError("hand_targets: give finger_length_h (human finger lengths) or scale")
        scale = geom.finger_length / np.asarray(finger_length_h, float)[hum]
    scale = np.asarray(scale, float)
    if knuckles_h is not None:
        k_h = geo.pose_apply(inv[:, None], np.asarray(knuckles_h, float)[:, hum])
        local = geom.knuckles[None] + scale[None, :, None] * (tips_h - k_h)
    else:
        local = scale[None, :, None] * tips_h
    tips = geo.pose_apply(hf[:, None], local)
    if contact is not None and contact_targets is not None:
        a = np.clip(np.asarray(contact, float), 0.0, 1.0)[..., None]
        tips = (1.0 - a) * tips + a * np.asarray(contact_targets, float)
    return palm, tips


@dataclass(frozen=True)
class TargetConfig:
    """How the human hand becomes robot targets (see the module docstring).

    Attributes:
        grip_depth: contact targets sit this far inside the object surface [m] (0 = the
            fingertip pad just touches; > 0 squeezes through the position servos).
        contact_ramp: blend time into / out of a contact [s] (centred on the onset).
        tip_clearance: free fingertip targets keep this clearance [m] from the object
            (on top of the pad radius).
        palm_contact_distance: during a grasp (at least two fingertips in demo contact), a
            palm whose front face is closer than this to the object [m] is moved onto it
            (power grasp: the palm is the opposing contact); farther palms are left alone.
        palm_press: the palm face target sits this far inside the surface [m].
        palm_clearance: outside grasps, the palm face keeps this distance from the object [m].
        table_clearance: every target keeps this height above the table [m] (tips: on
            top of the pad radius; palm: ``IKConfig.palm_table_margin`` + this).
        finger_scale: override of the robot/human finger-length ratio (None: per finger
            from the demo's bone lengths).
    """

    grip_depth: float = 0.02
    contact_ramp: float = 0.2
    tip_clearance: float = 0.003
    palm_contact_distance: float = 0.05
    palm_press: float = 0.0
    palm_clearance: float = 0.01
    table_clearance: float = 0.002
    finger_scale: float | None = None

    def __post_init__(self) -> None:
        for k in ("grip_depth", "contact_ramp", "tip_clearance", "palm_contact_distance", "palm_press",
                  "palm_clearance", "table_clearance"):
            if not getattr(self, k) >= 0:
                raise ConfigError(f"TargetConfig.{k} must be >= 0, got {getattr(self, k)}")
        if self.finger_scale is not None and not self.finger_scale > 0:
            raise ConfigError(f"TargetConfig.finger_scale must be > 0, got {self.finger_scale}")


def human_palm_length(demo) -> np.ndarray | float:
    """Wrist → middle MCP distance per frame (T,) [m] (keypoints), else a mean adult 0.093."""
    if demo.right_keypoints is not None:
        return np.linalg.norm(demo.right_keypoints[:, 9] - demo.right_keypoints[:, 0], axis=1)
    return 0.093


def human_finger_lengths(demo) -> np.ndarray:
    """(5,) knuckle → tip chain length of each human finger [m] (thumb from the CMC)."""
    if demo.right_keypoints is None:
        return np.array([0.090, 0.079, 0.079, 0.079, 0.058])  # mean adult, DexMV-like
    kp = demo.right_keypoints
    out = np.zeros(5)
    for f in range(5):
        ch = [4 * f + 1, 4 * f + 2, 4 * f + 3, 4 * f + 4]
        out[f] = np.mean(sum(np.linalg.norm(kp[:, b] - kp[:, a], axis=1) for a, b in zip(ch[:-1], ch[1:], strict=True)))
    return out
