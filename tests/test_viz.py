"""Viewer channels: Foxglove's frames and poses agree with the kinematics; live and exported."""

from __future__ import annotations

import json
from pathlib import Path

import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader

from service.cli import main
from service.core.rotations import matrix_from_quaternion
from service.edge.wire import pack
from tests.zenoh_helpers import client, query, start_service, stop_service

REGRESSION = Path(__file__).parents[1] / "recordings" / "regression" / "session.mcap"


def _T(translation: dict, rotation: dict) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = matrix_from_quaternion(np.array([rotation[k] for k in "xyzw"]))
    T[:3, 3] = [translation[k] for k in "xyz"]
    return T


def _messages(path: Path) -> list[tuple[str, str, int, bytes]]:
    with path.open("rb") as f:
        return [(c.topic, s.name if s else "", m.sequence, m.data) for s, c, m in make_reader(f).iter_messages()]


def check_viewer_channels(instrument, messages) -> int:
    joints = [(seq, msgpack.unpackb(d)) for t, _, seq, d in messages if t.endswith("/joints")]
    tfs = [(name, json.loads(d)) for t, name, _, d in messages if t.endswith("/viz/tf")]
    tips = [json.loads(d) for t, _, _, d in messages if t.endswith("/viz/tip")]
    plots = [json.loads(d) for t, _, _, d in messages if t.endswith("/viz/plot")]
    assert len(tfs) == len(tips) == len(plots) > 0
    assert joints
    for (name, tf), tip, plot in zip(tfs, tips, plots, strict=True):
        assert name == "foxglove.FrameTransforms"
        chain = np.eye(4)
        for t in tf["transforms"]:
            chain = chain @ _T(t["translation"], t["rotation"])
        assert tf["transforms"][-1]["child_frame_id"].endswith("/tip")
        q = np.array([plot[k] for k in ("q1_mm", "q2_rad", "q3_rad", "q4_rad", "q5_rad")])
        expected = instrument.fk(q)
        expected[:3, 3] *= 1e-3  # Foxglove: metres
        np.testing.assert_allclose(chain, expected, atol=1e-9)
        np.testing.assert_allclose(_T(tip["pose"]["position"], tip["pose"]["orientation"]), expected, atol=1e-9)
    return len(tfs)


def test_export_derives_foxglove_channels_that_agree_with_the_kinematics(instrument, tmp_path, capsys):
    out = tmp_path / "viz.mcap"
    assert main(["replay", "--export-foxglove", str(out), str(REGRESSION)]) == 0
    msgs = _messages(out)
    assert check_viewer_channels(instrument, msgs) > 100
    raw = [m for m in msgs if "/viz/" not in m[0]]
    assert len(raw) == len(_messages(REGRESSION)) - len([m for m in _messages(REGRESSION) if "/viz/" in m[0]])
    assert {name for t, name, _, _ in msgs if t.endswith("/viz/target")} == {"foxglove.PoseInFrame"}
    # the export replays like the original
    assert main(["replay", str(out), "--no-progress"]) == 0


@pytest.mark.parametrize("mode", ["final", "steps"])
def test_the_service_writes_viewer_channels_as_it_records(instrument, tmp_path, mode):
    svc = start_service(tmp_path, "--viz", mode)
    try:
        with client(svc.port) as (session, _, _):
            target = {"id": "viz", "position": [4.0, -8.0, 44.0], "orientation": [0.0, 0.0, 1.0, 0.0]}
            T = instrument.fk(np.array([12.0, 0.2, 0.1, -0.3, 0.2]))
            from service.core.rotations import quaternion_from_matrix

            target.update(position=T[:3, 3].tolist(), orientation=quaternion_from_matrix(T[:3, :3]).tolist())
            ok, r = query(session, "endo/ik/left/solve", pack(target))
            assert ok and r["commanded"]
    finally:
        stop_service(svc)
    msgs = [m for p in sorted(svc.recordings.glob("*.mcap")) for m in _messages(p)]
    commands = [m for m in msgs if m[0].endswith("/joints")]
    assert len(commands) > 1
    assert check_viewer_channels(instrument, msgs) == (len(commands) if mode == "steps" else 1)


def _schemas_and_channels(path: Path) -> tuple[list[str], dict[int, str]]:
    """The schema records of the data section (names, in order) and the schema each channel uses."""
    from mcap.records import Channel, Schema
    from mcap.stream_reader import StreamReader

    schemas, used, names = [], {}, {}
    with path.open("rb") as f:
        for record in StreamReader(f, emit_chunks=False).records:
            if isinstance(record, Schema) and record.id not in names:
                names[record.id] = record.name
                schemas.append(record.name)
            elif isinstance(record, Channel):
                used[record.id] = names[record.schema_id]
    return schemas, used


@pytest.mark.slow  # two exports of the regression set (about 20 s)
def test_the_export_writes_each_schema_once_and_only_those_its_channels_use(tmp_path, capsys):
    once = tmp_path / "once.mcap"
    twice = tmp_path / "twice.mcap"  # an export of an export: its viewer channels derived anew, not repeated
    assert main(["replay", "--export-foxglove", str(once), str(REGRESSION)]) == 0
    assert main(["replay", "--export-foxglove", str(twice), str(once)]) == 0
    for path in (once, twice):
        schemas, used = _schemas_and_channels(path)
        assert len(schemas) == len(set(schemas)), schemas
        assert set(schemas) == set(used.values()), (schemas, used)
    assert _messages(once) == _messages(twice)
    # a recording with no result to draw: no viewer message, so no viewer schema
    from mcap.writer import Writer

    from service.edge.mcap_files import copy_records, read_complete_records

    bare = tmp_path / "requests_only.mcap"
    with bare.open("wb") as f:
        w = Writer(f)
        w.start()
        copy_records(w, *read_complete_records(REGRESSION)[:4], keep=lambda c: c.topic.endswith("/request"))
        w.finish()
    exported = tmp_path / "bare_viz.mcap"
    assert main(["replay", "--export-foxglove", str(exported), str(bare)]) == 0
    assert "0 viewer messages" in capsys.readouterr().out
    schemas, used = _schemas_and_channels(exported)
    assert schemas == ["target_pose"] and set(used.values()) == {"target_pose"}
