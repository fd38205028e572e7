"""``spider-deploy retarget --backend warp`` end to end through the CLI, on Warp's CPU device.

Short (0.5 s of the default demo) with the ci preset, once as it is (guidance on) and once
with guidance off as the cpu preset has it: a model without guidance actuators then gets
windows whose gate holds the demo's contact flags (this crashed the Warp backend at its
first tick). MuJoCo Warp's kernels compile once per machine (cached in ``~/.cache/warp``).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import warp as wp

from spider_deploy.cli import main
from spider_deploy.formats import load_episode

wp.config.quiet = True


@pytest.mark.parametrize("guidance", ["on", "off"])
def test_retarget_cli_with_the_warp_backend_on_the_cpu_device(tmp_path, capsys, guidance):
    ep, rp = tmp_path / "ep.npz", tmp_path / "rep.json"
    argv = ["retarget", "default", "-o", str(ep), "--report", str(rp), "--backend", "warp", "--device", "cpu",
            "--preset", "ci", "--duration", "0.5", "--no-refine", "--quiet"]
    if guidance == "off":
        argv += ["--set", 'optimizer_overrides={"guidance": {"enabled": false}}']
    code = main(argv)
    rep = json.loads(rp.read_text())
    assert rep["backend"] == "warp" and rep["preset"] == "ci" and rep["device"] == "cpu"
    assert rep["optimizer"]["config"]["guidance"]["enabled"] is (guidance == "on")
    assert rep["sim_steps"] > 0 and rep["optimizer"]["iterations"] >= 1
    # 0.5 s of rest: the object stays where it is, but nothing was manipulated, so no success
    assert rep["object_pos_err_mean_m"] < 0.01
    assert rep["success_spider"] is False and "nothing is manipulated" in rep["contact_check"]["reason"]
    assert rep["preflight"]["ok"], rep["preflight"]["violations"]
    assert code == 1
    e = load_episode(ep)
    assert e.q.shape[1] == 23 and np.all(np.isfinite(e.q))
    assert "not a success" in capsys.readouterr().out


def test_cpu_backend_refuses_a_device(tmp_path, capsys):
    code = main(["retarget", "default", "-o", str(tmp_path / "ep.npz"), "--device", "cuda:0", "--preset", "ci",
                 "--duration", "0.5", "--quiet"])
    assert code == 2 and "device" in capsys.readouterr().err
