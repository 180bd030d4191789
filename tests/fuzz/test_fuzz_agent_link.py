"""Property-based fuzzing of the AgentLink stream, the orchestrator's side, against a real orchestrator process:
streams of a hello and then observations, reports, empty or unparsable messages, second hellos and out-of-order
sequence numbers. A stream whose messages are all well-formed ends OK when the agent closes it; the first malformed
message ends it with INVALID_ARGUMENT naming what was wrong. The orchestrator stays healthy and its memory flat.
100 streams here, 1000 under ``-m slow``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterator

import grpc
import pytest
from fuzz_cases import (
    INTERESTING_INTS,
    NON_FINITE,
    OBSERVATION_MUTATIONS,
    ODD_TEXT,
    Contract,
    Draw,
    Fault,
)
from fuzz_procs import CASES, SLOW_CASES, OrchestratorProcess, assert_no_leak, fuzz_settings, start_orchestrator
from hypothesis import given
from hypothesis import strategies as st

from trisystem.v1 import agent_pb2, common_pb2
from trisystem.views import CAMERAS

CONNECT = "/trisystem.v1.AgentLink/Connect"
MAX_EPOCH = 2**62  # documented in orchestrator.uplink
ROBOT_NAME = re.compile(r"[A-Za-z0-9_.\-]{1,64}")
# The orchestrator checks frames for consistency, not size, and reads no privileged truth.
LINK = Contract(cameras=(), image_size=0, state_dim=14, reads_privileged=False)
REPORT_KINDS = [k for k in agent_pb2.AgentReport.Kind.values() if k != agent_pb2.AgentReport.KIND_UNSPECIFIED]


class Stream:
    """The serialized messages of one stream and the faults of each (printed without the payloads)."""

    def __init__(self) -> None:
        self.messages: list[bytes] = []
        self.faults: list[list[Fault]] = []

    def add(self, payload: bytes, faults: list[Fault]) -> None:
        self.messages.append(payload)
        self.faults.append(faults)

    def __repr__(self) -> str:
        return f"Stream({[(len(m), [f.what for f in fs]) for m, fs in zip(self.messages, self.faults, strict=True)]})"


def hello_faults(draw: Draw, hello: agent_pb2.AgentHello) -> list[Fault]:
    """Up to two changes to a valid hello, with the faults the documented rules give them."""
    faults = []
    for change in draw(st.lists(st.sampled_from(["robot_id", "dims", "control_hz", "cameras"]), max_size=2,
                                unique=True)):
        if change == "robot_id":
            hello.robot_id = draw(st.one_of(ODD_TEXT, st.from_regex(ROBOT_NAME, fullmatch=True)))
            if not ROBOT_NAME.fullmatch(hello.robot_id):
                faults.append(Fault(f"robot_id {hello.robot_id[:20]!r}", ("robot_id",)))
        elif change == "dims":
            hello.state_dim, hello.action_dim = draw(st.tuples(*[st.one_of(
                st.sampled_from(INTERESTING_INTS).filter(lambda d: -(2**31) <= d < 2**31), st.integers(0, 1024))] * 2))
            if not (0 <= hello.state_dim <= 1024 and 0 <= hello.action_dim <= 1024):
                faults.append(Fault(f"dims {hello.state_dim}/{hello.action_dim}", ("state_dim",)))
        elif change == "control_hz":
            hello.control_hz = draw(st.one_of(st.sampled_from([*NON_FINITE, -1.0, 1e9, 0.0]), st.floats(0, 1000)))
            if not (math.isfinite(hello.control_hz) and 0 <= hello.control_hz <= 1000):
                faults.append(Fault(f"control_hz {hello.control_hz}", ("control_hz",)))
        else:
            cameras = draw(st.lists(st.one_of(st.sampled_from(CAMERAS), ODD_TEXT), max_size=20))
            del hello.cameras[:]
            hello.cameras.extend(cameras)
            if (len(cameras) > 16 or len(set(cameras)) != len(cameras)
                    or not all(ROBOT_NAME.fullmatch(c) for c in cameras)):
                faults.append(Fault(f"cameras {[c[:10] for c in cameras][:4]}", ("camera",)))
    return faults


def observation_message(draw: Draw, base: common_pb2.Observation, hello: agent_pb2.AgentHello, seq: int,
                        last_seq: int) -> tuple[agent_pb2.AgentUp, list[Fault], int]:
    """An observation for ``hello``'s robot after ``last_seq``, with up to two frame/state/truth mutations and
    maybe a link-level fault; the message, its faults and its seq."""
    up = agent_pb2.AgentUp(observation=base)
    obs = up.observation
    obs.robot_id, obs.seq = hello.robot_id, seq
    known = set(hello.cameras)
    for img in [i for i in obs.images if i.camera not in known]:
        obs.images.remove(img)  # the hello says which cameras come
    faults: list[Fault] = []
    chosen = draw(st.lists(st.sampled_from(OBSERVATION_MUTATIONS), max_size=2, unique_by=lambda m: m.name))
    for m in sorted(chosen, key=lambda m: m.order):
        fault = m.apply(draw, up, LINK)
        if fault is not None:
            faults.append(fault)
    if hello.state_dim not in (0, LINK.state_dim):
        faults.append(Fault(f"a state of {LINK.state_dim} after a hello of {hello.state_dim}", ("state",)))
    link = draw(st.sampled_from([None, None, None, "robot_id", "seq", "capture_time", "epoch"]))
    if link == "robot_id":
        obs.robot_id = draw(ODD_TEXT.filter(lambda r: r != hello.robot_id))
        faults.append(Fault("robot_id of another robot", ("robot_id",)))
    elif link == "seq" and last_seq >= 0:
        obs.seq = draw(st.integers(0, last_seq))
        faults.append(Fault(f"seq {obs.seq} after {last_seq}", ("seq",)))
    elif link == "capture_time":
        obs.capture_time = draw(st.sampled_from(NON_FINITE))
        faults.append(Fault("capture_time NaN/inf", ("capture_time",)))
    elif link == "epoch":
        obs.epoch_executing = draw(st.integers(MAX_EPOCH + 1, 2**64 - 1))
        faults.append(Fault("epoch_executing near 2^64", ("epoch_executing",)))
    return up, faults, int(obs.seq)


def report_message(draw: Draw) -> tuple[agent_pb2.AgentUp, list[Fault]]:
    """A report of a known kind, maybe with an unknown kind, a long detail, a corrupt epoch or bad periods."""
    report = agent_pb2.AgentReport(kind=draw(st.sampled_from(REPORT_KINDS)), detail=draw(st.text(max_size=40)),
                                   epoch=draw(st.integers(0, 1000)))
    report.control.periods.extend(draw(st.lists(st.floats(0.0, 0.2), max_size=30)))
    faults = []
    change = draw(st.sampled_from([None, None, "kind", "detail", "epoch", "periods", "many_periods"]))
    if change == "kind":
        report.kind = draw(st.sampled_from([0, 7, 99, -1, 2**31 - 1, -(2**31)]))
        faults.append(Fault(f"report kind {report.kind}", ("report kind",)))
    elif change == "detail":
        report.detail = draw(ODD_TEXT)
        if len(report.detail) > 4096:
            faults.append(Fault(f"detail of {len(report.detail)} characters", ("detail",)))
    elif change == "epoch":
        report.epoch = draw(st.integers(MAX_EPOCH + 1, 2**64 - 1))
        faults.append(Fault("epoch near 2^64", ("epoch",)))
    elif change == "periods":
        report.control.periods.append(draw(st.sampled_from([*NON_FINITE, -0.05, 1e9])))
        faults.append(Fault("a bad control period", ("period",)))
    elif change == "many_periods":
        report.control.periods.extend([0.05] * 10_001)
        faults.append(Fault("10 001 control periods", ("period",)))
    return agent_pb2.AgentUp(report=report), faults


def streams(base: common_pb2.Observation) -> st.SearchStrategy[Stream]:
    """A first message (mostly a hello, maybe changed) and up to six more."""
    @st.composite
    def build(draw: Draw) -> Stream:
        stream = Stream()
        hello = agent_pb2.AgentHello(robot_id=f"fuzz-{draw(st.integers(0, 9))}", robot_kind=draw(st.text(max_size=8)),
                                     cameras=list(CAMERAS), state_dim=14, action_dim=14, control_hz=20.0)
        first = draw(st.sampled_from(["hello"] * 6 + ["observation", "report", "empty", "garbage"]))
        if first == "hello":
            faults = hello_faults(draw, hello)
            stream.add(agent_pb2.AgentUp(hello=hello).SerializeToString(), faults)
        elif first == "garbage":
            stream.add(b"\xff" + draw(st.binary(max_size=64)), [Fault("unparsable first message", ("not a valid",))])
        else:
            up = {"observation": agent_pb2.AgentUp(observation=base), "empty": agent_pb2.AgentUp(),
                  "report": agent_pb2.AgentUp(report=agent_pb2.AgentReport(kind=1))}[first]
            stream.add(up.SerializeToString(), [Fault(f"{first} before the hello", ("hello",))])
        last_seq = -1
        for kind in draw(st.lists(st.sampled_from(["observation"] * 4 + ["report"] * 3 +
                                                  ["empty", "hello", "garbage"]), max_size=6)):
            if kind == "observation":
                up, faults, last_seq = observation_message(draw, base, hello, last_seq + 1 + draw(st.integers(0, 3)),
                                                           last_seq)
                stream.add(up.SerializeToString(), faults)
            elif kind == "report":
                up, faults = report_message(draw)
                stream.add(up.SerializeToString(), faults)
            elif kind == "empty":
                stream.add(b"", [Fault("an empty message", ("no hello, observation or report",))])
            elif kind == "hello":
                stream.add(agent_pb2.AgentUp(hello=hello).SerializeToString(), [Fault("a second hello", ("hello",))])
            else:
                stream.add(b"\xff\xff" + draw(st.binary(max_size=64)), [Fault("unparsable", ("not a valid",))])
        return stream
    return build()


def expected(stream: Stream) -> tuple[set[grpc.StatusCode], set[str]]:
    """The codes a correct orchestrator may end ``stream`` with, and the words its refusal must use: OK only for a
    stream without a certain fault; INVALID_ARGUMENT naming a fault of a message up to the first certainly bad one
    (a message whose faults are all uncertain, a truncated JPEG, may be refused or passed)."""
    names: set[str] = set()
    for faults in stream.faults:
        names |= {n for f in faults for n in f.names}
        if any(f.certain for f in faults):
            return {grpc.StatusCode.INVALID_ARGUMENT}, names
    return {grpc.StatusCode.OK, grpc.StatusCode.INVALID_ARGUMENT} if names else {grpc.StatusCode.OK}, names


def run_stream(channel: grpc.Channel, stream: Stream) -> tuple[grpc.StatusCode, str]:
    connect = channel.stream_stream(CONNECT, request_serializer=lambda b: b, response_deserializer=lambda b: b)

    def requests() -> Iterator[bytes]:
        yield from stream.messages

    try:
        for _ in connect(requests(), timeout=20):
            pass
    except grpc.RpcError as e:
        return e.code(), e.details() or ""
    return grpc.StatusCode.OK, ""


@pytest.fixture(scope="module")
def orchestrator(log_dir) -> Iterator[OrchestratorProcess]:
    orch = start_orchestrator(log_dir)
    yield orch
    orch.stop()


@pytest.mark.parametrize("cases", CASES)
def test_agent_link_streams(orchestrator, twin_observation, cases: int) -> None:
    channel = grpc.insecure_channel(orchestrator.link_address)
    played: list[Stream] = []

    @fuzz_settings(cases)
    @given(stream=streams(twin_observation))
    def one(stream: Stream) -> None:
        code, details = run_stream(channel, stream)
        allowed, names = expected(stream)
        told = f"{stream!r} -> {code.name}: {details[:300]!r}"
        assert code in allowed, told
        if code == grpc.StatusCode.INVALID_ARGUMENT:
            assert any(n.lower() in details.lower() for n in names), told
        assert orchestrator.healthy(), f"orchestrator unhealthy:\n{orchestrator.log_tail()}"
        played.append(stream)

    def replay(after_each: Callable[[], None]) -> None:
        for stream in played:
            run_stream(channel, stream)
            after_each()

    one()
    if cases >= SLOW_CASES:  # replays of 100 cases are too few to tell a leak from RSS noise
        assert_no_leak("orchestrator", orchestrator.memory, orchestrator.rss_kib, replay)
