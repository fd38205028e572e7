"""Episode: the deployable trajectory that retargeting writes and the streamer executes.

File layout (``format == "spider-deploy/episode/1"``). N control samples, n joints, n_tips
fingertips, L robot links in contact bookkeeping, S seeds. "World" is the robot base frame
(the scene's world); the demo was placed in it by ``placement``.

======================== ============ =====================================================
key                      shape        meaning
======================== ============ =====================================================
``format``               ()           ``"spider-deploy/episode/1"``
``dt``                   ()           [s] control period, > 0
``times``                (N,)         [s] sample times, ``times[k+1] - times[k] == dt``
``joint_names``          (n,)         joint order of ``q``/``qd``/``tau_ff`` (the robot spec's)
``q``                    (N, n)       [rad] / [m] joint position targets
``qd``                   (N, n)       [rad/s] / [m/s] joint velocity targets
``tau_ff``               (N, n)       [N·m] / [N] feed-forward joint torques
``object_pose``          (N, 7)       planned object pose ``xyz`` [m] + ``wxyz`` in the world
``tip_names``            (n_tips,)    fingertip (site) names
``tip_contact``          (N, n_tips)  bool: fingertip touches the object
``contact_links``        (L,)         robot link (body) names with a wrench column
``contact_wrench``       (N, L, 6)    wrench applied BY link l ON the object: force [N] then
                                      torque [N·m] about the object frame origin, both in
                                      world axes (so the columns sum to the net contact wrench)
``robot_name``           ()           robot spec name
``model_name``           ()           model identity: name
``model_sha256``         ()           model identity: sha256 of the model bytes
``placement``            (7,)         pose of the demo world in the robot base frame
``table_height``         ()           [m] table plane z in the world
``variations``           ()           JSON object: dynamics variations, parameter → value/range
``seeds``                (S,)         int64 random seeds used (>= 0)
``metrics``              ()           JSON object: evaluation metrics
``provenance``           ()           JSON object; must hold ``demo_hash`` (sha256 of the demo)
                                      and ``tool_version``; ``preset``, ``command`` recommended
``object_mesh_vertices`` (V, 3)       optional [m], object frame
``object_mesh_faces``    (F, 3)       optional int32, counter-clockwise from outside
``q_expected``           (N, n)       optional [rad] / [m] joint positions the plan expects
                                      the robot to reach (its simulated motion): differs
                                      from ``q`` where a finger presses the object — the
                                      streamer's tracking monitor compares with it
``content_sha256``       ()           sha256 of every other entry (:attr:`Episode.content_hash`,
                                      independent of compression), written by
                                      :func:`save_episode` and verified by :func:`load_episode`
======================== ============ =====================================================

**Integrity.** :func:`load_episode` recomputes ``content_sha256`` from what it loaded and
refuses a file whose content differs (a column swapped, a value or a name edited, a
robot relabelled): the checksum is not a signature — whoever rewrites a field can
rewrite it too — but no accident and no edit by a tool that does not know it passes.
A file without ``content_sha256`` (written before the field existed) is refused by
default, naming the field; ``load_episode(path, require_checksum=False)`` loads it (and
:func:`save_episode` then writes it with its checksum). For a robot the project knows
(:func:`spider_deploy.robots.spec.robot_names`), ``joint_names`` must be the spec's joint
order exactly: columns are never matched to joints by a permutation.

**Limits** (checked from the file's headers before any array is loaded, and on every
:class:`Episode`; outside them is a :class:`FormatError` naming the field and the limit):
``dt`` in [:data:`MIN_DT`, :data:`MAX_DT`] = [0.1 ms, 100 ms]; N samples at most
:data:`MAX_SAMPLES` = 200 000 and ``times[-1] - times[0]`` at most :data:`MAX_DURATION_S`
= 600 s (the streamer interpolates at 1 kHz: a day-long episode would fill the memory);
at most :data:`MAX_JOINTS` = 64 joints, 16 fingertips, 64 contact links, 1024 seeds; a
mesh of at most 100 000 vertices and 200 000 triangles.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import pathlib
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from spider_deploy import geometry as geo
from spider_deploy.errors import FormatError
from spider_deploy.formats._npz import (
    Dims,
    ModelIdentity,
    NpzReader,
    check_array,
    check_names,
    check_sha256,
    check_strictly_increasing,
    check_unit_quat,
    hash_entries,
    name_index,
    readonly,
    write_npz_atomic,
)
from spider_deploy.formats.tags import EPISODE_FORMAT

__all__ = ["EPISODE_FORMAT", "Episode", "JointTrack", "canonical_json", "load_episode", "save_episode"]

PathLike = str | os.PathLike
_W = "Episode"
_DT_RTOL = 1e-6  # allowed deviation of a time step from dt, relative to dt
MIN_DT, MAX_DT = 1e-4, 0.1  # [s]
MAX_SAMPLES = 200_000
MAX_DURATION_S = 600.0  # [s]
MAX_JOINTS = 64
#: the symbolic sizes' limits (``NpzReader(caps=...)``, ``check_array(max_len=...)``)
LIMITS: dict[str, int] = {"N": MAX_SAMPLES, "n": MAX_JOINTS, "n_tips": 16, "L": 64, "S": 1024,
                          "V": 100_000, "F": 200_000}
#: every array field's shape (what the headers are checked against before loading)
_SHAPES: dict[str, tuple[int | str, ...]] = {
    "dt": (), "times": ("N",), "joint_names": ("n",), "q": ("N", "n"), "qd": ("N", "n"), "tau_ff": ("N", "n"),
    "object_pose": ("N", 7), "tip_names": ("n_tips",), "tip_contact": ("N", "n_tips"), "contact_links": ("L",),
    "contact_wrench": ("N", "L", 6), "placement": (7,), "table_height": (), "seeds": ("S",),
    "object_mesh_vertices": ("V", 3), "object_mesh_faces": ("F", 3), "q_expected": ("N", "n"),
}


def canonical_json(where: str, field: str, value: str | Mapping[str, Any],
                   required: Iterable[str] = ()) -> str:
    """A JSON object (given as text or a mapping) as canonical text (sorted keys, no NaN)."""
    try:
        obj = json.loads(value) if isinstance(value, str) else value
        if not isinstance(obj, Mapping):
            raise FormatError(f"{where}: field '{field}' must be a JSON object, got {type(obj).__name__}")
        text = json.dumps(obj, sort_keys=True, allow_nan=False, separators=(",", ":"))
    except (TypeError, ValueError) as err:
        raise FormatError(f"{where}: field '{field}' is not valid JSON without NaN/inf ({err})") from err
    missing = [k for k in required if k not in obj]
    if missing:
        raise FormatError(f"{where}: field '{field}' lacks the key(s) {missing}")
    return text


@dataclasses.dataclass(frozen=True)
class JointTrack:
    """One joint's columns of an episode: position, velocity and torque (N,) each."""

    name: str
    q: np.ndarray
    qd: np.ndarray
    tau_ff: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class Episode:
    """A deployable trajectory on a constant-rate clock (units and frames: module docstring).

    Arrays are read-only; construction validates shapes, finiteness, the constant step,
    unique names and unit quaternions, and raises :class:`FormatError` naming the field.
    ``variations``/``metrics``/``provenance`` may be given as mappings; they are stored as
    canonical JSON text (read them back with :attr:`variations_data` etc.).
    """

    dt: float
    times: np.ndarray
    joint_names: tuple[str, ...]
    q: np.ndarray
    qd: np.ndarray
    tau_ff: np.ndarray
    object_pose: np.ndarray
    tip_names: tuple[str, ...]
    tip_contact: np.ndarray
    contact_links: tuple[str, ...]
    contact_wrench: np.ndarray
    robot_name: str
    model: ModelIdentity
    placement: np.ndarray
    table_height: float
    provenance: str
    variations: str = "{}"
    seeds: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    metrics: str = "{}"
    object_mesh_vertices: np.ndarray | None = None
    object_mesh_faces: np.ndarray | None = None
    q_expected: np.ndarray | None = None

    def __post_init__(self) -> None:
        w = _W
        if not isinstance(self.robot_name, str) or not self.robot_name.strip():
            raise FormatError(f"{w}: field 'robot_name' must be a non-empty string, got {self.robot_name!r}")
        if not isinstance(self.model, ModelIdentity):
            raise FormatError(f"{w}: field 'model' must be a ModelIdentity, got {type(self.model).__name__}")
        dt = float(check_array(w, "dt", self.dt, ()))
        if not MIN_DT <= dt <= MAX_DT:
            raise FormatError(f"{w}: field 'dt' is {dt:g} s, outside the limits [{MIN_DT:g}, {MAX_DT:g}] s")
        dims = Dims()
        names = check_names(w, "joint_names", self.joint_names)
        _check_joint_order(w, self.robot_name, names)
        dims.bind("n", len(names), "joint_names")
        tips = check_names(w, "tip_names", self.tip_names)
        dims.bind("n_tips", len(tips), "tip_names")
        links = check_names(w, "contact_links", self.contact_links)
        dims.bind("L", len(links), "contact_links")
        for field, dim in (("joint_names", "n"), ("tip_names", "n_tips"), ("contact_links", "L")):
            if dims.get(dim) > LIMITS[dim]:  # type: ignore[operator]
                raise FormatError(f"{w}: field '{field}' has {dims.get(dim)} names, above the limit of {LIMITS[dim]}")
        times = check_array(w, "times", self.times, ("N",), dims, min_len={"N": 1}, max_len=LIMITS)
        check_strictly_increasing(w, "times", times)
        if times[-1] - times[0] > MAX_DURATION_S:
            raise FormatError(
                f"{w}: field 'times' spans {times[-1] - times[0]:.6g} s, above the limit of {MAX_DURATION_S:g} s"
            )
        if times.size > 1:
            err = np.abs(np.diff(times) - dt)
            if err.max() > _DT_RTOL * dt:
                i = int(np.argmax(err))
                raise FormatError(
                    f"{w}: field 'times' step {times[i + 1] - times[i]:.9g} s at index {i + 1} differs from "
                    f"dt {dt:.9g} s by more than {_DT_RTOL:g}·dt"
                )
        q = check_array(w, "q", self.q, ("N", "n"), dims)
        qd = check_array(w, "qd", self.qd, ("N", "n"), dims)
        tau = check_array(w, "tau_ff", self.tau_ff, ("N", "n"), dims)
        obj = check_array(w, "object_pose", self.object_pose, ("N", 7), dims)
        obj[:, 3:] = geo.quat_continuous(check_unit_quat(w, "object_pose", obj[:, 3:]))
        contact = check_array(w, "tip_contact", self.tip_contact, ("N", "n_tips"), dims, kind="b")
        wrench = check_array(w, "contact_wrench", self.contact_wrench, ("N", "L", 6), dims)
        pl = check_array(w, "placement", self.placement, (7,))
        pl[3:] = check_unit_quat(w, "placement", pl[3:])
        table = float(check_array(w, "table_height", self.table_height, ()))
        seeds = check_array(w, "seeds", self.seeds, ("S",), dims, kind="i", max_len=LIMITS)
        if (seeds < 0).any():
            raise FormatError(f"{w}: field 'seeds' value {int(seeds[seeds < 0][0])} is negative, expected >= 0")
        prov = canonical_json(w, "provenance", self.provenance, required=("demo_hash", "tool_version"))
        check_sha256(w, "provenance.demo_hash", json.loads(prov)["demo_hash"])
        var = canonical_json(w, "variations", self.variations)
        met = canonical_json(w, "metrics", self.metrics)
        verts = faces = None
        if (self.object_mesh_vertices is None) != (self.object_mesh_faces is None):
            raise FormatError(f"{w}: fields 'object_mesh_vertices' and 'object_mesh_faces' must be given together")
        if self.object_mesh_vertices is not None:
            verts = check_array(w, "object_mesh_vertices", self.object_mesh_vertices, ("V", 3), dims, min_len={"V": 3},
                                max_len=LIMITS)
            faces = check_array(w, "object_mesh_faces", self.object_mesh_faces, ("F", 3), dims, kind="i",
                                min_len={"F": 1}, max_len=LIMITS)
            bad = (faces < 0) | (faces >= verts.shape[0])
            if bad.any():
                idx = tuple(int(i) for i in np.argwhere(bad)[0])
                raise FormatError(
                    f"{w}: field 'object_mesh_faces' vertex index {faces[idx]} at {list(idx)} is out of range "
                    f"(the mesh has {verts.shape[0]} vertices)"
                )
            faces = faces.astype(np.int32)
        q_exp = None if self.q_expected is None else check_array(w, "q_expected", self.q_expected, ("N", "n"), dims)
        s = object.__setattr__
        s(self, "dt", dt)
        s(self, "table_height", table)
        s(self, "joint_names", names)
        s(self, "tip_names", tips)
        s(self, "contact_links", links)
        s(self, "provenance", prov)
        s(self, "variations", var)
        s(self, "metrics", met)
        for k, v in (("times", times), ("q", q), ("qd", qd), ("tau_ff", tau), ("object_pose", obj),
                     ("tip_contact", contact), ("contact_wrench", wrench), ("placement", pl),
                     ("seeds", seeds), ("object_mesh_vertices", verts), ("object_mesh_faces", faces),
                     ("q_expected", q_exp)):
            s(self, k, readonly(v))

    # --- derived ----------------------------------------------------------------------

    @property
    def n_steps(self) -> int:
        """N, the number of control samples."""
        return int(self.times.shape[0])

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def duration(self) -> float:
        """``times[-1] - times[0]`` [s], the span of the samples."""
        return float(self.times[-1] - self.times[0])

    @property
    def demo_hash(self) -> str:
        """The demo's content hash recorded in the provenance."""
        return str(json.loads(self.provenance)["demo_hash"])

    @property
    def provenance_data(self) -> dict[str, Any]:
        return json.loads(self.provenance)

    @property
    def variations_data(self) -> dict[str, Any]:
        return json.loads(self.variations)

    @property
    def metrics_data(self) -> dict[str, Any]:
        return json.loads(self.metrics)

    @functools.cached_property
    def content_hash(self) -> str:
        """sha256 (hex) of the whole record (independent of compression); execution logs cite it."""
        return hash_entries(_entries(self))

    def joint_index(self, names: str | Iterable[str]) -> np.ndarray:
        """Column indices of ``names``; unknown names list the valid ones."""
        return name_index(_W, self.joint_names, names)

    def joint(self, name: str) -> JointTrack:
        """The columns of joint ``name`` (views, read-only)."""
        i = int(self.joint_index(name)[0])
        return JointTrack(name, self.q[:, i], self.qd[:, i], self.tau_ff[:, i])

    def slice(self, t0: float, t1: float, *, rebase: bool = False) -> Episode:
        """The samples with ``t0 <= t <= t1`` (1e-9 s tolerance) as a new episode.

        ``rebase``: shift times so the slice starts at 0. Metrics are kept but describe the
        whole episode; the provenance records the slice.
        """
        if not (np.isfinite(t0) and np.isfinite(t1) and t1 >= t0):
            raise FormatError(f"{_W}.slice: need finite t0 <= t1, got [{t0}, {t1}]")
        tol = 1e-9
        sel = np.flatnonzero((self.times >= t0 - tol) & (self.times <= t1 + tol))
        if sel.size == 0:
            raise FormatError(
                f"{_W}.slice: [{t0:.6f}, {t1:.6f}] s holds no sample; the episode spans "
                f"[{self.times[0]:.6f}, {self.times[-1]:.6f}] s"
            )
        a, b = int(sel[0]), int(sel[-1]) + 1
        times = self.times[a:b] - (self.times[a] if rebase else 0.0)
        prov = self.provenance_data
        prov["slice"] = {"t0": float(self.times[a]), "t1": float(self.times[b - 1]), "rebased": bool(rebase),
                         "parent_hash": self.content_hash}
        return dataclasses.replace(
            self, times=times, q=self.q[a:b], qd=self.qd[a:b], tau_ff=self.tau_ff[a:b],
            object_pose=self.object_pose[a:b], tip_contact=self.tip_contact[a:b],
            contact_wrench=self.contact_wrench[a:b], provenance=json.dumps(prov),
            q_expected=None if self.q_expected is None else self.q_expected[a:b],
        )


def _check_joint_order(where: str, robot_name: str, names: tuple[str, ...]) -> None:
    """For a robot the project knows, ``names`` must be its spec's joint order exactly."""
    try:
        from spider_deploy.robots import get_robot_spec, robot_names
    except ImportError:  # pragma: no cover - the spec is part of the base
        return
    if robot_name not in robot_names():
        return
    spec = tuple(get_robot_spec(robot_name).joint_names)
    if names != spec:
        if sorted(names) == sorted(spec):
            i = next(k for k, (a, b) in enumerate(zip(names, spec, strict=True)) if a != b)
            raise FormatError(
                f"{where}: field 'joint_names' is not the {robot_name} joint order: column {i} is {names[i]!r}, "
                f"expected {spec[i]!r} (columns are never reordered by name)"
            )
        missing = [n for n in spec if n not in names]
        extra = [n for n in names if n not in spec]
        raise FormatError(
            f"{where}: field 'joint_names' does not match robot {robot_name!r}: missing {missing[:4]}, "
            f"unknown {extra[:4]} ({len(names)} names, the robot has {len(spec)})"
        )


def _entries(e: Episode) -> dict[str, object]:
    out: dict[str, object] = {
        "format": EPISODE_FORMAT,
        "dt": np.float64(e.dt),
        "times": e.times,
        "joint_names": list(e.joint_names),
        "q": e.q,
        "qd": e.qd,
        "tau_ff": e.tau_ff,
        "object_pose": e.object_pose,
        "tip_names": list(e.tip_names),
        "tip_contact": e.tip_contact,
        "contact_links": list(e.contact_links),
        "contact_wrench": e.contact_wrench,
        "robot_name": e.robot_name,
        "model_name": e.model.name,
        "model_sha256": e.model.sha256,
        "placement": e.placement,
        "table_height": np.float64(e.table_height),
        "variations": e.variations,
        "seeds": e.seeds,
        "metrics": e.metrics,
        "provenance": e.provenance,
    }
    if e.object_mesh_vertices is not None:
        out["object_mesh_vertices"] = e.object_mesh_vertices
        out["object_mesh_faces"] = e.object_mesh_faces
    if e.q_expected is not None:
        out["q_expected"] = e.q_expected
    return out


def save_episode(episode: Episode, path: PathLike) -> pathlib.Path:
    """Write ``episode`` atomically (validated at construction) with its ``content_sha256``.
    Returns the path."""
    if not isinstance(episode, Episode):
        raise FormatError(f"save_episode: expected an Episode, got {type(episode).__name__}")
    return write_npz_atomic(path, {**_entries(episode), "content_sha256": episode.content_hash})


def load_episode(path: PathLike, *, require_checksum: bool = True) -> Episode:
    """Load and validate an episode file (unknown keys ignored) and verify its checksum.

    ``require_checksum``: refuse a file without ``content_sha256`` (written before the field
    existed); False loads it unverified. A checksum that does not match is always refused.
    """
    with NpzReader(path, caps=LIMITS) as r:
        w = r.where
        r.expect_format(EPISODE_FORMAT)
        r.bound(_SHAPES)
        try:
            model = ModelIdentity(r.string("model_name"), r.string("model_sha256"))
        except FormatError as err:
            raise FormatError(f"{w}: {err}") from err
        fields: dict[str, Any] = dict(
            dt=r.raw("dt"),
            joint_names=r.names("joint_names", dim="n"),
            tip_names=r.names("tip_names", dim="n_tips"),
            contact_links=r.names("contact_links", dim="L"),
            robot_name=r.string("robot_name"),
            model=model,
            variations=r.string("variations"),
            metrics=r.string("metrics"),
            provenance=r.string("provenance"),
        )
        for k in ("times", "q", "qd", "tau_ff", "object_pose", "tip_contact", "contact_wrench",
                  "placement", "table_height", "seeds"):
            fields[k] = r.raw(k)
        if r.has("object_mesh_vertices") or r.has("object_mesh_faces"):
            fields["object_mesh_vertices"] = r.raw("object_mesh_vertices")
            fields["object_mesh_faces"] = r.raw("object_mesh_faces")
        if r.has("q_expected"):
            fields["q_expected"] = r.raw("q_expected")
        stored = check_sha256(w, "content_sha256", r.string("content_sha256")) if r.has("content_sha256") else None
    try:
        ep = Episode(**fields)
    except FormatError as err:
        raise FormatError(f"{w}: {err}") from err
    if stored is None:
        if require_checksum:
            raise FormatError(
                f"{w}: field 'content_sha256' is missing (a file written before episodes carried a checksum): "
                "re-export it, or load it with load_episode(path, require_checksum=False) and save it again"
            )
    elif stored != ep.content_hash:
        raise FormatError(
            f"{w}: field 'content_sha256' {stored[:12]}… does not match the content ({ep.content_hash[:12]}…): "
            "the file was changed after it was written (a field edited, a column swapped)"
        )
    return ep

