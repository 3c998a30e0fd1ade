"""``endo-ik replay --export-foxglove``: a copy of a recording with the viewer channels derived for every step."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from service.core.kinematics import Instrument
from service.edge.foxglove import SCHEMAS, TOPICS, derive
from service.edge.mcap_files import copy_records, read_complete_records
from service.edge.wire import WireError, Workspace, decode_target
from service.tools.replay import read_recording, recorded_description


def export_foxglove(src: Path, dst: Path) -> int:
    """Copy the recording ``src`` to ``dst`` with the viewer channels derived; returns messages added.

    Each instrument is the one the recording's metadata describes (else Table I).
    """
    schemas, channels, messages, metas, _ = read_complete_records(src)
    rec = read_recording(src)
    served: dict[str, tuple[Instrument, Workspace]] = {}
    derived: list[tuple[str, int, int, bytes]] = []
    for req in rec.requests:
        if req.result is None or req.payload is None:
            continue
        if req.instrument not in served:
            described = recorded_description(rec.metadata, req.instrument)
            inst = Instrument(described) if described is not None else Instrument.default()
            served[req.instrument] = (inst, Workspace.of(inst))
        instrument, workspace = served[req.instrument]
        try:
            target = decode_target(req.payload, instrument, workspace, req.encoding).target2base
        except WireError:
            continue
        if req.commands:
            steps = [(int(c["step"]), np.array(c["q"], dtype=np.float64), int(c["stamp_ns"])) for c in req.commands]
        elif req.result.get("q") is not None:
            steps = [(int(req.result["steps"]), np.array(req.result["q"], dtype=np.float64),
                      int(req.result.get("stamp_ns", 0)))]
        else:
            continue
        derived += [(t, req.sequence, ts, d) for t, ts, d in derive(instrument, req.instrument, target,
                                                                    req.result.get("id"), steps)]
    with dst.open("wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="endo-ik export-foxglove")
        copy_records(w, schemas, channels, messages, metas, keep=lambda c: "/viz/" not in c.topic)  # derived anew
        viz_sid: dict[str, int] = {}  # each viewer schema once, when a channel first needs it
        viz_cid: dict[str, int] = {}
        for topic, seq, stamp, data in derived:
            if topic not in viz_cid:
                name = TOPICS[topic.rsplit("/", 1)[1]]
                if name not in viz_sid:
                    viz_sid[name] = w.register_schema(name, "jsonschema", json.dumps(SCHEMAS[name]).encode())
                units = "m (Foxglove)" if name.startswith("foxglove.") else "mm, rad, deg"
                viz_cid[topic] = w.register_channel(topic, "json", viz_sid[name], {"units": units})
            w.add_message(viz_cid[topic], stamp, data, stamp, seq & 0xFFFFFFFF)
        w.finish()
    return len(derived)
