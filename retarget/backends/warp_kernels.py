"""Warp kernels of the MuJoCo Warp backend: state broadcast, controls, on-device costs.

World layout: ``w = s * (G V) + g * V + v`` for sample ``s``, group (demo) ``g`` and
dynamics variation ``v``: the sample index is outermost, so a model field batched over
the ``G V`` (group, variation) pairs, which MuJoCo Warp reads as ``field[w % (G V)]``, is
exactly pair ``g V + v`` (and a field batched over V alone reads ``field[w % V] = v``).
Control rows are ``r = g S + s``.

The per-step cost reproduces :func:`retarget.costs.step_costs` (a plain L2 norm of the
weighted tangent-space error plus ``w_v`` times the L2 norm of the velocity error) and
:func:`retarget.costs.window_cost` (mean over the valid rows). Row ``h`` of a window is
the state **after** step ``h``. After ``mujoco_warp.step`` number ``h`` the joint state
(``qpos``, ``qvel``) is that of row ``h`` while the site poses (computed by the step's
kinematics before it integrates) are those of row ``h - 1``; so the joint/object part of
row ``h`` waits in ``pending`` until the palm pose of that state is known (after step
``h + 1``, or after one extra kinematics pass at the end of the window).

Only numpy-free Warp code here; imported by :mod:`retarget.backends.warp` only.
"""

from __future__ import annotations

import warp as wp

__all__ = [
    "N_TERMS",
    "broadcast_state",
    "clear_overflow",
    "cost_finish",
    "cost_step",
    "set_controls",
    "tile_groups",
]

#: Diagnostics accumulated per world, in the order of ``retarget.backends.base.COST_TERMS``:
#: obj_pos [m], obj_rot [rad], palm_pos [m], palm_rot [rad], joint RMS [rad], then the
#: contact-tip error [m] (mean over the fingertips in contact; 0 when none is).
N_TERMS = 6


# --- quaternion helpers (w, x, y, z in a vec4, MuJoCo order) -----------------------------


@wp.func
def _qmul(a: wp.vec4, b: wp.vec4) -> wp.vec4:
    return wp.vec4(
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    )


@wp.func
def _qconj(a: wp.vec4) -> wp.vec4:
    return wp.vec4(a[0], -a[1], -a[2], -a[3])


@wp.func
def _qlog(q: wp.vec4) -> wp.vec3:
    """Rotation vector of a quaternion (normalised, shortest arc), like geometry.quat_log."""
    n = wp.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    q = q / wp.max(n, 1.0e-30)
    if q[0] < 0.0:
        q = -q
    w = wp.clamp(q[0], -1.0, 1.0)
    v = wp.vec3(q[1], q[2], q[3])
    s = wp.length(v)
    if s < 1.0e-8:
        return v * (2.0 / w)
    return v * (2.0 * wp.atan2(s, w) / s)


@wp.func
def _qrot(q: wp.vec4, v: wp.vec3) -> wp.vec3:
    """R(q) v for a unit quaternion q."""
    u = wp.vec3(q[1], q[2], q[3])
    t = 2.0 * wp.cross(u, v)
    return v + q[0] * t + wp.cross(u, t)


@wp.func
def _mat2quat(m: wp.mat33) -> wp.vec4:
    """Unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method)."""
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    q = wp.vec4()
    if tr > 0.0:
        s = wp.sqrt(tr + 1.0) * 2.0
        q = wp.vec4(0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = wp.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2.0
        q = wp.vec4((m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s)
    elif m[1, 1] > m[2, 2]:
        s = wp.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2.0
        q = wp.vec4((m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s)
    else:
        s = wp.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2.0
        q = wp.vec4((m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s)
    return wp.normalize(q)


# --- kernels -----------------------------------------------------------------------------


@wp.func
def _group(w: int, gv: int, nvar: int) -> int:
    return (w % gv) // nvar


@wp.kernel
def broadcast_state(
    gv: int,
    nvar: int,
    committed: wp.array2d[float],
    obj_qadr: int,
    offsets: wp.array2d[float],
    offset_on: wp.array[int],
    state_out: wp.array2d[float],
    cost_out: wp.array[float],
    terms_out: wp.array2d[float],
    pending_out: wp.array2d[float],
):
    """Every world of group g gets committed[g] (+ its variation's object start offset).

    ``committed`` (G, nstate) is in ``mujoco_warp.set_state`` layout, whose qpos starts
    at index 1 (after time); ``offsets`` (V, 3) [m] are added to the object's free-joint
    position where ``offset_on[g]`` is 1. Also zeroes this world's cost accumulators.
    """
    w = wp.tid()
    g = _group(w, gv, nvar)
    v = w % nvar
    n = committed.shape[1]
    for i in range(n):
        state_out[w, i] = committed[g, i]
    if offset_on[g] != 0:
        for k in range(3):
            state_out[w, 1 + obj_qadr + k] = committed[g, 1 + obj_qadr + k] + offsets[v, k]
    cost_out[w] = 0.0
    for k in range(terms_out.shape[1]):
        terms_out[w, k] = 0.0
    for k in range(pending_out.shape[1]):
        pending_out[w, k] = 0.0


@wp.kernel
def clear_overflow(overflow: wp.array[int], flag: wp.array[int]):
    """Zero the per-world overflow bits (and the reduced flag) before a rollout."""
    w = wp.tid()
    overflow[w] = 0
    if w == 0:
        flag[0] = 0


@wp.kernel
def set_controls(
    h: int,
    gv: int,
    nvar: int,
    ctrl_in: wp.array3d[float],
    hist: wp.array3d[float],
    latency: wp.array[int],
    act_ids: wp.array[int],
    gate: wp.array3d[float],
    guide_ids: wp.array[int],
    guide_scale: wp.array[float],
    nsample: int,
    ctrl_out: wp.array2d[float],
):
    """Controls of step ``h`` for every world.

    Robot actuator j of world w (control row ``r = g S + s`` of ``ctrl_in`` (G S, H, nu))
    with latency L = latency[v] applies ``ctrl_in[r, h - L, j]`` once h >= L, before that
    the committed history ``hist[g, n_hist - L + h, j]`` (rows oldest first). Guidance
    actuator k gets ``guide_scale[g] * gate[g, h, k]``.
    """
    w, j = wp.tid()
    g = _group(w, gv, nvar)
    r = g * nsample + w // gv
    nu = act_ids.shape[0]
    if j < nu:
        lat = latency[w % nvar]
        if h >= lat:
            ctrl_out[w, act_ids[j]] = ctrl_in[r, h - lat, j]
        else:
            ctrl_out[w, act_ids[j]] = hist[g, hist.shape[1] - lat + h, j]
    else:
        k = j - nu
        ctrl_out[w, guide_ids[k]] = guide_scale[g] * gate[g, h, k]


@wp.func
def _palm_part(
    w: int,
    g: int,
    row: int,
    site_xpos: wp.array2d[wp.vec3],
    site_xmat: wp.array2d[wp.mat33],
    palm_site: int,
    palm_pos: wp.array3d[float],
    palm_quat: wp.array3d[float],
    w_pp: float,
    w_pr: float,
    terms: wp.array2d[float],
    valid_w: float,
) -> float:
    p = site_xpos[w, palm_site]
    dp = p - wp.vec3(palm_pos[g, row, 0], palm_pos[g, row, 1], palm_pos[g, row, 2])
    q = _mat2quat(site_xmat[w, palm_site])
    qr = wp.vec4(palm_quat[g, row, 0], palm_quat[g, row, 1], palm_quat[g, row, 2], palm_quat[g, row, 3])
    dr = _qlog(_qmul(_qconj(qr), q))
    terms[w, 2] += valid_w * wp.length(dp)
    terms[w, 3] += valid_w * wp.length(dr)
    return w_pp * w_pp * wp.dot(dp, dp) + w_pr * w_pr * wp.dot(dr, dr)


@wp.func
def _tip_part(
    w: int,
    g: int,
    row: int,
    site_xpos: wp.array2d[wp.vec3],
    xpos: wp.array2d[wp.vec3],
    xquat: wp.array2d[wp.quat],
    obj_body: int,
    tip_sites: wp.array[int],
    tip_pos_obj: wp.array3d[float],
    tip_gate: wp.array3d[float],
    w_ct: float,
    terms: wp.array2d[float],
    valid_w: float,
) -> float:
    """Contact-tip term of ``retarget.costs.step_costs``: fingertip error in the object frame."""
    nt = tip_sites.shape[0]
    if w_ct == 0.0 or nt == 0:
        return 0.0
    po = xpos[w, obj_body]
    qx = xquat[w, obj_body]  # mujoco_warp keeps MuJoCo's order (w, x, y, z) in a wp.quat
    qc = wp.vec4(qx[0], -qx[1], -qx[2], -qx[3])
    sq = float(0.0)  # noqa: UP018 (typed: mutated in the loop)
    err = float(0.0)  # noqa: UP018
    non = float(0.0)  # noqa: UP018
    for k in range(nt):
        gk = tip_gate[g, row, k]
        local = _qrot(qc, site_xpos[w, tip_sites[k]] - po)
        d = local - wp.vec3(tip_pos_obj[g, row, 3 * k], tip_pos_obj[g, row, 3 * k + 1], tip_pos_obj[g, row, 3 * k + 2])
        d2 = wp.dot(d, d)
        sq += gk * d2
        err += gk * wp.sqrt(d2)
        non += gk
    if non > 0.0:
        terms[w, 5] += valid_w * err / non
    return w_ct * w_ct * sq


@wp.func
def _finish_row(
    w: int,
    g: int,
    row: int,
    valid: wp.array2d[float],
    inv_nvalid: wp.array[float],
    site_xpos: wp.array2d[wp.vec3],
    site_xmat: wp.array2d[wp.mat33],
    palm_site: int,
    palm_pos: wp.array3d[float],
    palm_quat: wp.array3d[float],
    weights: wp.array[float],
    xpos: wp.array2d[wp.vec3],
    xquat: wp.array2d[wp.quat],
    obj_body: int,
    tip_sites: wp.array[int],
    tip_pos_obj: wp.array3d[float],
    tip_gate: wp.array3d[float],
    pending: wp.array2d[float],
    cost: wp.array[float],
    terms: wp.array2d[float],
):
    vw = valid[g, row] * inv_nvalid[g]
    sq = pending[w, 0] + _palm_part(
        w, g, row, site_xpos, site_xmat, palm_site, palm_pos, palm_quat, weights[2], weights[3], terms, vw
    )
    sq += _tip_part(w, g, row, site_xpos, xpos, xquat, obj_body, tip_sites, tip_pos_obj, tip_gate, weights[5],
                    terms, vw)
    cost[w] += vw * (wp.sqrt(sq) + weights[4] * wp.sqrt(pending[w, 1]))


@wp.func
def _sensor_terms(w: int, sensordata: wp.array2d[float], tf_adr: int, tf_allow: float, cl_adr: int,
                  weights: wp.array[float]) -> float:
    """The sensor-read terms of one row: the table force beyond the object's weight
    (``tf_adr`` >= 0) and the robot-object contact load beyond its limit (``cl_adr`` >= 0)."""
    c = float(0.0)  # noqa: UP018 (a Warp variable mutated below needs a typed declaration)
    if tf_adr >= 0:
        press = wp.max(sensordata[w, tf_adr] - tf_allow, 0.0)
        c += weights[6] * press + weights[7] * wp.max(press - weights[8], 0.0)
    if cl_adr >= 0:
        load = wp.max(wp.abs(sensordata[w, cl_adr]),
                      wp.max(wp.abs(sensordata[w, cl_adr + 1]), wp.abs(sensordata[w, cl_adr + 2])))
        c += weights[9] * wp.max(load - weights[10], 0.0)
    return c


@wp.kernel
def cost_step(
    h: int,
    gv: int,
    nvar: int,
    qpos: wp.array2d[float],
    qvel: wp.array2d[float],
    site_xpos: wp.array2d[wp.vec3],
    site_xmat: wp.array2d[wp.mat33],
    xpos: wp.array2d[wp.vec3],
    xquat: wp.array2d[wp.quat],
    palm_site: int,
    obj_body: int,
    tip_sites: wp.array[int],
    tip_pos_obj: wp.array3d[float],
    tip_gate: wp.array3d[float],
    obj_qadr: int,
    obj_dadr: int,
    jnt_qadr: wp.array[int],
    jnt_dadr: wp.array[int],
    jnt_w: wp.array[float],
    weights: wp.array[float],
    obj_pos: wp.array3d[float],
    obj_quat: wp.array3d[float],
    obj_vel: wp.array3d[float],
    palm_pos: wp.array3d[float],
    palm_quat: wp.array3d[float],
    joint_pos: wp.array3d[float],
    joint_vel: wp.array3d[float],
    valid: wp.array2d[float],
    inv_nvalid: wp.array[float],
    sensordata: wp.array2d[float],
    tf_adr: int,
    tf_allow: float,
    cl_adr: int,
    pending: wp.array2d[float],
    cost: wp.array[float],
    terms: wp.array2d[float],
):
    """After step ``h``: finish row h-1 (palm pose now known), start row h (joint state).

    The table-force and contact-load terms of row h-1 (``tf_adr`` / ``cl_adr`` >= 0) read the sensors step h
    evaluated (sensors are computed at the start of a step, for the state after step h-1),
    (the window's last row gets it in ``cost_finish``, after a forward pass).

    ``weights`` = (w_obj_pos, w_obj_rot, w_palm_pos, w_palm_rot, w_velocity, w_contact_tip,
    w_table_force, w_table_force_over, table_force_limit, w_contact_load_over, contact_load_limit);
    reference arrays are (G, H, ·) (``tip_pos_obj`` (G, H, 3 n_tips)); ``valid`` (G, H);
    ``inv_nvalid`` (G,) = 1 / max(sum valid, 1).
    ``pending[w]`` = (squared weighted object + joint error, squared velocity error) of
    the row waiting for its palm pose.
    """
    w = wp.tid()
    g = _group(w, gv, nvar)
    if h > 0:
        _finish_row(w, g, h - 1, valid, inv_nvalid, site_xpos, site_xmat, palm_site, palm_pos, palm_quat,
                    weights, xpos, xquat, obj_body, tip_sites, tip_pos_obj, tip_gate, pending, cost, terms)
        if tf_adr >= 0 or cl_adr >= 0:
            cost[w] += valid[g, h - 1] * inv_nvalid[g] * _sensor_terms(w, sensordata, tf_adr, tf_allow, cl_adr, weights)
    vw = valid[g, h] * inv_nvalid[g]
    # object pose and twist (free joint: pos, quat; qvel: world linear, local angular)
    p = wp.vec3(qpos[w, obj_qadr], qpos[w, obj_qadr + 1], qpos[w, obj_qadr + 2])
    q = wp.vec4(qpos[w, obj_qadr + 3], qpos[w, obj_qadr + 4], qpos[w, obj_qadr + 5], qpos[w, obj_qadr + 6])
    dp = p - wp.vec3(obj_pos[g, h, 0], obj_pos[g, h, 1], obj_pos[g, h, 2])
    qr = wp.vec4(obj_quat[g, h, 0], obj_quat[g, h, 1], obj_quat[g, h, 2], obj_quat[g, h, 3])
    dr = _qlog(_qmul(_qconj(qr), q))
    sq = float(weights[0] * weights[0] * wp.dot(dp, dp) + weights[1] * weights[1] * wp.dot(dr, dr))
    lin = wp.vec3(qvel[w, obj_dadr], qvel[w, obj_dadr + 1], qvel[w, obj_dadr + 2])
    ang_local = wp.vec3(qvel[w, obj_dadr + 3], qvel[w, obj_dadr + 4], qvel[w, obj_dadr + 5])
    qn = q / wp.max(wp.length(q), 1.0e-30)
    dv = lin - wp.vec3(obj_vel[g, h, 0], obj_vel[g, h, 1], obj_vel[g, h, 2])
    dw = _qrot(qn, ang_local) - wp.vec3(obj_vel[g, h, 3], obj_vel[g, h, 4], obj_vel[g, h, 5])
    vsq = float(wp.dot(dv, dv) + wp.dot(dw, dw))
    jsq = float(0.0)  # noqa: UP018 (a Warp variable mutated in the loop needs a typed declaration)
    nj = jnt_qadr.shape[0]
    for j in range(nj):
        dj = qpos[w, jnt_qadr[j]] - joint_pos[g, h, j]
        wj = jnt_w[j] * dj
        sq += wj * wj
        jsq += dj * dj
        dq = qvel[w, jnt_dadr[j]] - joint_vel[g, h, j]
        vsq += dq * dq
    pending[w, 0] = sq
    pending[w, 1] = vsq
    terms[w, 0] += vw * wp.length(dp)
    terms[w, 1] += vw * wp.length(dr)
    terms[w, 4] += vw * wp.sqrt(jsq / float(wp.max(nj, 1)))


@wp.kernel
def cost_finish(
    last: int,
    gv: int,
    nvar: int,
    site_xpos: wp.array2d[wp.vec3],
    site_xmat: wp.array2d[wp.mat33],
    xpos: wp.array2d[wp.vec3],
    xquat: wp.array2d[wp.quat],
    palm_site: int,
    obj_body: int,
    tip_sites: wp.array[int],
    tip_pos_obj: wp.array3d[float],
    tip_gate: wp.array3d[float],
    weights: wp.array[float],
    palm_pos: wp.array3d[float],
    palm_quat: wp.array3d[float],
    valid: wp.array2d[float],
    inv_nvalid: wp.array[float],
    pending: wp.array2d[float],
    overflow: wp.array[int],
    overflow_mask: int,
    sensordata: wp.array2d[float],
    tf_adr: int,
    tf_allow: float,
    cl_adr: int,
    cost: wp.array[float],
    terms: wp.array2d[float],
    flag: wp.array[int],
):
    """After the final kinematics pass (a forward pass with the table-force term): finish
    row ``last``; OR the overflow bits into flag."""
    w = wp.tid()
    g = _group(w, gv, nvar)
    _finish_row(w, g, last, valid, inv_nvalid, site_xpos, site_xmat, palm_site, palm_pos, palm_quat,
                weights, xpos, xquat, obj_body, tip_sites, tip_pos_obj, tip_gate, pending, cost, terms)
    if tf_adr >= 0 or cl_adr >= 0:
        cost[w] += valid[g, last] * inv_nvalid[g] * _sensor_terms(w, sensordata, tf_adr, tf_allow, cl_adr, weights)
    bits = overflow[w] & overflow_mask
    if bits != 0:
        wp.atomic_or(flag, 0, bits)


@wp.kernel
def tile_groups(nvar: int, committed: wp.array2d[float], state_out: wp.array2d[float]):
    """Nominal worlds ``c = g V + v``: state_out[c] = committed[g] (no offsets)."""
    c = wp.tid()
    g = c // nvar
    for i in range(committed.shape[1]):
        state_out[c, i] = committed[g, i]
