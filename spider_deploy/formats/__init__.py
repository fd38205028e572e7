"""Versioned file formats: demo, kinematic reference, episode, execution log.

Every format is an ``.npz`` read with ``allow_pickle=False``; every entry is a numeric
array or a 0-d/1-d unicode string; a ``format`` entry names the version. Loaders validate
strictly and raise :class:`~spider_deploy.errors.FormatError` naming the file, the field,
the value and what was expected; unknown keys are ignored on read and never written;
writers validate first and write atomically (temporary file + rename).
"""

from spider_deploy.formats._npz import ModelIdentity
from spider_deploy.formats.demo import (
    FINGER_NAMES,
    FINGERTIP_KEYPOINTS,
    HOI_FORMAT,
    MANO21_NAMES,
    WRIST_FRAMES,
    Demo,
    bone_length_series,
    bone_lengths,
    load_demo,
    load_hoi_npz,
    load_obj_mesh,
    load_spider_keypoints,
    palm_frame_from_keypoints,
    save_hoi_npz,
)
from spider_deploy.formats.episode import (
    EPISODE_FORMAT,
    Episode,
    JointTrack,
    load_episode,
    save_episode,
)
from spider_deploy.formats.execlog import (
    EVENT_LEVELS,
    EXEC_MODES,
    EXECLOG_FORMAT,
    ExecLog,
    ExecLogHeader,
    ExecLogWriter,
    load_execlog,
    recover_execlog,
)
from spider_deploy.formats.kinref import (
    KINREF_FORMAT,
    KinematicReference,
    load_kinref,
    save_kinref,
)

__all__ = [
    "EPISODE_FORMAT",
    "EVENT_LEVELS",
    "EXECLOG_FORMAT",
    "EXEC_MODES",
    "FINGERTIP_KEYPOINTS",
    "FINGER_NAMES",
    "HOI_FORMAT",
    "KINREF_FORMAT",
    "MANO21_NAMES",
    "WRIST_FRAMES",
    "Demo",
    "Episode",
    "ExecLog",
    "ExecLogHeader",
    "ExecLogWriter",
    "JointTrack",
    "KinematicReference",
    "ModelIdentity",
    "bone_length_series",
    "bone_lengths",
    "load_demo",
    "load_episode",
    "load_execlog",
    "load_hoi_npz",
    "load_kinref",
    "load_obj_mesh",
    "load_spider_keypoints",
    "palm_frame_from_keypoints",
    "recover_execlog",
    "save_episode",
    "save_hoi_npz",
    "save_kinref",
]
