"""Property-based fuzzing of every model-server RPC against real servers (the twin's oracle Brain and Critic, the
scripted Cerebellum), each in its own process: every malformed request gets INVALID_ARGUMENT naming what was
wrong (``fuzz_cases.expect``), every well-formed one an answer; the server stays SERVING and its resident memory
flat. 100 cases per RPC here, 1000 under ``-m slow``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import grpc
import pytest
from fuzz_cases import (
    OBSERVATION_MUTATIONS,
    SERVER_MUTATIONS,
    Case,
    Contract,
    Draw,
    Fault,
    Mutation,
    call,
    expect,
    no_observation,
    raw_payloads,
    requests,
    text_field,
)
from fuzz_procs import CASES, ROOT, SLOW_CASES, ModelServerProcess, assert_no_leak, fuzz_settings
from google.protobuf.message import Message
from hypothesis import given
from hypothesis import strategies as st

from services.cerebellum.backend import MAX_HORIZON
from services.common.requests import memory_strings
from trisystem import vocabulary
from trisystem.v1 import (
    brain_pb2,
    brain_pb2_grpc,
    cerebellum_pb2,
    cerebellum_pb2_grpc,
    common_pb2,
    critic_pb2,
    critic_pb2_grpc,
)

VOCAB = vocabulary.load()
SUBTASKS = tuple(s.text for s in VOCAB.subtasks + VOCAB.arm_explicit)


def horizon(draw: Draw, request: Message, c: Contract) -> Fault | None:
    h = draw(st.one_of(st.integers(0, 60), st.just(MAX_HORIZON), st.integers(MAX_HORIZON + 1, 2**32 - 1)))
    request.horizon = h
    if h > MAX_HORIZON:
        return Fault(f"horizon {h}", ("horizon",))
    # above the card's H a backend may serve (the scripted one plans any length) or refuse (a policy's fixed H)
    return Fault(f"horizon {h} over the card's", ("horizon",), certain=False) if h > c.horizon else None


def epoch(draw: Draw, request: Message, c: Contract) -> None:
    request.epoch = draw(st.integers(0, 2**64 - 1))
    return None


def describe(server: ModelServerProcess, stub: type) -> common_pb2.ModelCard:
    card: common_pb2.ModelCard = stub(server.channel()).Describe(common_pb2.DescribeRequest(), timeout=5)
    return card


def fuzz(server: ModelServerProcess, method: str, strategy: st.SearchStrategy[Case], cases: int) -> None:
    """Run ``cases`` cases of ``strategy`` against ``method``: each answer as ``expect`` says, the server SERVING
    after each, and (the slow suite's 1000 cases) no memory kept per request (``assert_no_leak``)."""
    channel = server.channel()
    payloads: list[bytes] = []

    @fuzz_settings(cases)
    @given(case=strategy)
    def one(case: Case) -> None:
        code, details = call(channel, method, case.payload)
        expect(case, code, details)
        assert server.serving(), f"{server.name} stopped serving:\n{server.log_tail()}"
        payloads.append(case.payload)

    def replay(after_each: Callable[[], None]) -> None:
        for payload in payloads:
            call(channel, method, payload)
            after_each()

    one()
    if cases >= SLOW_CASES:  # replays of 100 cases are too few to tell a leak from RSS noise
        assert_no_leak(server.name, server.memory, server.rss_kib, replay)


def fuzz_raw(server: ModelServerProcess, methods: Sequence[tuple[str, bytes]], cases: int) -> None:
    """Bytes that are mostly not the request, to every method: OK or INVALID_ARGUMENT with a reason, never UNKNOWN."""
    channel = server.channel()
    strategy = st.one_of(*(st.tuples(st.just(m), raw_payloads(valid)) for m, valid in methods))

    @fuzz_settings(cases)
    @given(method_case=strategy)
    def one(method_case: tuple[str, Case]) -> None:
        method, case = method_case
        code, details = call(channel, method, case.payload)
        assert code in (grpc.StatusCode.OK, grpc.StatusCode.INVALID_ARGUMENT), (method, code, details)
        assert code == grpc.StatusCode.OK or details, method
        assert server.serving(), server.log_tail()

    one()


@pytest.fixture(scope="module")
def brain(server_factory) -> ModelServerProcess:
    return server_factory("brain", "oracle")


@pytest.fixture(scope="module")
def cerebellum(server_factory) -> ModelServerProcess:
    return server_factory("cerebellum", "scripted")


@pytest.fixture(scope="module")
def critic(server_factory) -> ModelServerProcess:
    return server_factory("critic", "oracle")


def plan_request(obs: common_pb2.Observation) -> brain_pb2.PlanRequest:
    return brain_pb2.PlanRequest(observation=obs, instruction=VOCAB.instruction, memory="")


def act_request(obs: common_pb2.Observation) -> cerebellum_pb2.ActRequest:
    return cerebellum_pb2.ActRequest(observation=obs, subtask=VOCAB.subtasks[0].text, epoch=3, horizon=0)


def evaluate_request(obs: common_pb2.Observation) -> critic_pb2.EvaluateRequest:
    return critic_pb2.EvaluateRequest(observation=obs, subtask=VOCAB.subtasks[0].text)


def brain_cases(obs: common_pb2.Observation, contract: Contract) -> st.SearchStrategy[Case]:
    # the oracle Brain serves its task's instruction only
    return requests(plan_request(obs), contract, [*OBSERVATION_MUTATIONS, *SERVER_MUTATIONS, no_observation(),
                                                  text_field("instruction", [VOCAB.instruction]),
                                                  text_field("memory", ["", *memory_strings(VOCAB)])])


def act_cases(obs: common_pb2.Observation, contract: Contract) -> st.SearchStrategy[Case]:
    return requests(act_request(obs), contract, [*OBSERVATION_MUTATIONS, *SERVER_MUTATIONS, no_observation(),
                                                 text_field("subtask", [*SUBTASKS, VOCAB.instruction]),
                                                 Mutation("horizon", 3, horizon), Mutation("epoch", 3, epoch)])


def evaluate_cases(obs: common_pb2.Observation, contract: Contract) -> st.SearchStrategy[Case]:
    return requests(evaluate_request(obs), contract, [*OBSERVATION_MUTATIONS, *SERVER_MUTATIONS, no_observation(),
                                                      text_field("subtask", SUBTASKS)])


@pytest.mark.parametrize("cases", CASES)
def test_plan(brain, twin_observation, cases: int) -> None:
    contract = Contract.of(describe(brain, brain_pb2_grpc.BrainStub))
    fuzz(brain, "/trisystem.v1.Brain/Plan", brain_cases(twin_observation, contract), cases)


@pytest.mark.parametrize("cases", CASES)
def test_act(cerebellum, twin_observation, cases: int) -> None:
    contract = Contract.of(describe(cerebellum, cerebellum_pb2_grpc.CerebellumStub))
    fuzz(cerebellum, "/trisystem.v1.Cerebellum/Act", act_cases(twin_observation, contract), cases)


@pytest.mark.parametrize("cases", CASES)
def test_evaluate(critic, twin_observation, cases: int) -> None:
    contract = Contract.of(describe(critic, critic_pb2_grpc.CriticStub))
    fuzz(critic, "/trisystem.v1.Critic/Evaluate", evaluate_cases(twin_observation, contract), cases)


@pytest.mark.parametrize("cases", CASES)
def test_unparsable_bytes_to_every_rpc(brain, cerebellum, critic, twin_observation, cases: int) -> None:
    describe_bytes = common_pb2.DescribeRequest().SerializeToString()
    for server, service, method, request in (
            (brain, "Brain", "Plan", plan_request(twin_observation)),
            (cerebellum, "Cerebellum", "Act", act_request(twin_observation)),
            (critic, "Critic", "Evaluate", evaluate_request(twin_observation))):
        fuzz_raw(server, [(f"/trisystem.v1.{service}/{method}", request.SerializeToString()),
                          (f"/trisystem.v1.{service}/Describe", describe_bytes)], cases)


@pytest.fixture(scope="module")
def flow(server_factory) -> ModelServerProcess:
    """The learned Cerebellum on the committed development checkpoint: it reads the three cameras at 224²."""
    return server_factory("cerebellum", "flow", f"checkpoint={ROOT / 'models' / 'cerebellum' / 'flow-dev'}")


# The flow server takes ~15-20 s to load torch and warm up on these 2 cores: in the slow suite only.
@pytest.mark.parametrize("cases", [c for c in CASES if c.id == "slow"])
def test_act_flow(flow, twin_observation, cases: int) -> None:
    contract = Contract.of(describe(flow, cerebellum_pb2_grpc.CerebellumStub))
    assert contract.cameras and not contract.reads_privileged
    fuzz(flow, "/trisystem.v1.Cerebellum/Act", act_cases(twin_observation, contract), cases)
