"""spider-deploy: demo → physically feasible robot trajectory → checked, dry-run, streamed.

The base and the application: file formats, robot specs and models, the scene builder,
the CLI and the Rerun views. Retargeting lives in :mod:`retarget`, drivers and the twin
in :mod:`hardware`, calibration in :mod:`calibration`.
"""

from spider_deploy.errors import (
    ConfigError,
    DeviceTimeout,
    DriverError,
    FormatError,
    NotBuiltError,
    SafetyError,
    SpiderDeployError,
)

__version__ = "0.1.0"

__all__ = [
    "ConfigError",
    "DeviceTimeout",
    "DriverError",
    "FormatError",
    "NotBuiltError",
    "SafetyError",
    "SpiderDeployError",
    "__version__",
]
