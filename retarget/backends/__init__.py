"""Batched rollout backends behind one interface: MuJoCo CPU and MuJoCo Warp.

Backends by name (python-can style)::

    with make_backend("cpu", problem, cfg) as backend:
        result = optimize(problem, cfg, backend=backend)

``"cpu"``: :class:`retarget.backends.cpu.CpuBackend` (``mujoco.rollout``).
``"warp"``: ``retarget.backends.warp.WarpBackend`` (MuJoCo Warp, GPU), imported only when
asked for, so machines without Warp never import it.
"""

from __future__ import annotations

import importlib

from retarget.backends.base import (
    COST_TERMS,
    NominalTrajectory,
    RolloutBackend,
    RolloutModel,
    RolloutResult,
    build_rollout_model,
)
from spider_deploy.errors import ConfigError

__all__ = [
    "BACKENDS",
    "COST_TERMS",
    "NominalTrajectory",
    "RolloutBackend",
    "RolloutModel",
    "RolloutResult",
    "build_rollout_model",
    "make_backend",
]

#: name -> "module:class"
BACKENDS: dict[str, str] = {
    "cpu": "retarget.backends.cpu:CpuBackend",
    "warp": "retarget.backends.warp:WarpBackend",
}


def make_backend(name: str, problem, cfg, **kwargs) -> RolloutBackend:
    """Build backend ``name`` for ``problem`` and ``cfg`` (extra keyword arguments go to
    the backend's constructor).

    Raises:
        ConfigError: unknown name (lists the valid ones) or a backend that cannot be
            imported on this machine (names the missing module).
    """
    try:
        target = BACKENDS[name]
    except KeyError:
        raise ConfigError(f"unknown rollout backend {name!r}; valid: {sorted(BACKENDS)}") from None
    mod, cls = target.split(":")
    try:
        module = importlib.import_module(mod)
    except ImportError as err:
        raise ConfigError(f"rollout backend {name!r} is not available here: {err}") from err
    return getattr(module, cls)(problem, cfg, **kwargs)
