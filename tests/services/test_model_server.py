"""The shared server bootstrap on loopback: health gating, Describe, validation, reflection, metrics."""

from __future__ import annotations

import threading
import time
import urllib.request
from collections.abc import Callable

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase
from service_doubles import BrokenBrain, FirstSubtaskBrain, channel, observation

from services.common.testing import RunningServer, serve_in_thread
from trisystem import vocabulary
from trisystem.codec import image_to_proto, tensor_to_proto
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
SERVING = health_pb2.HealthCheckResponse.SERVING
NOT_SERVING = health_pb2.HealthCheckResponse.NOT_SERVING


def health_status(srv: RunningServer, service: str = "") -> int:
    stub = health_pb2_grpc.HealthStub(channel(srv))
    return stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=2).status


def plan_request(obs: common_pb2.Observation | None = None, **kw: str) -> brain_pb2.PlanRequest:
    req = brain_pb2.PlanRequest(**{"instruction": VOCAB.instruction, **kw})
    req.observation.CopyFrom(obs if obs is not None else observation())
    return req


def test_health_serving_only_after_warmup() -> None:
    backend = FirstSubtaskBrain({"gated": "true"})
    with serve_in_thread("brain", backend, wait_ready=False) as srv:
        stub = brain_pb2_grpc.BrainStub(channel(srv))
        for _ in range(3):  # stays NOT_SERVING however long warm-up takes
            assert health_status(srv) == NOT_SERVING
            assert health_status(srv, "trisystem.v1.Brain") == NOT_SERVING
            time.sleep(0.05)
        with pytest.raises(grpc.RpcError) as err:
            stub.Plan(plan_request(), timeout=2)
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE
        assert "not ready" in err.value.details()
        backend.gate.set()
        srv.wait_ready(10)
        assert health_status(srv) == SERVING
        assert health_status(srv, "trisystem.v1.Brain") == SERVING
        assert stub.Plan(plan_request(), timeout=2).subtask == VOCAB.subtasks[0].text


def test_failed_load_stays_not_serving() -> None:
    with serve_in_thread("brain", BrokenBrain(), wait_ready=False) as srv:
        with pytest.raises(RuntimeError, match="no weights here"):
            srv.wait_ready(10)
        assert health_status(srv) == NOT_SERVING


def test_health_answers_while_the_model_computes() -> None:
    with serve_in_thread("brain", FirstSubtaskBrain({"delay": "1.0"})) as srv:
        stub = brain_pb2_grpc.BrainStub(channel(srv))
        future = stub.Plan.future(plan_request(), timeout=5)
        time.sleep(0.2)
        t0 = time.perf_counter()
        assert health_status(srv) == SERVING
        assert time.perf_counter() - t0 < 0.5  # the model call blocks only the worker thread
        assert future.result().model_seconds >= 1.0


def test_describe_returns_the_card(brain: RunningServer, cerebellum: RunningServer, critic: RunningServer) -> None:
    card = brain_pb2_grpc.BrainStub(channel(brain)).Describe(common_pb2.DescribeRequest(), timeout=2)
    assert (card.service, card.backend, card.task) == ("brain", "first-subtask", "arrange_tableware")
    assert list(card.cameras) == ["cam_high", "cam_left_wrist", "cam_right_wrist"]
    assert (card.image_height, card.image_width, card.state_dim, card.action_dim) == (224, 224, 14, 14)
    assert card.version
    card = cerebellum_pb2_grpc.CerebellumStub(channel(cerebellum)).Describe(common_pb2.DescribeRequest(), timeout=2)
    assert (card.service, card.horizon, card.control_hz) == ("cerebellum", 50, 20.0)
    card = critic_pb2_grpc.CriticStub(channel(critic)).Describe(common_pb2.DescribeRequest(), timeout=2)
    assert (card.service, card.bins) == ("critic", 101)


def test_valid_requests_answer_with_model_seconds(cerebellum: RunningServer, critic: RunningServer) -> None:
    req = cerebellum_pb2.ActRequest(subtask=VOCAB.subtasks[1].text, epoch=3)
    req.observation.CopyFrom(observation(seq=11))
    chunk = cerebellum_pb2_grpc.CerebellumStub(channel(cerebellum)).Act(req, timeout=2)
    assert (list(chunk.actions.shape), chunk.epoch, chunk.observation_seq) == ([50, 14], 3, 11)
    assert chunk.dt == pytest.approx(0.05) and chunk.model_seconds > 0
    req.horizon, req.subtask = 10, VOCAB.instruction  # the single-system baseline sends the instruction
    assert list(cerebellum_pb2_grpc.CerebellumStub(channel(cerebellum)).Act(req, timeout=2).actions.shape) == [10, 14]
    ev = critic_pb2.EvaluateRequest(subtask=VOCAB.subtasks[0].text)
    ev.observation.CopyFrom(observation())
    resp = critic_pb2_grpc.CriticStub(channel(critic)).Evaluate(ev, timeout=2)
    assert resp.verdict.kind == critic_pb2.Verdict.PROGRESS and resp.verdict.bin == 50 and resp.model_seconds > 0


def _obs(mutate: Callable[[common_pb2.Observation], None]) -> common_pb2.Observation:
    obs = observation()
    mutate(obs)
    return obs


def _set_state(array: np.ndarray) -> Callable[[common_pb2.Observation], None]:
    return lambda o: o.state.CopyFrom(tensor_to_proto(array))


def _truncate_first_image(o: common_pb2.Observation) -> None:
    o.images[0].raw.data = o.images[0].raw.data[:-100]


def _corrupt_jpeg(o: common_pb2.Observation) -> None:
    frame = np.zeros((224, 224, 3), np.uint8)
    o.images[0].CopyFrom(image_to_proto("cam_high", frame, jpeg_quality=90))
    o.images[0].jpeg = o.images[0].jpeg[:200]


def _bad_state_dtype(o: common_pb2.Observation) -> None:
    o.state.dtype = "complex64"


BAD_OBSERVATIONS = {
    "state wrong shape": (_set_state(np.zeros(13, np.float32)), "shape"),
    "state wrong dtype": (_set_state(np.zeros(14, np.float64)), "dtype"),
    "state unknown dtype": (_bad_state_dtype, "dtype"),
    "state NaN": (_set_state(np.array([np.nan] + [0.0] * 13, np.float32)), "NaN"),
    "state inf": (_set_state(np.array([np.inf] + [0.0] * 13, np.float32)), "NaN or inf"),
    "state bytes truncated": (lambda o: setattr(o.state, "data", o.state.data[:-4]), "bytes"),
    "no state": (lambda o: o.ClearField("state"), "no state"),
    "truncated image": (_truncate_first_image, "truncated"),
    "corrupt JPEG": (_corrupt_jpeg, "JPEG"),
    "unknown camera": (lambda o: setattr(o.images[0], "camera", "cam_belly"), "unknown camera"),
    "duplicate camera": (lambda o: setattr(o.images[1], "camera", "cam_high"), "twice"),
    "wrong frame size": (lambda o: o.images[0].CopyFrom(image_to_proto("cam_high", np.zeros((96, 96, 3), np.uint8))),
                         "224x224 expected"),
    "missing camera": (lambda o: o.images.pop(), "lacks cameras ['cam_right_wrist']"),
    "image without payload": (lambda o: o.images[0].ClearField("raw"), "no payload"),
    "privileged NaN pose": (lambda o: o.privileged.objects.add(name="cup_a", position=[0, float("nan"), 0],
                                                                quaternion=[1, 0, 0, 0]), "NaN"),
}


def _invalid(call: Callable[[], object]) -> str:
    with pytest.raises(grpc.RpcError) as err:
        call()
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT, err.value.details()
    return err.value.details()


@pytest.mark.parametrize("case", sorted(BAD_OBSERVATIONS))
def test_malformed_observation_is_invalid_argument(case: str, brain: RunningServer, cerebellum: RunningServer,
                                                    critic: RunningServer) -> None:
    mutate, words = BAD_OBSERVATIONS[case]
    obs = _obs(mutate)
    plan = brain_pb2_grpc.BrainStub(channel(brain)).Plan
    act = cerebellum_pb2_grpc.CerebellumStub(channel(cerebellum)).Act
    evaluate = critic_pb2_grpc.CriticStub(channel(critic)).Evaluate
    calls = (
        lambda: plan(plan_request(obs), timeout=2),
        lambda: act(cerebellum_pb2.ActRequest(observation=obs, subtask=VOCAB.subtasks[0].text), timeout=2),
        lambda: evaluate(critic_pb2.EvaluateRequest(observation=obs, subtask=VOCAB.subtasks[0].text), timeout=2),
    )
    for call in calls:
        assert words in _invalid(call)


BAD_TEXT = {
    "empty subtask": ("", "subtask is empty"),
    "blank subtask": ("   ", "subtask is empty"),
    "subtask not in vocabulary": ("juggle the plates", "not in the arrange_tableware vocabulary"),
    "terminal subtask": (VOCAB.terminal, "terminal"),
}


@pytest.mark.parametrize("case", sorted(BAD_TEXT))
def test_malformed_subtask_is_invalid_argument(case: str, cerebellum: RunningServer, critic: RunningServer) -> None:
    subtask, words = BAD_TEXT[case]
    act = cerebellum_pb2_grpc.CerebellumStub(channel(cerebellum)).Act
    evaluate = critic_pb2_grpc.CriticStub(channel(critic)).Evaluate
    assert words in _invalid(lambda: act(cerebellum_pb2.ActRequest(observation=observation(), subtask=subtask),
                                         timeout=2))
    assert words in _invalid(lambda: evaluate(critic_pb2.EvaluateRequest(observation=observation(),
                                                                         subtask=subtask), timeout=2))


def test_critic_rejects_the_instruction(critic: RunningServer) -> None:
    evaluate = critic_pb2_grpc.CriticStub(channel(critic)).Evaluate
    req = critic_pb2.EvaluateRequest(observation=observation(), subtask=VOCAB.instruction)
    assert "not in the arrange_tableware vocabulary" in _invalid(lambda: evaluate(req, timeout=2))


def test_malformed_plan_and_act_fields(brain: RunningServer, cerebellum: RunningServer) -> None:
    plan = brain_pb2_grpc.BrainStub(channel(brain)).Plan
    assert "instruction is empty" in _invalid(lambda: plan(plan_request(instruction=""), timeout=2))
    assert "memory 'lunch time'" in _invalid(lambda: plan(plan_request(memory="lunch time"), timeout=2))
    assert "no observation" in _invalid(lambda: plan(brain_pb2.PlanRequest(instruction="x"), timeout=2))
    act = cerebellum_pb2_grpc.CerebellumStub(channel(cerebellum)).Act
    req = cerebellum_pb2.ActRequest(observation=observation(), subtask=VOCAB.subtasks[0].text, horizon=100_000)
    assert "horizon 100000" in _invalid(lambda: act(req, timeout=2))


def test_every_memory_string_is_accepted(brain: RunningServer) -> None:
    plan = brain_pb2_grpc.BrainStub(channel(brain)).Plan
    for memory in ("", VOCAB.memory_accident, VOCAB.memory_stagnation,
                   *(VOCAB.completed(s.text) for s in VOCAB.subtasks)):
        assert plan(plan_request(memory=memory), timeout=2).subtask


def test_message_limit_fits_more_than_grpc_default(critic: RunningServer) -> None:
    # Three 700x700 frames (4.4 MB) exceed gRPC's 4 MiB default; the raised limit lets them reach validation.
    req = critic_pb2.EvaluateRequest(observation=observation(size=700), subtask=VOCAB.subtasks[0].text)
    assert req.ByteSize() > 4 * 1024 * 1024
    details = _invalid(lambda: critic_pb2_grpc.CriticStub(channel(critic)).Evaluate(req, timeout=5))
    assert "224x224 expected" in details


def test_reflection_lists_the_services(brain: RunningServer) -> None:
    services = ProtoReflectionDescriptorDatabase(channel(brain)).get_services()
    assert {"trisystem.v1.Brain", "grpc.health.v1.Health",
            "grpc.reflection.v1alpha.ServerReflection"} <= set(services)


def _metric(text: str, line_start: str) -> float:
    return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines() if line.startswith(line_start))


def test_metrics_expose_model_seconds_and_request_codes(critic: RunningServer) -> None:
    stub = critic_pb2_grpc.CriticStub(channel(critic))
    before = urllib.request.urlopen(critic.metrics_url, timeout=2).read().decode()
    for _ in range(3):
        stub.Evaluate(critic_pb2.EvaluateRequest(observation=observation(), subtask=VOCAB.subtasks[0].text),
                      timeout=2)
    _invalid(lambda: stub.Evaluate(critic_pb2.EvaluateRequest(observation=observation(), subtask=""), timeout=2))
    after = urllib.request.urlopen(critic.metrics_url, timeout=2).read().decode()
    count = 'trisystem_model_seconds_count{service="critic"}'
    assert _metric(after, count) - _metric(before, count) == 3
    assert 'trisystem_model_seconds_bucket{le="0.001",service="critic"}' in after
    invalid = 'trisystem_server_requests_total{code="INVALID_ARGUMENT",method="Evaluate",service="critic"}'
    assert _metric(after, invalid) - _metric(before, invalid) == 1
    assert 'trisystem_server_ready{service="critic"} 1.0' in after
    info = [line for line in after.splitlines() if line.startswith("trisystem_server_info{")]
    assert len(info) == 1 and 'service="critic"' in info[0] and 'backend="halfway"' in info[0], info
    assert 'reads_privileged="false"' in info[0] and info[0].endswith(" 1.0"), info


def test_concurrent_requests_all_answer(critic: RunningServer) -> None:
    stub = critic_pb2_grpc.CriticStub(channel(critic))
    req = critic_pb2.EvaluateRequest(observation=observation(), subtask=VOCAB.subtasks[0].text)
    results: list[int] = []

    def worker() -> None:
        for _ in range(5):
            results.append(stub.Evaluate(req, timeout=5).verdict.bin)

    threads = [threading.Thread(target=worker) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results == [50] * 20


def test_wrong_backend_type_is_refused() -> None:
    with pytest.raises(TypeError, match="CriticBackend"), serve_in_thread("critic", FirstSubtaskBrain()):
        pass
    with pytest.raises(ValueError, match="unknown backend"), serve_in_thread("critic", "nonsense"):
        pass


def test_requests_that_expire_in_the_queue_are_skipped() -> None:
    backend = FirstSubtaskBrain({"delay": "0.5"})
    with serve_in_thread("brain", backend) as srv:
        stub = brain_pb2_grpc.BrainStub(channel(srv))
        slow = stub.Plan.future(plan_request(), timeout=5)
        time.sleep(0.1)
        with pytest.raises(grpc.RpcError) as err:
            stub.Plan(plan_request(), timeout=0.2)  # waits behind the slow call and expires there
        assert err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        assert slow.result().subtask
        time.sleep(0.5)
        text = urllib.request.urlopen(srv.metrics_url, timeout=2).read().decode()
        assert _metric(text, 'trisystem_model_seconds_count{service="brain"}') == 1


def test_jpeg_frames_are_accepted(critic: RunningServer) -> None:
    obs = observation()
    for img in obs.images:
        frame = np.frombuffer(img.raw.data, np.uint8).reshape(224, 224, 3)
        img.CopyFrom(image_to_proto(img.camera, frame, jpeg_quality=90))
    req = critic_pb2.EvaluateRequest(observation=obs, subtask=VOCAB.subtasks[0].text)
    assert critic_pb2_grpc.CriticStub(channel(critic)).Evaluate(req, timeout=2).verdict.bin == 50


def test_every_backend_checks_its_option_names_in_one_place() -> None:
    """A misspelled option of the learned Critic is an error that names it and lists the valid ones."""
    from services.common.backend import load_backend
    from services.critic.backend import BACKENDS

    with pytest.raises(ValueError, match=r"no option\(s\) \['treads'\]; it takes .*'threads'"):
        load_backend(BACKENDS, "florence2", {"treads": "2"})
    with pytest.raises(ValueError, match="constrained='maybe': expected true or false"):
        load_backend(BACKENDS, "florence2", {"constrained": "maybe"})
    critic = load_backend(BACKENDS, "florence2", {"aci_threshold": "0.7", "threads": "2"})
    assert (critic.options.aci_threshold, critic.options.threads, critic.options.constrained) == (0.7, 2, True)
