"""Stand-ins for the streaming tests (no tests here).

* :func:`standin_model`: a Panda-like arm (Franka's published kinematic offsets and link
  masses) + a 16-joint Allegro-like hand with the spec's joint and site names + table +
  a box object, 1 kHz, arm torque-driven. Used until ``spider_deploy.robots.models`` /
  ``spider_deploy.scene`` can build the real scene, and to keep tests fast.
* :class:`StandinHand`: the streamer's hand port (``set_target``/``spin_once``/``state``/
  ``hold``/``release``/``fault``/``stats``) driving the twin's hand joints with the Allegro
  host position loop's gains, at 333 Hz. Used where the CAN driver is not under test.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from spider_deploy.robots import get_robot_spec

# Franka modified-DH offsets (a_{i-1}, d_i, alpha_{i-1}) and link masses [kg].
_DH = [(0.0, 0.333, 0.0), (0.0, 0.0, -math.pi / 2), (0.0, 0.316, math.pi / 2),
       (0.0825, 0.0, math.pi / 2), (-0.0825, 0.384, -math.pi / 2), (0.0, 0.0, math.pi / 2),
       (0.088, 0.0, math.pi / 2)]
_MASS = [4.97, 0.65, 3.23, 3.59, 1.23, 1.67, 0.74]


def _quat_x(a: float) -> str:
    return f"{math.cos(a / 2):.9f} {math.sin(a / 2):.9f} 0 0"


def standin_xml(robot_name: str = "franka_allegro", table_height: float = 0.0,
                object_pos=(0.55, 0.0, 0.03), object_half=(0.025, 0.025, 0.03),
                base_pos=(0.0, 0.0, 0.0)) -> str:
    spec = get_robot_spec(robot_name)
    arm = spec.arm
    lim = {j.name: j for j in spec.joints}
    body = []
    closers = []
    for i, ((a, d, alpha), m) in enumerate(zip(_DH, _MASS, strict=True)):
        pos = (a, -math.sin(alpha) * d, math.cos(alpha) * d)
        jn = arm.joints[i]
        r = 0.06 if i < 4 else 0.045
        body.append(
            f'<body name="link{i + 1}" pos="{pos[0]:.6f} {pos[1]:.6f} {pos[2]:.6f}" quat="{_quat_x(alpha)}">'
            f'<inertial pos="0 0 0" mass="{m}" diaginertia="{0.02 * m / 3:.5f} {0.02 * m / 3:.5f} {0.01 * m / 3:.5f}"/>'
            f'<joint name="{jn.name}" axis="0 0 1" range="{jn.lower} {jn.upper}" armature="0.1" damping="0.5"/>'
            f'<geom type="sphere" size="{r}" contype="2" conaffinity="1" rgba=".9 .9 .9 1"/>')
        closers.append("</body>")
    # flange 0.107 m along link7 z; hand base at the mount transform
    mp, mq = spec.mount.pos, spec.mount.quat
    body.append('<site name="flange" pos="0 0 0.107"/>')
    body.append(f'<body name="hand_base" pos="{mp[0]} {mp[1]} {mp[2] + 0.107}" quat="{mq[0]} {mq[1]} {mq[2]} {mq[3]}">'
                '<inertial pos="0 0 0.05" mass="0.6" diaginertia="0.002 0.002 0.001"/>'
                '<geom type="box" size="0.02 0.05 0.05" pos="0 0 0.05" contype="2" conaffinity="1"/>'
                '<site name="palm" pos="0.03 0 0.05"/>')
    finger_y = {"index": 0.045, "middle": 0.0, "ring": -0.045}
    for f in ("index", "middle", "ring", "thumb"):
        names = [f"{f}_j{k}" for k in range(4)]
        if f == "thumb":
            body.append('<body name="thumb_base" pos="0.03 0.03 0.02" quat="0.7071 0 0.7071 0">')
        else:
            body.append(f'<body name="{f}_base" pos="0 {finger_y[f]} 0.1">')
        axes = ["1 0 0", "0 1 0", "0 1 0", "0 1 0"]
        lengths = [0.016, 0.054, 0.038, 0.027]
        for k, (n, ax, ln) in enumerate(zip(names, axes, lengths, strict=True)):
            j = lim[n]
            body.append(f'<body name="{n}_link" pos="0 0 {0.0 if k == 0 else lengths[k - 1]}">'
                        f'<inertial pos="0 0 {ln / 2}" mass="0.02" diaginertia="1e-5 1e-5 4e-6"/>'
                        f'<joint name="{n}" axis="{ax}" range="{j.lower} {j.upper}" armature="0.004" damping="0.02"/>'
                        f'<geom type="capsule" fromto="0 0 0 0 0 {ln}" size="0.012" contype="2" conaffinity="1" friction="1.2 0.01 0.001"/>')
        body.append(f'<site name="{f}_tip" pos="0 0 {lengths[-1]}"/>')
        body.append("</body>" * 5)
    body.append("</body>")  # hand_base
    body.extend(closers)
    hx, hy, hz = object_half
    ox, oy, oz = object_pos
    return f"""<mujoco model="standin_{robot_name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="implicitfast" cone="elliptic"/>
  <worldbody>
    <geom name="table" type="box" size="1 1 0.02" pos="0.5 0 {table_height - 0.02}" contype="1" conaffinity="3" friction="0.8 0.01 0.001"/>
    <body name="robot_base" pos="{base_pos[0]} {base_pos[1]} {base_pos[2]}">
      {''.join(body)}
    </body>
    <body name="object" pos="{ox} {oy} {oz + table_height}">
      <freejoint name="object_free"/>
      <geom type="box" size="{hx} {hy} {hz}" mass="0.2" contype="1" conaffinity="3" friction="1.0 0.01 0.001"/>
    </body>
  </worldbody>
  <contact><exclude body1="robot_base" body2="link1"/></contact>
</mujoco>"""


def standin_model(robot_name: str = "franka_allegro", **kw) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(standin_xml(robot_name, **kw))


class StandinHand:
    """Hand port over the twin's hand joints: 333 Hz PD (Allegro host-loop gains)."""

    def __init__(self, twin, period_steps: int = 3) -> None:
        hand = twin.robot.hand
        self.twin = twin
        scale = hand.max_joint_torque / hand.pwm_full_scale["v4"]
        self.kp = hand.kp_pwm_per_rad * scale  # [N·m/rad]
        self.kd = hand.kd_pwm_s_per_rad * scale
        self.cap = np.array(hand.pwm_caps, dtype=float) * scale
        self.target = twin.hand_q()
        self.torque = np.zeros(16)
        self.period = period_steps
        self.fault: str | None = None
        self.mode = "track"
        self.frames = 0
        self.fault_at: float | None = None
        twin.add_device(self)

    # streamer-facing API
    def spin_once(self) -> int:
        if self.fault_at is not None and self.twin.time >= self.fault_at and self.fault is None:
            self.fault = "hand reported joint communication timeout (stand-in)"
        return 1 if self.fault else 0

    def set_target(self, q) -> None:
        if self.mode == "track" and self.fault is None:
            self.target = np.asarray(q, dtype=float).copy()

    def state(self):
        return self.twin.hand_q(), self.twin.hand_dq()

    def hold(self) -> None:
        self.mode = "hold"
        self.target = self.twin.hand_q()

    def release(self) -> None:
        self.mode = "release"

    def stats(self) -> dict:
        return {"frames": self.frames}

    # twin device
    def pre_step(self, twin) -> None:
        if twin.steps % self.period == 0:
            self.frames += 1
            if self.mode == "release":
                self.torque[:] = 0.0
            else:
                q, dq = twin.hand_q(), twin.hand_dq()
                self.torque = np.clip(self.kp * (self.target - q) - self.kd * dq, -self.cap, self.cap)
        twin.data.qfrc_applied[twin.hand_dadr] += self.torque

    def post_step(self, twin) -> None:
        pass


def make_twin(robot_name: str = "franka_allegro", realtime: bool = False, dynamics=None, **kw):
    """Stand-in twin at the spec's home pose (arm home, hand open), object on the table."""
    from hardware.twin.twin import Twin

    spec = get_robot_spec(robot_name)
    twin = Twin(standin_model(robot_name, **kw), spec, realtime=realtime, dynamics=dynamics)
    twin.set_state(arm_q=np.array(spec.arm.home), hand_q=spec.home[len(spec.arm.joints):])
    return twin


def synthetic_episode(robot_name: str = "franka_allegro", *, duration: float = 1.0, dt: float = 0.01,
                      arm_amp=(0.25, -0.15, 0.15, 0.2, 0.25, -0.25, 0.3), hand_amp: float = 0.3,
                      start_offset=None, object_pose=(0.55, 0.0, 0.03, 1.0, 0.0, 0.0, 0.0),
                      model_identity=("standin", "0" * 64), table_height: float = 0.0):
    """A smooth episode from the spec's home pose: q = home + amp · (1 - cos(2π t / T)) / 2.

    Returns a real :class:`~spider_deploy.formats.episode.Episode` (starts and ends at rest).
    """
    from spider_deploy.formats import ModelIdentity
    from spider_deploy.formats.episode import Episode

    spec = get_robot_spec(robot_name)
    if model_identity == "project":
        model_identity = project_identity(robot_name)
    n = spec.n_joints
    N = int(round(duration / dt)) + 1
    t = np.arange(N) * dt
    s = 0.5 * (1 - np.cos(2 * np.pi * t / duration))
    sd = 0.5 * (2 * np.pi / duration) * np.sin(2 * np.pi * t / duration)
    home = spec.home.copy()
    if start_offset is not None:
        home[:7] += np.asarray(start_offset)
    amp = np.zeros(n)
    amp[:7] = arm_amp
    amp[7:] = hand_amp
    q = home + s[:, None] * amp
    qd = sd[:, None] * amp
    lim = spec.limits()
    q = np.clip(q, lim["lower"] + 0.03, lim["upper"] - 0.03)
    tips = spec.fingertip_sites
    return Episode(
        dt=dt, times=t, joint_names=spec.joint_names, q=q, qd=qd, tau_ff=np.zeros((N, n)),
        object_pose=np.tile(np.asarray(object_pose, dtype=float), (N, 1)), tip_names=tips,
        tip_contact=np.zeros((N, len(tips)), dtype=bool), contact_links=(),
        contact_wrench=np.zeros((N, 0, 6)), robot_name=robot_name,
        model=ModelIdentity(*model_identity), placement=np.array([0, 0, 0, 1.0, 0, 0, 0]),
        table_height=table_height,
        provenance={"demo_hash": "1" * 64, "tool_version": "test"},
    )


def project_identity(robot_name: str = "franka_allegro") -> tuple[str, str]:
    """(name, sha256) of the project's model of the robot (what the pre-flight expects)."""
    from spider_deploy.robots.models import model_identity, robot_mjspec

    ident = model_identity(robot_mjspec(robot_name))
    return ident["name"], ident["sha256"]
