"""Table registration: from marks to the calibration file's table section, by file or interactively.

* :func:`table_calibration` turns a :class:`~calibration.frames.TableFit` into the file's
  :class:`~spider_deploy.formats.calibration.TableCalibration`.
* :func:`register_table` fits marks whose base coordinates are known (POINTS.json).
* :func:`record_marks` is the interactive session: for each mark the operator brings the
  tool to it — hand-guiding the arm, or jogging it with commands — and records it; the arm
  is read through the Franka driver (:class:`~calibration.probe.ArmProbe`), so the same
  session runs against the real arm and the twin. Once three marks are recorded, the
  session predicts where the next mark is and ``approach`` jogs there (a safe height
  above it). Commands (lengths in mm)::

      x+ [MM] | x- | y+ | y- | z+ | z-   jog along a base axis (default step: 'step MM')
      move DX DY DZ                      jog by a vector in the base frame
      approach [MM]                      jog to MM above the predicted next mark (default 10)
      where                              print the tool point (and its table coordinates)
      record                             record the current mark here, go to the next
      skip | redo NAME                   leave the current mark / measure NAME again
      recover                            clear the robot's errors after a reflex
      done                               fit and finish (>= 3 marks)
      abort                              stop, nothing is written
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from calibration.frames import DegenerateMarksError, Mark, TableFit, TableFitConfig, fit_table_frame
from calibration.probe import ArmProbe
from spider_deploy.errors import ConfigError, DriverError, SafetyError, SpiderDeployError
from spider_deploy.formats.calibration import TableCalibration, TablePoint, utc_now

__all__ = ["SessionAborted", "record_marks", "register_table", "table_calibration"]


class SessionAborted(ConfigError):
    """The operator aborted the interactive session; nothing was written."""


def table_calibration(fit: TableFit, tool: str) -> TableCalibration:
    """The calibration file's table section for ``fit`` (measured with ``tool``)."""
    T = fit.T_base_table
    return TableCalibration(
        T_base_table=tuple(tuple(float(x) for x in row) for row in T),
        residuals_m=tuple(float(r) for r in fit.residuals_m),
        points=tuple(TablePoint(n, tuple(float(x) for x in p), tuple(float(x) for x in b))  # type: ignore[arg-type]
                     for n, p, b in zip(fit.names, fit.table_xyz, fit.base_xyz, strict=True)),
        tool=tool,
        plane_normal=tuple(float(x) for x in fit.plane_normal),  # type: ignore[arg-type]
        plane_rms_m=float(fit.plane_rms_m),
        tilt_deg=math.degrees(fit.tilt_rad),
        yaw_deg=math.degrees(fit.yaw_rad),
        std_translation_m=tuple(float(x) if math.isfinite(x) else 0.0 for x in fit.std_translation_m),  # type: ignore[arg-type]
        std_rotation_deg=tuple(math.degrees(x) if math.isfinite(x) else 0.0 for x in fit.std_rotation_rad),  # type: ignore[arg-type]
        created_utc=utc_now(),
    )


def register_table(marks: Sequence[Mark], tool: str = "unknown",
                   config: TableFitConfig | None = None) -> tuple[TableFit, TableCalibration]:
    """Fit the table frame to measured marks; returns the fit and the file section."""
    fit = fit_table_frame(marks, config or TableFitConfig())
    return fit, table_calibration(fit, tool)


_AXES = {"x": 0, "y": 1, "z": 2}


def _mm(tok: str) -> float:
    try:
        v = float(tok)
    except ValueError:
        raise ConfigError(f"{tok!r} is not a number (mm)") from None
    if not math.isfinite(v):
        raise ConfigError(f"{tok!r} is not a finite number (mm)")
    return v * 1e-3


def record_marks(probe: ArmProbe, marks: Sequence[Mark], read_line: Callable[[str], str],
                 write: Callable[[str], None] = print, *, config: TableFitConfig | None = None,
                 step_m: float = 0.005, approach_m: float = 0.01) -> list[Mark]:
    """The interactive session (commands in the module docstring).

    Args:
        probe: the arm and tool (real arm or twin).
        marks: the marks to measure (names and table coordinates; ``base_xyz`` ignored).
        read_line: returns the operator's next command (``input``, or a script in tests).
        write: prints a line for the operator.
        config: the fit's thresholds (``done`` refuses a set the fit would refuse).
        step_m: initial jog step of ``x+`` etc. [m].
        approach_m: default height above the predicted mark for ``approach`` [m].

    Returns:
        The recorded marks (at least 3), with ``base_xyz`` measured, in the input order.

    Raises:
        SessionAborted: the operator typed ``abort`` (or the input ended).
    """
    config = config or TableFitConfig()
    todo = [Mark(m.name, m.table_xyz) for m in marks]
    names = [m.name for m in todo]
    if len(set(names)) != len(names):
        raise DegenerateMarksError(f"mark names {names} are not unique")
    got: dict[str, Mark] = {}
    cur = 0

    def next_open(i: int) -> int:
        for k in list(range(i, len(todo))) + list(range(0, i)):
            if todo[k].name not in got:
                return k
        return -1

    def partial_fit() -> TableFit | None:
        if len(got) < 3:
            return None
        try:
            return fit_table_frame([got[n] for n in names if n in got],
                                   TableFitConfig(config.min_points, config.min_separation_m, config.min_line_offset_m,
                                                  max_residual_m=1.0))
        except DegenerateMarksError:
            return None

    def prompt() -> str:
        if cur < 0:
            return "all marks recorded; 'done' to fit, 'redo NAME' to measure one again > "
        m = todo[cur]
        t = m.table_xyz
        return f"mark {m.name} (table {t[0]:.3f} {t[1]:.3f} {t[2]:.3f} m) [{len(got)}/{len(todo)}] > "

    write(f"{len(todo)} marks; bring the tool ({probe.kin.tool.label}) to each and type 'record'. "
          "Commands: x+/x-/y+/y-/z+/z- [mm], step MM, move DX DY DZ, approach [MM], where, record, skip, "
          "redo NAME, recover, done, abort")
    cur = next_open(0)
    while True:
        try:
            line = read_line(prompt())
        except EOFError:
            raise SessionAborted("input ended before 'done'; nothing was written") from None
        tok = line.strip().split()
        if not tok:
            continue
        cmd, args = tok[0].lower(), tok[1:]
        try:
            if cmd in ("abort", "quit", "exit"):
                raise SessionAborted("aborted by the operator; nothing was written")
            if len(cmd) == 2 and cmd[0] in _AXES and cmd[1] in "+-":
                d = np.zeros(3)
                d[_AXES[cmd[0]]] = (_mm(args[0]) if args else step_m) * (1.0 if cmd[1] == "+" else -1.0)
                p = probe.jog(d)
                write(f"tool at {p[0]:.4f} {p[1]:.4f} {p[2]:.4f} m")
            elif cmd == "step":
                if len(args) != 1 or not _mm(args[0]) > 0:
                    raise ConfigError("usage: step MM (a positive length)")
                step_m = _mm(args[0])
                write(f"step {step_m * 1e3:g} mm")
            elif cmd == "move":
                if len(args) != 3:
                    raise ConfigError("usage: move DX DY DZ (mm, base frame)")
                p = probe.jog(np.array([_mm(a) for a in args]))
                write(f"tool at {p[0]:.4f} {p[1]:.4f} {p[2]:.4f} m")
            elif cmd == "approach":
                fit = partial_fit()
                if fit is None or cur < 0:
                    raise ConfigError("approach needs 3 recorded marks (not on one line) and a mark to go to")
                h = _mm(args[0]) if args else approach_m
                target = fit.table_to_base(np.asarray(todo[cur].table_xyz)) + np.array([0.0, 0.0, h])
                here = probe.measure(1)[0]
                # up first, then across, then down: never drag the tool over the table
                legs = [np.array([0.0, 0.0, max(0.0, target[2] - here[2])]),
                        np.array([target[0] - here[0], target[1] - here[1], 0.0]),
                        np.array([0.0, 0.0, min(0.0, target[2] - here[2])])]
                p = here
                for leg in legs:
                    n = int(math.ceil(np.linalg.norm(leg) / probe.config.max_step_m))
                    for _ in range(n):
                        p = probe.jog(leg / n)
                write(f"{h * 1e3:g} mm above the predicted {todo[cur].name}: tool at {p[0]:.4f} {p[1]:.4f} {p[2]:.4f} m")
            elif cmd == "where":
                p, spread = probe.measure()
                text = f"tool at {p[0]:.4f} {p[1]:.4f} {p[2]:.4f} m (spread {spread * 1e6:.0f} µm)"
                fit = partial_fit()
                if fit is not None:
                    tp = fit.base_to_table(p)
                    text += f"; table {tp[0]:.4f} {tp[1]:.4f} {tp[2]:.4f} m"
                    if cur >= 0:
                        d = fit.table_to_base(np.asarray(todo[cur].table_xyz)) - p
                        text += f"; predicted {todo[cur].name}: move {d[0] * 1e3:.1f} {d[1] * 1e3:.1f} {d[2] * 1e3:.1f} mm"
                write(text)
            elif cmd == "record":
                if cur < 0:
                    raise ConfigError("every mark is recorded; 'redo NAME' to measure one again, or 'done'")
                p, spread = probe.measure()
                m = todo[cur]
                got[m.name] = Mark(m.name, m.table_xyz, (float(p[0]), float(p[1]), float(p[2])))
                write(f"recorded {m.name} at {p[0]:.4f} {p[1]:.4f} {p[2]:.4f} m (spread {spread * 1e6:.0f} µm)")
                fit = partial_fit()
                if fit is not None:
                    worst = int(np.argmax(fit.residuals_m))
                    write(f"fit of {len(got)} marks: rms {fit.rms_m * 1e3:.2f} mm, worst {fit.names[worst]} "
                          f"{fit.residuals_m[worst] * 1e3:.2f} mm")
                cur = next_open(cur + 1)
            elif cmd == "skip":
                if cur >= 0:
                    write(f"skipped {todo[cur].name}")
                    k = next_open(cur + 1)
                    cur = k if k != cur else cur
            elif cmd == "redo":
                if len(args) != 1 or args[0] not in names:
                    raise ConfigError(f"usage: redo NAME, one of {names}")
                got.pop(args[0], None)
                cur = names.index(args[0])
            elif cmd == "recover":
                probe.recover()
                write("robot errors cleared")
            elif cmd == "done":
                recorded = [got[n] for n in names if n in got]
                fit = fit_table_frame(recorded, config)  # refuses a degenerate set, naming the marks
                write(f"table frame from {len(recorded)} marks: rms {fit.rms_m * 1e3:.2f} mm, "
                      f"max {fit.max_residual_m * 1e3:.2f} mm")
                return recorded
            elif cmd in ("help", "?"):
                write(__doc__.split("Commands (lengths in mm)::", 1)[1].rstrip() if __doc__ else "")
            else:
                raise ConfigError(f"unknown command {cmd!r}; type 'help'")
        except SessionAborted:
            raise
        except (DegenerateMarksError, SafetyError, DriverError, ConfigError) as err:
            write(f"refused: {err}")
        except SpiderDeployError as err:  # pragma: no cover - any other project error: report, go on
            write(f"error: {err}")
