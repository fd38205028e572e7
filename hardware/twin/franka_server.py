"""The twin's Franka: pylibfranka's ``Robot`` calls answered by the MuJoCo twin.

:class:`TwinFrankaServer` implements the calls the driver makes on ``pylibfranka.Robot``
(``read_once``, ``start_joint_position_control``, ``set_collision_behavior``,
``set_joint_impedance``, ``automatic_error_recovery``, ``stop``) and the returned
:class:`TwinActiveControl` implements ``readOnce``/``writeOnce``. Inside the twin it is the
robot's controller:

* **joint impedance** (``ControllerMode.JointImpedance``): each 1 ms step applies
  ``τ = K (q_c − q) + D (q̇_c − q̇) + M(q) q̈_c + c(q, q̇) + g(q)`` (the commanded
  acceleration through the arm's mass matrix, Coriolis and gravity of the whole robot tree,
  i.e. a correctly configured end-effector load), clipped to the spec's joint torque limits.
  ``K``/``D`` default to the robot's own (:class:`~hardware.twin.twin.TwinDynamics`:
  Franka's default joint impedance, 3000…2000 N·m/rad); ``set_joint_impedance`` changes
  them. ``TwinDynamics.inertia_feedforward = False`` drops ``M q̈_c``. ``q_c`` is the
  commanded pose; when no motion runs it holds the pose where the last motion ended.

  No torque-rate clip: the 1000 N·m/s torque rate of the robot's limits (HARDWARE.md) is a
  limit on *commanded* signals, like the position/velocity/acceleration/jerk limits in the
  same list: it applies to the torques a user's torque controller sends (libfranka's rate
  limiter, ``controller_torque_discontinuity``), not to the robot's internal impedance loop,
  whose drives close their current loops far faster than 1 kHz. Emulating it on the internal
  loop was unfaithful and unstable: at 3000 N·m/rad one cycle's 1 N·m step answers only
  0.33 mrad of error, and the lagging torque fed a limit cycle on joint 1 (it reached
  −2.2 rad/s in a dry-run). Without it the explicit 1 kHz stiffness is stable with margin: with the models'
  armature the stiffest mode has ω·dt ≈ 0.14 (Panda) / 0.16 (FR3), far below the
  explicit-spring bound of 2, and ``−D q̇`` is integrated implicitly (joint damping).
* **the robot's own checks** on every command, by backward differences at 1 ms
  (:class:`~hardware.franka.limits.JointMotionChecker`): start pose, position, velocity,
  acceleration (``velocity_discontinuity``), jerk (``acceleration_discontinuity``); on the
  measured motion: joint position and velocity limits. Order within a cycle: the command
  for the cycle first, then the measured state, then the control step. A stiff arm that
  tracks a stream running into a limit reaches it together with the command (the measured
  state of a cycle already shows the motion the next command asks for); in this order a
  stream that leaves the limits is refused with the command's flag, as the robot validates
  a command before it executes it.
* **communication**: a cycle without a new command is missed (an injected stall of the
  host, ``stall_cycles``, is that many missed cycles; a lost network, ``network_lost``, loses
  every command and a read gives up after :data:`NETWORK_TIMEOUT_CYCLES` with a
  ``"network"`` error, as libfranka's receive does); the robot extrapolates the
  command at constant acceleration (FCI's model for lost packets) and aborts after 20
  consecutive misses
  (``communication_constraints_violation``).
* **collision reflex**: the estimated external torque (low-pass filtered, 5 ms) above
  ``upper_torque_thresholds`` → ``joint_reflex``; the external wrench at the flange above
  ``upper_force_thresholds`` → ``cartesian_reflex``.

Like the robot, a violation aborts the motion (the arm holds where it is, robot mode
``kReflex``) and the next ``readOnce``/``writeOnce`` raises
:class:`~hardware.franka.types.FrankaError` (kind ``"control"``) with the flags;
``automatic_error_recovery()`` clears them.

Timing: every ``readOnce`` (and ``Robot.read_once``) is one 1 ms robot cycle. In lockstep
it steps the twin once and returns at once; in real-time mode it first waits for the next
1 ms boundary of the wall clock, and cycles the host was late for (its response time
beyond one period) are stepped as missed.
"""

from __future__ import annotations

import numpy as np

from hardware.franka.limits import CHECK_FLAGS, JointMotionChecker
from hardware.franka.types import (
    ControllerMode,
    Duration,
    Errors,
    FrankaError,
    JointPositions,
    RobotMode,
    RobotState,
)
from hardware.twin.twin import Twin
from spider_deploy.trajectory import WRENCH_ESTIMATE_FILTER_S

__all__ = ["MISSED_CYCLES_LIMIT", "NETWORK_TIMEOUT_CYCLES", "START_POSE_TOLERANCE", "TwinActiveControl", "TwinFrankaServer"]

MISSED_CYCLES_LIMIT = 20  # consecutive missed cycles → communication_constraints_violation
NETWORK_TIMEOUT_CYCLES = 100  # a read without the robot's state gives up (network error) after this many cycles
START_POSE_TOLERANCE = 1e-6  # [rad] first command vs. commanded pose q_c
EXT_TORQUE_FILTER_S = WRENCH_ESTIMATE_FILTER_S  # [s] time constant of the external torque / wrench estimate

DEFAULT_TORQUE_THRESHOLDS = (20.0, 20.0, 18.0, 18.0, 16.0, 14.0, 12.0)  # [N·m] libfranka example
DEFAULT_FORCE_THRESHOLDS = (20.0, 20.0, 20.0, 25.0, 25.0, 25.0)  # [N, N·m] libfranka example


class TwinFrankaServer:
    """A Franka arm served by the twin, with pylibfranka's ``Robot`` methods.

    Args:
        twin: the simulation; the server attaches itself as a device.
        flange_site: site whose Jacobian maps the external torque to the end-effector
            wrench (``O_F_ext_hat_K``), or None to skip the Cartesian estimate.
    """

    def __init__(self, twin: Twin, flange_site: str | None = "flange") -> None:
        import mujoco

        self._mj = mujoco
        self.twin = twin
        arm = twin.robot.arm
        assert arm is not None  # Twin guarantees an arm
        self.arm = arm
        lim = arm.as_arrays()
        self._torque_max = lim["torque"]
        self._lower, self._upper = lim["lower"], lim["upper"]
        self.K = np.asarray(twin.dynamics.impedance_stiffness, dtype=float).copy()
        self.D = np.asarray(twin.dynamics.impedance_damping, dtype=float).copy()
        self.checker = JointMotionChecker(arm, dt=twin.dt)
        self.lower_torque = np.array(DEFAULT_TORQUE_THRESHOLDS)
        self.upper_torque = np.array(DEFAULT_TORQUE_THRESHOLDS)
        self.lower_force = np.array(DEFAULT_FORCE_THRESHOLDS)
        self.upper_force = np.array(DEFAULT_FORCE_THRESHOLDS)
        self._site = -1
        if flange_site is not None:
            self._site = mujoco.mj_name2id(twin.model, mujoco.mjtObj.mjOBJ_SITE, flange_site)
        self._jacp = np.zeros((3, twin.model.nv))
        self._jacr = np.zeros((3, twin.model.nv))
        self._Mfull = np.zeros((twin.model.nv, twin.model.nv))
        self._ix = np.ix_(twin.arm_dadr, twin.arm_dadr)
        self.inertia_feedforward = bool(getattr(twin.dynamics, "inertia_feedforward", True))
        # commanded motion
        self.q_c = twin.arm_q()
        self.dq_c = np.zeros(7)
        self.ddq_c = np.zeros(7)
        # the robot is already holding its pose: start from the gravity-compensating torque
        self._tau = twin.data.qfrc_bias[twin.arm_dadr].copy()
        self._tau_ext = np.zeros(7)
        self._f_ext = np.zeros(6)
        self._alpha = twin.dt / (EXT_TORQUE_FILTER_S + twin.dt)
        self.errors = Errors()
        self.last_motion_errors = Errors()
        self.mode = RobotMode.kIdle
        self.control: TwinActiveControl | None = None
        self.cycles = 0
        self.missed_total = 0
        self._t_base: float | None = None  # real-time pacing origin
        self._t_return: float | None = None  # when the last read returned (real time)
        self.realtime_lag_s = 0.0  # total slip of the twin behind the wall clock [s]
        # Fault injection: the next n commands are lost on the "network"; the network lost
        # for good (no command arrives, no state returns: a read times out after
        # NETWORK_TIMEOUT_CYCLES); the host stalls for n cycles before its next read.
        self.drop_commands = 0
        self.network_lost = False
        self.stall_cycles = 0
        twin.add_device(self)

    # --- pylibfranka Robot API ---------------------------------------------------------

    def read_once(self) -> RobotState:
        """Wait for the next robot cycle (1 ms) and return the state."""
        self._cycle(commanded=self.control is None)
        return self._state()

    def start_joint_position_control(self, mode: ControllerMode = ControllerMode.JointImpedance) -> TwinActiveControl:
        """Start an external joint-position motion; returns the active control."""
        if not isinstance(mode, ControllerMode):
            raise FrankaError(f"start_joint_position_control: mode {mode!r} is not a ControllerMode",
                              kind="invalid_operation")
        if self.control is not None and self.control.active:
            raise FrankaError("start_joint_position_control: a motion is already running",
                              kind="invalid_operation")
        if self.errors:
            raise FrankaError(f"cannot start a motion while the robot is in error {self.errors}; "
                              "call automatic_error_recovery()", self.errors, kind="command")
        self.q_c = self.twin.arm_q() if self.mode == RobotMode.kIdle and self.control is None and self.cycles == 0 else self.q_c
        self.dq_c[:] = 0.0
        self.ddq_c[:] = 0.0
        self.checker.reset(self.q_c)
        self.mode = RobotMode.kMove
        self.control = TwinActiveControl(self, mode)
        return self.control

    def set_collision_behavior(self, lower_torque_thresholds, upper_torque_thresholds,
                               lower_force_thresholds, upper_force_thresholds) -> None:
        """Contact (lower) and collision-reflex (upper) thresholds [N·m] (7,), [N, N·m] (6,)."""
        self._idle_only("set_collision_behavior")
        vals = [np.asarray(v, dtype=float) for v in (lower_torque_thresholds, upper_torque_thresholds,
                                                     lower_force_thresholds, upper_force_thresholds)]
        for v, n, what in zip(vals, (7, 7, 6, 6), ("lower_torque", "upper_torque", "lower_force", "upper_force"), strict=True):
            if v.shape != (n,) or not np.all(v > 0):
                raise FrankaError(f"set_collision_behavior: {what}_thresholds must be {n} positive values, got {v}",
                                  kind="command")
        self.lower_torque, self.upper_torque, self.lower_force, self.upper_force = vals

    def set_joint_impedance(self, K_theta) -> None:
        """Joint stiffness of the internal controller [N·m/rad] (7,)."""
        self._idle_only("set_joint_impedance")
        k = np.asarray(K_theta, dtype=float)
        if k.shape != (7,) or not np.all(k >= 0):
            raise FrankaError(f"set_joint_impedance: K_theta must be 7 values >= 0, got {k}", kind="command")
        self.K = k.copy()
        # damping follows the stiffness as in Franka's controller: D ∝ sqrt(K)
        ref_k = np.asarray(self.twin.dynamics.impedance_stiffness)
        ref_d = np.asarray(self.twin.dynamics.impedance_damping)
        self.D = ref_d * np.sqrt(np.divide(k, ref_k, out=np.ones(7), where=ref_k > 0))
        self.twin.set_impedance_damping(self.D)

    def automatic_error_recovery(self) -> None:
        """Clear the robot's errors (the motion stays aborted)."""
        self.errors = Errors()
        self.mode = RobotMode.kIdle
        self.q_c = self.twin.arm_q()
        self.dq_c[:] = 0.0
        self.ddq_c[:] = 0.0

    def stop(self) -> None:
        """Stop any running motion; the arm holds its commanded pose."""
        if self.control is not None:
            self.control.active = False
        self.dq_c[:] = 0.0
        self.ddq_c[:] = 0.0
        if self.mode == RobotMode.kMove:
            self.mode = RobotMode.kIdle

    # --- twin device -------------------------------------------------------------------

    def pre_step(self, twin: Twin) -> None:
        d = twin.data
        q = d.qpos[twin.arm_qadr]
        dq = d.qvel[twin.arm_dadr]
        bias = d.qfrc_bias[twin.arm_dadr]
        # net motor torque, limited in size as the robot's drives are (no rate clip: see the
        # module docstring)
        tau = self.K * (self.q_c - q) + self.D * (self.dq_c - dq) + bias
        if self.inertia_feedforward:
            # the commanded acceleration through the arm's mass matrix (armature included):
            # the robot's controller tracks a joint trajectory within ~1e-3 rad, which
            # stiffness and damping alone lag by about M q̈_c / K
            self._mj.mj_fullM(twin.model, d, self._Mfull)
            tau += self._Mfull[self._ix] @ self.ddq_c
        np.clip(tau, -self._torque_max, self._torque_max, out=tau)
        self._tau[:] = tau
        # -D q̇ is integrated implicitly through the joints' damping (Twin.set_impedance_damping),
        # so the explicit part adds back D q̇ at the current velocity
        d.qfrc_applied[twin.arm_dadr] += tau + self.D * dq

    def post_step(self, twin: Twin) -> None:
        a = self._alpha
        self._tau_ext += a * (twin.external_arm_torque() - self._tau_ext)
        if self._site >= 0:
            self._mj.mj_jacSite(twin.model, twin.data, self._jacp, self._jacr, self._site)
            J = np.vstack((self._jacp[:, twin.arm_dadr], self._jacr[:, twin.arm_dadr]))
            # least-squares wrench F with J^T F = tau_ext
            f = np.linalg.lstsq(J.T, self._tau_ext, rcond=None)[0]
            self._f_ext += a * (f - self._f_ext)

    # --- internals ---------------------------------------------------------------------

    def _idle_only(self, what: str) -> None:
        if self.control is not None and self.control.active:
            raise FrankaError(f"{what}: not allowed while a motion is running", kind="invalid_operation")

    def _cycle(self, commanded: bool) -> None:
        """One robot cycle (and, in real time, the cycles the host was late for).

        Real time: the host's response time is the wall time from the previous return of
        a read to this call; every full period beyond the first is a cycle the robot ran
        without a command (extrapolated, counted as missed). The twin's own physics time
        is not charged to the host (the robot computes on its own hardware); if the
        physics cannot keep up, the schedule slips: the twin runs slower than real time
        (never faster), and :attr:`realtime_lag_s` sums the slip.
        """
        twin = self.twin
        wall = twin.wall
        late = 0
        t_base = 0.0
        if wall is not None:
            now = wall.now()
            if self._t_return is not None:
                late = int((now - self._t_return) / twin.dt)  # host response > 1 period
            if self._t_base is None:
                self._t_base = now - twin.time
            t_base = self._t_base
        late += self.stall_cycles  # an injected stall: the host was that many cycles late
        self.stall_cycles = 0
        for _ in range(late):
            self._advance(commanded=False)
        self._advance(commanded=commanded)
        if wall is not None:
            # the robot computes during the cycle and sends the state at its boundary:
            # physics first, then wait for the boundary (a steady period for the host)
            target = t_base + twin.time
            now = wall.now()
            if now < target:
                wall.sleep_until(target)
            else:  # the twin itself is behind: the schedule slips (no burst of fast cycles)
                self.realtime_lag_s += now - target
                self._t_base = t_base + (now - target)
            self._t_return = wall.now()

    def _advance(self, commanded: bool) -> None:
        ctrl = self.control
        if ctrl is not None and ctrl.active:
            if commanded:
                ctrl.missed_streak = 0
            else:
                ctrl.missed_streak += 1
                self.missed_total += 1
                # extrapolate the command at constant acceleration, as FCI does
                dt = self.twin.dt
                self._accept(self.q_c + (self.dq_c + self.ddq_c * dt) * dt, extrapolated=True)
                if ctrl.missed_streak >= MISSED_CYCLES_LIMIT and not self.errors:
                    self._abort("communication_constraints_violation",
                                f"{ctrl.missed_streak} consecutive cycles without a command")
            ctrl.history = (ctrl.history << 1 | (1 if commanded else 0)) & ((1 << 100) - 1)
        # the cycle's command is checked (above, or in writeOnce) before the measured state
        self._robot_checks()
        self.twin.step()
        self.cycles += 1

    def _robot_checks(self) -> None:
        if self.errors:
            return
        twin = self.twin
        q, dq = twin.data.qpos[twin.arm_qadr], twin.data.qvel[twin.arm_dadr]
        if (q < self._lower).any() or (q > self._upper).any():
            i = int(np.argmax(np.maximum(self._lower - q, q - self._upper)))
            self._abort("joint_position_limits_violation",
                        f"joint {self.arm.joint_names[i]} at {q[i]:.4f} rad outside "
                        f"[{self._lower[i]}, {self._upper[i]}]")
            return
        vmax = self.arm.velocity_limits(q) if self.arm.position_dependent_velocity else self.checker.vel
        if (np.abs(dq) > vmax).any():
            i = int(np.argmax(np.abs(dq) - vmax))
            self._abort("joint_velocity_violation",
                        f"joint {self.arm.joint_names[i]} velocity {dq[i]:.4f} rad/s exceeds {vmax[i]:.4f}")
            return
        if self.mode != RobotMode.kMove:
            return
        over = np.abs(self._tau_ext) > self.upper_torque
        if over.any():
            i = int(np.argmax(np.abs(self._tau_ext) / self.upper_torque))
            self._abort("joint_reflex", f"joint {self.arm.joint_names[i]} external torque "
                        f"{self._tau_ext[i]:.2f} N·m exceeds {self.upper_torque[i]:.2f} N·m")
            return
        if self._site >= 0:
            overf = np.abs(self._f_ext) > self.upper_force
            if overf.any():
                i = int(np.argmax(np.abs(self._f_ext) / self.upper_force))
                axis = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")[i]
                self._abort("cartesian_reflex", f"external wrench {axis} {self._f_ext[i]:.2f} "
                            f"exceeds {self.upper_force[i]:.2f}")

    def _abort(self, flag: str, detail: str) -> None:
        """The robot aborts the motion: flag the error, hold where the arm is."""
        self.errors.set(flag)
        self.last_motion_errors = self.errors.copy()
        self.error_detail = detail
        self.mode = RobotMode.kReflex
        self.q_c = self.twin.arm_q()
        self.dq_c[:] = 0.0
        self.ddq_c[:] = 0.0
        if self.control is not None:
            self.control.active = False
            self.control.aborted = True

    def _accept(self, q: np.ndarray, extrapolated: bool = False) -> None:
        """The controller takes ``q`` as the next commanded pose, after the robot's checks."""
        dt = self.twin.dt
        flags = self.checker.check(q)
        if flags:
            names = sorted({CHECK_FLAGS[b][0] for b in CHECK_FLAGS if flags & b})
            detail = self.checker.describe(flags) + (" (extrapolated command)" if extrapolated else "")
            for n in names[:-1]:
                self.errors.set(n)
            self._abort(names[-1], detail)
            return
        dq = (q - self.q_c) / dt
        self.ddq_c[:] = (dq - self.dq_c) / dt
        self.dq_c[:] = dq
        self.q_c = np.array(q, dtype=float)

    def _state(self) -> RobotState:
        twin = self.twin
        d = twin.data
        T = np.eye(4)
        if self._site >= 0:
            T[:3, :3] = d.site_xmat[self._site].reshape(3, 3)
            T[:3, 3] = d.site_xpos[self._site]
        ctrl = self.control
        rate = 1.0
        if ctrl is not None and ctrl.cycles_seen:
            n = min(ctrl.cycles_seen, 100)
            rate = bin(ctrl.history & ((1 << n) - 1)).count("1") / n
        tau_J = self._tau.copy()
        return RobotState(
            q=d.qpos[twin.arm_qadr].copy(),
            dq=d.qvel[twin.arm_dadr].copy(),
            q_d=self.q_c.copy(),
            dq_d=self.dq_c.copy(),
            ddq_d=self.ddq_c.copy(),
            tau_J=tau_J,
            tau_J_d=self._tau.copy(),
            tau_ext_hat_filtered=self._tau_ext.copy(),
            O_F_ext_hat_K=self._f_ext.copy(),
            O_T_EE=T.flatten(order="F"),
            joint_contact=(np.abs(self._tau_ext) > self.lower_torque).astype(float),
            joint_collision=(np.abs(self._tau_ext) > self.upper_torque).astype(float),
            current_errors=self.errors.copy(),
            last_motion_errors=self.last_motion_errors.copy(),
            control_command_success_rate=rate,
            robot_mode=self.mode,
            time=Duration(self.cycles),
        )


class TwinActiveControl:
    """The running joint-position motion: pylibfranka's ``ActiveControl`` on the twin."""

    def __init__(self, server: TwinFrankaServer, mode: ControllerMode) -> None:
        self.server = server
        self.mode = mode
        self.active = True
        self.aborted = False
        self.finished = False
        self.missed_streak = 0
        self.history = 0  # bit per cycle, 1 = command received (newest in bit 0)
        self.cycles_seen = 0
        self._first = True
        self._written = False
        self._first_read = True

    def _raise_if_aborted(self) -> None:
        s = self.server
        if self.aborted:
            detail = getattr(s, "error_detail", "")
            raise FrankaError(f"Motion aborted by reflex! {s.last_motion_errors} {detail}".rstrip(),
                              s.last_motion_errors, kind="control")
        if self.finished or not self.active:
            raise FrankaError("the motion has finished; start a new control", kind="invalid_operation")

    def readOnce(self) -> tuple[RobotState, Duration]:
        """Wait for the next cycle; return (state, time since the last read)."""
        self._raise_if_aborted()
        s = self.server
        if self._first_read:
            # the first read returns the state at start (no cycle elapses)
            self._first_read = False
            return s._state(), Duration(0)
        if s.network_lost:  # no state arrives: the robot runs on, the host's receive times out
            for _ in range(NETWORK_TIMEOUT_CYCLES):
                s._advance(commanded=False)
            raise FrankaError(f"libfranka: UDP receive: Timeout (no robot state for {NETWORK_TIMEOUT_CYCLES} ms: "
                              "network lost)", kind="network")
        before = s.cycles
        s._cycle(commanded=self._written)
        self._written = False
        self.cycles_seen += s.cycles - before
        self._raise_if_aborted()
        return s._state(), Duration(s.cycles - before)

    def writeOnce(self, command: JointPositions) -> None:
        """Send the command for this cycle. Set ``command.motion_finished`` on the last one."""
        self._raise_if_aborted()
        s = self.server
        q = np.asarray(command.q, dtype=float)
        if q.shape != (7,):
            raise FrankaError(f"writeOnce: JointPositions.q must have 7 values, got shape {q.shape}",
                              kind="invalid_operation")
        if s.network_lost:
            return
        if s.drop_commands > 0:  # lost on the network (fault injection)
            s.drop_commands -= 1
            return
        if self._written:
            return  # a second write in one cycle replaces nothing on the robot: ignored
        self._written = True
        if self._first:
            self._first = False
            err = np.abs(q - s.q_c)
            if not np.all(err <= START_POSE_TOLERANCE):
                i = int(np.argmax(err))
                s._abort("joint_position_motion_generator_start_pose_invalid",
                         f"first command joint {s.arm.joint_names[i]} {q[i]:.6f} rad differs from "
                         f"commanded pose {s.q_c[i]:.6f} rad by {err[i]:.2e} > {START_POSE_TOLERANCE}")
                return
        s._accept(q)
        if command.motion_finished and self.active:
            # The robot holds the last pose: that implied step must be within limits too.
            s._accept(s.q_c.copy())
            if s.errors:
                return
            self.active = False
            self.finished = True
            s.dq_c[:] = 0.0
            s.ddq_c[:] = 0.0
            s.mode = RobotMode.kIdle
