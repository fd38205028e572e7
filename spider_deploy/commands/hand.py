"""``spider-deploy hand ...``: Allegro hand utilities on any python-can interface.

``spider-deploy hand info --can INTERFACE:CHANNEL`` prints the hand's info (hardware and
firmware versions, side, PWM scale), serial, joint temperatures and status, read with RTR
requests only: it never turns the servos on or changes the report periods. ``--can twin``
starts an emulated Allegro v4 (the project's ``allegro_floating`` model, or the hand-only
model while that is not available; real time, background thread) on an in-process
virtual channel and queries it with the same code.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import uuid
from typing import Any

from hardware.allegro.config import AllegroDriverConfig, parse_can_arg
from hardware.allegro.driver import HandInfo, read_hand_info
from spider_deploy.clock import WallClock

__all__ = ["add_hand_parser", "hand_info_main", "hand_main", "info_to_dict"]


def add_hand_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``hand`` (with its ``info`` sub-command) to ``subparsers``; returns the ``hand`` parser."""
    p = subparsers.add_parser("hand", help="Allegro hand utilities (hand info --can IFACE:CHANNEL)",
                              description="Allegro Hand v4 utilities over CAN.")
    sub = p.add_subparsers(dest="hand_command", metavar="HAND_COMMAND", required=True)
    info = sub.add_parser("info", help="print the hand's info, serial, temperatures and status",
                          description="Query an Allegro v4 hand with RTR requests (changes nothing on the hand).")
    info.add_argument("--can", required=True, metavar="INTERFACE:CHANNEL",
                      help="python-can interface and channel, e.g. socketcan:can0, pcan:PCAN_USBBUS1, "
                           "virtual:NAME; or 'twin' for an emulated hand")
    info.add_argument("--device-id", type=int, default=0, help="hand device id 0..3 (default 0)")
    info.add_argument("--bitrate", type=int, default=1_000_000, help="bit/s (default 1000000)")
    info.add_argument("--status-bit2", choices=("throttling", "internal_comm_fault"), default="throttling",
                      help="reading of status bit 2 (default: temperature throttling)")
    info.add_argument("--reply-timeout", type=float, default=0.05, help="seconds per request try (default 0.05)")
    info.add_argument("--log", metavar="FILE", default=None, help="record every frame to FILE (.blf or .log)")
    info.add_argument("--json", action="store_true", help="print JSON instead of text")
    info.set_defaults(_hand_main=hand_info_main)
    return p


def hand_main(args: argparse.Namespace) -> int:
    """Dispatch ``spider-deploy hand <command>``."""
    return int(args._hand_main(args))


def info_to_dict(info: HandInfo) -> dict[str, Any]:
    """JSON-ready view of a :class:`HandInfo`."""
    return {
        "can": info.can, "device_id": info.device_id,
        "hw_version": f"0x{info.hw_version:04X}", "fw_version": f"0x{info.fw_version:04X}",
        "generation": info.generation, "pwm_full_scale": info.pwm_full_scale, "side": info.side,
        "serial": info.serial, "palm_temperature_c": info.palm_temperature_c,
        "status": {"raw": info.status.raw, "bits": list(info.status.names()), "bit2_reading": info.status.bit2},
        "temperatures_c": list(info.temperatures_c) if info.temperatures_c is not None else None,
        "other_host": list(info.other_host),
    }


def hand_info_main(args: argparse.Namespace) -> int:
    """``spider-deploy hand info``: print the hand's info; 0 on success.

    Raises:
        ConfigError (bad ``--can``), AllegroTimeout (no reply), AllegroBusError (bus).
    """
    iface, channel = parse_can_arg(args.can)
    kw = dict(device_id=args.device_id, bitrate=args.bitrate, status_bit2=args.status_bit2,
              reply_timeout_s=args.reply_timeout, log_path=args.log)
    clock = WallClock()
    if iface == "twin":
        from hardware.twin.allegro_firmware import FirmwareConfig, HandTwin
        from hardware.twin.hand_plant import default_hand_model

        model, source = default_hand_model()
        channel = f"spider-hand-twin-{uuid.uuid4().hex[:8]}"
        config = AllegroDriverConfig(interface="virtual", channel=channel, **kw)
        with HandTwin(channel, clock=clock, model=model, firmware=FirmwareConfig(device_id=args.device_id)) as twin:
            twin.start_thread()
            info = dataclasses.replace(read_hand_info(config, clock),
                                       can=f"twin (emulated, virtual:{channel}, model {source.split()[0]})")
    else:
        config = AllegroDriverConfig(interface=iface, channel=channel, **kw)
        info = read_hand_info(config, clock)
    if args.json:
        print(json.dumps(info_to_dict(info), indent=2))
    else:
        print("\n".join(info.lines()))
    return 0
