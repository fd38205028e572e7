"""PNG reports and rich terminal tables."""

from __future__ import annotations

import matplotlib.image as mpimg
import numpy as np
import pytest
from rich.console import Console

from spider_deploy.errors import FormatError
from spider_deploy.formats import ExecLog, ExecLogHeader, ModelIdentity
from spider_deploy.viz.reports import (
    ablation_table,
    execlog_figure,
    execution_figure,
    flatten_metrics,
    metrics_table,
    print_tables,
    retarget_figure,
    tracking_stats,
    tracking_table,
)

JOINTS = ("panda_joint1", "panda_joint2", "index_j0", "index_j1", "thumb_j0")


def _render(*tables) -> str:
    con = Console(record=True, width=140)
    print_tables(*tables, console=con)
    return con.export_text()


def test_tracking_stats_values():
    t = np.arange(5) * 0.1
    qc = np.zeros((5, 2))
    qm = np.zeros((5, 2))
    qm[:, 0] = [0, 0.1, -0.3, 0.1, 0]
    qm[3, 1] = 0.02
    s = tracking_stats(("a", "b"), t, qc, qm)
    assert s[0].max == pytest.approx(0.3) and s[0].t_max == pytest.approx(0.2)
    assert s[0].rms == pytest.approx(np.sqrt((0.01 + 0.09 + 0.01) / 5))
    assert s[1].max == pytest.approx(0.02) and s[1].t_max == pytest.approx(0.3)
    with pytest.raises(FormatError, match="tracking_stats"):
        tracking_stats(("a",), t, qc, qm)


def test_tables_render():
    stats = tracking_stats(JOINTS, np.arange(3.0), np.zeros((3, 5)), np.full((3, 5), 0.004))
    text = _render(tracking_table(stats, warn_rad=0.01),
                   metrics_table({"success": True, "object": {"pos_err_m": 0.0123, "rot_err_rad": 0.2}}),
                   ablation_table({"IK only": {"success": 0.0, "obj_err_m": 0.12},
                                   "SPIDER": {"success": 1.0, "obj_err_m": 0.011}}))
    assert "panda_joint2" in text and "4.00" in text  # 4 mrad
    assert "object.pos_err_m" in text and "0.0123" in text
    assert "IK only" in text and "0.011" in text
    assert flatten_metrics({"a": {"b": {"c": 1}}}) == {"a.b.c": 1}


def test_retarget_figure(tmp_path):
    n = 100
    t = np.linspace(0, 2, n)
    q = np.stack([np.sin(t + k) for k in range(len(JOINTS))], axis=1)
    p = retarget_figure(tmp_path / "r.png", times=t, object_pos_err=0.01 * t, object_rot_err=0.1 * t,
                        joint_names=JOINTS, q_opt=q, q_ref=q + 0.05,
                        ablation={"IK": {"success": 0.1}, "full": {"success": 0.9}})
    a = mpimg.imread(p)
    assert a.shape[0] > 600 and a.shape[1] > 1000  # three rows: object error, joints, ablation
    assert a[..., :3].std() > 0.05  # not blank
    with pytest.raises(FormatError, match="png"):
        retarget_figure(tmp_path / "r.jpg", times=t, object_pos_err=t, object_rot_err=t, joint_names=JOINTS, q_opt=q)
    with pytest.raises(FormatError, match="q_opt"):
        retarget_figure(tmp_path / "r.png", times=t, object_pos_err=t, object_rot_err=t, joint_names=JOINTS,
                        q_opt=q[:, :2])


def test_execution_and_execlog_figures(tmp_path):
    n = 500
    t = np.arange(n) * 1e-3
    qc = np.stack([np.sin(3 * t + k) for k in range(len(JOINTS))], axis=1)
    qm = qc - 0.002
    ov = np.zeros(n, dtype=bool)
    ov[100] = True
    p = execution_figure(tmp_path / "e.png", t=t, joint_names=JOINTS, q_cmd=qc, q_meas=qm,
                         object_pos_err=np.full(n, 0.003), object_rot_err=np.full(n, 0.01),
                         compute_s=np.full(n, 2e-4), overrun=ov, tick_dt=1e-3)
    assert mpimg.imread(p).shape[1] > 1000
    h = ExecLogHeader(episode_hash="a" * 64, robot_name="standin", model=ModelIdentity("m", "b" * 64),
                      mode="dry-run", arm_joint_names=JOINTS[:2], hand_joint_names=JOINTS[2:],
                      start_wall_time=0.0, tick_dt=1e-3)
    log = ExecLog(header=h, t=t, arm_q_cmd=qc[:, :2], arm_q_meas=qm[:, :2], hand_q_cmd=qc[:, 2:],
                  hand_q_meas=qm[:, 2:], compute_s=np.full(n, 2e-4), overrun=ov, event_t=np.zeros(0),
                  event_level=(), event_source=(), event_text=())
    q = execlog_figure(tmp_path / "log.png", log)
    assert mpimg.imread(q)[..., :3].std() > 0.05
