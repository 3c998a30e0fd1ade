"""Channels a person can look at: Foxglove's 3D and plot panels, derived from the raw recording.

For every joint command (and every result) of a request: the instrument's link frames
(``foxglove.FrameTransforms``, ``<instrument>/base`` → ``<instrument>/link_1`` … ``/tip``), the tip
pose and the target pose (``foxglove.PoseInFrame``), and a plot-friendly row of joint values and
errors (``endo_ik.PlotPoint``). JSON messages with JSON Schemas. **Lengths in metres** in the Foxglove
messages, as Foxglove's 3D panel expects; the plot row keeps mm, rad and degrees, named in its fields.

The service writes them beside the raw channels as it records when asked (``--viz final``: the final
configuration of each request; ``--viz steps``: every step), from a background thread that shares the
interpreter with the solver, so they cost solve time and are off by default; ``endo-ik replay --export-foxglove``
derives them for every step from any old recording.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.core.kinematics import Array, Instrument, orientation_error_deg, position_error_mm
from service.core.rotations import quaternion_from_matrix
from service.edge.thread_names import VIZ, named

log = logging.getLogger("endo_ik.viz")
MM_TO_M = 1e-3

JOINT_FIELDS = ("q1_mm", "q2_rad", "q3_rad", "q4_rad", "q5_rad")
_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_VEC = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.FrameTransforms": {
        "title": "foxglove.FrameTransforms", "type": "object",
        "properties": {"transforms": {"type": "array", "items": {
            "type": "object",
            "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                           "child_frame_id": {"type": "string"}, "translation": _VEC, "rotation": _QUAT}}}}},
    "foxglove.PoseInFrame": {
        "title": "foxglove.PoseInFrame", "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                       "pose": {"type": "object", "properties": {"position": _VEC, "orientation": _QUAT}}}},
    "endo_ik.PlotPoint": {
        "title": "endo_ik.PlotPoint", "type": "object",
        "properties": {"id": {"anyOf": [{"type": "string"}, {"type": "integer"}, {"type": "null"}]},
                       "step": {"type": "integer"},
                       **{f: {"type": "number"} for f in JOINT_FIELDS},
                       "position_error_mm": {"type": "number"}, "orientation_error_deg": {"type": "number"}}},
}
TOPICS = {"tf": "foxglove.FrameTransforms", "tip": "foxglove.PoseInFrame", "target": "foxglove.PoseInFrame",
          "plot": "endo_ik.PlotPoint"}


def viz_topic(instrument: str, kind: str) -> str:
    return f"/endo_ik/{instrument}/viz/{kind}"


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _pose(T: Array) -> dict[str, Any]:
    p = T[:3, 3] * MM_TO_M
    q = quaternion_from_matrix(T[:3, :3])
    return {"position": dict(zip("xyz", map(float, p), strict=True)),
            "orientation": dict(zip("xyzw", map(float, q), strict=True))}


def frame_transforms(instrument: Instrument, name: str, q: Array, stamp_ns: int) -> dict[str, Any]:
    frames = np.asarray(instrument.link_frames(q))  # (J + 1, 4, 4), each in the base frame
    names = [f"{name}/link_{j + 1}" for j in range(instrument.dof)] + [f"{name}/tip"]
    parents = np.concatenate([np.eye(4)[None], frames[:-1]])
    rel = np.linalg.inv(parents) @ frames  # each frame in its parent's, all at once
    positions, rotations = rel[:, :3, 3] * MM_TO_M, quaternion_from_matrix(rel[:, :3, :3])
    stamp = _stamp(stamp_ns)
    transforms = [{"timestamp": stamp, "parent_frame_id": parent, "child_frame_id": child,
                   "translation": dict(zip("xyz", map(float, p), strict=True)),
                   "rotation": dict(zip("xyzw", map(float, r), strict=True))}
                  for parent, child, p, r in zip([f"{name}/base", *names[:-1]], names, positions, rotations,
                                                 strict=True)]
    return {"transforms": transforms}


def derive(instrument: Instrument, name: str, target2base: Array | None, rid: Any,
           steps: list[tuple[int, Array, int]]) -> list[tuple[str, int, bytes]]:
    """Viewer messages of one request: ``(topic, log_time_ns, json bytes)``.

    :param steps: ``(step index, q (J,), stamp_ns)`` of every joint command (or the result's q).
    """
    out: list[tuple[str, int, bytes]] = []
    if target2base is not None and steps:
        msg = {"timestamp": _stamp(steps[0][2]), "frame_id": f"{name}/base", "pose": _pose(target2base)}
        out.append((viz_topic(name, "target"), steps[0][2], json.dumps(msg).encode()))
    for k, q, stamp in steps:
        tip = instrument.fk(q)
        out.append((viz_topic(name, "tf"), stamp, json.dumps(frame_transforms(instrument, name, q, stamp)).encode()))
        out.append((viz_topic(name, "tip"), stamp, json.dumps(
            {"timestamp": _stamp(stamp), "frame_id": f"{name}/base", "pose": _pose(tip)}).encode()))
        row: dict[str, Any] = {"id": rid, "step": int(k)}
        row.update({f: float(v) for f, v in zip(JOINT_FIELDS, q, strict=True)})
        if target2base is not None:
            row["position_error_mm"] = float(position_error_mm(tip, target2base))
            row["orientation_error_deg"] = float(orientation_error_deg(tip, target2base))
        out.append((viz_topic(name, "plot"), stamp, json.dumps(row).encode()))
    return out


@dataclass
class VizJob:
    instrument: str
    sequence: int
    target2base: Array | None
    rid: Any
    steps: list[tuple[int, Array, int]]


class LiveViz:
    """Derives viewer channels in a background thread and writes them through the recorder.

    A bounded queue: under a flood the viewer channels skip requests (counted), the raw channels never do.
    """

    def __init__(self, recorder: Any, instruments: dict[str, Instrument], every_step: bool = False,
                 maxsize: int = 256) -> None:
        self.recorder, self.instruments, self.every_step = recorder, instruments, every_step
        self._queue: queue.Queue[VizJob | None] = queue.Queue(maxsize=maxsize)
        self.skipped = 0
        self._thread = threading.Thread(target=named(VIZ, self._run), name="viz", daemon=True)

    def start(self) -> LiveViz:
        self._thread.start()
        return self

    def submit(self, job: VizJob) -> None:
        if not self.every_step:
            job.steps = job.steps[-1:]
        try:
            self._queue.put_nowait(job)
        except queue.Full:
            self.skipped += 1

    def _run(self) -> None:
        while (job := self._queue.get()) is not None:
            try:
                for topic, stamp, data in derive(self.instruments[job.instrument], job.instrument, job.target2base,
                                                 job.rid, job.steps):
                    name = TOPICS[topic.rsplit("/", 1)[1]]
                    self.recorder.write_json(topic, name, SCHEMAS[name], data, job.sequence, stamp)
            except Exception:
                log.exception("viewer channels for request %d failed", job.sequence)

    def close(self) -> None:
        try:
            self._queue.put(None, timeout=1.0)
        except queue.Full:
            pass
        self._thread.join(timeout=1.0)
