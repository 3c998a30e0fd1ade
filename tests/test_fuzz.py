"""Hostile input, generated: the decoder answers every payload with a request or a WireError, nothing else.

Four strategies of 2,500 examples each (10,000 per run): random bytes, random msgpack structures,
valid targets with one field replaced by something hostile, and valid targets cut short. A sample of
them goes to the live service, which must refuse each with a reason and then serve a valid request.
"""

from __future__ import annotations

import math
import random
from typing import Any

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.core.formulation import step_sizes
from service.core.kinematics import Instrument
from service.edge.config import InstrumentSettings
from service.edge.handler import InstrumentState, RequestHandler
from service.edge.wire import TargetRequest, WireError, Workspace, decode_target, pack
from service.solvers.policy import PolicySolver
from tests.wire_examples import valid

INST = Instrument.default()
WORKSPACE = Workspace.of(INST)
FUZZ = settings(max_examples=2500, deadline=None, suppress_health_check=[HealthCheck.too_slow])

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=40), st.binary(max_size=40),
)
structures = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=8), st.dictionaries(st.text(max_size=12), inner, max_size=8)), max_leaves=30)
hostile_values = st.one_of(
    structures,
    st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=0, max_size=8),
    st.lists(st.floats(min_value=-1e6, max_value=1e6), min_size=3, max_size=5),
    st.lists(st.floats(), min_size=100, max_size=2000),
    st.text(min_size=1000, max_size=6000),
)
fields = st.sampled_from(["id", "position", "orientation", "matrix", "seed", "tolerance", "allow_approximate",
                          "stamp_ns", "extra_field"])


def check_outcome(payload: bytes) -> str:
    """Decode; anything but a TargetRequest or a WireError is a bug. Returns the WireError text or 'ok'."""
    try:
        r = decode_target(payload, INST, WORKSPACE)
    except WireError as err:
        assert err.field and err.problem and str(err).startswith(err.field)
        return str(err)
    assert isinstance(r, TargetRequest)
    T = r.target2base
    assert np.all(np.isfinite(T)) and abs(np.linalg.det(T[:3, :3]) - 1) < 1e-5
    if r.seed is not None:
        assert INST.within_limits(r.seed)
    return "ok"


@FUZZ
@given(st.binary(max_size=512))
def test_random_bytes_are_refused_or_decoded(payload):
    check_outcome(payload)


@FUZZ
@given(structures)
def test_random_msgpack_structures_are_refused_or_decoded(obj):
    check_outcome(msgpack.packb(obj, use_bin_type=True))


@FUZZ
@given(fields, hostile_values, st.booleans())
def test_a_valid_target_with_one_hostile_field_is_refused_by_name(field, value, matrix_form):
    msg = valid()
    if matrix_form:
        msg = {"id": "m", "matrix": INST.fk(np.zeros(5)).tolist()}
    msg[field] = value
    outcome = check_outcome(pack(msg))
    if outcome != "ok":
        assert field in outcome or outcome.startswith("payload")


@FUZZ
@given(st.floats(0.0, 1.0, exclude_max=True), st.sampled_from([0.0, 0.5, 1.0]))
def test_a_valid_target_cut_short_is_refused(fraction, seed_scale):
    payload = pack(valid(seed=(np.array([10.0, 0.1, 0.1, 0.1, 0.1]) * seed_scale).tolist()))
    cut = payload[: int(len(payload) * fraction)]
    assert check_outcome(cut) != "ok"


@settings(max_examples=150, deadline=None)
@given(st.lists(st.floats(-1.5, 1.5), min_size=5, max_size=5), st.lists(st.floats(0.0, 1.0), min_size=5, max_size=5))
def test_no_solve_ever_leaves_the_limits_or_outruns_the_step_size(scale, start):
    """Safety invariant over the solver: targets up to 50 % past every limit, any start inside them."""
    solver = _solver()
    mid, half = (INST.lower + INST.upper) / 2, (INST.upper - INST.lower) / 2
    target = INST.fk(mid + np.array(scale) * half)
    q0 = INST.lower + np.array(start) * (INST.upper - INST.lower)
    r = solver.solve(target, q0)
    assert np.all(np.isfinite(r.path)) and np.all(INST.within_limits(r.path))
    assert np.all(np.abs(np.diff(r.path, axis=0)) <= step_sizes(solver.formulation, INST) + 1e-12)
    assert r.status in ("reached", "unreachable")
    assert math.isfinite(r.position_error_mm) and math.isfinite(r.orientation_error_deg)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(fields, hostile_values, st.lists(st.floats(-1.5, 1.5), min_size=5, max_size=5), st.booleans())
def test_the_handler_answers_any_payload_and_commands_only_what_may_move(field, value, scale, allow):
    """Through the request handler, in-process: every payload is answered, the rejection says what the
    decoder said, and whatever is commanded is finite, inside the limits and a verdict that may move."""
    handler = _handler()
    mid, half = (INST.lower + INST.upper) / 2, (INST.upper - INST.lower) / 2
    T = INST.fk(mid + np.array(scale) * half)  # up to 50 % past every limit
    msg = {"id": "h", "matrix": T.tolist(), "allow_approximate": allow}
    if field not in ("matrix", "allow_approximate"):
        msg[field] = value
    payload = pack(msg)
    out = handler.answer(payload, "target", "endo/ik/left/target", 1, InstrumentState.home(handler.settings))
    assert out.result is not None
    result = dict(out.result.body)
    refused = check_outcome(payload)
    if refused != "ok":
        assert result["status"] == "rejected" and result["message"] == refused and not out.commands
        return
    assert result["status"] in ("reached", "unreachable")
    may = result["status"] == "reached" or allow
    assert result["commanded"] == bool(out.commands) and (may or not out.commands)
    for c in out.commands:
        q = np.array(c.body["q"])
        assert np.all(np.isfinite(q)) and INST.within_limits(q)
    if out.commands:
        assert out.commands[-1].body["final"] and out.commands[-1].body["q"] == result["q"]


_cache: dict[str, Any] = {}


def _solver() -> PolicySolver:
    if "s" not in _cache:
        _cache["s"] = PolicySolver.load()
    solver: PolicySolver = _cache["s"]
    return solver


def _handler() -> RequestHandler:
    if "h" not in _cache:
        _cache["h"] = RequestHandler(_solver(), InstrumentSettings("left"), WORKSPACE)
    handler: RequestHandler = _cache["h"]
    return handler


def hostile_sample(n: int, seed: int) -> list[bytes]:
    """``n`` hostile payloads of every kind above, from ``seed`` (for the live service)."""
    rng = random.Random(seed)
    out: list[bytes] = []
    kinds = ["bytes", "cut", "field", "nan", "quat", "far", "seed"]
    for i in range(n):
        kind = kinds[i % len(kinds)]
        msg = valid(id=f"fuzz-{i}")
        if kind == "bytes":
            out.append(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 64))))
            continue
        if kind == "cut":
            data = pack(msg)
            out.append(data[: rng.randint(0, len(data) - 1)])
            continue
        if kind == "field":
            msg[rng.choice(["position", "orientation", "seed", "tolerance"])] = rng.choice(
                ["x", [1.0] * rng.randint(0, 9), {"a": 1}, None, True])
        elif kind == "nan":
            msg["position"] = [rng.choice([math.nan, math.inf, -math.inf]), 0.0, 40.0]
        elif kind == "quat":
            msg["orientation"] = [0.0, 0.0, 1.0 + rng.uniform(1e-5, 5), 0.0]
        elif kind == "far":
            msg["position"] = [rng.uniform(-1e4, 1e4), rng.uniform(-1e4, 1e4), rng.uniform(200, 1e4)]
        elif kind == "seed":
            msg["seed"] = [rng.uniform(25, 100), 0.0, 0.0, 0.0, 0.0]
        out.append(pack(msg))
    return out


def test_the_live_service_refuses_a_hostile_sample_with_reasons_and_keeps_serving(tmp_path):
    from tests.zenoh_helpers import client, query, start_service, stop_service

    svc = start_service(tmp_path)
    try:
        with client(svc.port) as (session, joints, _):
            for k, payload in enumerate(hostile_sample(140, seed=7)):
                ok, reply = query(session, "endo/ik/left/solve", payload)
                assert not ok and reply["status"] == "rejected" and reply["message"], (k, reply)
            ok, good = query(session, "endo/ik/left/solve", pack(valid(id="after-fuzz", position=[0.0, 0.0, 56.5])))
            assert ok and good["status"] == "reached"
            assert all(str(c["id"]).startswith("after-fuzz") for c in joints.messages)
    finally:
        assert stop_service(svc) < 2.0
    assert svc.proc.returncode == 0
