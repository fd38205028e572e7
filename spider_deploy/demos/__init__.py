"""Built-in demonstrations that need no external data.

:func:`make_default_demo` builds the default demo (a right hand lifting a box, HOI-npz v1
conventions) procedurally and deterministically; :func:`write_default_demo` saves it.
"""

from spider_deploy.demos.default import (
    BOX_SIZE,
    CONTACT_FINGERS,
    DEFAULT_DEMO_FPS,
    DEFAULT_DEMO_PHASES,
    LIFT_HEIGHT,
    box_mesh,
    box_signed_distance,
    make_default_demo,
    write_default_demo,
)
from spider_deploy.demos.hand import HAND_PARAM_NAMES, N_HAND_PARAMS, hand_keypoints

__all__ = [
    "BOX_SIZE",
    "CONTACT_FINGERS",
    "DEFAULT_DEMO_FPS",
    "DEFAULT_DEMO_PHASES",
    "HAND_PARAM_NAMES",
    "LIFT_HEIGHT",
    "N_HAND_PARAMS",
    "box_mesh",
    "box_signed_distance",
    "hand_keypoints",
    "make_default_demo",
    "write_default_demo",
]
