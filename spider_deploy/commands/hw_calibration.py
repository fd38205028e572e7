"""The calibration file in ``check`` / ``dry-run`` / ``play``: the model it deploys, the table
it plays on, the touch check of the placed object.

``--calibration calib.json`` (the file the episode was retargeted with, or a newer one of
the same set-up):

* the pre-flight checks the episode against the model with the file's hand mount (the
  identity an episode retargeted with it records; its kinematics for the clearance
  checks), and ``dry-run``'s twin mounts the hand so;
* the pre-flight report shows each calibration section with its residuals and age;
* ``dry-run`` / ``play`` check the episode's placement against the file's table frame
  (:func:`spider_deploy.table_frame.check_episode_table`): the table top it was planned on
  against the calibrated plane under the object's start (``--table-tolerance-mm``), and,
  when the episode records the frame it was planned for, the object's start in that frame
  against this one (``--table-shift-tolerance-mm``, ``--table-yaw-tolerance-deg``). Beyond
  a tolerance they refuse (exit 2) before anything moves; otherwise they print where to
  put the object, in table coordinates (x, y, yaw);
* ``--touch-check``: before the playback the index fingertip touches the object's top where
  the plan has it (:mod:`calibration.touch`); a touch off by more than
  ``--touch-tolerance-mm``, or none, refuses the run (exit 2). ``dry-run`` runs it on the
  twin (``--twin-object-shift DX,DY,DZ`` mm places the twin's object that far off, to
  rehearse a refusal); ``play`` on the robot, after the confirmation.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

from spider_deploy.errors import ConfigError, SafetyError

__all__ = ["add_calibration_args", "calibration_of", "check_table", "dry_run_kw", "mount_of", "preflight_kw",
           "print_calibration",
           "touch_check_robot", "touch_check_twin_of"]


def add_calibration_args(p: argparse.ArgumentParser, *, placement: bool = True, twin: bool = False) -> None:
    """The calibration options of ``check`` (``placement=False``), ``dry-run`` (``twin``) and ``play``."""
    g = p.add_argument_group("calibration")
    g.add_argument("--calibration", default=None, metavar="calib.json",
                   help="the robot set-up's calibration file: its hand mount is the deployed model's; its table "
                   "frame checks the episode's placement; its sections and ages are shown")
    if not placement:
        return
    g.add_argument("--table-tolerance-mm", type=float, default=5.0,
                   help="refuse an episode planned on a table top this far from the calibrated one (default 5 mm)")
    g.add_argument("--table-shift-tolerance-mm", type=float, default=20.0,
                   help="refuse an episode planned for a table frame whose object start is this far from this "
                   "frame's (default 20 mm)")
    g.add_argument("--table-yaw-tolerance-deg", type=float, default=3.0, help="the same for its yaw (default 3 deg)")
    g.add_argument("--touch-check", action="store_true",
                   help="touch the placed object's top with the index fingertip before playing; refuse when off")
    g.add_argument("--touch-tolerance-mm", type=float, default=5.0,
                   help="largest distance of the touch from the predicted top (default 5 mm)")
    if twin:
        g.add_argument("--twin-object-shift", default=None, metavar="DX,DY,DZ",
                       help="place the twin's object this far [mm] from the episode's start (rehearse the checks)")


def calibration_of(args: argparse.Namespace, robot_name: str) -> tuple[Any, Any]:
    """The ``--calibration`` file (:class:`~spider_deploy.formats.calibration.Calibration`) and its
    :class:`~spider_deploy.table_frame.CalibrationRef`, read once; (None, None) without it.
    A file of another robot is refused."""
    path = getattr(args, "calibration", None)
    if path is None:
        return None, None
    cached = getattr(args, "_calibration_loaded", None)
    if cached is not None:
        return cached
    from spider_deploy.formats.calibration import load_calibration
    from spider_deploy.table_frame import calibration_ref

    cal = load_calibration(path)
    if cal.robot_name != robot_name:
        raise ConfigError(f"--calibration {path} is for robot {cal.robot_name!r}, not {robot_name!r}")
    out = (cal, calibration_ref(cal, path))
    args._calibration_loaded = out
    return out


def _check_tolerances(args: argparse.Namespace) -> Any:
    from spider_deploy.table_frame import TableTolerance

    for opt, v, hi in (("--table-tolerance-mm", args.table_tolerance_mm, 50.0),
                       ("--table-shift-tolerance-mm", args.table_shift_tolerance_mm, 200.0),
                       ("--table-yaw-tolerance-deg", args.table_yaw_tolerance_deg, 30.0),
                       ("--touch-tolerance-mm", args.touch_tolerance_mm, 50.0)):
        if not (math.isfinite(v) and 0.0 < v <= hi):
            raise ConfigError(f"{opt} {v:g}: outside the safe range (0, {hi:g}]")
    return TableTolerance(height_m=args.table_tolerance_mm * 1e-3, shift_m=args.table_shift_tolerance_mm * 1e-3,
                          yaw_deg=args.table_yaw_tolerance_deg)


def preflight_kw(args: argparse.Namespace, robot_name: str) -> dict[str, Any]:
    """``preflight(...)``'s model arguments for the calibrated mount ({} without one)."""
    _, ref = calibration_of(args, robot_name)
    if ref is None or ref.mount is None:
        return {}
    from spider_deploy.robots.models import load_model, robot_identity

    ident = robot_identity(robot_name, mount=ref.mount)
    return {"expected_identity": (ident["name"], ident["sha256"]), "fk_model": load_model(robot_name, mount=ref.mount)}


def mount_of(args: argparse.Namespace, robot_name: str) -> Any:
    """The calibrated hand mount (None: the spec's)."""
    _, ref = calibration_of(args, robot_name)
    return None if ref is None else ref.mount


def print_calibration(args: argparse.Namespace, robot_name: str) -> None:
    """The pre-flight report's calibration part: each section, its residuals and age."""
    cal, ref = calibration_of(args, robot_name)
    if cal is None:
        print("calibration: none given (--calibration): the spec's mount, no table check")
        return
    from spider_deploy.formats.calibration import describe_calibration

    print(f"calibration {args.calibration} (sha256 {ref.sha256[:12]}…):")
    print("\n".join("  " + line for line in describe_calibration(cal)))


def check_table(args: argparse.Namespace, episode: Any) -> dict[str, Any] | None:
    """The episode's placement against the calibrated table (printed); raises SafetyError
    (nothing moved) beyond a tolerance. None without a calibration or a table frame."""
    _, ref = calibration_of(args, episode.robot_name)
    if ref is None:
        return None
    tol = _check_tolerances(args)
    if ref.table is None:
        print("table: the calibration has no table frame: the placement is not checked")
        return None
    from spider_deploy.table_frame import check_episode_table

    res = check_episode_table(episode, ref.table, tol)
    print("\n".join(res.lines()))
    if not res.ok:
        raise SafetyError("the episode does not fit the calibrated table; nothing moved: " + "; ".join(res.problems))
    return res.to_dict()


def _touch_config(args: argparse.Namespace) -> Any:
    from calibration.touch import TouchCheckConfig

    return TouchCheckConfig(tolerance_m=args.touch_tolerance_mm * 1e-3)


def _shift(text: str | None) -> Any:
    if text is None:
        return None
    import numpy as np

    try:
        v = np.array([float(x) for x in text.split(",")])
    except ValueError:
        raise ConfigError(f"--twin-object-shift {text!r}: expected DX,DY,DZ in mm") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.abs(v).max() > 500.0:
        raise ConfigError(f"--twin-object-shift {text!r}: expected 3 finite numbers within ±500 mm")
    return v * 1e-3


def _result(res: Any) -> dict[str, Any]:
    print(res.message)
    if not res.ok:
        raise SafetyError(f"{res.message}; nothing was played")
    return res.to_dict()


def touch_check_twin_of(args: argparse.Namespace, episode: Any) -> dict[str, Any] | None:
    """``--touch-check`` of ``dry-run``: on the twin (its object ``--twin-object-shift`` off).
    Raises SafetyError when the touch is off. None when not asked for."""
    if not getattr(args, "touch_check", False):
        return None
    _check_tolerances(args)
    from calibration.touch import touch_check_twin

    return _result(touch_check_twin(episode, mount=mount_of(args, episode.robot_name),
                                    object_shift=_shift(args.twin_object_shift), config=_touch_config(args)))


def touch_check_robot(args: argparse.Namespace, episode: Any, host: str, iface: str, channel: str) -> dict[str, Any] | None:
    """``--touch-check`` of ``play``: the real arm (libfranka) and hand (CAN, holding the
    pointing pose) touch the object's predicted top. Raises SafetyError when the touch is
    off. None when not asked for."""
    if not getattr(args, "touch_check", False):
        return None
    import time

    import numpy as np

    from calibration.probe import ToolKinematics, tool_for
    from calibration.rig import POINTING_HAND_Q
    from calibration.touch import predicted_top, touch_check
    from hardware.allegro.config import AllegroDriverConfig
    from hardware.allegro.driver import AllegroDriver
    from hardware.franka.driver import FrankaArm
    from hardware.franka.libfranka_backend import LibfrankaRobot
    from spider_deploy.clock import WallClock
    from spider_deploy.robots import get_robot_spec

    cfg = _touch_config(args)
    robot = get_robot_spec(episode.robot_name)
    top = predicted_top(episode.object_mesh_vertices, episode.object_mesh_faces, np.asarray(episode.object_pose[0]))
    hand = AllegroDriver(AllegroDriverConfig(interface=iface, channel=channel), WallClock())
    try:
        hand.open()
        hand.start_thread()
        hand.set_target(np.array(POINTING_HAND_Q))
        time.sleep(1.5)
        with FrankaArm(LibfrankaRobot(host, realtime=args.realtime_config)) as arm:
            kin = ToolKinematics(robot, tool_for(robot, cfg.tool), mount=mount_of(args, robot.name),
                                 hand_q=lambda: hand.state().q)
            res = touch_check(arm, kin, top, cfg)
    finally:
        hand.close(raise_fault=False)
    return _result(res)


def dry_run_kw(args: argparse.Namespace, episode: Any) -> dict[str, Any]:
    """``dry_run(...)``'s twin model with the calibrated hand mount ({} without one)."""
    mount = mount_of(args, episode.robot_name)
    if mount is None:
        return {}
    from hardware.session import episode_twin_model

    return {"model": episode_twin_model(episode, mount=mount)}
