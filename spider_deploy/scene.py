"""The scene: robot + table + object, as one MuJoCo ``MjSpec`` (used by retargeting and the twin).

* **Robot**: :func:`spider_deploy.robots.models.robot_mjspec` (the robot base frame is the
  scene's world frame; names as built there).
* **Table**: a box named :data:`TABLE_GEOM` whose top is at ``table_height`` (robot base
  frame). Its contact with the robot's root body (which stands on it) is excluded.
* **Object**: a free body :data:`OBJECT_BODY` (joint :data:`OBJECT_JOINT`) with one
  collision mesh per convex piece of the object's mesh (``object_col_<i>``, from
  :func:`spider_deploy.mesh.convex_decomposition`-style pieces) and the full mesh as a visual geom
  (``object_visual``, no contact, no mass). Mass and inertia come from the closed mesh at a
  uniform density, or a given total mass (:class:`ObjectSpec`).

Positions [m], quaternions w, x, y, z. The object starts at ``ObjectSpec.pose`` (its
``qpos0``); the robot at its ``home`` keyframe unless a state is set.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from spider_deploy.errors import ConfigError
from spider_deploy.objects import OBJECT_FRICTION, TABLE_FRICTION

__all__ = [
    "SCENE_CONE",
    "SCENE_IMPRATIO",
    "SCENE_INTEGRATOR",
    "OBJECT_BODY",
    "OBJECT_JOINT",
    "OBJECT_VISUAL_GEOM",
    "TABLE_GEOM",
    "ObjectSpec",
    "Scene",
    "TableSpec",
    "build_scene",
    "geom_lowest_point",
]

OBJECT_BODY = "object"
OBJECT_JOINT = "object_free"
OBJECT_VISUAL_GEOM = "object_visual"
TABLE_GEOM = "table"


@dataclass(frozen=True, eq=False)
class ObjectSpec:
    """A rigid object for the scene.

    Attributes:
        name: a label (the body is always :data:`OBJECT_BODY`).
        vertices: (V, 3), faces: (F, 3): the closed visual mesh, object frame [m].
        pieces: convex collision pieces, each ``(vertices (n, 3), faces (m, 3))`` in the
            object frame (e.g. :func:`spider_deploy.mesh.convex_decomposition`).
        mass: total mass [kg]; com: (3,) [m]; inertia: (3, 3) about the COM [kg m²]
            (:func:`spider_deploy.mesh.mass_properties`).
        pose: (7,) initial pose in the robot base frame.
        friction: MuJoCo geom friction (sliding, torsional, rolling).
        condim: contact dimensionality of the object's collision geoms.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    pieces: tuple
    mass: float
    com: np.ndarray
    inertia: np.ndarray
    pose: np.ndarray
    friction: tuple[float, float, float] = OBJECT_FRICTION
    condim: int = 4

    def __post_init__(self) -> None:
        if not self.mass > 0:
            raise ConfigError(f"ObjectSpec {self.name}: mass {self.mass} kg must be > 0")
        pose = np.asarray(self.pose, float)
        if pose.shape != (7,) or not np.all(np.isfinite(pose)):
            raise ConfigError(f"ObjectSpec {self.name}: pose must be a finite (7,) xyz+wxyz, got {pose}")
        n = np.linalg.norm(pose[3:])
        if abs(n - 1) > 1e-6:
            raise ConfigError(f"ObjectSpec {self.name}: pose quaternion norm {n:.6f} must be 1")
        if not self.pieces:
            raise ConfigError(f"ObjectSpec {self.name}: needs at least one convex collision piece")
        if self.condim not in (1, 3, 4, 6):
            raise ConfigError(f"ObjectSpec {self.name}: condim {self.condim} must be 1, 3, 4 or 6")
        object.__setattr__(self, "pose", pose)

    @staticmethod
    def from_mesh(name: str, vertices: np.ndarray, faces: np.ndarray, pose: np.ndarray, *,
                  density: float | None = None, mass: float | None = None, pieces=None,
                  convex: dict | None = None, **kw) -> ObjectSpec:
        """Mass properties from the mesh (``density`` [kg/m³] or ``mass`` [kg]) and convex
        pieces from :func:`spider_deploy.mesh.convex_decomposition` (cached) unless given."""
        from spider_deploy.mesh import convex_decomposition, mass_properties

        if density is None and mass is None:
            raise ConfigError(f"ObjectSpec {name}: give the object's density [kg/m^3] or mass [kg]")
        mp = mass_properties(vertices, faces, density=density, mass=mass)
        if pieces is None:
            pieces = convex_decomposition(vertices, faces, **(convex or {}))
        pcs = tuple((np.asarray(p.vertices, float), np.asarray(p.faces, int)) if hasattr(p, "vertices")
                    else (np.asarray(p[0], float), np.asarray(p[1], int)) for p in pieces)
        return ObjectSpec(name=name, vertices=np.asarray(vertices, float), faces=np.asarray(faces, int),
                          pieces=pcs, mass=mp.mass, com=mp.com, inertia=mp.inertia, pose=pose, **kw)


@dataclass(frozen=True)
class TableSpec:
    """The table: a box whose top is at ``height`` [m] (robot base frame).

    ``center_xy`` [m] and ``half_size`` (x, y, z) [m] place it; ``friction`` as MuJoCo.
    """

    height: float = 0.0
    center_xy: tuple[float, float] = (0.45, 0.0)
    half_size: tuple[float, float, float] = (0.75, 0.9, 0.02)
    friction: tuple[float, float, float] = TABLE_FRICTION

    def __post_init__(self) -> None:
        if not all(h > 0 for h in self.half_size):
            raise ConfigError(f"TableSpec.half_size {self.half_size} must be > 0")


@dataclass(frozen=True, eq=False)
class Scene:
    """A built scene: the editable ``spec`` and the names other stages look up."""

    spec: mujoco.MjSpec
    robot: str
    object_body: str | None
    object_joint: str | None
    table_geom: str
    table_height: float
    object_geoms: tuple[str, ...] = ()
    info: dict = field(default_factory=dict)

    def compile(self) -> mujoco.MjModel:
        return self.spec.compile()


def _mat_quat(R: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).ravel())
    return q


#: Integrator of scenes with an object. ``implicitfast``: MuJoCo 4 (4.0.1 here) integrates
#: the gyroscopic term of a standalone free body (the object) implicitly in both
#: ``implicit`` and ``implicitfast`` (a free anisotropic body spinning at 20 rad/s follows
#: the same trajectory to 1e-14 with either), so the two differ only in the robot's
#: Coriolis derivatives. On the DexMV mustard scene (elliptic cone, impratio 10, dt 0.01 s)
#: at 1, 0.5 and 0.25 × the default density (0.31 / 0.15 / 0.08 kg), the IK reference, the
#: same with guidance at full strength, a squeeze (finger flexion targets +0.5 rad once
#: all four tips touch) and 48 noisy squeezes each: no divergence with either integrator,
#: the same peak angular speeds (≤ 45 rad/s), the grasp holds and lifts (peak lift 13-21 cm
#: of the demo's 16.8) — ``benchmarks/integrator_stability.py``. ``implicit`` costs 42 more
#: MuJoCo Warp kernel launches per step (147 vs 105 outside the solver loop) and ~1.8× the
#: Warp CPU-device step time. An earlier report of a 0.15 kg bottle diverging with
#: ``implicitfast`` is not reproduced on this scene with MuJoCo 4.0.1, with the elliptic
#: cone or with the pyramidal cone and impratio 1.
SCENE_INTEGRATOR = "implicitfast"

#: Friction cone and impedance ratio of scenes with an object. With MuJoCo's default
#: pyramidal cone and ``impratio = 1`` the soft friction of four fingertip pads let a
#: 0.1 kg box slide out of a closed grasp; an elliptic cone with ``impratio = 10`` (friction
#: rows stiffer than the normal ones, as MuJoCo's documentation recommends for grasping)
#: held a 0.6 kg object in the same grasp (measured on the default demo's box).
SCENE_CONE = "elliptic"
SCENE_IMPRATIO = 10.0


def build_scene(robot: str, obj: ObjectSpec | None = None, *, table: TableSpec | None = None,
                robot_spec: mujoco.MjSpec | None = None, integrator: str | None = SCENE_INTEGRATOR,
                cone: str | None = SCENE_CONE, impratio: float | None = SCENE_IMPRATIO,
                **robot_kw) -> Scene:
    """Robot + table (+ object) as one ``MjSpec``.

    Args:
        robot: robot name (:func:`spider_deploy.robots.spec.robot_names`).
        obj: the object, or None for an empty table.
        table: the table (default: top at z = 0, in front of the robot).
        robot_spec: a robot spec to build on (default: ``robot_mjspec(robot, **robot_kw)``);
            it is modified in place.
        integrator: ``"implicit"``, ``"implicitfast"``, ``"euler"`` or ``"rk4"`` for a
            scene with an object (:data:`SCENE_INTEGRATOR`); None keeps the robot model's.
        cone, impratio: ``"elliptic"`` or ``"pyramidal"`` and the friction-to-normal impedance
            ratio (> 0) for a scene with an object (:data:`SCENE_CONE`,
            :data:`SCENE_IMPRATIO`); None keeps the robot model's.
        robot_kw: ``mount``, ``hand_actuation``, ``arm_actuation``, ``timestep``, ``source``.
    """
    from spider_deploy.robots.models import robot_mjspec

    table = TableSpec() if table is None else table
    spec = robot_spec if robot_spec is not None else robot_mjspec(robot, **robot_kw)
    spec.modelname = f"{robot}_scene"
    if obj is not None and integrator is not None:
        table_ = {"implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
                  "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
                  "euler": mujoco.mjtIntegrator.mjINT_EULER, "rk4": mujoco.mjtIntegrator.mjINT_RK4}
        if integrator not in table_:
            raise ConfigError(f"build_scene: integrator {integrator!r} is not one of {sorted(table_)}")
        spec.option.integrator = table_[integrator]
    if obj is not None and cone is not None:
        cones = {"elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC, "pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL}
        if cone not in cones:
            raise ConfigError(f"build_scene: cone {cone!r} is not one of {sorted(cones)}")
        spec.option.cone = cones[cone]
    if obj is not None and impratio is not None:
        if not (np.isfinite(impratio) and impratio > 0):
            raise ConfigError(f"build_scene: impratio {impratio!r} must be a finite value > 0")
        spec.option.impratio = float(impratio)
    wb = spec.worldbody
    root = _arm_root(spec)
    hx, hy, hz = table.half_size
    tg = wb.add_geom(name=TABLE_GEOM, type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, hz],
                     pos=[table.center_xy[0], table.center_xy[1], table.height - hz],
                     friction=list(table.friction), rgba=[0.55, 0.45, 0.35, 1.0])
    tg.group = 0
    # The robot's root body (arm base) stands on the table: no contact between them.
    if root is not None:
        spec.add_exclude(bodyname1="world", bodyname2=root)
    object_geoms: list[str] = []
    info: dict = {"table_height": float(table.height)}
    if obj is not None:
        pose = obj.pose
        body = wb.add_body(name=OBJECT_BODY, pos=list(pose[:3]), quat=list(pose[3:]))
        body.add_freejoint(name=OBJECT_JOINT)
        # Explicit inertial from the closed mesh (principal axes).
        evals, evecs = np.linalg.eigh(0.5 * (obj.inertia + obj.inertia.T))
        if np.linalg.det(evecs) < 0:
            evecs[:, 0] *= -1
        body.explicitinertial = True
        body.mass = float(obj.mass)
        body.ipos = [float(x) for x in obj.com]
        body.iquat = [float(x) for x in _mat_quat(evecs)]
        body.inertia = [float(max(e, 1e-9)) for e in evals]
        for i, (pv, pf) in enumerate(obj.pieces):
            mname = f"object_col_{i}"
            spec.add_mesh(name=mname, uservert=np.asarray(pv, float).ravel().tolist(),
                          userface=np.asarray(pf, int).ravel().tolist())
            g = body.add_geom(name=mname, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mname,
                              friction=list(obj.friction), condim=obj.condim, group=3,
                              rgba=[0.9, 0.6, 0.1, 0.4])
            g.mass = 0.0
            object_geoms.append(mname)
        spec.add_mesh(name=OBJECT_VISUAL_GEOM, uservert=np.asarray(obj.vertices, float).ravel().tolist(),
                      userface=np.asarray(obj.faces, int).ravel().tolist())
        vg = body.add_geom(name=OBJECT_VISUAL_GEOM, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=OBJECT_VISUAL_GEOM,
                           contype=0, conaffinity=0, group=2, rgba=[0.95, 0.8, 0.1, 1.0])
        vg.mass = 0.0
        info.update(object=obj.name, object_mass_kg=float(obj.mass), object_pieces=len(obj.pieces))
    return Scene(spec=spec, robot=robot, object_body=OBJECT_BODY if obj is not None else None,
                 object_joint=OBJECT_JOINT if obj is not None else None, table_geom=TABLE_GEOM,
                 table_height=float(table.height), object_geoms=tuple(object_geoms), info=info)


def _arm_root(spec: mujoco.MjSpec) -> str | None:
    """Name of the robot's fixed root body (arm base), or None for a floating hand."""
    for b in spec.worldbody.bodies:
        if b.name != OBJECT_BODY and not list(b.joints):
            return b.name
    return None


def geom_lowest_point(m: mujoco.MjModel, d: mujoco.MjData, g: int) -> tuple[float, np.ndarray]:
    """World height [m] and position (3,) of geom ``g``'s lowest point at ``d``'s
    kinematics: exact for spheres, capsules, cylinders and boxes, the lowest vertex for
    meshes, the bounding box's lowest corner otherwise. The table clearance of the plans
    and the pre-flight's table check both measure with it."""
    c = d.geom_xpos[g]
    R = d.geom_xmat[g].reshape(3, 3)  # columns: the geom's axes in world; row 2: their heights
    sz = m.geom_size[g]
    # a plain int: a numpy integer is never `in` a tuple of the enum's members
    t = int(m.geom_type[g])
    GT = mujoco.mjtGeom
    if t == GT.mjGEOM_SPHERE:
        off = np.array([0.0, 0.0, -sz[0]])
    elif t == GT.mjGEOM_BOX:
        off = R @ (-np.sign(R[2]) * sz)
    elif t == GT.mjGEOM_CAPSULE or t == GT.mjGEOM_CYLINDER:
        axis = R[:, 2]
        off = -np.sign(axis[2]) * sz[1] * axis
        if t == GT.mjGEOM_CAPSULE:
            off = off + np.array([0.0, 0.0, -sz[0]])
        else:
            radial = np.array([0.0, 0.0, -1.0]) + axis * axis[2]
            nr = np.linalg.norm(radial)
            if nr > 1e-9:
                off = off + sz[0] * radial / nr
    elif t == GT.mjGEOM_MESH and m.geom_dataid[g] >= 0:
        mid = int(m.geom_dataid[g])
        a, n = int(m.mesh_vertadr[mid]), int(m.mesh_vertnum[mid])
        v = m.mesh_vert[a:a + n]
        off = R @ v[int(np.argmin(v @ R[2]))]
    else:  # ellipsoid, height field ...: the bounding box (centre, half sizes in the geom frame)
        aabb = m.geom_aabb[g]
        off = R @ (aabb[:3] - np.sign(R[2]) * aabb[3:])
    p_ = c + off
    return float(p_[2]), p_
