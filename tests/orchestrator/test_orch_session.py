"""Episodes through the real orchestrator service: real model servers (services' bootstrap, toy-world backends),
the AgentLink server, a gRPC agent double; loopback only."""

from __future__ import annotations

import asyncio
import contextlib
import gc
import json
import time
import weakref
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from orch_doubles import RECOVERY, SUBTASKS, VOCAB, FakeAgent, WorldBrain, WorldCritic, ZeroCerebellum

from orchestrator.clients import Deadlines, Endpoints
from orchestrator.metrics import REGISTRY
from orchestrator.scheduler import SchedulerConfig
from orchestrator.service import Orchestrator, OrchestratorConfig
from orchestrator.session_config import SessionConfig
from orchestrator.tasks import Mode, RobotBusy, TaskRequest, TaskStatus, UnknownRobot, UnknownTask
from services.common.testing import RunningServer, serve_in_thread

LARGE, SMALL, CUP = SUBTASKS[:3]


@dataclass
class Stack:
    brain: WorldBrain
    critic: WorldCritic
    cerebellum: ZeroCerebellum
    servers: dict[str, RunningServer]

    def endpoints(self) -> Endpoints:
        return Endpoints(brain=self.servers["brain"].address, cerebellum=self.servers["cerebellum"].address,
                         critic=self.servers["critic"].address)


@contextlib.contextmanager
def stack(cerebellum_options: dict[str, str] | None = None, critic: WorldCritic | None = None) -> Iterator[Stack]:
    brain, critic = WorldBrain(), critic or WorldCritic()
    cerebellum = ZeroCerebellum(cerebellum_options)
    with (serve_in_thread("brain", brain, metrics=False) as b, serve_in_thread("critic", critic, metrics=False) as c,
          serve_in_thread("cerebellum", cerebellum, metrics=False) as ce):
        yield Stack(brain, critic, cerebellum, {"brain": b, "critic": c, "cerebellum": ce})


def config(st: Stack, home: Path, *, n_stag: int = 180, settle_ticks: int = SchedulerConfig.settle_ticks,
           deadlines: Deadlines | None = None, **session: float) -> OrchestratorConfig:
    return OrchestratorConfig(
        endpoints=st.endpoints(), deadlines=deadlines or Deadlines(plan=2.0, act=2.0, evaluate=1.0),
        scheduler=SchedulerConfig(n_stag=n_stag, settle_ticks=settle_ticks),
        session=SessionConfig(**{"time_limit_s": 20.0, "critic_hz": 200.0, "backoff_initial_s": 0.05,
                                 "backoff_max_s": 0.2, **session}),  # type: ignore[arg-type]
        home=home, reports=False)


async def until(predicate: Callable[[], bool], timeout: float = 15.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)


@contextlib.asynccontextmanager
async def running(cfg: OrchestratorConfig, robot: str, **agent: object):
    orch = Orchestrator(cfg)
    port = await orch.start("127.0.0.1", 0)
    bot = FakeAgent(f"127.0.0.1:{port}", robot_id=robot, **agent)  # type: ignore[arg-type]
    await bot.start()
    try:
        await until(lambda: any(r.id == robot for r in orch.robots()), what="the agent's hello")
        yield orch, bot
    finally:
        await bot.close()
        await orch.shutdown()


async def finish(orch: Orchestrator, task_id: str, timeout: float = 20.0) -> TaskStatus:
    await until(lambda: orch.task(task_id).done, timeout, what=f"task {task_id} to end")
    return orch.task(task_id)


def metric(name: str, **labels: str) -> float:
    return REGISTRY.get_sample_value(name, labels) or 0.0


def chunk_epochs_respect_flushes(bot: FakeAgent) -> bool:
    """After Flush{e} went down, no chunk of an epoch below e followed it."""
    floor = 0
    for msg in bot.down:
        kind = msg.WhichOneof("msg")
        if kind == "flush":
            floor = max(floor, msg.flush.epoch)
        elif kind == "chunk" and msg.chunk.epoch < floor:
            return False
    return True


def run(coro: object) -> None:
    asyncio.run(asyncio.wait_for(coro, 60))  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------------------------- tri
def test_tri_episode_with_a_fallen_cup(tmp_path: Path) -> None:
    async def main() -> None:
        with stack() as st:
            async with running(config(st, tmp_path), "tri1", push_during=SMALL, push_after=10) as (orch, bot):
                tid = await orch.start_task(TaskRequest(instruction=VOCAB.instruction, robot="tri1",
                                                        scenario="fallen", seed=3))
                status = await finish(orch, tid)
                assert status.state == "succeeded", status.reason
                assert status.brain_calls == {"start": 1, "completed": 4, "anomaly": 1}
                assert status.preemptions == {"completed": 4, "anomaly": 1}
                # Brain calls in tri = subtasks completed + anomalies + 1 start
                assert sum(status.brain_calls.values()) == sum(status.preemptions.values()) + 1
                assert st.brain.calls == [
                    ("", LARGE), (VOCAB.completed(LARGE), SMALL), (VOCAB.memory_accident, RECOVERY),
                    (VOCAB.completed(RECOVERY), SMALL), (VOCAB.completed(SMALL), CUP),
                    (VOCAB.completed(CUP), VOCAB.terminal)]
                assert chunk_epochs_respect_flushes(bot)
                assert bot.starts == 1 and bot.resets == 0
                assert bot.down[0].WhichOneof("msg") == "start" and bot.down[0].start.scenario == "fallen"
                # the stop is queued last, after the episode end's flush, and reaches the agent asynchronously
                await until(lambda: bot.down[-1].WhichOneof("msg") == "stop", what="the stop to reach the agent")
                summary = json.loads((Path(status.run_dir or "") / "summary.json").read_text())
                assert summary["outcome"] == "succeeded"
                assert summary["subtasks"] == [LARGE, SMALL, RECOVERY, SMALL, CUP, VOCAB.terminal]
                assert summary["brain_calls"] == status.brain_calls
                assert summary["preemptions"] == status.preemptions
                assert summary["chunks_sent"] > 0 and summary["duration_s"] > 0
                trace = [json.loads(line) for line in (Path(status.run_dir or "") / "trace.jsonl").open()]
                types = {r["type"] for r in trace}
                assert {"episode_start", "verdict", "trigger", "brain", "chunk", "flush", "episode_end"} <= types
                verdict = next(r for r in trace if r["type"] == "verdict")
                assert {"value", "kind", "epoch", "subtask", "latency"} <= verdict.keys()
                assert all(r["t"] >= 0 for r in trace)
                anomaly = next(r for r in trace if r["type"] == "trigger" and r["trigger"] == "anomaly")
                assert anomaly["memory"] == VOCAB.memory_accident and anomaly["subtask"] == SMALL
                assert metric("trisystem_brain_calls_total", robot="tri1", reason="start") == 1
                assert metric("trisystem_brain_calls_total", robot="tri1", reason="completed") == 4
                assert metric("trisystem_preemptions_total", robot="tri1", reason="anomaly") == 1
                # The first <aci> tick only starts the run: the accident fires on the second (aci_confirm 2).
                assert summary["aci_unconfirmed_ticks"] == 1
                assert metric("trisystem_triggers_withheld_total", robot="tri1", reason="unconfirmed") == 1
                assert metric("trisystem_critic_evaluations_total", robot="tri1") == summary["critic_evaluations"]
                assert metric("trisystem_epoch", robot="tri1") == status.epoch
                assert metric("trisystem_rpc_seconds_count", robot="tri1", service="brain", method="Plan") == 6
                assert metric("trisystem_control_overruns_total", robot="tri1") > 0
                assert metric("trisystem_control_period_seconds_count", robot="tri1") > 0
    run(main())


def test_stagnation_resets_the_robot_and_tells_the_brain(tmp_path: Path) -> None:
    async def main() -> None:
        with stack() as st:
            st.critic.frozen.set()
            async with running(config(st, tmp_path, n_stag=5), "stag1") as (orch, bot):
                tid = await orch.start_task(TaskRequest(instruction=VOCAB.instruction, robot="stag1"))
                await until(lambda: orch.task(tid).preemptions.get("stagnation", 0) >= 2, what="two stagnations")
                await until(lambda: bot.resets >= 2, what="two resets to reach the agent")  # they go asynchronously
                status = await orch.stop_task(tid)
                assert status.state == "stopped"
                assert set(status.preemptions) == {"stagnation"}
                assert (VOCAB.memory_stagnation, LARGE) in st.brain.calls
                kinds = [m.WhichOneof("msg") for m in bot.down]
                first_reset = kinds.index("reset")
                assert kinds[first_reset - 1] == "flush"  # A <- {} before the reset
                assert bot.down[first_reset].reset.epoch == bot.down[first_reset - 1].flush.epoch
                assert chunk_epochs_respect_flushes(bot)
    run(main())


def test_late_chunk_of_an_old_epoch_is_discarded(tmp_path: Path) -> None:
    async def main() -> None:
        with stack({"first_delay": "0.4"}) as st:
            st.critic.done.set()  # every verdict completes the subtask: replans while the slow chunk is out
            # no settling: the replan must come while the slow chunk is out, whatever the machine's load
            async with running(config(st, tmp_path, settle_ticks=0), "late1") as (orch, bot):
                tid = await orch.start_task(TaskRequest(instruction=VOCAB.instruction, robot="late1"))
                await until(lambda: metric("trisystem_chunks_discarded_total", robot="late1",
                                           reason="stale_epoch") >= 1, what="a discarded chunk")
                status = await orch.stop_task(tid)
                # epoch 1 is the episode's first; its slow chunk came back after the first replan (epoch 2)
                assert all(m.chunk.epoch >= 2 for m in bot.down if m.WhichOneof("msg") == "chunk")
                assert chunk_epochs_respect_flushes(bot)
                trace = [json.loads(line) for line in (Path(status.run_dir or "") / "trace.jsonl").open()]
                late = [r for r in trace if r["type"] == "chunk" and not r["executed"]]
                assert late and late[0]["epoch"] == 1 and late[0]["reason"] == "stale_epoch"
    run(main())


# ------------------------------------------------------------------------------------------------------------ modes
def test_dual_mode_queries_the_brain_for_every_chunk(tmp_path: Path) -> None:
    async def main() -> None:
        with stack() as st:
            async with running(config(st, tmp_path), "dual1") as (orch, bot):
                tid = await orch.start_task(TaskRequest(instruction=VOCAB.instruction, mode=Mode.DUAL,
                                                        robot="dual1"))
                status = await finish(orch, tid)
                assert status.state == "succeeded", status.reason
                summary = json.loads((Path(status.run_dir or "") / "summary.json").read_text())
                assert set(status.brain_calls) == {"chunk"}
                # one Brain call per chunk, and the last one answered the terminal subtask
                assert status.brain_calls["chunk"] == summary["chunks_sent"] + 1
                assert all(memory == "" for memory, _ in st.brain.calls)
                assert st.critic.calls == 0 and status.preemptions == {}
    run(main())


def test_single_mode_sends_the_instruction_to_the_cerebellum(tmp_path: Path) -> None:
    async def main() -> None:
        with stack() as st:
            async with running(config(st, tmp_path, time_limit_s=0.8), "single1") as (orch, bot):
                tid = await orch.start_task(TaskRequest(instruction=VOCAB.instruction, mode=Mode.SINGLE,
                                                        robot="single1"))
                status = await finish(orch, tid)
                assert status.state == "timeout"
                assert status.brain_calls == {} and st.brain.calls == [] and st.critic.calls == 0
                assert st.cerebellum.subtasks and set(st.cerebellum.subtasks) == {VOCAB.instruction}
                assert any(m.WhichOneof("msg") == "chunk" for m in bot.down)
    run(main())


# -------------------------------------------------------------------------------------------------------- failures
def test_critic_dies_robot_holds_and_episode_is_degraded(tmp_path: Path) -> None:
    async def main() -> None:
        with stack() as st:
            async with running(config(st, tmp_path, time_limit_s=2.5), "deg1") as (orch, bot):
                tid = await orch.start_task(TaskRequest(instruction=VOCAB.instruction, robot="deg1"))
                await until(lambda: st.critic.calls > 3, what="critic running")
                st.servers["critic"].stop()
                await until(lambda: orch.task(tid).state == "degraded", what="degraded")
                assert "critic" in orch.task(tid).reason
                await asyncio.sleep(0.1)
                sent = len(bot.down)
                await asyncio.sleep(0.4)
                assert not [m for m in bot.down[sent:] if m.WhichOneof("msg") == "chunk"]  # the robot holds
                assert bot.down[-1].WhichOneof("msg") == "flush" or not bot.down[sent:]
                status = await finish(orch, tid)
                assert status.state == "degraded" and "critic" in status.reason
                summary = json.loads((Path(status.run_dir or "") / "summary.json").read_text())
                assert summary["outcome"] == "degraded" and summary["degraded"][0]["service"] == "critic"
                assert orch.health()["status"] == "ok"  # nothing crashed
    run(main())


class SlowCritic(WorldCritic):
    """The toy world's Critic, 40 ms a verdict: slower than the agent's 5 ms frames."""

    def evaluate(self, obs, subtask):  # noqa: ANN001, ANN201 - the interface's signature
        time.sleep(0.04)
        return super().evaluate(obs, subtask)


def test_frames_a_busy_critic_never_judged_are_counted(tmp_path: Path) -> None:
    async def main() -> None:
        with stack(critic=SlowCritic()) as st:
            async with running(config(st, tmp_path, time_limit_s=1.5), "slow1") as (orch, bot):
                tid = await orch.start_task(TaskRequest(instruction=VOCAB.instruction, robot="slow1"))
                status = await finish(orch, tid)
                summary = json.loads((Path(status.run_dir or "") / "summary.json").read_text())
                skipped, verdicts = summary["critic_frames_skipped"], summary["critic_evaluations"]
                frames = metric("trisystem_observations_total", robot="slow1")
                # about 8 frames arrive during each 40 ms verdict; none of those waiting out a Brain query count
                assert verdicts >= 10 and skipped >= 3 * verdicts, summary
                assert skipped + verdicts <= frames
                assert metric("trisystem_critic_frames_skipped_total", robot="slow1") == skipped
    run(main())


def test_brain_failure_holds_then_recovers(tmp_path: Path) -> None:
    async def main() -> None:
        with stack() as st:
            st.brain.broken.set()
            async with running(config(st, tmp_path), "rec1") as (orch, bot):
                tid = await orch.start_task(TaskRequest(instruction=VOCAB.instruction, robot="rec1"))
                await until(lambda: orch.task(tid).state == "degraded", what="degraded")
                assert "brain" in orch.task(tid).reason
                assert not any(m.WhichOneof("msg") == "chunk" for m in bot.down)
                st.brain.broken.clear()
                status = await finish(orch, tid)
                assert status.state == "succeeded", status.reason
                kinds = [e["type"] for e in status.events]
                assert "hold" in kinds and "resume" in kinds
    run(main())


def test_cerebellum_too_slow_is_degraded(tmp_path: Path) -> None:
    async def main() -> None:
        with stack({"delay": "0.5"}) as st:
            cfg = config(st, tmp_path, time_limit_s=1.5, deadlines=Deadlines(plan=2.0, act=0.1, evaluate=1.0))
            async with running(cfg, "slow1") as (orch, bot):
                tid = await orch.start_task(TaskRequest(instruction=VOCAB.instruction, robot="slow1"))
                status = await finish(orch, tid)
                assert status.state == "degraded" and "DEADLINE_EXCEEDED" in status.reason
                assert not any(m.WhichOneof("msg") == "chunk" for m in bot.down)
    run(main())


def test_robot_disconnect_fails_the_episode(tmp_path: Path) -> None:
    async def main() -> None:
        with stack() as st:
            async with running(config(st, tmp_path), "gone1") as (orch, bot):
                tid = await orch.start_task(TaskRequest(instruction=VOCAB.instruction, robot="gone1"))
                await until(lambda: orch.task(tid).current_subtask is not None, what="the first subtask")
                await bot.close()
                status = await finish(orch, tid)
                assert status.state == "failed" and "disconnected" in status.reason
                await until(lambda: not orch.robots(), what="the robot to be unregistered")
    run(main())


# ------------------------------------------------------------------------------------------------------ control API
def test_control_api(tmp_path: Path) -> None:
    async def main() -> None:
        with stack() as st:
            async with running(config(st, tmp_path), "api1") as (orch, bot):
                [info] = orch.robots()
                assert (info.id, info.kind, info.cameras, info.action_dim, info.task) == (
                    "api1", "double", ("cam_high",), 14, None)
                await until(lambda: orch.latest_frame("api1") is not None, what="a frame")
                assert (orch.latest_frame("api1") or b"").startswith(b"\xff\xd8")
                with pytest.raises(UnknownRobot):
                    orch.latest_frame("nobody")
                with pytest.raises(UnknownRobot):
                    await orch.start_task(TaskRequest(instruction=VOCAB.instruction, robot="nobody"))
                with pytest.raises(UnknownTask):
                    orch.task("nope")
                with pytest.raises(UnknownTask):
                    await orch.stop_task("nope")
                events: list[dict[str, object]] = []

                async def listen() -> None:
                    async for event in orch.subscribe():
                        events.append(event)

                listener = asyncio.create_task(listen())
                await asyncio.sleep(0)
                st.critic.frozen.set()  # keeps the task running
                tid = await orch.start_task(TaskRequest(instruction=VOCAB.instruction, robot="api1"))
                with pytest.raises(RobotBusy):
                    await orch.start_task(TaskRequest(instruction=VOCAB.instruction, robot="api1"))
                assert orch.robots()[0].task == tid
                await until(lambda: orch.task(tid).critic_value is not None, what="a critic value")
                status = orch.task(tid)
                assert status.state == "running" and status.current_subtask == LARGE
                assert status.critic_value == pytest.approx(-0.5) and status.mode is Mode.TRI
                assert [t.id for t in orch.tasks()] == [tid]
                stopped = await orch.stop_task(tid)
                assert stopped.state == "stopped" and stopped.ended_at is not None
                assert (await orch.stop_task(tid)).state == "stopped"  # stopping a finished task returns it
                assert orch.robots()[0].task is None
                await asyncio.sleep(0.05)
                listener.cancel()
                types = {e["type"] for e in events if e.get("task") == tid}
                assert {"task", "episode_start", "brain", "verdict", "episode_end"} <= types
                tid2 = await orch.start_task(TaskRequest(instruction=VOCAB.instruction, robot="api1"))
                assert [t.id for t in orch.tasks()] == [tid2, tid]  # newest first
                await orch.stop_task(tid2)
    run(main())


def test_task_request_validation() -> None:
    with pytest.raises(ValueError, match="instruction"):
        TaskRequest(instruction=" ")
    with pytest.raises(ValueError, match="seed"):
        TaskRequest(instruction="x", seed=-1)
    with pytest.raises(ValueError):
        TaskRequest(instruction="x", mode="quad")  # type: ignore[arg-type]
    assert TaskRequest(instruction="x", mode="dual").mode is Mode.DUAL  # type: ignore[arg-type]


def test_consecutive_episodes_continue_the_epochs(tmp_path: Path) -> None:
    # The agent never lowers its epoch floor: a second episode (or a reconnected robot) must plan above it.
    async def main() -> None:
        with stack() as st:
            async with running(config(st, tmp_path), "again1") as (orch, bot):
                first = await finish(orch, await orch.start_task(TaskRequest(instruction=VOCAB.instruction,
                                                                             robot="again1")))
                executed = len(bot.executed)
                second = await finish(orch, await orch.start_task(TaskRequest(instruction=VOCAB.instruction,
                                                                              robot="again1", seed=1)))
                assert first.state == second.state == "succeeded", (first.reason, second.reason)
                assert len(bot.executed) > executed  # the second episode's chunks were executed
                assert min(e for e, _ in bot.executed[executed:]) > first.epoch
                assert bot.starts == 2
    run(main())


def test_a_finished_task_keeps_its_status_not_its_session(tmp_path: Path) -> None:
    # A finished session holds its link and so the link's last frames: listing 500 tasks must not keep 500 of them.
    async def main() -> None:
        with stack() as st:
            async with running(config(st, tmp_path), "kept1") as (orch, bot):
                tid = await orch.start_task(TaskRequest(instruction=VOCAB.instruction, robot="kept1"))
                session = weakref.ref(orch._sessions[tid])
                status = await finish(orch, tid)
                gc.collect()
                assert session() is None
                assert orch.task(tid) == status and status.state == "succeeded"
                assert [t.id for t in orch.tasks()] == [tid] and orch.health()["tasks"] == 1
                backlog = orch.subscribe(tid, after=0)
                first = await anext(aiter(backlog))
                assert first["seq"] == 1 and first["task"] == tid
                await backlog.aclose()
                assert (await orch.stop_task(tid)) == status
    run(main())


def test_stop_right_after_start(tmp_path: Path) -> None:
    async def main() -> None:
        with stack() as st:
            async with running(config(st, tmp_path), "quick1") as (orch, bot):
                tid = await orch.start_task(TaskRequest(instruction=VOCAB.instruction, robot="quick1"))
                status = await orch.stop_task(tid)
                assert status.state == "stopped" and status.done
                assert (Path(status.run_dir or "") / "summary.json").exists()
    run(main())


def test_run_directory_gets_video_and_timeline(tmp_path: Path) -> None:
    import dataclasses

    async def main() -> None:
        with stack() as st:
            cfg = dataclasses.replace(config(st, tmp_path), reports=True)
            async with running(cfg, "rep1", push_during=LARGE, push_after=5) as (orch, bot):
                tid = await orch.start_task(TaskRequest(instruction=VOCAB.instruction, robot="rep1"))
                status = await finish(orch, tid)
                assert status.state == "succeeded", status.reason
                run_dir = Path(status.run_dir or "")
                assert (run_dir / "head.mp4").stat().st_size > 0
                assert (run_dir / "timeline.png").stat().st_size > 0
    run(main())


def test_two_robots_at_once_and_a_reconnect(tmp_path: Path) -> None:
    async def main() -> None:
        with stack() as st:
            async with running(config(st, tmp_path), "duo1") as (orch, bot1):
                port = orch.link_port
                bot2 = FakeAgent(f"127.0.0.1:{port}", robot_id="duo2", push_during=CUP, push_after=3)
                await bot2.start()
                try:
                    await until(lambda: len(orch.robots()) == 2, what="two robots")
                    t1 = await orch.start_task(TaskRequest(instruction=VOCAB.instruction, robot="duo1"))
                    t2 = await orch.start_task(TaskRequest(instruction=VOCAB.instruction, robot="duo2"))
                    s1, s2 = await finish(orch, t1), await finish(orch, t2)
                    assert s1.state == s2.state == "succeeded", (s1.reason, s2.reason)
                    assert s1.preemptions == {"completed": 3} and s2.preemptions == {"completed": 4, "anomaly": 1}
                    assert metric("trisystem_preemptions_total", robot="duo2", reason="anomaly") == 1
                    assert metric("trisystem_preemptions_total", robot="duo1", reason="anomaly") == 0
                finally:
                    await bot2.close()
                await until(lambda: [r.id for r in orch.robots()] == ["duo1"], what="duo2 to leave")
                again = FakeAgent(f"127.0.0.1:{port}", robot_id="duo2")  # the same robot dials in again
                await again.start()
                try:
                    await until(lambda: len(orch.robots()) == 2, what="duo2 back")
                    s3 = await finish(orch, await orch.start_task(TaskRequest(instruction=VOCAB.instruction,
                                                                              robot="duo2")))
                    assert s3.state == "succeeded", s3.reason
                    first_epoch = next(m.flush.epoch for m in again.down if m.WhichOneof("msg") == "flush")
                    assert first_epoch > s2.epoch  # epochs continue across connections of one robot
                finally:
                    await again.close()
    run(main())
