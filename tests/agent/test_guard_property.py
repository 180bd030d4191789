"""A property test of the agent's chunk acceptance and safety (``robot_agent.guard``) over random chunks, flushes and
ticks: whatever arrives (NaN, inf, out-of-limit targets, over-speed jumps, wrong shapes and dtypes, huge
dimensions, stale or out-of-order epochs), every command stays inside the joint limits and within one period's
reach of the previous command, exactly, as the float32 numbers the robot receives; no action of an epoch below the
floor runs; and every refusal is counted under its reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from robot_agent.guard import ActionGuard
from robot_agent.metrics import AgentMetrics
from robot_agent.robot import RobotSpec
from robot_agent.safety import ActionRejected
from trisystem.v1 import common_pb2

N = 14
DT = 0.05
SLOW = [pytest.param(100, id="fast"), pytest.param(2000, id="slow", marks=pytest.mark.slow)]


def awkward_spec() -> RobotSpec:
    """Limits and speeds float32 cannot hold exactly (multiples of pi), grippers in [0, 1]."""
    lower = np.full(N, -math.pi)
    upper = np.full(N, math.pi / 3)
    lower[[6, 13]], upper[[6, 13]] = 0.0, 1.0
    return RobotSpec(joint_names=tuple(f"j{i}" for i in range(N)), lower=lower, upper=upper, home=np.zeros(N),
                     max_speed=np.full(N, math.pi / 1.7))


@dataclass(frozen=True)
class Chunk:
    """A chunk as sent, and the refusal it must get (None: it is well-formed)."""

    message: common_pb2.ActionChunk
    rejected: str | None


KINDS = ["near", "near", "near", "jumps", "out_of_limits", "huge", "nan", "inf", "shape", "empty", "dtype",
         "truncated", "huge_dims"]


@st.composite
def chunks(draw: st.DrawFn, epoch_hint: int) -> Chunk:
    kind = draw(st.sampled_from(KINDS))
    h = draw(st.integers(1, 60))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    scale = {"near": 0.05, "jumps": 3.0, "out_of_limits": 10.0, "huge": 1e30}.get(kind, 0.05)
    actions = (rng.standard_normal((h, N)) * scale).astype(np.float32)
    rejected: str | None = None
    if kind in ("nan", "inf"):
        actions[rng.integers(h), rng.integers(N)] = np.nan if kind == "nan" else -np.inf
        rejected = "non_finite"
    elif kind == "shape":
        actions = np.zeros(draw(st.sampled_from([(h, N - 1), (h, N + 1), (h,), (h, N, 1), (N, h + N)])), np.float32)
        rejected = "shape"
    elif kind == "empty":
        actions = np.zeros((0, N), np.float32)
        rejected = "shape"
    tensor = common_pb2.Tensor(data=actions.tobytes(), shape=list(actions.shape), dtype="float32")
    if kind == "dtype":
        tensor.dtype = draw(st.sampled_from(["float64", "int32", "uint8", "float16", "", "<f4"]))
        tensor.data = np.zeros((h, N), np.float64).tobytes()
        rejected = "malformed"
    elif kind == "truncated":
        tensor.data = tensor.data[:-draw(st.integers(1, 8))]
        rejected = "malformed"
    elif kind == "huge_dims":
        del tensor.shape[:]
        tensor.shape.extend(draw(st.sampled_from([[2**40, N], [2**31, 2**31, N], [2**62, N], [-1, N]])))
        rejected = "malformed"
    epoch = max(0, epoch_hint + draw(st.integers(-2, 2)))
    message = common_pb2.ActionChunk(actions=tensor, epoch=epoch, observation_seq=draw(st.integers(0, 20)), dt=DT)
    return Chunk(message, rejected)


EVENTS = st.lists(st.one_of(
    st.tuples(st.just("chunk"), st.integers(0, 8), st.integers(0, 70)),  # epoch hint, skip
    st.tuples(st.just("flush"), st.integers(0, 8), st.just(0)),
    st.tuples(st.just("tick"), st.integers(1, 30), st.just(0)),
), max_size=40)


def count(metrics: AgentMetrics, name: str, **labels: str) -> float:
    return metrics.registry.get_sample_value(name, {"robot": "prop", **labels}) or 0.0


@pytest.mark.parametrize("spec_name", ["kinematic", "awkward"])
@pytest.mark.parametrize("cases", SLOW)
def test_commands_never_leave_the_limits(spec_name: str, cases: int, robot) -> None:
    spec = robot.spec if spec_name == "kinematic" else awkward_spec()

    @settings(max_examples=cases, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
    @given(events=EVENTS, data=st.data())
    def run(events: list[tuple[str, int, int]], data: st.DataObject) -> None:
        metrics = AgentMetrics("prop")
        guard = ActionGuard(spec, DT, metrics)
        lower, upper, step = guard.safety.lower, guard.safety.upper, guard.safety.step
        previous = guard.safety.clip_to_limits(spec.home)
        floor = 0  # the highest flush or admitted epoch: nothing older may run
        held: tuple[int, int, int] | None = None  # the buffer's chunk (epoch, seq, actions left); None: empty
        refused: dict[str, int] = {}
        for kind, a, b in events:
            if kind == "flush":
                guard.buffer.flush(a)
                floor = max(floor, a)
            elif kind == "chunk":
                chunk = data.draw(chunks(a))
                msg = chunk.message
                if chunk.rejected is not None:
                    with pytest.raises(ActionRejected) as err:
                        guard.admit(msg, b)
                    assert err.value.reason == chunk.rejected, str(err.value)
                    refused[chunk.rejected] = refused.get(chunk.rejected, 0) + 1
                    held = None  # a garbage chunk clears the buffer: the robot holds
                    continue
                h = int(msg.actions.shape[0])
                admission = guard.admit(msg, b)
                if msg.epoch < floor:
                    want = "stale_epoch"
                elif held is not None and msg.epoch == held[0] and msg.observation_seq < held[1]:
                    want = "out_of_order"
                elif b >= h:
                    want = "elapsed"
                else:
                    want = ""
                assert admission.kind == want and admission.accepted == (not want), (admission, want)
                if want:
                    refused[want] = refused.get(want, 0) + 1
                else:
                    floor = int(msg.epoch)
                    held = (int(msg.epoch), int(msg.observation_seq), h - b)
            else:
                for _ in range(a):
                    popped = guard.next_command(previous)
                    runnable = held is not None and held[0] >= floor and held[2] > 0
                    assert (popped is not None) == runnable, (held, floor)
                    if popped is None:
                        held = None  # the buffer drops a flushed or finished chunk when it finds it
                        continue
                    assert held is not None
                    item, clamped = popped
                    assert item.epoch >= floor, f"action of epoch {item.epoch} ran below floor {floor}"
                    command = clamped.command
                    assert command.dtype == np.float32 and command.shape == (N,)
                    assert np.all(command >= lower) and np.all(command <= upper), command
                    assert np.all(np.abs(command.astype(np.float64) - previous.astype(np.float64)) <= step)
                    if np.all((item.action >= lower) & (item.action <= upper)
                              & (np.abs(item.action - previous.astype(np.float64)) <= step)):
                        np.testing.assert_array_equal(command, item.action)  # a legal action runs unchanged
                    previous = command
                    held = (held[0], held[1], held[2] - 1)
        for reason, n in refused.items():
            assert count(metrics, "trisystem_agent_chunks_rejected_total", reason=reason) == n, reason
        assert sum(count(metrics, "trisystem_agent_chunks_rejected_total", reason=r) for r in
                   ("malformed", "shape", "non_finite", "stale_epoch", "out_of_order", "elapsed")) == sum(
            refused.values())

    run()
