"""Recording setup: targets, CLI options, joint groups, and the blueprint stored in each .rrd."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from spider_deploy.errors import ConfigError
from spider_deploy.viz.rr_util import (
    RecordingTarget,
    add_recording_args,
    close_recording,
    grpc_url,
    joint_group,
    joint_groups,
    make_blueprint,
    open_recording,
    send_series,
    target_from_args,
)
from spider_deploy.viz.rrd_read import blueprint_views, read_column, read_rrd


def test_targets_and_cli_options():
    with pytest.raises(ConfigError, match="at least one"):
        RecordingTarget()
    with pytest.raises(ConfigError, match=r"\.rrd"):
        RecordingTarget(path=Path("x.npz"))
    assert grpc_url("10.0.0.2:9876") == "rerun+http://10.0.0.2:9876/proxy"
    assert grpc_url("rerun+http://h:1/proxy") == "rerun+http://h:1/proxy"
    with pytest.raises(ConfigError, match="HOST:PORT"):
        grpc_url("localhost")
    p = argparse.ArgumentParser()
    add_recording_args(p)
    assert target_from_args(p.parse_args([])) is None
    t = target_from_args(p.parse_args(["--rrd", "a.rrd", "--connect", "h:1"]))
    assert t == RecordingTarget(path=Path("a.rrd"), connect="h:1")
    with pytest.raises(ConfigError, match="stage"):
        open_recording("calibration", "x.rrd")


def test_joint_groups_follow_the_spec_names():
    from spider_deploy.robots import get_robot_spec

    names = get_robot_spec("franka_allegro").joint_names
    assert joint_groups(names) == ["arm", "index", "middle", "ring", "thumb"]
    assert joint_groups(get_robot_spec("allegro_floating").joint_names)[0] == "wrist"
    assert joint_group("thumb_j3") == "thumb" and joint_group("fr3_joint1") == "arm"


@pytest.mark.parametrize("stage", ["demo", "retarget", "episode", "execution"])
def test_blueprint_is_stored_with_3d_joint_plots_and_events(tmp_path, stage):
    from spider_deploy.robots import get_robot_spec

    names = get_robot_spec("franka_allegro").joint_names
    path = tmp_path / f"{stage}.rrd"
    bp = make_blueprint(stage, joint_names=names, focus=((0.5, 0, 0.1), 0.3))
    rec = open_recording(stage, path, blueprint=bp)
    send_series(rec, "plots/x", np.arange(3) * 0.1, np.arange(6.0).reshape(3, 2), names=["a", "b"])
    close_recording(rec)
    views = blueprint_views(path)
    kinds = [v[0] for v in views]
    assert kinds.count("3D") == 1 and ("3D", "3D", "world") in views
    assert ("TextLog", "events", "events") in views
    if stage != "demo":
        assert ("TimeSeries", "joints: arm", "plots/joints/arm") in views
        assert ("TimeSeries", "joints: thumb", "plots/joints/thumb") in views
    if stage == "execution":
        assert ("TimeSeries", "tracking error", "plots/joint_error") in views
    # send_series: (N, k) values are N rows of k scalars, with the legend names static
    _, v = read_column(path, "plots/x", "Scalars:scalars", "episode_time")
    assert v == [[0.0, 1.0], [2.0, 3.0], [4.0, 5.0]]
    _, n = read_column(path, "plots/x", "SeriesLines:names")
    assert n == [["a", "b"]]
    s = read_rrd(path)
    assert s.application_id == f"spider-deploy-{stage}" and "log_time" not in s.timelines
    with pytest.raises(ConfigError, match="focus"):
        make_blueprint(stage, focus=((0, 0), 1.0))
