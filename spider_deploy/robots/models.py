"""The project's own robot models: MJCF built from :mod:`spider_deploy.robots.spec` + JSON.

Three robots (names from :func:`spider_deploy.robots.spec.robot_names`):

``franka_allegro`` / ``fr3_allegro``
    A Franka Panda (FER) or FR3 arm, 7 joints, with an Allegro v4 right hand on the flange.
``allegro_floating``
    The Allegro hand on a 6-DoF virtual wrist (see *Virtual wrist* below).

Every joint limit, torque limit and hand servo gain is read from ``spec.py``; link offsets,
inertias and collision primitives come from the JSON files in ``robots/assets`` (each says
where its numbers come from). Joint ``i``, actuator ``i`` and ``RobotSpec.joint_names[i]``
are the same thing, in the same order, with the same name.

Frames and sites (all models)
-----------------------------
``flange`` (arm robots)
    Franka's flange frame F: link7 moved 0.107 m along its z axis, no rotation (Franka's
    DH table). MuJoCo Menagerie's panda ``attachment_site`` is the same point, rotated
    by :data:`MENAGERIE_PANDA_ATTACHMENT_IN_FLANGE` (135° about z).
``palm``
    The *hand base frame*: origin on the palm's wrist (mounting) face, on the line through
    the finger bases; +z along the palm toward the fingers, +x out of the palm's front (the
    side the fingers flex to), +y toward the index finger and thumb. The public Allegro URDF
    ``base_link`` frame (= Menagerie's ``palm`` body) sits at :data:`HAND_BASE_TO_BASE_LINK`
    in this frame. The body called ``palm`` has this frame too.
``index_tip``, ``middle_tip``, ``ring_tip``, ``thumb_tip``
    The centre of the fingertip sphere (radius 0.012 m), oriented like the distal link. The
    contact point on an object is 0.012 m from it along the contact normal.

Mount
-----
On an arm the hand base frame is placed in the flange frame by a
:class:`~spider_deploy.robots.spec.MountTransform` (``pos`` [m], ``quat`` w, x, y, z): the palm
body sits at ``flange ∘ mount``. ``None`` takes the robot spec's default mount.

Virtual wrist (``allegro_floating``)
------------------------------------
The body ``palm`` sits at the world origin and carries six joints, applied in this order:
slides ``wrist_x, wrist_y, wrist_z`` along the *world* x, y, z axes, then hinges
``wrist_rx, wrist_ry, wrist_rz`` about the palm's own x, then y, then z axis. With
``q = qpos[0:6]`` the palm (hand base frame) pose in the world is exactly::

    p_palm = (q0, q1, q2)                       [m]
    R_palm = Rx(q3) @ Ry(q4) @ Rz(q5)           (intrinsic x-y-z Euler angles) [rad]

No hidden offset or rotated frame: :func:`wrist_qpos_to_palm_pose` and
:func:`palm_pose_to_wrist_qpos` convert both ways (the public SPIDER code's virtual wrist
lives in a rotated frame, so its raw qpos is not a world pose; this one is).

Actuation and dynamics
----------------------
``hand_actuation="position"``: position servos with the host loop's public gains
(``kp_pwm_per_rad``, ``kd_pwm_s_per_rad`` converted to N·m through 0.70 N·m per 1200 PWM),
force limited per joint to the public driver's PWM cap in N·m. ``"torque"``: motors, ctrl in
N·m, ctrlrange ±``max_joint_torque`` (the twin's emulated firmware turns PWM into torque).
``arm_actuation="position"``: servos with Franka's default joint impedance stiffness,
forcerange ± the spec torque limit; ``"torque"``: motors, ctrl in N·m, ±torque limit. For
``allegro_floating`` ``arm_actuation`` selects the virtual wrist's actuators.

Gravity: the arm's own controller compensates the arm's links and its configured load, so
arm links get ``gravcomp=1`` and the palm gets ``gravcomp = M_hand / m_palm`` (the whole hand's
weight, applied at the palm's centre of mass, like Franka's point-mass load model), both
routed through the arm (or virtual wrist) joints' actuators (``actuatorgravcomp``), so they
count against the joint torque limits. The fingers themselves feel gravity, as on the robot.
In ``"torque"`` mode ctrl is therefore the torque *on top of* gravity compensation, as in
libfranka's torque interface.

Collision geometry is primitives only: capsules (arm), boxes (palm, phalanges) and spheres
(fingertips), ~34 geoms. Fingertips: condim 4, μ 1.0 (see ``allegro_v4_right.json``). Contacts
between a body and its parent are off (MuJoCo default); other excluded pairs are listed in
the JSON files.

Attaching into a scene
----------------------
:func:`robot_mjspec` returns a standalone ``MjSpec`` whose worldbody holds one root body
(``panda_link0`` / ``fr3_link0`` / ``palm``). A scene can either add its bodies to this spec
(names and the option block stay as built), or ``scene.attach(robot_spec, frame=..., prefix="")``
(names stay unprefixed; the *scene's* option block then applies).

Reference models
----------------
``source="menagerie"`` builds the same robot from MuJoCo Menagerie's panda (or FR3) and
wonik_allegro right hand, via the ``mujoco-menagerie`` package (which reads
``MENAGERIE_ROOT``): Menagerie meshes and inertias, this module's joint names, limits,
joint dynamics, actuators, gravity compensation, sites and mount. Hand bodies, geoms and
assets carry the prefix ``allegro_``; arm links are renamed ``<arm>_link0..7``.
"""

from __future__ import annotations

import hashlib
import os
import pathlib
import re
import tempfile
import xml.etree.ElementTree as ET
from typing import TYPE_CHECKING, Any, Literal

import mujoco
import numpy as np

from spider_deploy import geometry as geo
from spider_deploy.errors import ConfigError
from spider_deploy.robots._mjcf import new_spec, read_asset, set_joint_limits, snap
from spider_deploy.robots.registry import get_robot_spec, model_module
from spider_deploy.robots.spec import ArmSpec, HandSpec, MountTransform, RobotSpec

if TYPE_CHECKING:  # pragma: no cover
    import pinocchio

__all__ = [
    "ACTUATIONS",
    "SOURCES",
    "Actuation",
    "Source",
    "load_model",
    "menagerie_spec",
    "model_identity",
    "robot_identity",
    "palm_pose_to_wrist_qpos",
    "pinocchio_model",
    "pinocchio_q_indices",
    "robot_mjspec",
    "strip_menagerie",
    "wrist_qpos_to_palm_pose",
]

Actuation = Literal["position", "torque"]
Source = Literal["own", "menagerie"]
ACTUATIONS: tuple[str, ...] = ("position", "torque")
SOURCES: tuple[str, ...] = ("own", "menagerie")

ASSETS = pathlib.Path(__file__).resolve().with_name("assets")


# --- small maths ------------------------------------------------------------------------


def _axis_quat(angle: np.ndarray, axis: int) -> np.ndarray:
    q = np.zeros(np.shape(angle) + (4,))
    q[..., 0] = np.cos(0.5 * angle)
    q[..., 1 + axis] = np.sin(0.5 * angle)
    return q


# --- virtual wrist ----------------------------------------------------------------------


def wrist_qpos_to_palm_pose(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World pose of the palm (hand base frame) of ``allegro_floating`` from its wrist qpos.

    ``q``: (..., 6) = ``wrist_x, wrist_y, wrist_z`` [m], ``wrist_rx, wrist_ry, wrist_rz`` [rad].
    Returns ``pos`` (..., 3) [m] and ``quat`` (..., 4) (w, x, y, z) with
    ``R = Rx(q3) Ry(q4) Rz(q5)``.
    """
    q = np.asarray(q, dtype=float)
    if q.shape[-1:] != (6,):
        raise ConfigError(f"wrist qpos must have shape (..., 6), got {q.shape}")
    quat = geo.quat_multiply(geo.quat_multiply(_axis_quat(q[..., 3], 0), _axis_quat(q[..., 4], 1)), _axis_quat(q[..., 5], 2))
    return q[..., :3].copy(), quat


def _wrap_near(angle: np.ndarray, ref: np.ndarray) -> np.ndarray:
    return angle + 2 * np.pi * np.round((ref - angle) / (2 * np.pi))


def palm_pose_to_wrist_qpos(
    pos: np.ndarray,
    quat: np.ndarray,
    *,
    reference: np.ndarray | None = None,
    continuous: bool = False,
) -> np.ndarray:
    """Wrist qpos (..., 6) of ``allegro_floating`` that puts the palm at a world pose.

    ``pos`` (..., 3) [m], ``quat`` (..., 4) (w, x, y, z; normalised here). The angles solve
    ``R = Rx(a) Ry(b) Rz(c)``. Without ``reference`` the principal solution is returned
    (``b`` in [-π/2, π/2], ``a``, ``c`` in (-π, π]). With ``reference`` (..., 6) or (6,),
    the solution (of the two Euler branches, each shifted by multiples of 2π) nearest to it
    is returned. ``continuous=True`` treats the leading axis as time and makes each frame
    nearest to the previous one (the first nearest to ``reference`` if given), so a
    trajectory has no 2π jumps. Results can leave the joints' ±2π range only if the
    reference or the motion does; range checks belong to the safety checks.
    Near ``b = ±π/2`` (gimbal lock) only ``a + c`` (or ``a - c``) is determined.
    """
    pos = np.asarray(pos, dtype=float)
    quat = np.asarray(quat, dtype=float)
    if pos.shape[-1:] != (3,) or quat.shape[-1:] != (4,) or pos.shape[:-1] != quat.shape[:-1]:
        raise ConfigError(f"pos must be (..., 3) and quat (..., 4) with the same leading shape; got {pos.shape} and {quat.shape}")
    norm = np.linalg.norm(quat, axis=-1, keepdims=True)
    if np.any(~np.isfinite(norm)) or np.any(norm < 1e-9):
        raise ConfigError("quat contains a zero-norm or non-finite quaternion")
    R = geo.quat_to_matrix(quat / norm)
    a = np.arctan2(-R[..., 1, 2], R[..., 2, 2])
    b = np.arctan2(R[..., 0, 2], np.hypot(R[..., 1, 2], R[..., 2, 2]))
    c = np.arctan2(-R[..., 0, 1], R[..., 0, 0])
    e1 = np.stack([a, b, c], axis=-1)
    e2 = np.stack([a + np.pi, np.pi - b, c + np.pi], axis=-1)

    def nearest(ang1: np.ndarray, ang2: np.ndarray, ref: np.ndarray) -> np.ndarray:
        c1, c2 = _wrap_near(ang1, ref), _wrap_near(ang2, ref)
        d1 = np.linalg.norm(c1 - ref, axis=-1, keepdims=True)
        d2 = np.linalg.norm(c2 - ref, axis=-1, keepdims=True)
        return np.where(d1 <= d2, c1, c2)

    if continuous:
        if pos.ndim < 2:
            raise ConfigError("continuous=True needs a leading time axis: pos (T, ..., 3)")
        out = np.empty_like(e1)
        prev = None if reference is None else np.broadcast_to(np.asarray(reference, float)[..., 3:], e1.shape[1:])
        for t in range(e1.shape[0]):
            out[t] = e1[t] if prev is None else nearest(e1[t], e2[t], prev)
            prev = out[t]
        ang = out
    elif reference is not None:
        ref = np.asarray(reference, dtype=float)
        if ref.shape[-1:] != (6,):
            raise ConfigError(f"reference must have shape (..., 6), got {ref.shape}")
        ang = nearest(e1, e2, np.broadcast_to(ref[..., 3:], e1.shape))
    else:
        ang = e1
    return np.concatenate([pos, ang], axis=-1)


# --- assets -----------------------------------------------------------------------------


def _check_choice(field: str, value: str, valid: tuple[str, ...]) -> None:
    if value not in valid:
        raise ConfigError(f"{field}={value!r} is not one of {list(valid)}")


def _add_wrist_joints(palm: mujoco.MjsBody, rs: RobotSpec) -> None:
    gains = read_asset(ASSETS / "virtual_wrist.json")
    for k, js in enumerate(rs.wrist_joints):
        kind = "slide" if k < 3 else "hinge"
        joint = palm.add_joint(type=mujoco.mjtJoint.mjJNT_SLIDE if k < 3 else mujoco.mjtJoint.mjJNT_HINGE,
                               axis=[float(i == k % 3) for i in range(3)])
        set_joint_limits(joint, js, gains[kind], gravcomp=True)


def _servo_gains(rs: RobotSpec) -> list[tuple[float, float, float]]:
    """(kp, kv, force limit) per joint in ``rs.joint_names`` order, for position servos."""
    out: list[tuple[float, float, float]] = []
    wrist = read_asset(ASSETS / "virtual_wrist.json")
    for k, js in enumerate(rs.wrist_joints):
        g = wrist["slide" if k < 3 else "hinge"]
        out.append((g["kp"], g["kv"], js.torque))
    if rs.arm:
        out += model_module(rs.arm).servo_gains(rs.arm)
    out += rs.hand.servo_gains()
    return out


def _finish(spec: mujoco.MjSpec, rs: RobotSpec, palm: mujoco.MjsBody, hand_mass: float, palm_mass: float,
            hand_actuation: str, arm_actuation: str) -> None:
    """Actuators (one per joint, same name, spec order), load compensation, home keyframe."""
    palm.gravcomp = hand_mass / palm_mass
    n_hand = len(rs.hand.joints)
    gains = _servo_gains(rs)
    home = rs.home
    ctrl_home = np.zeros(rs.n_joints)
    for i, js in enumerate(rs.joints):
        is_hand = i >= rs.n_joints - n_hand
        mode = hand_actuation if is_hand else arm_actuation
        act = spec.add_actuator(name=js.name, target=js.name)
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        kp, kv, fmax = gains[i]
        if mode == "position":
            act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
            act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
            act.gainprm = [kp] + [0.0] * 9
            act.biasprm = [0.0, -kp, -kv] + [0.0] * 7
            act.ctrlrange = [js.lower, js.upper]
            act.forcerange = [-fmax, fmax]
            ctrl_home[i] = home[i]
        else:
            tmax = js.torque
            act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
            act.biastype = mujoco.mjtBias.mjBIAS_NONE
            act.gainprm = [1.0] + [0.0] * 9
            act.ctrlrange = [-tmax, tmax]
            act.forcerange = [-tmax, tmax]
    spec.add_key(name="home", qpos=snap(home), ctrl=snap(ctrl_home))


def _build_own(rs: RobotSpec, mount: MountTransform, hand_actuation: str, arm_actuation: str, timestep: float) -> mujoco.MjSpec:
    spec = new_spec(rs.name, timestep)
    hand = model_module(rs.hand)
    if rs.arm:
        arm = model_module(rs.arm)
        last = arm.build_own(spec, rs.arm)
        pos, quat = arm.mount_frame(mount)
        palm = hand.build_own(spec, rs, last, pos, quat)
        arm.add_excludes(spec, rs.arm)
    else:
        palm = hand.build_own(spec, rs, spec.worldbody, [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
        _add_wrist_joints(palm, rs)
    total, palm_mass = hand.own_masses()
    _finish(spec, rs, palm, total, palm_mass, hand_actuation, arm_actuation)
    return spec


# --- Menagerie-based reference build ------------------------------------------------------


def menagerie_spec(robot: str, entry: str) -> mujoco.MjSpec:
    """Menagerie's model ``robot``/``entry`` as a spec with absolute asset paths (the
    ``mujoco-menagerie`` package, which reads ``MENAGERIE_ROOT``)."""
    try:
        import mujoco_menagerie
    except ImportError as err:
        raise ConfigError("source='menagerie' needs the mujoco-menagerie package (pip install mujoco-menagerie)") from err
    try:
        path = mujoco_menagerie.get(robot).xml(entry)
        spec = mujoco.MjSpec.from_file(str(path))
    except (mujoco_menagerie.MenagerieError, OSError, ValueError) as err:
        raise ConfigError(
            f"Menagerie model {robot}/{entry} unavailable ({err}); set MENAGERIE_ROOT to a "
            "mujoco_menagerie checkout that contains it") from err
    # Absolute asset paths, so the spec compiles wherever it is attached or written.
    base = pathlib.Path(path).parent / (spec.meshdir or "")
    for mesh in spec.meshes:
        if mesh.file and not os.path.isabs(mesh.file):
            mesh.file = str((base / mesh.file).resolve())
    spec.meshdir = ""
    return spec


def strip_menagerie(spec: mujoco.MjSpec) -> None:
    """Remove Menagerie's actuators and keyframes (the project adds its own)."""
    for act in list(spec.actuators):
        spec.delete(act)
    for key in list(spec.keys):
        spec.delete(key)


def _menagerie_builder(part: HandSpec | ArmSpec) -> Any:
    build = getattr(model_module(part), "build_menagerie", None)
    if build is None:
        raise ConfigError(f"{part.name}: no Menagerie reference model (its model module {part.model} has no "
                          "build_menagerie)")
    return build


def _build_menagerie(rs: RobotSpec, mount: MountTransform, hand_actuation: str, arm_actuation: str, timestep: float) -> mujoco.MjSpec:
    hand, prefix = _menagerie_builder(rs.hand)(rs)
    if rs.arm:
        spec, hand_frame = _menagerie_builder(rs.arm)(rs, timestep, mount)
    else:
        spec = new_spec(f"{rs.name}_menagerie", timestep)
        hand_frame = spec.worldbody.add_frame()
    spec.attach(hand, frame=hand_frame, prefix=prefix)
    # attach prefixes every name of the hand; give joints and sites their spec names back.
    keep = {*rs.joint_names, rs.palm_site, *rs.fingertip_sites, *rs.hand.fingertip_geoms}
    for el in list(spec.joints) + list(spec.sites) + list(spec.geoms):
        if el.name.startswith(prefix) and el.name[len(prefix):] in keep:
            el.name = el.name[len(prefix):]
    palm = spec.body(prefix + "palm")
    if not rs.arm:
        _add_wrist_joints(palm, rs)
    model = spec.compile()
    pid = model.body(palm.name).id
    _finish(spec, rs, palm, float(model.body_subtreemass[pid]), float(model.body_mass[pid]), hand_actuation, arm_actuation)
    return spec


# --- public API -------------------------------------------------------------------------


def robot_mjspec(
    robot: str,
    *,
    mount: MountTransform | None = None,
    hand_actuation: Actuation = "position",
    arm_actuation: Actuation = "position",
    timestep: float = 0.01,
    source: Source = "own",
) -> mujoco.MjSpec:
    """The robot alone as an editable, attachable ``MjSpec`` (see the module docstring).

    ``robot``: a name from :func:`~spider_deploy.robots.spec.robot_names`. ``mount``: hand
    base frame in the flange frame (arm robots; ``None`` = the spec's default). ``timestep``
    [s] (retargeting 0.01, twin 0.001), integrator ``implicitfast``. ``source``: ``"own"``
    (this project's MJCF) or ``"menagerie"`` (Menagerie meshes; raises ``ConfigError`` when
    the Menagerie models are not available).
    """
    rs = get_robot_spec(robot)
    _check_choice("hand_actuation", hand_actuation, ACTUATIONS)
    _check_choice("arm_actuation", arm_actuation, ACTUATIONS)
    _check_choice("source", source, SOURCES)
    if not (isinstance(timestep, (int, float)) and 0.0 < timestep <= 0.05):
        raise ConfigError(f"timestep {timestep!r} s must be in (0, 0.05]")
    if mount is not None and rs.arm is None:
        raise ConfigError(f"robot {robot}: mount applies to arm robots only (this hand is on a virtual wrist)")
    if mount is not None and not isinstance(mount, MountTransform):
        raise ConfigError(f"mount must be a MountTransform, got {type(mount).__name__}")
    mount = mount or rs.mount
    build = _build_own if source == "own" else _build_menagerie
    return build(rs, mount, hand_actuation, arm_actuation, float(timestep))


def load_model(robot: str, **kw: Any) -> mujoco.MjModel:
    """Compiled ``MjModel`` of :func:`robot_mjspec` ``(robot, **kw)``."""
    return robot_mjspec(robot, **kw).compile()


def _as_spec(model: mujoco.MjSpec | str | os.PathLike[str]) -> mujoco.MjSpec:
    if isinstance(model, mujoco.MjSpec):
        return model.copy()
    if isinstance(model, str) and model.lstrip().startswith("<"):
        return mujoco.MjSpec.from_string(model)
    if isinstance(model, (str, os.PathLike)):
        path = pathlib.Path(model)
        if not path.is_file():
            raise ConfigError(f"model file {path} not found")
        return mujoco.MjSpec.from_file(str(path))
    raise ConfigError(f"expected an MjSpec, MJCF text or a path, got {type(model).__name__}")


_PATH_ATTR = re.compile(r'\s(meshdir|texturedir|assetdir)="[^"]*"')
_FILE_ATTR = re.compile(r'\sfile="([^"]*)"')
# Round-off MuJoCo leaves in compiled mesh offsets (|x| ~ 1e-16) differs between compiles.
_TINY = re.compile(r"(?<![\w.])-?\d(?:\.\d+)?e-(?:1\d|[2-9]\d)\b")


def model_identity(model: mujoco.MjSpec | str | os.PathLike[str]) -> dict[str, str]:
    """``{"name", "sha256"}`` identifying a robot (or scene) model by content.

    ``model``: an ``MjSpec``, MJCF text, or an MJCF file path. The hash is over the
    canonical MJCF MuJoCo writes for the compiled model after one save/load round trip (so
    a spec and the XML saved from it hash the same), with asset directories removed and
    file names reduced to their base name (so it does not depend on where files live), plus
    the compiled mesh vertices and faces (so it does depend on what the meshes contain).
    Stable across runs and machines for one MuJoCo version.
    """
    spec = _as_spec(model)
    try:
        spec.compile()
        spec = mujoco.MjSpec.from_string(_TINY.sub("0", spec.to_xml()))
        compiled = spec.compile()
        xml = _TINY.sub("0", spec.to_xml())
    except ValueError as err:
        raise ConfigError(f"model {spec.modelname!r} does not compile: {err}") from err
    xml = _PATH_ATTR.sub("", xml)
    xml = _FILE_ATTR.sub(lambda mt: f' file="{os.path.basename(mt.group(1))}"', xml)
    h = hashlib.sha256(xml.encode())
    h.update(np.ascontiguousarray(compiled.mesh_vert, dtype="<f4").tobytes())
    h.update(np.ascontiguousarray(compiled.mesh_face, dtype="<i4").tobytes())
    return {"name": spec.modelname, "sha256": h.hexdigest()}


def robot_identity(robot: str, *, mount: MountTransform | None = None) -> dict[str, str]:
    """:func:`model_identity` of the project's model of ``robot`` with the hand ``mount``
    (None: the spec's default): what an episode made with that mount records, and what the
    pre-flight compares it with on a robot calibrated so. Arm robots only take a mount."""
    return model_identity(robot_mjspec(robot, mount=mount))


def pinocchio_model(robot: str, **kw: Any) -> pinocchio.Model:
    """Pinocchio model parsed from the same MJCF as :func:`robot_mjspec` ``(robot, **kw)``.

    Inertias are written explicitly from the compiled MuJoCo model first, so both engines
    see identical kinematics and inertia. Every MJCF site is a Pinocchio frame of the same
    name (``flange``, ``palm``, ``*_tip``). The 6 wrist joints of ``allegro_floating`` share
    one body and so become one Pinocchio composite joint; use :func:`pinocchio_q_indices`
    rather than joint ids.
    """
    try:
        import pinocchio as pin
    except ImportError as err:
        raise ConfigError("pinocchio_model needs the 'pin' package") from err
    spec = robot_mjspec(robot, **kw)
    compiled = spec.compile()
    for body in spec.bodies:
        if body.name == "world" or not body.name:
            continue
        b = compiled.body(body.name)
        body.explicitinertial = True
        body.mass = float(b.mass[0])
        body.ipos = snap(b.ipos)
        body.iquat = snap(b.iquat)
        body.inertia = [float(x) for x in b.inertia]
        body.fullinertia = [float("nan")] + [0.0] * 5
    spec.compile()
    xml = _flatten_frames(spec.to_xml())
    with tempfile.TemporaryDirectory(prefix="spider_pin_") as tmp:
        path = pathlib.Path(tmp) / f"{spec.modelname}.xml"
        path.write_text(xml)
        return pin.buildModelFromMJCF(str(path))


def _flatten_frames(xml: str) -> str:
    """Fold every MJCF ``<frame>`` into the poses of its children (Pinocchio skips frames)."""
    root = ET.fromstring(xml)

    def floats(el: ET.Element, key: str, default: list[float]) -> np.ndarray:
        return np.array([float(x) for x in el.get(key, " ".join(map(str, default))).split()])

    def fold(parent: ET.Element) -> None:
        for i, el in enumerate(list(parent)):
            fold(el)
            if el.tag != "frame":
                continue
            if set(el.attrib) - {"pos", "quat", "name", "childclass"}:
                raise ConfigError(f"cannot fold MJCF frame with attributes {sorted(el.attrib)}")
            fpos, fquat = floats(el, "pos", [0, 0, 0]), floats(el, "quat", [1, 0, 0, 0])
            fquat = fquat / np.linalg.norm(fquat)
            R = geo.quat_to_matrix(fquat)
            for k, child in enumerate(list(el)):
                if child.tag not in ("body", "site", "geom", "camera", "light"):
                    raise ConfigError(f"cannot fold an MJCF frame holding <{child.tag}>")
                if set(child.attrib) & {"euler", "axisangle", "xyaxes", "zaxis"}:
                    raise ConfigError(f"cannot fold frame child {child.get('name')!r}: give it a quat")
                if child.tag != "body" and "class" in child.attrib and "pos" not in child.attrib:
                    raise ConfigError(f"cannot fold frame child {child.get('name')!r}: its pos comes from a class")
                if "fromto" in child.attrib:
                    ft = floats(child, "fromto", [0] * 6)
                    child.set("fromto", " ".join(repr(float(x)) for x in np.concatenate([fpos + R @ ft[:3], fpos + R @ ft[3:]])))
                else:
                    child.set("pos", " ".join(repr(float(x)) for x in fpos + R @ floats(child, "pos", [0, 0, 0])))
                    child.set("quat", " ".join(repr(float(x)) for x in geo.quat_multiply(fquat, floats(child, "quat", [1, 0, 0, 0]))))
                if "childclass" in el.attrib and "class" not in child.attrib and "childclass" not in child.attrib:
                    child.set("childclass", el.attrib["childclass"])
                parent.insert(i + k, child)
            parent.remove(el)

    fold(root)
    return ET.tostring(root, encoding="unicode")


def pinocchio_q_indices(model: pinocchio.Model, robot: str, names: tuple[str, ...] | list[str] | None = None) -> np.ndarray:
    """Indices into Pinocchio's ``q`` of spec joints ``names`` (default: all, spec order).

    ``model`` must come from :func:`pinocchio_model` for ``robot``. Every joint here has one
    coordinate. A composite joint (several MJCF joints in one body) is named
    ``Composite_<first joint>`` and holds the next joints of the spec order.
    """
    rs = get_robot_spec(robot)
    names = list(rs.joint_names if names is None else names)
    order = list(rs.joint_names)
    lut: dict[str, int] = {}
    for jid in range(1, model.njoints):
        jm, jname = model.joints[jid], model.names[jid]
        if jname.startswith("Composite_"):
            first = jname[len("Composite_"):]
            if first not in order:
                raise ConfigError(f"pinocchio composite joint {jname}: {first!r} is not a joint of {robot}")
            k = order.index(first)
            for s in range(jm.nq):
                lut[order[k + s]] = jm.idx_q + s
        else:
            if jm.nq != 1:
                raise ConfigError(f"pinocchio joint {jname} has nq={jm.nq}; expected 1")
            lut[jname] = jm.idx_q
    missing = [n for n in names if n not in lut]
    if missing:
        raise ConfigError(f"joint(s) {missing} not in the pinocchio model; it has {sorted(lut)}")
    return np.array([lut[n] for n in names], dtype=int)
