"""Defaults of the manipulated object and the table, in one place.

Demo files carry no mass, friction or collision geometry; retargeting (the scene it
optimizes in) and the twin (the scene a plan is dry-run in) must assume the same, or a
plan is checked against a different world than it was made for. Both read them here.
"""

from __future__ import annotations

from dataclasses import dataclass

from spider_deploy.errors import ConfigError

__all__ = [
    "DEFAULT_CONVEX",
    "OBJECT_DENSITY",
    "OBJECT_FRICTION",
    "TABLE_FRICTION",
    "ConvexSettings",
]

#: Object density when neither the episode nor the user gives the mass [kg/m³]: a
#: half-full container (the DexMV mustard bottle 0.31 kg, the default demo's box 0.15 kg).
#: Chosen for the hand: with the public driver's PWM caps the modelled Allegro presses
#: 1.5–3 N per fingertip, and a full YCB bottle (1000 kg/m³, 0.61 kg) slips out of a
#: fingertip grasp in most rollouts. Give the mass when the real object's is known.
OBJECT_DENSITY = 500.0

#: MuJoCo geom friction of the object (sliding, torsional, rolling).
OBJECT_FRICTION = (1.0, 0.005, 0.0001)

#: MuJoCo geom friction of the table top (sliding, torsional, rolling).
TABLE_FRICTION = (0.8, 0.005, 0.0001)


@dataclass(frozen=True)
class ConvexSettings:
    """Convex decomposition of the object mesh (CoACD) into collision pieces.

    ``threshold``: concavity threshold (smaller = more, tighter pieces); at most
    ``max_hulls`` pieces of at most ``max_hull_vertices`` vertices each.
    """

    threshold: float = 0.05
    max_hulls: int = 8
    max_hull_vertices: int = 128

    def __post_init__(self) -> None:
        if not 0 < self.threshold <= 1:
            raise ConfigError(f"ConvexSettings.threshold {self.threshold} must be in (0, 1]")
        if self.max_hulls < 1 or self.max_hull_vertices < 4:
            raise ConfigError(f"ConvexSettings: max_hulls {self.max_hulls} must be >= 1 and "
                              f"max_hull_vertices {self.max_hull_vertices} >= 4")

    def as_kwargs(self) -> dict[str, float | int]:
        """Keyword arguments of :func:`spider_deploy.mesh.convex_decomposition`."""
        return {"threshold": self.threshold, "max_hulls": self.max_hulls,
                "max_hull_vertices": self.max_hull_vertices}


#: The decomposition retargeting and the twin both use.
DEFAULT_CONVEX = ConvexSettings()
