"""MJCF of the Allegro v4 right hand: the project's own model and Menagerie's, re-framed.

The hand base frame (body and site ``palm``): origin on the palm's wrist (mounting) face,
on the line through the finger bases; +z along the palm toward the fingers, +x out of the
palm's front (the side the fingers flex to), +y toward the index finger and thumb. The
public Allegro URDF ``base_link`` frame (= Menagerie's ``palm`` body) sits at
:data:`HAND_BASE_TO_BASE_LINK` in this frame. Fingertip sites ``<finger>_tip`` are the
centres of the fingertip spheres (radius 0.012 m); the spheres are ``<finger>_tip_pad``.
Link geometry, masses, joint dynamics and contact settings: ``allegro_v4_right.json``.
"""

from __future__ import annotations

import pathlib
import re

import mujoco
import numpy as np

from spider_deploy.errors import ConfigError
from spider_deploy.robots._mjcf import add_geom_box, read_asset, set_joint_limits, snap
from spider_deploy.robots.allegro import FINGERS, as_allegro
from spider_deploy.robots.spec import RobotSpec

__all__ = ["ASSET", "HAND_BASE_TO_BASE_LINK", "MENAGERIE", "MENAGERIE_FINGER", "MENAGERIE_PREFIX",
           "build_menagerie", "build_own", "own_masses"]

ASSET = pathlib.Path(__file__).resolve().with_name("allegro_v4_right.json")

#: Position [m] of the Allegro URDF ``base_link`` (Menagerie ``palm`` body) frame in the
#: hand base frame; the two frames have the same orientation.
HAND_BASE_TO_BASE_LINK: tuple[float, float, float] = (0.0, 0.0, 0.095)

#: Menagerie's model of this hand (package folder, entry), its finger prefixes, and the
#: prefix its names get when attached.
MENAGERIE = ("wonik_allegro", "right_hand")
MENAGERIE_FINGER = {"ff": "index", "mf": "middle", "rf": "ring", "th": "thumb"}
MENAGERIE_PREFIX = "allegro_"


def _box_inertia(m: float, half: np.ndarray) -> np.ndarray:
    a, b, c = (2 * np.asarray(half, float)) ** 2
    return m / 12.0 * np.array([b + c, a + c, a + b])


def _combine(parts: list[tuple[float, np.ndarray, np.ndarray]]) -> tuple[float, np.ndarray, list[float]]:
    """Mass, COM and full inertia [ixx iyy izz ixy ixz iyz] about the COM of rigid parts.

    Each part: (mass, COM (3,), principal moments (3,) about its COM, axes = body axes).
    """
    mass = float(sum(p[0] for p in parts))
    com = np.sum([p[0] * np.asarray(p[1], float) for p in parts], axis=0) / mass
    inertia = np.zeros((3, 3))
    for m, c, diag in parts:
        d = np.asarray(c, float) - com
        inertia += np.diag(diag) + m * (d @ d * np.eye(3) - np.outer(d, d))
    return mass, com, [float(inertia[i, j]) for i, j in ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))]


def build_own(spec: mujoco.MjSpec, rs: RobotSpec, parent: mujoco.MjsBody, pos: list[float],
              quat: list[float]) -> mujoco.MjsBody:
    """The own Allegro model under ``parent``; body ``palm`` = hand base frame at pos/quat."""
    data = read_asset(ASSET)
    hand = as_allegro(rs.hand, f"robot {rs.name}: hand")
    dyn = data["joint"]
    black, white = [0.2, 0.2, 0.2, 1.0], [0.9, 0.9, 0.9, 1.0]
    c_link, c_tip = data["contact"]["link"], data["contact"]["tip"]
    palm = parent.add_body(name="palm", pos=pos, quat=quat)
    center, half = data["palm"]["box"]
    m, com, inertia = _combine([(data["palm"]["mass"], np.array(center), _box_inertia(data["palm"]["mass"], half))])
    palm.explicitinertial, palm.mass, palm.ipos, palm.fullinertia = True, m, snap(com), inertia
    add_geom_box(palm, "palm_box", center, half, black, c_link)
    palm.add_site(name=rs.palm_site, pos=[0.0, 0.0, 0.0])
    tip = data["fingertip"]
    for f, finger in enumerate(FINGERS):
        fd = data["fingers"][finger]
        body = palm
        for j, part in enumerate(("base", "proximal", "medial", "distal")):
            if j == 0:
                body = body.add_body(name=f"{finger}_{part}", pos=fd["base_pos"], quat=fd["base_quat"])
            else:
                body = body.add_body(name=f"{finger}_{part}", pos=fd["offsets"][j - 1])
            joint = body.add_joint(type=mujoco.mjtJoint.mjJNT_HINGE, axis=[float(x) for x in fd["axes"][j]])
            set_joint_limits(joint, hand.joints[hand.can_index(f, j)], dyn, gravcomp=False)
            center, half = fd["boxes"][j]
            add_geom_box(body, f"{finger}_{part}_box", center, half, black, c_link)
            parts = [(fd["masses"][j], np.array(center, float), _box_inertia(fd["masses"][j], half))]
            if part == "distal":
                r = tip["radius"]
                body.add_geom(name=hand.fingertip_geoms[f], type=mujoco.mjtGeom.mjGEOM_SPHERE, pos=fd["tip"],
                              size=[r, 0.0, 0.0], rgba=white, condim=c_tip["condim"],
                              friction=c_tip["friction"], mass=0.0)
                body.add_site(name=rs.fingertip_sites[f], pos=fd["tip"])
                parts.append((tip["mass"], np.array(fd["tip"], float), np.full(3, 0.4 * tip["mass"] * r * r)))
            m, com, inertia = _combine(parts)
            body.explicitinertial, body.mass, body.ipos, body.fullinertia = True, m, snap(com), inertia
    for a, b in data.get("exclude", []):
        spec.add_exclude(bodyname1=a, bodyname2=b)
    return palm


def own_masses() -> tuple[float, float]:
    """(whole hand, palm) mass [kg] of the own model."""
    data = read_asset(ASSET)
    palm = data["palm"]["mass"]
    total = palm + sum(sum(fd["masses"]) + data["fingertip"]["mass"] for fd in data["fingers"].values())
    return total, palm


def build_menagerie(rs: RobotSpec) -> tuple[mujoco.MjSpec, str]:
    """Menagerie's right hand with this project's joint names, limits and dynamics, the palm
    re-framed onto the hand base frame, fingertip sites and pads named as in the own model.
    Returns the hand spec and the prefix to attach it with."""
    from spider_deploy.robots.models import menagerie_spec, strip_menagerie

    hand = menagerie_spec(*MENAGERIE)
    strip_menagerie(hand)
    data = read_asset(ASSET)
    hand_joints = list(hand.joints)
    if len(hand_joints) != len(rs.hand.joints):
        raise ConfigError(f"Menagerie {MENAGERIE}: expected {len(rs.hand.joints)} joints, found {len(hand_joints)}")
    for joint in hand_joints:
        m = re.fullmatch(r"(ff|mf|rf|th)j([0-3])", joint.name)
        if not m:
            raise ConfigError(f"Menagerie {MENAGERIE}: unexpected joint {joint.name!r}")
        f = FINGERS.index(MENAGERIE_FINGER[m.group(1)])
        own = as_allegro(rs.hand, f"robot {rs.name}: hand")
        set_joint_limits(joint, own.joints[own.can_index(f, int(m.group(2)))], data["joint"], gravcomp=False)
    # Re-frame the palm body onto the hand base frame: move its contents by HAND_BASE_TO_BASE_LINK.
    palm = hand.body("palm")
    off = np.asarray(HAND_BASE_TO_BASE_LINK)
    palm.pos, palm.quat = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]
    for child in list(palm.geoms) + list(palm.bodies):
        child.pos = snap(np.asarray(child.pos) + off)
    palm.add_site(name=rs.palm_site, pos=[0.0, 0.0, 0.0])
    for short, finger in MENAGERIE_FINGER.items():
        f = FINGERS.index(finger)
        tip_body = hand.body(f"{short}_tip")
        tip_body.add_site(name=rs.fingertip_sites[f], pos=data["fingers"][finger]["tip"])
        pads = [g for g in tip_body.geoms if g.contype or g.conaffinity]
        if len(pads) != 1:
            raise ConfigError(f"Menagerie {MENAGERIE}: expected one fingertip collision geom in {tip_body.name}")
        pads[0].name = rs.hand.fingertip_geoms[f]
    return hand, MENAGERIE_PREFIX
