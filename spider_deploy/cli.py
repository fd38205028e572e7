"""The ``spider-deploy`` command line: parse, call the library, print.

Each command is a module of :mod:`spider_deploy.commands`, wired here by name; the
modules are imported only when their command runs, so ``--help`` stays fast and a
missing optional dependency only affects its own command. A command whose capability
is not built yet says so and exits 2: it never prints made-up output.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from spider_deploy import __version__
from spider_deploy.errors import SpiderDeployError

__all__ = ["build_parser", "main"]

EXIT_OK, EXIT_FAIL, EXIT_REFUSED = 0, 1, 2


@dataclass(frozen=True)
class _Command:
    name: str
    help: str
    module: str  # "package.module" providing add_parser / main functions
    add_parser: str  # name of add_<x>_parser(subparsers) in module
    main: str  # name of <x>_main(args) -> int in module
    issue: str  # where the capability is specified (for not-yet-built commands)


_COMMANDS: tuple[_Command, ...] = (
    _Command("demo", "run every stage on the embedded default demo, write all artifacts",
             "spider_deploy.commands.app", "add_demo_parser", "demo_main", "issue 2"),
    _Command("retarget", "demo -> physically feasible episode (SPIDER)",
             "spider_deploy.commands.retarget", "add_retarget_parser", "retarget_main", "issue 3"),
    _Command("check", "pre-flight checks of an episode against every limit",
             "spider_deploy.commands.hw", "add_check_parser", "check_main", "issue 6"),
    _Command("dry-run", "play an episode (or a demo) on the simulated twin",
             "spider_deploy.commands.hw", "add_dry_run_parser", "dry_run_main", "issue 6"),
    _Command("play", "stream an episode (or a demo) to the real Franka + Allegro",
             "spider_deploy.commands.hw", "add_play_parser", "play_main", "issue 6"),
    _Command("hand", "Allegro hand utilities (hand info --can IFACE:CHANNEL)",
             "spider_deploy.commands.hand", "add_hand_parser", "hand_main", "issue 5"),
    _Command("calibrate", "fit the twin / world frame to what the robot did",
             "spider_deploy.commands.calibrate", "add_calibrate_parser", "calibrate_main", "calibration"),
    _Command("view", "open a demo, episode or execution log in Rerun",
             "spider_deploy.commands.view", "add_view_parser", "view_main", "issue 7"),
    _Command("batch", "retarget several demos in one launch (fills a GPU)",
             "spider_deploy.commands.batch", "add_batch_parser", "batch_main", "issue 17"),
)


def _resolve(cmd: _Command) -> tuple[Callable | None, Callable | None]:
    """The command's (add_parser, main), or (None, None) while it is not built."""
    try:
        mod = importlib.import_module(cmd.module)
    except ModuleNotFoundError as err:
        if err.name and (cmd.module == err.name or cmd.module.startswith(err.name + ".")):
            return None, None
        raise
    add, run = getattr(mod, cmd.add_parser, None), getattr(mod, cmd.main, None)
    if add is None or run is None:
        return None, None
    return add, run


def _not_built(cmd: _Command) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        print(f"spider-deploy {cmd.name}: not built yet (see {cmd.issue}); nothing was done.",
              file=sys.stderr)
        return EXIT_REFUSED

    return run


def build_parser(resolve: bool = True) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="spider-deploy",
        description="Retarget a human demo to a Franka + Allegro, check it, dry-run it on the "
        "MuJoCo twin, stream it to the robot, and log everything to Rerun.",
    )
    p.add_argument("--version", action="version", version=f"spider-deploy {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for cmd in _COMMANDS:
        add, run = _resolve(cmd) if resolve else (None, None)
        if add is None:
            sp = sub.add_parser(cmd.name, help=f"{cmd.help} [not built yet]",
                                description=f"{cmd.help}. Not built yet ({cmd.issue}): exits 2.")
            sp.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
            sp.set_defaults(_main=_not_built(cmd))
        else:
            sp = add(sub)
            sp.set_defaults(_main=run)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args._main(args))
    except SpiderDeployError as err:
        print(f"{type(err).__name__}: {err}", file=sys.stderr)
        return EXIT_REFUSED
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
