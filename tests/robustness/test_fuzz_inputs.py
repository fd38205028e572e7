"""Property tests of everything that reads outside data: the file loaders on damaged bytes
and on fields of any dtype and shape, the JSON loaders on any JSON, and the Allegro CAN
decoder on any frame. A loader either returns a valid record or raises one of the
project's errors (``FormatError`` / ``ConfigError``), with a one-line message; the decoder
never raises at all (its contract: bus content is data, not control flow).
"""

from __future__ import annotations

import json
import pathlib
import tempfile

import can
import numpy as np
import pytest
import robust_cases as rc
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from hardware.allegro import protocol
from spider_deploy.errors import ConfigError, FormatError
from spider_deploy.formats import load_demo, load_episode, load_execlog, load_kinref
from spider_deploy.formats.placement import load_placement
from spider_deploy.formats.twin_dynamics import load_twin_dynamics

LOADERS = {"demo": load_demo, "episode": load_episode, "kinref": load_kinref, "execlog": load_execlog}
FUZZ = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module")
def bases():
    with tempfile.TemporaryDirectory(prefix="spider-fuzz-") as tmp:
        b = rc.build_bases(pathlib.Path(tmp))
        yield {k: (p, p.read_bytes() if p.is_file() else b"") for k, p in b.items()}


def _load(loader, data: bytes, suffix: str = ".npz"):
    with tempfile.TemporaryDirectory() as tmp:
        p = pathlib.Path(tmp) / f"x{suffix}"
        p.write_bytes(data)
        try:
            return loader(p)
        except (FormatError, ConfigError) as err:
            assert "\n" not in str(err), str(err)
            return err


@FUZZ
@given(data=st.data())
def test_loaders_on_damaged_bytes(bases, data):
    fmt = data.draw(st.sampled_from(sorted(LOADERS)))
    raw = bytearray(bases[fmt][1])
    for _ in range(data.draw(st.integers(0, 6))):
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(raw)))
    if data.draw(st.booleans()):
        raw = raw[:cut]
    _load(LOADERS[fmt], bytes(raw))


_FIELDS = {"demo": ("fps", "right_keypoints", "object_pose", "object_names", "object_0_vertices", "object_0_faces",
                    "table_height"),
           "episode": ("dt", "times", "q", "qd", "joint_names", "object_pose", "tip_contact", "contact_wrench",
                       "placement", "seeds", "robot_name"),
           "kinref": ("times", "qpos", "joint_names", "placement", "ik_residuals", "demo_hash"),
           "execlog": ("t", "arm_q_cmd", "hand_q_meas", "overrun", "event_t", "event_level", "tick_dt", "mode")}
_DTYPES = st.sampled_from([np.float64, np.float32, np.int64, np.int32, np.uint8, np.bool_, np.complex64, "U3"])


@FUZZ
@given(data=st.data())
def test_loaders_on_fields_of_any_dtype_and_shape(bases, data):
    fmt = data.draw(st.sampled_from(sorted(_FIELDS)))
    with np.load(bases[fmt][0], allow_pickle=False) as z:
        entries = {k: z[k] for k in z.files}
    for key in data.draw(st.lists(st.sampled_from(_FIELDS[fmt]), min_size=1, max_size=2, unique=True)):
        entries[key] = data.draw(hnp.arrays(_DTYPES, hnp.array_shapes(min_dims=0, max_dims=3, max_side=6)))
    with tempfile.TemporaryDirectory() as tmp:
        p = pathlib.Path(tmp) / "x.npz"
        np.savez(p, **entries)
        try:
            LOADERS[fmt](p)
        except (FormatError, ConfigError) as err:
            assert "\n" not in str(err)


_JSON = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
                     lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
                     max_leaves=12)
_JSON_FILES = {"placement": (load_placement, {"format": "spider-deploy/placement/1", "yaw": 0.1, "x": 0.5, "y": 0.0}),
               "twin": (load_twin_dynamics, {"format": "spider-twin-dynamics/1", "object_mass": 0.3})}


@FUZZ
@given(which=st.sampled_from(sorted(_JSON_FILES)), key=st.sampled_from(
    ["format", "yaw", "x", "y", "table_height", "score", "source", "object_mass", "arm_damping", "object_friction",
     "impedance_stiffness", "inertia_feedforward", "other"]), value=_JSON, whole=st.booleans())
def test_json_loaders_on_any_json(which, key, value, whole):
    loader, good = _JSON_FILES[which]
    doc = value if whole else {**good, key: value}
    _load(loader, json.dumps(doc).encode(), ".json")


_MESSAGES = tuple(getattr(protocol, n) for n in protocol.__all__
                  if isinstance(getattr(protocol, n), type) and n not in ("MsgId", "StatusBit"))


@settings(max_examples=600, deadline=None)
@given(arb=st.integers(0, 0x1FFFFFFF), data=st.binary(max_size=8), remote=st.booleans(), extended=st.booleans(),
       error=st.booleans(), bit2=st.sampled_from(["throttling", "internal_comm_fault"]))
def test_the_can_decoder_never_raises(arb, data, remote, extended, error, bit2):
    msg = can.Message(arbitration_id=arb if extended else arb & 0x7FF, data=data, dlc=len(data),
                      is_remote_frame=remote, is_extended_id=extended, is_error_frame=error)
    m = protocol.decode(msg, bit2)
    assert isinstance(m, _MESSAGES), type(m)


@settings(max_examples=300, deadline=None)
@given(mid=st.sampled_from(sorted(int(m) for m in protocol.MsgId)), dev=st.integers(0, 3), data=st.binary(max_size=8))
def test_the_can_decoder_on_every_known_id(mid, dev, data):
    m = protocol.decode(can.Message(arbitration_id=protocol.can_id(mid, dev), data=data, dlc=len(data),
                                    is_extended_id=False))
    assert isinstance(m, _MESSAGES)
    if not isinstance(m, (protocol.Malformed, protocol.Unknown)):
        assert m.device_id == dev
