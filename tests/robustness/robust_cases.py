"""Bad inputs for every file format x every command that reads it, and the runner that
tries them (``tests/robustness/test_bad_inputs.py``, ``benchmarks/reliability.py``).

Each :class:`Case` is one command line with one bad thing in it: a damaged or hostile
file (empty, truncated, a FIFO, a device, a pickle, NaN, a forged header declaring
gigabytes, a compressed bomb, an absurd rate, an edited episode...), an unsafe option,
or an output path that would destroy data. :func:`run_cases` runs them all in ONE
process (the CLI's ``main``, in-process) with tripwires on the work that must not start
(the retargeting pipeline, the twin's dry-run, the robot's play) and records, per case:
the exit code, the error line, any traceback, the files written, the calls that reached
a driver, and the process's peak memory so far (``ru_maxrss``: a case's own peak is at
most that). :func:`verdict` says whether the case was refused cleanly.

Run directly: ``python tests/robustness/robust_cases.py [--json OUT]``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import pathlib
import re
import resource
import signal
import sys
import time
import traceback
import zipfile
from collections.abc import Callable
from typing import Any

import numpy as np

TESTS = pathlib.Path(__file__).resolve().parents[1]
if str(TESTS) not in sys.path:
    sys.path.insert(0, str(TESTS))

#: a case passes only if the process's peak resident memory stays below this [bytes]
MEMORY_LIMIT = 1024**3
CASE_TIMEOUT_S = 30

ROBOT = "franka_allegro"
ARM = "franka:192.0.2.1"  # TEST-NET: nothing answers there
HAND = "can:virtual:robustness"


@dataclasses.dataclass(frozen=True)
class Case:
    """One bad command line. ``argv`` may hold ``{bad}`` (the bad file), ``{out}`` (a fresh
    output folder) and ``{base:NAME}`` (a good file). ``expect``: text the error must hold
    (the field, the option or what was found); ``where``: ``"stderr"`` (a one-line error)
    or ``"report"`` (a pre-flight violation in the printed report)."""

    group: str  # the format, or "options" / "outputs"
    kind: str  # what is bad
    command: str
    argv: tuple[str, ...]
    expect: str
    where: str = "stderr"
    stdin: str | None = None

    @property
    def id(self) -> str:
        return f"{self.group}/{self.kind}/{self.command}"


# --- good files -----------------------------------------------------------------------


def _hoi_entries(T: int = 40) -> dict[str, np.ndarray]:
    """A small valid HOI-npz v1 demo (1.33 s at 30 fps): a hand over a box."""
    t = np.linspace(0.0, 1.0, T)
    kp = np.zeros((T, 21, 3))
    kp[:, :, 0] = np.linspace(0.0, 0.1, 21)
    kp[:, 5, 1], kp[:, 17, 1] = 0.02, -0.02
    kp[:, 9, 0], kp[:, 9, 1] = 0.09, 0.0
    kp[:, :, 2] = 0.1 + 0.01 * t[:, None]
    pose = np.tile([0.0, 0.0, 0.05, 1.0, 0.0, 0.0, 0.0], (1, T, 1))
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]]) * 0.05
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=np.int32)
    return {"format": np.array("hoi-npz/1"), "fps": np.float64(30.0), "right_keypoints": kp,
            "object_pose": pose, "object_names": np.array(["box"]), "object_0_vertices": v,
            "object_0_faces": f, "table_height": np.float64(0.0), "source": np.array("test"),
            "license": np.array("test")}


def _spider_entries(T: int = 40) -> dict[str, np.ndarray]:
    q = np.tile([0.3, 0.0, 0.2, 1.0, 0.0, 0.0, 0.0], (T, 1))
    return {"qpos_wrist_right": q, "qpos_finger_right": np.tile(q[:, None, :], (1, 5, 1)),
            "qpos_obj_right": q.copy()}


def build_bases(root: pathlib.Path) -> dict[str, pathlib.Path]:
    """Write one valid file of every format under ``root/base``; returns name -> path."""
    from test_stream_standins import synthetic_episode

    from spider_deploy.formats import ModelIdentity
    from spider_deploy.formats.episode import save_episode
    from spider_deploy.formats.execlog import ExecLogHeader, ExecLogWriter
    from spider_deploy.formats.kinref import KinematicReference, save_kinref
    from spider_deploy.formats.placement import Placement, save_placement
    from spider_deploy.formats.twin_dynamics import TwinDynamics, save_twin_dynamics

    b = root / "base"
    b.mkdir(parents=True, exist_ok=True)
    out = {"demo": b / "demo.npz", "spider": b / "keypoints.npz", "kinref": b / "kinref.npz",
           "episode": b / "episode.npz", "execlog": b / "log.npz", "parts": b / "killed.npz.parts",
           "placement": b / "placement.json", "twin": b / "twin.json"}
    np.savez(out["demo"], **_hoi_entries())
    np.savez(out["spider"], **_spider_entries())
    ep = synthetic_episode(duration=0.8, model_identity="project")
    save_episode(ep, out["episode"])
    n = 30
    save_kinref(KinematicReference(
        robot_name=ROBOT, model=ep.model, joint_names=ep.joint_names, times=np.arange(n) * 0.01,
        qpos=np.asarray(ep.q[:n]), placement=np.array([0.5, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]),
        demo_hash="1" * 64, residual_names=("wrist_pos",), ik_residuals=np.zeros((n, 1)), provenance="{}"),
        out["kinref"])
    header = ExecLogHeader(episode_hash=ep.content_hash, robot_name=ROBOT, model=ModelIdentity("m", "b" * 64),
                           mode="dry-run", arm_joint_names=ep.joint_names[:7], hand_joint_names=ep.joint_names[7:],
                           start_wall_time=0.0)
    for path, close in ((out["execlog"], True), (b / "killed.npz", False)):
        w = ExecLogWriter(path, header, background=False, block_rows=20)
        for k in range(50):
            w.append(k * 1e-3, np.asarray(ep.q[0, :7]), np.asarray(ep.q[0, :7]), np.asarray(ep.q[0, 7:]),
                     np.asarray(ep.q[0, 7:]))
        w.event(0.01, "info", "stream", "phase play")
        w.close() if close else w.flush()
    save_placement(Placement(yaw=0.2, x=0.5, y=0.0), out["placement"])
    save_twin_dynamics(TwinDynamics(object_mass=0.3), out["twin"])
    return out


# --- bad files ------------------------------------------------------------------------


def _entries(path: pathlib.Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _forge(path: pathlib.Path, entries: dict[str, np.ndarray], field: str, shape: tuple[int, ...]) -> None:
    """``entries`` with ``field`` replaced by a bare header declaring ``shape`` float64."""
    with zipfile.ZipFile(path, "w") as zf:
        for k, v in entries.items():
            if k == field:
                buf = io.BytesIO()
                np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": shape})
                zf.writestr(k + ".npy", buf.getvalue() + b"\0" * 256)
                continue
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asanyarray(v), allow_pickle=False)
            zf.writestr(k + ".npy", buf.getvalue())


def _savez(path: pathlib.Path, entries: dict[str, Any], *, pickle: bool = False) -> None:
    with open(path, "wb") as f:
        if pickle:
            np.savez(f, **entries)  # object arrays are pickled into the file
        else:
            np.savez(f, **{k: np.asarray(v) for k, v in entries.items()})


Maker = Callable[[pathlib.Path, pathlib.Path], None]


def _bytes_of(fn: Callable[[bytes], bytes]) -> Maker:
    return lambda base, bad: bad.write_bytes(fn(base.read_bytes()))


def _edit(fn: Callable[[dict[str, np.ndarray]], dict[str, Any]], *, pickle: bool = False) -> Maker:
    return lambda base, bad: _savez(bad, fn(_entries(base)), pickle=pickle)


def _mkfifo(base: pathlib.Path, bad: pathlib.Path) -> None:
    os.mkfifo(bad)


def _mkdir(base: pathlib.Path, bad: pathlib.Path) -> None:
    bad.mkdir()


def _device(base: pathlib.Path, bad: pathlib.Path) -> None:
    os.symlink("/dev/zero", bad)


def _nothing(base: pathlib.Path, bad: pathlib.Path) -> None:
    pass


def _with(**kv: Any) -> Callable[[dict[str, np.ndarray]], dict[str, Any]]:
    return lambda e: {**e, **kv}


def _without(key: str) -> Callable[[dict[str, np.ndarray]], dict[str, Any]]:
    return lambda e: {k: v for k, v in e.items() if k != key}


def _set(key: str, fn: Callable[[np.ndarray], Any]) -> Callable[[dict[str, np.ndarray]], dict[str, Any]]:
    return lambda e: {**e, key: fn(e[key])}


def _nan(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.reshape(-1)[a.size // 2] = np.nan
    return a


def _generic_npz(field: str, *, has_format: bool = True) -> dict[str, tuple[Maker, str]]:
    """Mutations every .npz format meets: (maker, the text the error must hold)."""
    out: dict[str, tuple[Maker, str]] = {
        "empty": (_bytes_of(lambda d: b""), "empty"),
        "garbage": (_bytes_of(lambda d: bytes(range(256)) * 8), "not a readable .npz"),
        "truncated-half": (_bytes_of(lambda d: d[: len(d) // 2]), "bad.npz"),
        "truncated-tail": (_bytes_of(lambda d: d[:-40]), "bad.npz"),
        "npy-not-npz": (lambda base, bad: np.save(open(bad, "wb"), np.zeros(3)), "single array"),
        "fifo": (_mkfifo, "FIFO"),
        "directory": (_mkdir, "directory"),
        "device": (_device, "device"),
        "missing": (_nothing, "no such file"),
        "pickled-field": (_edit(_set(field, lambda a: np.array([{"x": 1}, None], dtype=object)), pickle=True),
                          f"'{field}'"),
        "nan": (_edit(_set(field, _nan)), f"'{field}'"),
        "strings": (_edit(_set(field, lambda a: np.full(a.shape, "x"))), f"'{field}'"),
        "extra-axis": (_edit(_set(field, lambda a: np.asarray(a)[..., None])), f"'{field}'"),
        "field-missing": (_edit(_without(field)), f"'{field}'"),
        "forged-header": (lambda base, bad: _forge(bad, _entries(base), field, (10**9, 23)), f"'{field}'"),
    }
    if has_format:
        out["format-version"] = (_edit(lambda e: {**e, "format": np.array(str(e["format"])[:-1] + "99")}),
                                 "'format'")
    return out


def _tile_frames(e: dict[str, np.ndarray], reps: int) -> dict[str, np.ndarray]:
    return {**e, "right_keypoints": np.tile(e["right_keypoints"], (reps, 1, 1)),
            "object_pose": np.tile(e["object_pose"], (1, reps, 1))}


def _bomb(e: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    T = 150_000  # real zeros: 50 MB that compress to a few hundred kB
    return {**e, "right_keypoints": np.zeros((T, 21, 3)), "object_pose": np.zeros((1, T, 7))}


def _compressed(fn: Callable[[dict[str, np.ndarray]], dict[str, Any]]) -> Maker:
    return lambda base, bad: np.savez_compressed(bad, **fn(_entries(base)))


def _episode_mutations() -> dict[str, tuple[Maker, str]]:
    def swap(e):
        q = np.array(e["q"])
        q[:, [0, 1]] = q[:, [1, 0]]
        return {**e, "q": q}

    def long_dt(e):
        return {**e, "dt": np.float64(100.0), "times": e["times"][0] + 100.0 * np.arange(e["times"].size)}

    def tiny_dt(e):
        return {**e, "dt": np.float64(1e-9), "times": 1e-9 * np.arange(e["times"].size)}

    return {
        "dt-100s": (_edit(long_dt), "'dt'"),
        "dt-1ns": (_edit(tiny_dt), "'dt'"),
        "edited-value": (_edit(_set("table_height", lambda a: np.float64(a) + 0.01)), "content_sha256"),
        "swapped-columns": (_edit(swap), "content_sha256"),
        "no-checksum": (_edit(_without("content_sha256")), "content_sha256"),
        "bomb": (_compressed(lambda e: {**e, "times": np.zeros(300_000)}), "'times'"),
        "names-permuted": (_resaved(_permuted_names), "'joint_names'"),
    }


def _permuted_names(ep: Any) -> dict[str, Any]:
    """The record's arrays with joints 0 and 1 swapped, names and columns together (and a
    fresh checksum): only the joint-order rule can catch it."""
    from spider_deploy.formats.episode import _entries as episode_entries

    order = [1, 0] + list(range(2, ep.n_joints))
    e = dict(episode_entries(ep))
    e["joint_names"] = [ep.joint_names[i] for i in order]
    for k in ("q", "qd", "tau_ff"):
        e[k] = np.asarray(getattr(ep, k))[:, order]
    from spider_deploy.formats._npz import hash_entries

    e["content_sha256"] = hash_entries(e)
    return e


def _resaved(fn: Callable[[Any], dict[str, Any]]) -> Maker:
    def make(base: pathlib.Path, bad: pathlib.Path) -> None:
        from spider_deploy.formats.episode import load_episode

        _savez(bad, {k: (np.array(v) if isinstance(v, str) else v) for k, v in fn(load_episode(base)).items()})
    return make


def _relabelled(robot: str) -> Maker:
    """A valid episode for ``robot``: the base one carried over with the names, the model
    hash the project computes and a fresh checksum (only the named robot can refuse it)."""
    def make(base: pathlib.Path, bad: pathlib.Path) -> None:
        from test_stream_standins import project_identity, synthetic_episode

        from spider_deploy.formats import ModelIdentity
        from spider_deploy.formats.episode import save_episode

        ep = synthetic_episode(duration=2.0, model_identity="project")
        names = tuple(n.replace("panda_", "fr3_") for n in ep.joint_names)
        save_episode(dataclasses.replace(ep, robot_name=robot, joint_names=names,
                                         model=ModelIdentity(*project_identity(robot))), bad)
    return make


def _twin_of(robot: str) -> Maker:
    """A valid twin-dynamics file that names ``robot``."""
    def make(base: pathlib.Path, bad: pathlib.Path) -> None:
        from spider_deploy.formats.twin_dynamics import TwinDynamics, save_twin_dynamics

        save_twin_dynamics(TwinDynamics(object_mass=0.3), bad, robot_name=robot)
    return make


def _foreign_model(base: pathlib.Path, bad: pathlib.Path) -> None:
    from spider_deploy.formats import ModelIdentity
    from spider_deploy.formats.episode import load_episode, save_episode

    save_episode(dataclasses.replace(load_episode(base), model=ModelIdentity("other.xml", "0" * 64)), bad)


def _parts_mutations() -> dict[str, tuple[Maker, str]]:
    import shutil

    def copy_then(fn: Callable[[pathlib.Path], None]) -> Maker:
        def make(base: pathlib.Path, bad: pathlib.Path) -> None:
            shutil.copytree(base, bad)
            fn(bad)
        return make

    def truncate(p: pathlib.Path) -> None:
        f = p / "chunk_000001.npz"
        f.write_bytes(f.read_bytes()[:100])

    def forge(p: pathlib.Path) -> None:
        f = p / "chunk_000000.npz"
        _forge(f, _entries(f), "t", (10**10,))

    return {
        "no-header": (copy_then(lambda p: (p / "header.npz").unlink()), "header.npz"),
        "chunk-gap": (copy_then(lambda p: (p / "chunk_000001.npz").unlink()), "chunk 000001 is missing"),
        "damaged-chunk": (copy_then(truncate), "chunk_000001.npz"),
        "forged-chunk": (copy_then(forge), "'t'"),
        "empty-header": (copy_then(lambda p: (p / "header.npz").write_bytes(b"")), "empty"),
    }


def _json_mutations(good: dict[str, Any], specific: dict[str, tuple[Any, str]]) -> dict[str, tuple[Maker, str]]:
    def text(s: str | bytes) -> Maker:
        return lambda base, bad: bad.write_bytes(s if isinstance(s, bytes) else s.encode())

    out: dict[str, tuple[Maker, str]] = {
        "empty": (text(""), "empty"),
        "not-json": (text("{format: nope"), "invalid JSON"),
        "nan": (text(json.dumps(good).replace('"format"', '"nan_value": NaN, "format"')), "NaN"),
        "list": (text("[1, 2, 3]"), "JSON object"),
        "format-version": (text(json.dumps({**good, "format": "x/9"})), "format"),
        "unknown-key": (text(json.dumps({**good, "surprise": 1})), "surprise"),
        "huge": (text(json.dumps({**good, "comment": "x" * 2_000_000})), "exceeds the limit"),
        "not-utf8": (text(b"\xff\xfe{}"), "UTF-8"),
        "deep-nesting": (text("[" * 200_000 + "]" * 200_000), "invalid JSON"),
        "fifo": (_mkfifo, "FIFO"),
        "directory": (_mkdir, "directory"),
        "device": (_device, "device"),
        "missing": (_nothing, "no such file"),
    }
    for name, (data, expect) in specific.items():
        out[name] = (text(json.dumps({**good, **data})), expect)
    return out


# --- the matrix -----------------------------------------------------------------------


def _commands(fmt: str) -> dict[str, tuple[str, ...]]:
    """The command lines that read a file of format ``fmt`` (``{bad}``: the file)."""
    run = ("--log", "{out}/l.npz", "--report", "{out}/r.json")
    play = ("--robot", ROBOT, "--arm", ARM, "--hand", HAND, "--yes", "--log", "{out}/p.npz")
    view = ("-o", "{out}/v.rrd", "--no-viewer", "--no-robot-model")
    if fmt in ("demo", "spider"):
        fps = ("--fps", "30") if fmt == "spider" else ()
        return {"retarget": ("retarget", "{bad}", "-o", "{out}/ep.npz", "--quiet", *fps),
                "dry-run": ("dry-run", "{bad}", *run, *fps), "play": ("play", "{bad}", *play, *fps),
                "view": ("view", "{bad}", *view, *(("--fps", "30") if fmt == "spider" else ()))}
    if fmt == "kinref":
        return {"retarget": ("retarget", "{base:demo}", "-o", "{out}/ep.npz", "--kinref", "{bad}", "--quiet")}
    if fmt == "episode":
        return {"check": ("check", "{bad}"), "dry-run": ("dry-run", "{bad}", *run), "play": ("play", "{bad}", *play),
                "view": ("view", "{bad}", *view),
                "view-log": ("view", "{base:execlog}", *view, "--episode", "{bad}")}
    if fmt in ("execlog", "parts"):
        return {"view": ("view", "{bad}", *view)}
    if fmt == "placement":
        return {"retarget": ("retarget", "{base:demo}", "-o", "{out}/ep.npz", "--placement", "{bad}", "--quiet")}
    if fmt == "twin":
        return {"dry-run": ("dry-run", "{base:episode}", *run, "--twin-calibration", "{bad}"),
                "retarget": ("retarget", "{base:demo}", "-o", "{out}/ep.npz", "--twin-dynamics", "{bad}", "--quiet")}
    raise KeyError(fmt)


def _file_mutations() -> dict[str, dict[str, tuple[Maker, str]]]:
    demo = _generic_npz("right_keypoints")
    demo.update({
        "fps-tiny": (_edit(_with(fps=np.float64(1e-6))), "'fps'"),
        "fps-huge": (_edit(_with(fps=np.float64(1e9))), "'fps'"),
        "fps-zero": (_edit(_with(fps=np.float64(0.0))), "'fps'"),
        "days-long": (_compressed(lambda e: {**_tile_frames(e, 1000), "fps": np.float64(1.0)}), "600 s"),
        "bomb": (_compressed(_bomb), "T=150000"),
        "forged-vertices": (lambda base, bad: _forge(bad, _entries(base), "object_0_vertices", (3 * 10**8, 3)),
                            "'object_0_vertices'"),
        "face-index": (_edit(_set("object_0_faces", lambda a: np.where(a == 3, 99, a).astype(np.int32))),
                       "'object_0_faces'"),
        "quaternion": (_edit(_set("object_pose", lambda a: np.concatenate([a[..., :3], 0.5 * a[..., 3:]], -1))),
                       "'object_pose'"),
        "two-frames": (_edit(lambda e: {**e, "right_keypoints": e["right_keypoints"][:2],
                                        "object_pose": e["object_pose"][:, :2]}), "0.0667 s"),
    })
    spider = _generic_npz("qpos_wrist_right", has_format=False)
    spider["field-missing"] = (spider["field-missing"][0], "not SPIDER keypoints")  # then it is no demo at all
    spider.update({"bomb": (_compressed(lambda e: {k: np.zeros((150_000,) + v.shape[1:]) for k, v in e.items()}),
                            "T=150000")})
    kinref = _generic_npz("qpos")
    del kinref["missing"]  # a missing cache is the normal case: it is made
    kinref.update({
        "times-repeat": (_edit(_set("times", lambda a: np.where(np.arange(a.size) == 3, a[2], a))), "'times'"),
        "negative-residual": (_edit(_set("ik_residuals", lambda a: a - 1.0)), "'ik_residuals'"),
        "demo-hash": (_edit(_with(demo_hash=np.array("xyz"))), "'demo_hash'"),
    })
    episode = _generic_npz("q")
    episode.update(_episode_mutations())
    execlog = _generic_npz("arm_q_cmd")
    execlog.update({
        "t-repeat": (_edit(_set("t", lambda a: np.where(np.arange(a.size) == 5, a[4], a))), "'t'"),
        "event-level": (_edit(_set("event_level", lambda a: np.array(["loud"] * a.size))), "'event_level'"),
        "tick-dt": (_edit(_with(tick_dt=np.float64(100.0))), "'tick_dt'"),
        "mode": (_edit(_with(mode=np.array("run"))), "'mode'"),
    })
    placement_good = {"format": "spider-deploy/placement/1", "yaw": 0.2, "x": 0.5, "y": 0.0}
    placement = _json_mutations(placement_good, {
        "x-string": ({"x": "far"}, "Placement.x"), "x-far": ({"x": 1e6}, "Placement.x"),
        "y-bool": ({"y": True}, "Placement.y")})
    twin_good = {"format": "spider-twin-dynamics/1", "object_mass": 0.3}
    twin = _json_mutations(twin_good, {
        "mass-negative": ({"object_mass": -1.0}, "object_mass"),
        "damping-length": ({"arm_damping": [1.0, 2.0]}, "arm_damping"),
        "damping-negative": ({"arm_damping": [-1.0] * 7}, "arm_damping"),
        "robot-unknown": ({"robot_name": "ur5_allegro"}, "robot_name")})
    return {"demo": demo, "spider": spider, "kinref": kinref, "episode": episode, "execlog": execlog,
            "parts": _parts_mutations(), "placement": placement, "twin": twin}


_SUFFIX = {"placement": ".json", "twin": ".json", "parts": ".npz.parts"}


def generate() -> list[tuple[Case, Maker | None, str]]:
    """Every case, with the maker of its bad file and the good file it starts from."""
    out: list[tuple[Case, Maker | None, str]] = []
    base_of = {"parts": "parts"}
    for fmt, muts in _file_mutations().items():
        for kind, (maker, expect) in muts.items():
            for cmd, argv in _commands(fmt).items():
                if fmt == "demo" and kind == "two-frames" and cmd != "retarget":
                    continue  # a short demo is a valid file; retargeting refuses it
                out.append((Case(fmt, kind, cmd, argv, expect), maker, base_of.get(fmt, fmt)))
    # valid episodes that only the robot being moved, or the deployment's model, can refuse
    for cmd, argv in (("play", _commands("episode")["play"]),
                      ("dry-run", _commands("episode")["dry-run"] + ("--robot", ROBOT))):
        out.append((Case("episode", "relabelled-fr3", cmd, argv, "deploying to 'franka_allegro'", where="report"),
                    _relabelled("fr3_allegro"), "episode"))
    for cmd in ("check", "dry-run", "play"):
        out.append((Case("episode", "foreign-model", cmd, _commands("episode")[cmd], "model_identity",
                         where="report"), _foreign_model, "episode"))
    # a valid twin-dynamics file measured on another robot: retargeting for this one refuses it
    for cmd in ("retarget", "dry-run"):
        out.append((Case("twin", "other-robot", cmd, _commands("twin")[cmd], "robot_name"),
                    _twin_of("fr3_allegro"), "twin"))
    out += [(c, None, "") for c in _option_cases() + _output_cases()]
    return out


def _option_cases() -> list[Case]:
    run = ("--log", "{out}/l.npz", "--report", "{out}/r.json")
    play = ("--robot", ROBOT, "--arm", ARM, "--hand", HAND, "--yes", "--log", "{out}/p.npz")
    per = {"check": ("check", "{base:episode}"), "dry-run": ("dry-run", "{base:episode}", *run),
           "play": ("play", "{base:episode}", *play)}
    cases = []
    for opt, val, expect in (("--position-margin", "-0.1", "--position-margin"),
                             ("--hand-position-margin", "-0.05", "--hand-position-margin"),
                             ("--limit-fraction", "1.5", "--limit-fraction"), ("--limit-fraction", "0", "--limit-fraction"),
                             ("--smoothing", "-0.01", "--smoothing"), ("--speed", "50", "--speed"),
                             ("--position-margin", "nan", "--position-margin")):
        for cmd, argv in per.items():
            cases.append(Case("options", f"{opt}={val}", cmd, argv + (opt, val), expect))
    cases += [
        Case("options", "duration-0.001", "retarget", ("retarget", "{base:demo}", "-o", "{out}/ep.npz", "--quiet",
                                                       "--duration", "0.001"), "--duration"),
        Case("options", "no-robot", "play", ("play", "{base:episode}", "--arm", ARM, "--hand", HAND, "--yes"),
             "--robot"),
        Case("options", "piped-yes", "play", ("play", "{base:episode}", "--robot", ROBOT, "--arm", ARM, "--hand", HAND,
                                              "--log", "{out}/p.npz"), "needs a terminal", stdin="yes\n"),
        Case("options", "fault-spec", "dry-run", ("dry-run", "{base:episode}", *run, "--fault", "meteor@1"), "meteor"),
    ]
    return cases


def _output_cases() -> list[Case]:
    """Output paths that would destroy data or fail only after the work (all refused first)."""
    ep, demo = "{base:episode}", "{base:demo}"
    play = ("play", ep, "--robot", ROBOT, "--arm", ARM, "--hand", HAND, "--yes")
    view = ("--no-viewer", "--no-robot-model")
    c = [
        ("log-is-input", "dry-run", ("dry-run", ep, "--log", ep, "--report", "{out}/r.json", "--force"), "is the input"),
        ("report-is-input", "dry-run", ("dry-run", ep, "--log", "{out}/l.npz", "--report", ep, "--force"), "is the input"),
        ("log-is-a-directory", "dry-run", ("dry-run", ep, "--log", "{out}", "--report", "{out}/r.json"), "directory"),
        ("log-under-a-file", "dry-run", ("dry-run", ep, "--log", "{base:twin}/l.npz", "--report", "{out}/r.json"),
         "not a folder"),
        ("report-unwritable", "dry-run", ("dry-run", ep, "--log", "{out}/l.npz", "--report", "/sys/r.json"),
         "cannot create"),
        ("rrd-unwritable", "dry-run", ("dry-run", ep, "--log", "{out}/l.npz", "--report", "{out}/r.json",
                                       "--rrd", "/sys/x.rrd"), "cannot create"),
        ("log-exists", "dry-run", ("dry-run", ep, "--log", "{base:execlog}", "--report", "{out}/r.json"), "exists"),
        ("parts-exist", "dry-run", ("dry-run", ep, "--log", "{base:killed}", "--report", "{out}/r.json", "--force"),
         "never replaced"),
        ("output-is-input", "retarget", ("retarget", demo, "-o", demo, "--force", "--quiet"), "is the input"),
        ("output-exists", "retarget", ("retarget", demo, "-o", ep, "--quiet"), "exists"),
        ("output-is-a-directory", "retarget", ("retarget", demo, "-o", "{out}", "--quiet"), "directory"),
        ("report-unwritable", "retarget", ("retarget", demo, "-o", "{out}/e.npz", "--report", "/sys/r.json",
                                           "--quiet"), "cannot create"),
        ("kinref-is-input", "retarget", ("retarget", demo, "-o", "{out}/e.npz", "--kinref", demo, "--quiet"),
         "is the input"),
        ("log-is-input", "play", play + ("--log", ep, "--force"), "is the input"),
        ("log-exists", "play", play + ("--log", "{base:execlog}", "--force"), "never replaced"),
        ("report-unwritable", "play", play + ("--log", "{out}/p.npz", "--report", "/sys/r.json"), "cannot create"),
        ("out-exists", "view", ("view", ep, "-o", "{base:rrd}", *view), "exists"),
        ("out-unwritable", "view", ("view", ep, "-o", "/sys/x.rrd", *view), "cannot create"),
    ]
    return [Case("outputs", k, cmd, argv, expect) for k, cmd, argv, expect in c]


# --- running --------------------------------------------------------------------------


class _Tripwires:
    """The work a refused input must never start: the retargeting pipeline, and the calls
    that reach a driver (the twin's dry-run, the robot's play)."""

    def __init__(self) -> None:
        import hardware
        import retarget.pipeline

        self.calls: list[str] = []
        self._undo: list[tuple[Any, str, Any]] = []
        for mod, name in ((retarget.pipeline, "retarget"), (hardware, "dry_run"), (hardware, "play")):
            self._undo.append((mod, name, mod.__dict__.get(name)))
            setattr(mod, name, self._trip(name))

    def _trip(self, name: str) -> Callable[..., Any]:
        def f(*a: Any, **k: Any) -> Any:
            self.calls.append(name)
            raise RuntimeError(f"tripwire: {name} was called for a bad input")
        return f

    def restore(self) -> None:
        for mod, name, old in self._undo:
            if old is None:
                mod.__dict__.pop(name, None)
            else:
                setattr(mod, name, old)


def _snapshot(root: pathlib.Path) -> dict[str, tuple[int, int]]:
    """Every entry under ``root``: size and modification time (folders: existence only)."""
    out = {}
    for p in root.rglob("*"):
        try:
            st = p.lstat()
        except OSError:
            continue
        out[str(p.relative_to(root))] = (0, 0) if p.is_dir() and not p.is_symlink() else (st.st_size, st.st_mtime_ns)
    return out


def _maxrss() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: kB


class _Timeout(Exception):
    pass


def _alarm(signum: int, frame: Any) -> None:
    raise _Timeout(f"no answer within {CASE_TIMEOUT_S} s")


def run_case(case: Case, d: pathlib.Path, bases: dict[str, pathlib.Path], root: pathlib.Path) -> dict[str, Any]:
    """Run one case in this process: its bad file is ``d/in/bad*`` (made by the caller, one
    per kind, shared by the commands that read it); outputs go to a fresh ``d/out-COMMAND``.
    Returns what happened (see the module docstring)."""
    from spider_deploy.cli import main

    bad = d / "in" / ("bad" + _SUFFIX.get(case.group, ".npz"))
    outdir = d / f"out-{case.command}"
    outdir.mkdir(parents=True)
    subs = {"{bad}": str(bad), "{out}": str(outdir)}
    subs.update({f"{{base:{k}}}": str(v) for k, v in bases.items()})
    argv = [re.sub(r"\{bad\}|\{out\}|\{base:\w+\}", lambda m: subs[m.group(0)], a) for a in case.argv]
    before = {"case": _snapshot(d), "base": _snapshot(root / "base")}
    err, out = io.StringIO(), io.StringIO()
    wires = _Tripwires()
    rc: int | None = None
    tb = ""
    old_stdin = sys.stdin
    t0 = time.perf_counter()
    signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(CASE_TIMEOUT_S)
    try:
        sys.stdin = io.StringIO(case.stdin or "")
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            rc = main(argv)
    except SystemExit as e:  # argparse
        rc = int(e.code) if isinstance(e.code, int) else 2
    except BaseException as e:  # noqa: BLE001 - a traceback is what the case looks for
        tb = "".join(traceback.format_exception(type(e), e, e.__traceback__))[-3000:]
    finally:
        signal.alarm(0)
        sys.stdin = old_stdin
        wires.restore()
    seconds = time.perf_counter() - t0
    after = {"case": _snapshot(d), "base": _snapshot(root / "base")}
    written = sorted(k for k in set(after["case"]) | set(before["case"])
                     if before["case"].get(k) != after["case"].get(k))
    written += sorted(f"base/{k}" for k in set(after["base"]) | set(before["base"])
                      if before["base"].get(k) != after["base"].get(k))
    return {"id": case.id, "group": case.group, "kind": case.kind, "command": case.command, "expect": case.expect,
            "where": case.where, "argv": argv, "rc": rc, "stderr": err.getvalue()[-2000:],
            "stdout": out.getvalue()[-4000:], "traceback": tb, "written": written, "driver_calls": wires.calls,
            "maxrss": _maxrss(), "seconds": seconds}


_ERROR_LINE = re.compile(r"^[A-Z]\w*Error: ")


#: the criteria of a clean refusal, in the order the table shows them
CRITERIA = ("exit 2", "error names the field", "no traceback", "nothing written", "no driver call", "memory < 1 GB")


def checks(r: dict[str, Any]) -> dict[str, str]:
    """Each criterion of :data:`CRITERIA` -> what was wrong ('' when it holds)."""
    out = dict.fromkeys(CRITERIA, "")
    if r["rc"] != 2:
        out["exit 2"] = f"exit {r['rc']}"
    lines = [ln for ln in r["stderr"].splitlines() if ln.strip()]
    if r["where"] == "stderr":
        errors = [ln for ln in lines if _ERROR_LINE.match(ln) or ": error: " in ln or "not confirmed" in ln]
        if len(errors) != 1:
            out["error names the field"] = f"{len(errors)} error lines"
        elif r["expect"] not in errors[0]:
            out["error names the field"] = f"the error does not name {r['expect']!r}: {errors[0][:200]}"
    elif r["expect"] not in r["stdout"]:
        out["error names the field"] = f"the report does not name {r['expect']!r}"
    if r["traceback"] or "Traceback" in r["stderr"]:
        out["no traceback"] = "traceback: " + (r["traceback"].strip().splitlines() or ["printed"])[-1]
    allowed = {"out-dry-run/r.json"} if r["where"] == "report" and r["command"] == "dry-run" else set()
    written = [w for w in r["written"] if w not in allowed]  # a refused dry-run reports why, by design
    if written:
        out["nothing written"] = f"wrote {written[:3]}"
    if r["driver_calls"]:
        out["no driver call"] = f"reached {r['driver_calls']}"
    if r["maxrss"] >= MEMORY_LIMIT:
        out["memory < 1 GB"] = f"peak memory {r['maxrss'] / 2**20:.0f} MiB"
    return out


def verdict(r: dict[str, Any]) -> str:
    """'' when the case was refused cleanly, else what was wrong."""
    return "; ".join(v for v in checks(r).values() if v)


def run_cases(root: pathlib.Path, *, only: str | None = None,
              progress: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Build the good files under ``root``, run every case (``only``: ids containing it)."""
    import functools
    import logging

    import spider_deploy.cli

    logging.disable(logging.CRITICAL)
    # one parser for every case (building it costs 20 ms; parse_args does not change it)
    spider_deploy.cli.build_parser = functools.lru_cache(maxsize=1)(spider_deploy.cli.build_parser)
    bases = build_bases(root)
    bases["killed"] = bases["parts"].with_name(bases["parts"].name[: -len(".parts")])
    rrd = root / "base" / "existing.rrd"
    rrd.write_bytes(b"a recording")
    bases["rrd"] = rrd
    results = []
    made: dict[tuple[str, str], pathlib.Path] = {}
    for case, maker, base in generate():
        if only and only not in case.id:
            continue
        d = made.get((case.group, case.kind))
        if d is None:
            d = made[(case.group, case.kind)] = root / f"m{len(made):03d}"
            (d / "in").mkdir(parents=True)
            if maker is not None:
                maker(bases[base], d / "in" / ("bad" + _SUFFIX.get(case.group, ".npz")))
        r = run_case(case, d, bases, root)
        r["verdict"] = verdict(r)
        results.append(r)
        if progress is not None:
            progress(r)
    return results


def main(argv: list[str] | None = None) -> int:
    import argparse
    import tempfile

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", type=pathlib.Path, help="write every result as one JSON line")
    p.add_argument("--only", help="run the cases whose id holds this text")
    p.add_argument("--keep", type=pathlib.Path, help="work in this folder (kept) instead of a temporary one")
    p.add_argument("--address-space-gb", type=float,
                   help="cap the process's address space (RLIMIT_AS): code that allocates without bounds then "
                   "fails its case with a MemoryError instead of being killed with every case after it")
    a = p.parse_args(argv)
    if a.address_space_gb:
        cap = int(a.address_space_gb * 1024**3)
        resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
    with tempfile.TemporaryDirectory(prefix="spider-robust-") as tmp:
        root = a.keep or pathlib.Path(tmp)
        res = run_cases(root, only=a.only)
    if a.json:
        a.json.write_text("".join(json.dumps(r) + "\n" for r in res))
    bad = [r for r in res if r["verdict"]]
    for r in bad:
        print(f"NOT CLEAN {r['id']}: {r['verdict']}")
    print(f"{len(res)} cases, {len(res) - len(bad)} refused cleanly, peak memory "
          f"{max(r['maxrss'] for r in res) / 2**20:.0f} MiB")
    return 0 if not bad else 1


if __name__ == "__main__":
    sys.exit(main())
