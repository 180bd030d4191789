"""One expert episode on the twin, executed the way the runtime executes it: chunk after chunk, replanned from
fresh observations, with the subtask chosen by the oracle Brain logic (``task.next_subtask``).

A segment is one attempt at one subtask. It ends when the oracle Critic's progress reaches completion (the goal
holds, the gripper has let go, the arm has withdrawn), or in an anomaly: a cup knocked over by *Fallen*'s push, a
dropped object or a missed grasp (the last two injected by ``FaultConfig``). Like the orchestrator on an event, the
runner then discards the rest of the chunk and asks for the next subtask. Per-frame ground truth: the subtask text
and its index in ``vocab.all_texts``, whether the frame belongs to a segment that ended in an anomaly, and the fault
kind active at that frame. With a ``PolicyDriver`` (``takeover``), a learned policy may drive an attempt's first
frames (fault kind ``policy``) before the expert continues it. With ``EpisodeConfig.park_rate``, an attempt that
follows a completion may start with both arms driven home for a while (fault kind ``park``): the scene a stagnation
reset leaves, some goals done and nothing moving, which demonstrations otherwise show only at the start. With
``EpisodeConfig.late_right_rate``, a cup knocked over beside the running subtask may be left lying until that
subtask is done, and righted after it: the paper's Brain rights it "at the latest by the end of the current
subtask", and a runtime whose Critic missed the fall asks the Brain only at the completion. With
``EpisodeConfig.stall_rate``, an attempt may be cut short partway by the runtime's stagnation reset (the arms driven
home as ``TwinRobot.reset_to_home`` drives them, letting go of what they hold), parked there a while (fault kind
``park``) and then resumed: the scene the Brain is asked about after a stagnation reset, the running subtask still
to do.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from robot_agent.twin import task
from robot_agent.twin.env import TablewareEnv
from robot_agent.twin.expert import ExpertPlanner
from robot_agent.twin.faults import NO_FAULT, FaultConfig, check_frames, check_rate, draw_fault, draw_frames
from robot_agent.twin.robot import reset_path
from robot_agent.twin.takeover import PolicyDriver
from trisystem import vocabulary
from trisystem.dataset.columns import KNOCK_FAULTS, PARK_FAULT, POLICY_FAULT
from trisystem.observation import PrivilegedTruth
from trisystem.vocabulary import Vocabulary

COMPLETE = 0.96  # the oracle Critic's completion level (V > tau_succ)
DROP_SETTLE = 15  # frames after a drop before the segment is declared anomalous (the fall is visible)
MISS_SETTLE = 8  # frames after an empty close (the arm starts lifting nothing)
PUSH_SETTLE = 2  # frames after the cup is detected fallen


@dataclass(frozen=True)
class StepRecord:
    """One control step as it happens: the observation (images only when rendering), the action then applied.

    ``anomaly`` flags are only known once a segment ends; they are in ``EpisodeResult``.
    """

    frame_index: int
    timestamp: float
    images: dict[str, np.ndarray]
    state: np.ndarray
    action: np.ndarray
    subtask: str
    subtask_index: int
    fault: str
    truth: PrivilegedTruth


@dataclass(frozen=True)
class Segment:
    """Frames [start, end) spent on one attempt at ``subtask``; ``outcome`` is completed, anomaly or timeout."""

    start: int
    end: int
    subtask: str
    subtask_index: int
    outcome: str
    fault: str = NO_FAULT
    arm: str = ""  # the arm that served the attempt
    explicit: str = ""  # the attempt in the arm-explicit phrasing (side and arm), for the Table-2 ablation

    @property
    def anomaly(self) -> bool:
        return self.outcome == "anomaly"


@dataclass
class EpisodeResult:
    """Per-frame labels and the outcome of one expert episode."""

    scenario: str
    seed: int
    success: bool
    steps: int
    subtasks: list[str] = field(default_factory=list)
    subtask_index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    anomaly: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    faults: list[str] = field(default_factory=list)
    segments: list[Segment] = field(default_factory=list)
    states: np.ndarray = field(default_factory=lambda: np.zeros((0, 14), dtype=np.float32))
    actions: np.ndarray = field(default_factory=lambda: np.zeros((0, 14), dtype=np.float32))
    push_frame: int | None = None


@dataclass(frozen=True)
class EpisodeConfig:
    """Chunking and limits of an episode."""

    horizon: int = 50
    max_steps: int = 2400  # 120 s at 20 Hz
    arm_explicit: bool = False
    park_rate: float = 0.0  # probability that an attempt after a completion starts with the arms parked
    park_frames: tuple[int, int] = (20, 60)  # how long they stay parked, drawn in [lo, hi]
    late_right_rate: float = 0.0  # probability that a cup knocked over beside the subtask lies until it is done
    stall_rate: float = 0.0  # probability that an attempt is reset to home partway, parked, then resumed
    stall_after: tuple[int, int] = (20, 120)  # frames into the attempt at which the reset starts, drawn in [lo, hi]

    def __post_init__(self) -> None:
        check_rate("park_rate", self.park_rate)
        check_frames("park_frames", self.park_frames)
        check_rate("late_right_rate", self.late_right_rate)
        check_rate("stall_rate", self.stall_rate)
        check_frames("stall_after", self.stall_after)


class _Attempt:
    """Book-keeping of the segment in progress."""

    def __init__(self, subtask: str, index: int, start: int, fault: str, arm: str, explicit: str) -> None:
        self.subtask, self.index, self.start, self.fault = subtask, index, start, fault
        self.arm, self.explicit = arm, explicit
        self.fault_active = False  # the fault is being applied now
        self.anomaly_at: int | None = None  # frame at which the segment must end as an anomaly
        self.hesitation_left = 0
        self.hesitation_at = -1
        self.dropped = False
        self.fallen_before: set[str] = set()  # objects already down when the attempt began
        self.late = False  # a cup fell beside it and the attempt goes on to its completion
        self.stall_at: int | None = None  # frame at which a stagnation reset cuts it short, then it resumes


def run_expert_episode(env: TablewareEnv, scenario: str, seed: int, faults: FaultConfig | None = None,
                       on_step: Callable[[StepRecord], None] | None = None,
                       config: EpisodeConfig | None = None, planner: ExpertPlanner | None = None,
                       vocab: Vocabulary | None = None, driver: PolicyDriver | None = None) -> EpisodeResult:
    """Run the scripted expert on ``scenario``/``seed`` until the task is done or ``max_steps``.

    Faults (when ``faults`` is given) are drawn from a generator seeded by (seed, scenario), so the same call
    gives the same episode. With a ``driver``, a fault-free first attempt may start under the learned policy it
    asks (``takeover``), drawn from a generator of its own, so the other draws are those of a run without one;
    parking, late righting and stalls draw from their own too.
    ``on_step`` gets a ``StepRecord`` per control step (frames present when the env renders), so a recorder can
    stream video without holding the episode in memory.
    """
    cfg = config or EpisodeConfig()
    vocab = vocab or vocabulary.load()
    planner = planner or ExpertPlanner(vocab=vocab)
    all_texts = vocab.all_texts
    rng = np.random.default_rng([int(seed), 7919, len(scenario)])
    takeover_rng = np.random.default_rng([int(seed), 104729, len(scenario)])
    park_rng = np.random.default_rng([int(seed), 1299709, len(scenario)])
    late_rng = np.random.default_rng([int(seed), 15485863, len(scenario)])
    stall_rng = np.random.default_rng([int(seed), 32452843, len(scenario)])
    env.reset(scenario, seed)

    labels: list[str] = []
    fault_labels: list[str] = []
    states: list[np.ndarray] = []
    actions: list[np.ndarray] = []
    segments: list[Segment] = []
    attempted: set[str] = set()
    frame = 0
    push_frame: int | None = None
    attempt: _Attempt | None = None

    def close(outcome: str) -> None:
        nonlocal attempt
        assert attempt is not None
        segments.append(Segment(attempt.start, frame, attempt.subtask, attempt.index, outcome,
                                attempt.fault if attempt.fault else NO_FAULT, attempt.arm, attempt.explicit))
        attempt = None

    def execute(state: np.ndarray, truth: PrivilegedTruth, action: np.ndarray, frame_fault: str,
                images: dict[str, np.ndarray] | None = None) -> PrivilegedTruth | None:
        """Record and apply one action; the truth after it, or None when the attempt ended with it (an anomaly or
        completion)."""
        nonlocal frame, push_frame
        assert attempt is not None
        if env.push_started_at is not None and push_frame is None:
            push_frame = frame
        new_fallen = set(task.fallen_objects(truth)) - attempt.fallen_before
        if new_fallen and attempt.anomaly_at is None and not attempt.late:
            own = set(task.subtask_objects(vocab.base_of(attempt.subtask)))
            if cfg.late_right_rate and not new_fallen & own and late_rng.uniform() < cfg.late_right_rate:
                attempt.late = True
            else:
                attempt.anomaly_at = frame + PUSH_SETTLE
            if not attempt.fault:
                pushed = push_frame is not None and push_frame >= attempt.start
                attempt.fault = "push" if pushed else "knocked_over"
        if attempt.fault in KNOCK_FAULTS:
            frame_fault = attempt.fault
        if images is None:
            images = env.render() if env.config.render else {}
        record = StepRecord(frame, frame / env.spec.control_hz, images, state, action.astype(np.float32),
                            attempt.subtask, attempt.index, frame_fault, truth)
        if on_step is not None:
            on_step(record)
        env.step(action)
        labels.append(attempt.subtask)
        fault_labels.append(frame_fault)
        states.append(state)
        actions.append(action.astype(np.float32))
        frame += 1
        if attempt.anomaly_at is not None and frame >= attempt.anomaly_at:
            close("anomaly")
            return None
        after = env.truth()
        if task.subtask_progress(attempt.subtask, after, env.state(), vocab) >= COMPLETE:
            close("completed")
            return None
        return after

    def drive(truth: PrivilegedTruth, until: int, fault: str,
              chunk: Callable[[PrivilegedTruth], tuple[np.ndarray, dict[str, np.ndarray] | None]]) -> bool:
        """Execute the chunks ``chunk`` gives (its actions, and the frame's images if it rendered them) up to frame
        ``until``, each frame labelled ``fault``, before the expert plans the attempt; True when it ended meanwhile."""
        now: PrivilegedTruth | None = truth
        while now is not None and frame < until:
            actions, images = chunk(now)
            for k, action in enumerate(actions[:until - frame]):
                now = execute(env.state(), now, action.astype(np.float64), fault, images if k == 0 else None)
                if now is None:
                    break
        return now is None

    def stall(truth: PrivilegedTruth) -> bool:
        """The runtime's stagnation reset in the middle of the attempt: the arms driven home, then parked a while,
        every frame labelled ``park``; True when the attempt ended meanwhile (its goal met as the arm withdrew, or
        an object let go of fell over)."""
        path = reset_path(env.state(), env.spec.home, env.spec.max_speed, env.spec.control_hz)
        targets = np.asarray([*path, *([env.spec.home] * draw_frames(cfg.park_frames, stall_rng))])
        return drive(truth, min(frame + len(targets), cfg.max_steps), PARK_FAULT, lambda _: (targets, None))

    def policy_chunk(policy: PolicyDriver, subtask: str,
                     _: PrivilegedTruth) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The learned policy's next chunk, up to the actions executed before the next request, and its images."""
        images = env.render()
        chunk = policy.chunk(images, env.state(), subtask, seed=int(takeover_rng.integers(1, 2**63)))
        return chunk[:policy.config.executed], images

    while frame < cfg.max_steps:
        truth = env.truth()
        subtask = task.next_subtask(truth, "", vocab, arm_explicit=cfg.arm_explicit)
        if subtask == vocab.terminal:
            break
        base = vocab.base_of(subtask).text
        fault = NO_FAULT
        driven = 0  # frames the policy drives before the expert takes over
        if base not in attempted:
            held = not vocab.base_of(subtask).recovery
            fault = draw_fault(faults, rng, grasp_possible=held)
            attempted.add(base)
            if driver is not None and not fault and takeover_rng.uniform() < driver.config.rate:
                driven = draw_frames(driver.config.frames, takeover_rng)
        base_sub = vocab.base_of(subtask)
        arm = task.subtask_arm(vocab.get(subtask), truth, env.state())
        attempt = _Attempt(subtask, all_texts.index(subtask), frame, fault, arm,
                           task.explicit_phrasing(vocab, base_sub, truth, arm))
        if fault == "hesitation":
            attempt.hesitation_at = frame + int(rng.integers(5, 60))
            attempt.hesitation_left = draw_frames(faults.hesitation_frames if faults else (10, 30), rng)
        attempt.fallen_before = set(task.fallen_objects(truth))
        if cfg.stall_rate and stall_rng.uniform() < cfg.stall_rate:
            attempt.stall_at = frame + draw_frames(cfg.stall_after, stall_rng)
        ended = False
        if cfg.park_rate and not driven and segments and segments[-1].outcome == "completed" \
                and park_rng.uniform() < cfg.park_rate:
            until = min(frame + draw_frames(cfg.park_frames, park_rng), cfg.max_steps)
            ended = drive(truth, until, PARK_FAULT,
                          lambda now: (planner.plan(env.state(), now, vocab.terminal, cfg.horizon).actions, None))
        if driven:
            assert driver is not None
            attempt.fault = POLICY_FAULT
            ended = drive(truth, min(frame + driven, cfg.max_steps), POLICY_FAULT,
                          partial(policy_chunk, driver, subtask))
        while not ended and frame < cfg.max_steps:
            obs_state = env.state()
            truth = env.truth()
            plan = planner.plan(obs_state, truth, subtask, cfg.horizon, miss_grasp=fault == "missed_grasp")
            i = 0
            prev_action = plan.actions[0]
            while i < len(plan.actions) and frame < cfg.max_steps:
                state = env.state()
                action = plan.actions[i].astype(np.float64)
                frame_fault = NO_FAULT
                if attempt.hesitation_left > 0 and frame >= attempt.hesitation_at:
                    action = prev_action.astype(np.float64)
                    attempt.hesitation_left -= 1
                    frame_fault = "hesitation"
                else:
                    i += 1
                if fault == "jitter":
                    noise = rng.normal(0.0, faults.jitter_std if faults else 0.006, size=14)
                    noise[[6, 13]] = 0.0
                    action = action + noise
                    frame_fault = "jitter"
                if fault == "drop" and plan.phases[max(i - 1, 0)] in ("lift", "carry"):
                    obj_z = max(truth.pose(n).position[2] for n in task.subtask_objects(vocab.base_of(subtask)))
                    if attempt.dropped or obj_z > 0.02:
                        if not attempt.dropped:
                            attempt.dropped = True
                            attempt.anomaly_at = frame + DROP_SETTLE
                        action = action.copy()
                        action[[6, 13]] = 1.0
                if attempt.dropped:
                    frame_fault = "drop"
                if fault == "missed_grasp":
                    frame_fault = "missed_grasp"
                    arm_k = 0 if plan.arm == "left" else 1
                    if attempt.anomaly_at is None and plan.phases[max(i - 1, 0)] in ("lift", "carry") \
                            and state[7 * arm_k + 6] < 0.04:
                        attempt.anomaly_at = frame + MISS_SETTLE
                after = execute(state, truth, action, frame_fault)
                prev_action = action
                if after is None:
                    ended = True
                    break
                truth = after
                if attempt.stall_at is not None and frame >= attempt.stall_at:
                    attempt.stall_at = None
                    ended = stall(truth)
                    break  # replan from where the reset left the arms
        if not ended:
            close("timeout")
    if attempt is not None:
        close("timeout")

    anomaly = np.zeros(frame, dtype=bool)
    for s in segments:
        if s.anomaly:
            anomaly[s.start:s.end] = True
    return EpisodeResult(
        scenario=scenario, seed=int(seed), success=env.truth().task_success, steps=frame, subtasks=labels,
        subtask_index=np.array([all_texts.index(t) for t in labels], dtype=np.int64), anomaly=anomaly,
        faults=fault_labels, segments=segments,
        states=np.asarray(states, dtype=np.float32).reshape(-1, 14),
        actions=np.asarray(actions, dtype=np.float32).reshape(-1, 14), push_frame=push_frame)

