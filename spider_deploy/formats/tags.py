"""The ``format`` entry of each ``.npz`` format: the version tags, in one place.

Each format module re-exports its own tag; :mod:`spider_deploy.formats.sniff` reads them
here, so telling files apart needs none of the loaders.
"""

from __future__ import annotations

__all__ = ["EPISODE_FORMAT", "EXECLOG_FORMAT", "HOI_FORMAT", "KINREF_FORMAT"]

HOI_FORMAT = "hoi-npz/1"  # human demonstrations (shared/demos/README.md)
EPISODE_FORMAT = "spider-deploy/episode/1"
EXECLOG_FORMAT = "spider-deploy/execlog/1"
KINREF_FORMAT = "spider-deploy/kinref/1"
