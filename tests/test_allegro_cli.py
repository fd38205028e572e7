"""``spider-deploy hand info``: against the emulated hand (--can twin), errors, JSON."""

from __future__ import annotations

import json
import pathlib
import shutil
import subprocess
import sys

from spider_deploy.cli import main


def test_hand_info_twin_text(capsys):
    assert main(["hand", "info", "--can", "twin"]) == 0
    out = capsys.readouterr().out
    assert "Allegro v4 (right)" in out and "serial      SAH040R1" in out
    assert "hardware    0x0402   firmware 0x0406   PWM full scale 1200" in out
    assert "status      0x00" in out
    for finger in ("index", "middle", "ring", "thumb"):
        assert f"temp {finger}" in out
    assert "thumb_j3  30 °C" in out


def test_hand_info_twin_json_device_id(capsys):
    assert main(["hand", "info", "--can", "twin", "--json", "--device-id", "2"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["device_id"] == 2 and info["generation"] == 4 and info["pwm_full_scale"] == 1200
    assert info["temperatures_c"] == [30] * 16 and info["status"]["raw"] == 0
    assert info["other_host"] == []


def test_hand_info_no_hand_exits_2(capsys):
    assert main(["hand", "info", "--can", "virtual:nobody-here", "--reply-timeout", "0.01"]) == 2
    err = capsys.readouterr().err
    assert "AllegroTimeout" in err and "no info, serial, status" in err


def test_hand_info_bad_can_arg(capsys):
    assert main(["hand", "info", "--can", "can0"]) == 2
    assert "INTERFACE:CHANNEL" in capsys.readouterr().err


def test_hand_info_log_file(tmp_path, capsys):
    log = tmp_path / "info.log"
    assert main(["hand", "info", "--can", "twin", "--log", str(log)]) == 0
    text = log.read_text()
    assert "200#" in text and "220#" in text  # candump lines of the info and serial replies


def test_hand_info_console_script():
    exe = shutil.which("spider-deploy", path=str(pathlib.Path(sys.executable).parent))
    cmd = [exe] if exe else [sys.executable, "-m", "spider_deploy.cli"]
    r = subprocess.run([*cmd, "hand", "info", "--can", "twin"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "serial      SAH040R1" in r.stdout
