"""The twin as the robot a calibration measures: arm server and Allegro firmware in lockstep.

:class:`TwinRig` builds the MuJoCo twin (robot, table, an object out of the way), serves
the arm through :class:`~hardware.twin.franka_server.TwinFrankaServer` (opened with the
real :class:`~hardware.franka.driver.FrankaArm`) and the hand through the emulated firmware
on a fresh python-can virtual channel with the real
:class:`~hardware.allegro.driver.AllegroDriver`. Everything runs on the twin's clock: every
arm cycle steps the twin by 1 ms and :meth:`TwinRig.spin` (pass it as ``on_cycle``) lets the
hand driver handle that millisecond's frames. Used by the interactive calibrations'
``--twin`` mode and their tests; ``firmware`` plants what a calibration should find (e.g.
encoder offsets, :attr:`~hardware.twin.allegro_firmware.FirmwareConfig.encoder_offset_rad`).

A context manager: closing stops the hand (zero torque, servo off) and shuts the bus down.

:class:`HandFixture` is the plate an operator presses the fingers onto for the joint-offset
calibration: a stiff spring-damper pulling the twin's hand joints to a reference pose
(with an optional seating error per placement) while engaged.

:class:`ScriptedOperator` plays the operator of an interactive table registration on the
twin: it knows where the marks really are (a frame the test or benchmark chose), looks
at the tool in the twin and types what an operator would (lift, move over the mark aiming
with a given error, touch, record; ``approach`` once the session can predict the mark).
"""

from __future__ import annotations

import itertools
import uuid
from typing import Any

import can
import numpy as np

from hardware.allegro.config import AllegroDriverConfig
from hardware.allegro.driver import AllegroDriver
from hardware.franka.driver import FrankaArm, FrankaArmConfig
from hardware.twin.allegro_firmware import AllegroFirmware, FaultInjection, FirmwareConfig
from hardware.twin.franka_server import TwinFrankaServer
from hardware.twin.hand_plant import MujocoHandPlant
from hardware.twin.twin import Twin, build_twin_model
from spider_deploy.errors import DeviceTimeout
from spider_deploy.formats.twin_dynamics import TwinDynamics
from spider_deploy.robots import get_robot_spec

__all__ = ["POINTING_HAND_Q", "HandFixture", "ScriptedOperator", "TwinRig", "twin_hand_factory"]

#: Allegro pose [rad] (16,) CAN order for touching marks with the index pad: index nearly
#: straight, middle and ring curled, thumb folded in (only the index pad reaches the table).
POINTING_HAND_Q = (0.0, 0.3, 0.3, 0.2, 0.0, 1.2, 1.0, 0.6, 0.0, 1.2, 1.0, 0.6, 0.5, 0.2, 0.4, 0.4)

_AWAY = np.array([0.0, 0.7, 0.03, 1.0, 0.0, 0.0, 0.0])  # the scene's object, out of reach of the marks
_counter = itertools.count()


class TwinRig:
    """The twin with its arm server and hand firmware + driver (see the module docstring).

    Args:
        robot_name: a robot with an arm (``franka_allegro``, ``fr3_allegro``).
        table_height: table top z [m] in the base frame.
        arm_q: initial arm joints [rad] (7,) (default the spec's home).
        hand_q: hand pose [rad] (16,) the driver holds (default the spec's open hand).
        firmware: the emulated hand (planted offsets, friction, torque scale).
        faults: what the emulated hand's traffic suffers (a frame delay is a latency).
        driver: the hand driver's settings (joint offsets to apply, gains); its bus is
            replaced by the rig's virtual channel.
        dynamics: twin dynamics parameters.
        model: the twin's scene (default :func:`~hardware.twin.twin.build_twin_model`).
        mount: the hand's real mount on the twin (a :class:`MountTransform`; default the
            spec's): the scene is then the robot and the table, no object.
    """

    def __init__(self, robot_name: str = "franka_allegro", *, table_height: float = 0.0,
                 arm_q: np.ndarray | None = None, hand_q: np.ndarray | None = None,
                 firmware: FirmwareConfig | None = None, faults: FaultInjection | None = None,
                 driver: AllegroDriverConfig | None = None,
                 dynamics: TwinDynamics | None = None, model: Any = None, mount: Any = None,
                 arm_config: FrankaArmConfig | None = None) -> None:
        self.robot = get_robot_spec(robot_name)
        r = self.robot
        n_arm = len(r.arm_joints)
        if model is None and mount is not None:  # the hand mounted otherwise than the spec says
            from hardware.twin.twin import TWIN_DT
            from spider_deploy.scene import TableSpec, build_scene

            model = build_scene(r.name, None, table=TableSpec(height=table_height), arm_actuation="torque",
                                hand_actuation="torque", timestep=TWIN_DT, mount=mount).spec.compile()
        self.model = model if model is not None else build_twin_model(r.name, table_height=table_height,
                                                                      object_pose=_AWAY)
        has_object = any(self.model.body(i).name == "object" for i in range(self.model.nbody))
        self.twin = Twin(self.model, r, dynamics=dynamics, object_body="object" if has_object else None)
        self.hand_q0 = np.asarray(r.home[n_arm:] if hand_q is None else hand_q, float)
        obj = _AWAY if self.twin.object_body >= 0 else None
        self.twin.set_state(arm_q=np.asarray(r.arm.home if arm_q is None else arm_q, float),  # type: ignore[union-attr]
                            hand_q=self.hand_q0, object_pose=obj)
        self.server = TwinFrankaServer(self.twin, flange_site=r.flange_site)
        self.channel = f"spider-calib-{uuid.uuid4().hex[:8]}-{next(_counter)}"
        self._fw_bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        plant = MujocoHandPlant(self.twin.model, self.twin.data, r.hand.joint_names, accumulate=True)
        self.firmware = AllegroFirmware(self._fw_bus, plant, self.twin.clock, firmware or FirmwareConfig(),
                                        faults or FaultInjection())
        self.twin.add_device(self.firmware)
        cfg = driver or AllegroDriverConfig()
        from spider_deploy.config import replace

        cfg = replace(cfg, interface="virtual", channel=self.channel)
        self.hand = AllegroDriver(cfg, self.twin.clock)
        self.arm = FrankaArm(self.server, arm_config or FrankaArmConfig())
        self._closed = False
        try:
            self._start_hand()
            self.arm.open()
        except BaseException:
            self.close()
            raise

    def _start_hand(self, timeout_s: float = 2.0) -> None:
        h = self.hand
        h.begin()
        for _ in range(int(timeout_s * 1000)):
            self.server.read_once()
            h.spin_once()
            if h.running:
                break
            h.raise_if_fault()
        else:
            raise DeviceTimeout(f"twin hand did not start within {timeout_s} s (driver {h.phase.value})")
        h.set_target(self.hand_q0)

    def spin(self) -> None:
        """The hand driver handles the frames of the cycle that just ran (``on_cycle``)."""
        self.hand.spin_once()

    def hold(self, seconds: float) -> None:
        """Let ``seconds`` of twin time pass, the robot idle (holding)."""
        for _ in range(int(round(seconds * 1000))):
            self.server.read_once()
            self.hand.spin_once()

    def advance(self, seconds: float) -> None:
        """Same as :meth:`hold` (the ``advance`` of the offset calibration)."""
        self.hold(seconds)

    def hand_q(self) -> np.ndarray:
        """The hand joints the driver measures [rad] (16,) (offsets applied)."""
        return self.hand.state().q

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.arm.close()
            self.hand.close(raise_fault=False)
        finally:
            self.twin.remove_device(self.firmware)
            self._fw_bus.shutdown()

    def __enter__(self) -> TwinRig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def twin_hand_factory(dynamics: TwinDynamics | None, driver: AllegroDriverConfig | None = None) -> Any:
    """A ``hand_factory`` for :func:`hardware.dry_run` whose emulated Allegro has the hand servo
    parameters of ``dynamics`` (torque scale, gear friction, latency:
    :func:`hardware.twin.allegro_firmware.firmware_for`): a twin with those parameters
    hidden from whoever reads its logs."""
    from hardware.twin.allegro_firmware import firmware_for

    def factory(twin: Twin) -> tuple[Any, Any, Any]:
        fw_cfg, faults = firmware_for(dynamics)
        channel = f"spider-calib-hand-{uuid.uuid4().hex[:8]}-{next(_counter)}"
        bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        plant = MujocoHandPlant(twin.model, twin.data, twin.hand_joint_names, accumulate=True)
        fw = AllegroFirmware(bus, plant, twin.clock, fw_cfg, faults)
        twin.add_device(fw)
        from spider_deploy.config import replace

        drv = AllegroDriver(replace(driver or AllegroDriverConfig(), interface="virtual", channel=channel), twin.clock)

        def close() -> None:
            try:
                drv.close(raise_fault=False)
            finally:
                twin.remove_device(fw)
                bus.shutdown()

        return drv, fw, close

    return factory


class HandFixture:
    """A fixture holding the twin's hand in ``pose`` [rad] (16,) while engaged (a twin device).

    ``stiffness`` [N·m/rad] and ``damping`` [N·m·s/rad] per joint: 20 and 0.4 hold a finger
    within about a milliradian of the pose against gravity and gear friction (the joint's
    armature keeps this explicit spring stable at 1 kHz). ``seating_sigma_rad``: each
    :meth:`engage` seats the hand with this much random error per joint (how repeatably an
    operator presses it onto the plate).
    """

    def __init__(self, rig: TwinRig, pose: np.ndarray, *, stiffness: float = 20.0, damping: float = 0.4,
                 seating_sigma_rad: float = 0.0, seed: int = 0) -> None:
        self.rig, self.pose = rig, np.asarray(pose, float)
        self.k, self.d, self.sigma = stiffness, damping, seating_sigma_rad
        self.rng = np.random.default_rng(seed)
        self.engaged = False
        self._target = self.pose.copy()
        rig.twin.add_device(self)

    def engage(self, _trial: int = 0) -> None:
        self._target = self.pose + self.sigma * self.rng.standard_normal(self.pose.shape)
        self.engaged = True

    def release(self, _trial: int = 0) -> None:
        self.engaged = False

    def pre_step(self, twin: Twin) -> None:
        if not self.engaged:
            return
        d = twin.data
        q, qd = d.qpos[twin.hand_qadr], d.qvel[twin.hand_dadr]
        d.qfrc_applied[twin.hand_dadr] += self.k * (self._target - q) - self.d * qd

    def post_step(self, twin: Twin) -> None:
        pass


class ScriptedOperator:
    """An operator for :func:`calibration.table.record_marks` on the twin (see the module
    docstring). Call it as ``read_line``; pass :attr:`log`'s ``append`` as ``write``.

    Args:
        rig: the twin.
        tool_site, probe_radius_m: the tool (as :class:`calibration.probe.Tool`).
        marks_base: name → true base-frame position [m] (3,) of each mark.
        aim_sigma_m: the operator's aiming error per horizontal axis [m] (the touch itself is
            made at the table, so z has none).
        approach_from: use ``approach`` from this many recorded marks on (0: never).
        place_tolerance_m: how close to the aim point the operator stops jogging [m].
        seed: of the aiming errors.
    """

    def __init__(self, rig: TwinRig, tool_site: str, probe_radius_m: float, marks_base: dict[str, np.ndarray], *,
                 aim_sigma_m: float = 0.0, approach_from: int = 3, place_tolerance_m: float = 1e-4,
                 max_jog_m: float = 0.09, seed: int = 0, max_commands: int = 400) -> None:
        self.rig, self.site, self.radius = rig, tool_site, probe_radius_m
        self.marks_base = {k: np.asarray(v, float) for k, v in marks_base.items()}
        self.rng = np.random.default_rng(seed)
        self.sigma, self.approach_from, self.tol, self.max_jog = aim_sigma_m, approach_from, place_tolerance_m, max_jog_m
        self.max_commands = max_commands
        self.aim: dict[str, np.ndarray] = {}
        self.approached: set[str] = set()
        self.lines: list[str] = []
        self.log: list[str] = []

    def tool(self) -> np.ndarray:
        """Where the tool's touching point really is (the twin's truth) [m]."""
        return self.rig.twin.site_pos(self.site) - np.array([0.0, 0.0, self.radius])

    def __call__(self, prompt: str) -> str:
        last = self.log[-1] if self.log else ""
        if last.startswith("refused"):
            raise RuntimeError(f"the session refused the operator's {self.lines[-1]!r}: {last}")
        if len(self.lines) >= self.max_commands:
            raise RuntimeError(f"the operator gave up after {len(self.lines)} commands")
        line = self._next(prompt)
        self.lines.append(line)
        return line

    def _next(self, prompt: str) -> str:
        if prompt.startswith("all marks recorded"):
            return "done"
        name = prompt.split()[1]
        if name not in self.aim:
            b = self.marks_base[name].copy()
            b[:2] += self.sigma * self.rng.standard_normal(2)
            self.aim[name] = b
        aim = self.aim[name]
        here = self.tool()
        if self.approach_from and len(self.aim) > self.approach_from and name not in self.approached:
            self.approached.add(name)
            return "approach 10"
        if np.linalg.norm((aim - here)[:2]) > self.tol:
            if here[2] < aim[2] + 0.008:
                return "z+ 10"  # lift before moving across
            d = aim + [0.0, 0.0, 0.01] - here
            d = d * min(1.0, self.max_jog / float(np.linalg.norm(d))) * 1e3
            return f"move {d[0]:.3f} {d[1]:.3f} {d[2]:.3f}"
        if here[2] - aim[2] > self.tol / 2:
            return f"move 0 0 {-(here[2] - aim[2]) * 1e3:.3f}"
        return "record"
