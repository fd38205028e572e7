"""The one exception tree of spider-deploy.

Every error a user can meet derives from :class:`SpiderDeployError`. Messages name the
field or joint, the value and the limit, e.g.::

    SafetyError: joint panda_joint4 velocity 2.61 rad/s exceeds limit 2.175 at t=1.234 s
"""

from __future__ import annotations

__all__ = [
    "ConfigError",
    "DeviceTimeout",
    "DriverError",
    "FormatError",
    "NotBuiltError",
    "SafetyError",
    "SpiderDeployError",
]


class SpiderDeployError(Exception):
    """Base class of every spider-deploy error."""


class FormatError(SpiderDeployError):
    """A file or in-memory record does not match its format (field, value, expected)."""


class ConfigError(SpiderDeployError):
    """A configuration object was given an unknown key, a wrong type or a bad value."""


class SafetyError(SpiderDeployError):
    """A limit would be or was violated; nothing moved (pre-flight) or a stop was made."""


class DriverError(SpiderDeployError):
    """A hardware (or twin) driver failed, faulted, or was used out of order."""


class DeviceTimeout(DriverError):
    """A device stopped answering within its deadline."""


class NotBuiltError(SpiderDeployError):
    """A command exists in the CLI but its capability has not been built yet."""
