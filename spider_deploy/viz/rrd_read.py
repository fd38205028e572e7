"""Read a written ``.rrd`` back with Rerun's own loader (``rerun.chunk.RrdReader``).

Used by the tests (entity paths, timelines, value counts per stage), by
``spider-deploy view FILE --summary`` on machines without a display, and by the
renderer that draws images of the logged data (``benchmarks/render_views.py``).

Rerun 0.41 has no ``rerun.dataframe`` module any more; its local reader is
``rerun.chunk.RrdReader(path).stream()`` (chunks as Arrow record batches). The
DataFusion query layer (``ChunkStore.reader``) needs the optional ``datafusion``
package, which is not a dependency, so this module works on the chunks directly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from spider_deploy.errors import FormatError

__all__ = ["EntitySummary", "RecordingSummary", "blueprint_views", "read_column", "read_rrd"]

_ROW_ID = "rerun.controls.RowId"


@dataclass
class EntitySummary:
    """What one entity holds: component names, timelines, row counts."""

    path: str
    components: set[str] = field(default_factory=set)
    timelines: set[str] = field(default_factory=set)
    rows: int = 0  # temporal rows (summed over chunks)
    static_rows: int = 0

    @property
    def static(self) -> bool:
        return self.static_rows > 0 and self.rows == 0


@dataclass
class RecordingSummary:
    """Contents of an ``.rrd``: application/recording ids, entities, timelines, blueprint."""

    path: Path
    application_id: str
    recording_id: str
    entities: dict[str, EntitySummary]
    timelines: set[str]
    has_blueprint: bool
    size_bytes: int

    def under(self, prefix: str) -> dict[str, EntitySummary]:
        """Entities at or below ``prefix`` (with or without the leading '/')."""
        p = "/" + prefix.strip("/")
        return {k: v for k, v in self.entities.items() if k == p or k.startswith(p + "/")}


def _reader(path: str | Path):
    import rerun as rr

    path = Path(path)
    if not path.is_file():
        raise FormatError(f"recording {str(path)!r}: file not found")
    try:
        return rr.chunk.RrdReader(path)
    except Exception as err:  # the binding raises ValueError / OSError on a bad file
        raise FormatError(f"recording {str(path)!r}: not a readable .rrd ({err})") from err


def read_rrd(path: str | Path) -> RecordingSummary:
    """Summarise the first recording store of ``path`` (entities, timelines, rows)."""
    rd = _reader(path)
    recs = rd.recordings()
    if not recs:
        raise FormatError(f"recording {str(path)!r}: the file holds no recording store")
    entities: dict[str, EntitySummary] = {}
    timelines: set[str] = set()
    for chunk in rd.stream(store=recs[0]):
        ent = entities.setdefault(chunk.entity_path, EntitySummary(chunk.entity_path))
        tl = set(chunk.timeline_names)
        timelines |= tl
        ent.timelines |= tl
        names = chunk.to_record_batch().schema.names
        ent.components |= {n for n in names if n != _ROW_ID and n not in tl}
        if chunk.is_static:
            ent.static_rows += chunk.num_rows
        else:
            ent.rows += chunk.num_rows
    return RecordingSummary(
        path=Path(path),
        application_id=recs[0].application_id,
        recording_id=recs[0].recording_id,
        entities=entities,
        timelines=timelines,
        has_blueprint=bool(rd.blueprints()),
        size_bytes=Path(path).stat().st_size,
    )


def _index_to_float(col) -> np.ndarray:
    import pyarrow as pa

    t = col.type
    if pa.types.is_duration(t) or pa.types.is_timestamp(t):
        ns = col.cast(pa.int64()).to_numpy(zero_copy_only=False)
        return ns.astype(np.float64) * 1e-9
    return col.to_numpy(zero_copy_only=False).astype(np.float64)


def read_column(
    path: str | Path, entity: str, component: str, timeline: str | None = None
) -> tuple[np.ndarray | None, list]:
    """All rows of ``entity``'s ``component`` (e.g. ``"Scalars:scalars"``), sorted by time.

    Returns ``(times, values)``: ``times`` in seconds for duration/timestamp timelines
    (the sequence number for sequence timelines), or None for static rows (``timeline``
    None); ``values`` one Python list per row (Arrow ``to_pylist``).
    """
    rd = _reader(path)
    want = "/" + entity.strip("/")
    times: list[np.ndarray] = []
    values: list = []
    for chunk in rd.stream():
        if chunk.entity_path != want:
            continue
        if timeline is None and not chunk.is_static:
            continue
        if timeline is not None and timeline not in chunk.timeline_names:
            continue
        rb = chunk.to_record_batch()
        if component not in rb.schema.names:
            continue
        vals = rb.column(component).to_pylist()
        if timeline is not None:
            times.append(_index_to_float(rb.column(timeline)))
        values.extend(vals)
    if timeline is None:
        return None, values
    if not times:
        return np.zeros(0), []
    t = np.concatenate(times)
    order = np.argsort(t, kind="stable")
    return t[order], [values[i] for i in order]


def blueprint_views(path: str | Path) -> list[tuple[str, str, str]]:
    """The views of the blueprint stored in ``path``: ``(kind, name, origin)`` each, e.g.
    ``("3D", "3D", "world")``, ``("TimeSeries", "joints: arm", "plots/joints/arm")``,
    ``("TextLog", "events", "events")``. Empty when the file holds no blueprint."""
    rd = _reader(path)
    out: list[tuple[str, str, str]] = []
    for bp in rd.blueprints():
        for chunk in rd.stream(store=bp):
            if not chunk.entity_path.startswith("/view/"):
                continue
            rb = chunk.to_record_batch()
            names = rb.schema.names
            if "ViewBlueprint:class_identifier" not in names:
                continue

            def col(k: str, rb=rb, names=names) -> list:
                return rb.column(k).to_pylist() if k in names else [None] * rb.num_rows

            for kind, name, origin in zip(col("ViewBlueprint:class_identifier"), col("ViewBlueprint:display_name"),
                                          col("ViewBlueprint:space_origin"), strict=True):
                out.append(((kind or [""])[0], (name or [""])[0], (origin or [""])[0]))
    return out
