"""``trisystem twin``: evaluate the scripted expert, collect LeRobot datasets, render an episode to look at.

    trisystem twin expert-eval --scenario all --episodes 50 --json runs/expert.json
    trisystem twin collect --scenario ordered --episodes 20 --out data/twin --faults 0.3 --cups-right-only
    trisystem twin render --scenario fallen --seed 0 --out runs/render
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from robot_agent.twin.episode import EpisodeConfig
    from robot_agent.twin.takeover import TakeoverConfig

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

SCENARIO_CHOICES = ("ordered", "scattered", "left_cup", "fallen", "all")


def _checked(parse, ok, what: str):
    """An argparse ``type``: ``parse`` the text, then require ``ok(value)``; errors name ``what`` was expected."""
    def check(text: str):
        try:
            value = parse(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not ok(value):
            raise argparse.ArgumentTypeError(f"expected {what}, got {value}")
        return value
    return check


_positive_int = _checked(int, lambda v: v >= 1, "a positive integer")
_seed = _checked(int, lambda v: v >= 0, "a non-negative integer seed")
_rate = _checked(float, lambda v: 0.0 <= v <= 1.0, "a fault rate in [0, 1]")


def home_path(text: str) -> Path:
    """A command-line path; a relative one is taken under ``$TRISYSTEM_HOME`` when that is set."""
    path = Path(text).expanduser()
    home = os.environ.get("TRISYSTEM_HOME")
    return path if path.is_absolute() or not home else Path(home) / path


def scenarios_of(choice: str) -> tuple[str, ...]:
    """The scenarios a ``--scenario`` choice names ("all" = every scenario, in the task's order)."""
    from robot_agent.twin.task import SCENARIOS

    if choice == "all":
        return tuple(SCENARIOS)
    if choice not in SCENARIOS:
        raise ValueError(f"unknown scenario {choice!r}; choose from {', '.join(SCENARIOS)} or all")
    return (choice,)


# --- expert-eval ---------------------------------------------------------------------------------------------


@dataclass
class ScenarioScore:
    """Expert successes over seeded episodes of one scenario."""

    episodes: int = 0
    success: int = 0
    failed_seeds: list[int] = field(default_factory=list)
    seconds: float = 0.0


def _episode_config(args: argparse.Namespace) -> EpisodeConfig:
    """The episode runner's settings from a command's options (the runner's defaults for those it lacks)."""
    from robot_agent.twin.episode import EpisodeConfig

    park_frames = getattr(args, "park_frames", None)
    given = {"max_steps": args.max_steps, "park_rate": getattr(args, "park", None),
             "park_frames": tuple(park_frames) if park_frames is not None else None,
             "late_right_rate": getattr(args, "late_right", None), "stall_rate": getattr(args, "stall", None)}
    return EpisodeConfig(**{k: v for k, v in given.items() if v is not None})


def expert_eval(scenarios: tuple[str, ...], episodes: int, seed_start: int = 0,
                config: EpisodeConfig | None = None, progress: bool = True) -> dict[str, ScenarioScore]:
    """Run the scripted expert (faults off, rendering off) on ``episodes`` seeds of each scenario."""
    from tqdm import tqdm

    from robot_agent.twin.env import TablewareEnv, TwinConfig
    from robot_agent.twin.episode import EpisodeConfig, run_expert_episode

    episode_config = config or EpisodeConfig()

    scores = {s: ScenarioScore() for s in scenarios}
    env = TablewareEnv(TwinConfig(render=False))
    try:
        with tqdm(total=episodes * len(scenarios), desc="expert-eval", unit="ep", disable=not progress,
                  file=sys.stderr) as bar:
            for scenario in scenarios:
                score = scores[scenario]
                for seed in range(seed_start, seed_start + episodes):
                    t0 = time.perf_counter()
                    result = run_expert_episode(env, scenario, seed, config=episode_config)
                    score.seconds += time.perf_counter() - t0
                    score.episodes += 1
                    if result.success:
                        score.success += 1
                    else:
                        score.failed_seeds.append(seed)
                    bar.set_postfix_str(f"{scenario} {score.success}/{score.episodes}")
                    bar.update()
    finally:
        env.close()
    return scores


def format_table(scores: dict[str, ScenarioScore]) -> str:
    """The per-scenario success table as text."""
    lines = [f"{'scenario':<10} {'episodes':>8} {'success':>8} {'rate':>7} {'s/episode':>10}"]
    for name, s in scores.items():
        rate = s.success / s.episodes if s.episodes else 0.0
        per = s.seconds / s.episodes if s.episodes else 0.0
        lines.append(f"{name:<10} {s.episodes:>8} {s.success:>8} {rate:>7.1%} {per:>10.2f}")
    return "\n".join(lines)


def _cmd_expert_eval(args: argparse.Namespace) -> int:
    scores = expert_eval(scenarios_of(args.scenario), args.episodes, args.seed_start, _episode_config(args),
                         progress=not args.no_progress)
    print(format_table(scores))
    for name, s in scores.items():
        if s.failed_seeds:
            print(f"{name}: failed seeds {s.failed_seeds}")
    report = {"scenarios": {name: {"episodes": s.episodes, "success": s.success, "failed_seeds": s.failed_seeds}
                            for name, s in scores.items()}}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0


# --- collect -------------------------------------------------------------------------------------------------


@dataclass
class CollectSummary:
    """What a collection run wrote."""

    out: Path
    episodes: int
    frames: int
    success: int
    seconds: float
    skipped: int = 0  # (scenario, seed) pairs already in the dataset (resume)


def episode_metadata(result, fault_rate: float, cups_right_only: bool) -> dict:
    """Episode-level columns for ``meta/episodes``: how the episode was made, its outcome and its true segments
    (one per attempt, so a retry after an anomaly is a boundary even though the subtask text repeats)."""
    segs = result.segments
    return {
        "scenario": result.scenario,
        "seed": int(result.seed),
        "success": bool(result.success),
        "fault_rate": float(fault_rate),
        "cups_right_only": bool(cups_right_only),
        "push_frame": -1 if result.push_frame is None else int(result.push_frame),
        "segments/start": [int(x.start) for x in segs],
        "segments/end": [int(x.end) for x in segs],
        "segments/subtask": [x.subtask for x in segs],
        "segments/subtask_index": [int(x.subtask_index) for x in segs],
        "segments/outcome": [x.outcome for x in segs],
        "segments/fault": [x.fault for x in segs],
        "segments/arm": [x.arm for x in segs],
        "segments/subtask_explicit": [x.explicit for x in segs],
    }


def recorded_pairs(out: Path) -> set[tuple[str, int]]:
    """The (scenario, seed) pairs a dataset already holds (none when ``out`` holds no dataset yet)."""
    from trisystem.dataset.columns import INFO_PATH
    from trisystem.dataset.reader import LeRobotDataset

    if not (out / INFO_PATH).exists():
        return set()
    return {(str(m["scenario"]), int(m["seed"])) for m in LeRobotDataset(out).episodes}


def collect(out: Path, scenarios: tuple[str, ...], episodes: int, seed_start: int = 0, fault_rate: float = 0.0,
            cups_right_only: bool = False, append: bool = False, config: EpisodeConfig | None = None,
            progress: bool = True, resume: bool = False, batch: int = 10,
            takeover: TakeoverConfig | None = None) -> CollectSummary:
    """Record ``episodes`` expert episodes per scenario (seeds ``seed_start``...) as a LeRobot v3.0 dataset.

    Frames stream from the episode runner's ``on_step`` into the video encoders; the ground-truth labels (known
    once the episode ran) are attached before the episode's rows are written. Each finished episode is in the
    dataset at once, so a collection killed midway keeps every finished episode (``DatasetWriter``); the writer is
    closed every ``batch`` episodes, and each batch's episodes share files. ``resume`` skips the (scenario, seed)
    pairs the dataset already holds and appends the rest. With ``takeover``, the Cerebellum server it names drives
    the start of some first attempts (``robot_agent.twin.takeover``). ``config`` (``EpisodeConfig``) sets the
    limits, parked arms before some attempts after a completion or partway through one (stalls; frames labelled
    ``park``) and cups knocked over beside the running subtask left lying until it is done.
    """
    from tqdm import tqdm

    from robot_agent.twin.env import ENVIRONMENT_NAMES, TablewareEnv, TwinConfig, environment_state
    from robot_agent.twin.episode import EpisodeConfig, FaultConfig, run_expert_episode
    from robot_agent.twin.takeover import PolicyDriver
    from trisystem.dataset.columns import DatasetConfig
    from trisystem.dataset.writer import DatasetWriter

    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    done = recorded_pairs(out) if resume else set()
    plan = [(sc, seed) for sc in scenarios for seed in range(seed_start, seed_start + episodes)
            if (sc, seed) not in done]
    if done and plan:
        from trisystem.dataset.writeback import drop_columns, written_back

        labels = written_back(out)
        if labels:  # new data files could not hold them: dropped, to be annotated again once the set is complete
            drop_columns(out, labels)
            print(f"dropped the written-back columns {labels} of {out} before appending; annotate it again",
                  file=sys.stderr)
    env = TablewareEnv(TwinConfig(render=True, cups_right_only=cups_right_only))
    faults = FaultConfig(rate=fault_rate) if fault_rate > 0 else None
    episode_config = config or EpisodeConfig()
    driver = PolicyDriver(takeover) if takeover is not None else None
    dataset_config = DatasetConfig(fps=int(env.spec.control_hz), cameras=tuple(env.spec.cameras),
                                   image_size=env.spec.image_size, joint_names=tuple(env.spec.joint_names),
                                   environment_names=ENVIRONMENT_NAMES)
    t0 = time.perf_counter()
    success = written_episodes = written_frames = 0
    try:
        with tqdm(total=len(plan), desc="collect", unit="ep", disable=not progress, file=sys.stderr) as bar:
            for start in range(0, len(plan), batch):
                with DatasetWriter(out, dataset_config, append=append or resume or start > 0) as writer:
                    first_episodes, first_frames = writer.num_episodes, writer.num_frames
                    for scenario, seed in plan[start:start + batch]:
                        writer.begin_episode()

                        def on_step(step, _w=writer) -> None:
                            _w.add_frame(step.state, step.action, step.images, timestamp=step.timestamp,
                                         subtask=step.subtask, fault=step.fault,
                                         environment=environment_state(step.truth))

                        result = run_expert_episode(env, scenario, seed, faults=faults, on_step=on_step,
                                                    config=episode_config, driver=driver)
                        # anomaly flags are known only once each segment ended
                        writer.set_labels(result.subtasks, result.anomaly, result.faults)
                        writer.end_episode(**episode_metadata(result, fault_rate, cups_right_only))
                        success += int(result.success)
                        bar.set_postfix_str(f"{scenario} {seed} ok {success}")
                        bar.update()
                    written_episodes += writer.num_episodes - first_episodes
                    written_frames += writer.num_frames - first_frames
    finally:
        env.close()
        if driver is not None:
            driver.close()
    return CollectSummary(out=out, episodes=written_episodes, frames=written_frames, success=success,
                          seconds=time.perf_counter() - t0, skipped=len(done))


def _cmd_collect(args: argparse.Namespace) -> int:
    from robot_agent.twin.takeover import TakeoverConfig

    summary = collect(args.out, scenarios_of(args.scenario), args.episodes, args.seed_start, args.faults,
                      args.cups_right_only, args.append, _episode_config(args), progress=not args.no_progress,
                      resume=args.resume, batch=args.batch,
                      takeover=TakeoverConfig(args.takeover, args.takeover_rate, tuple(args.takeover_frames))
                      if args.takeover else None)
    rate = summary.episodes / summary.seconds * 60 if summary.seconds else 0.0
    skipped = f", {summary.skipped} already there" if summary.skipped else ""
    print(f"wrote {summary.episodes} episodes ({summary.frames} frames, {summary.success} expert successes{skipped}) "
          f"to {summary.out} in {summary.seconds:.1f} s ({rate:.2f} episodes/min)")
    return 0


# --- render --------------------------------------------------------------------------------------------------


def _cmd_render(args: argparse.Namespace) -> int:
    from robot_agent.twin.render import render_episode

    result = render_episode(args.scenario, args.seed, args.out, fault_rate=args.faults, cells=args.cells,
                            config=_episode_config(args))
    print(f"{args.scenario} seed {args.seed}: {'success' if result.success else 'FAILED'} in {result.frames} frames")
    print(f"video: {result.video}")
    print(f"contact sheet: {result.contact_sheet}")
    return 0


# --- parser --------------------------------------------------------------------------------------------------


def _common(p: argparse.ArgumentParser, all_allowed: bool = True) -> None:
    choices = SCENARIO_CHOICES if all_allowed else SCENARIO_CHOICES[:-1]
    p.add_argument("--scenario", required=True, choices=choices, help="layout generator (paper §4.1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--max-steps", type=_positive_int, default=None, metavar="N",
                   help="cut each episode after N control steps (default: the episode runner's limit)")


def register(parser: argparse.ArgumentParser, name: str) -> None:
    """Add the ``twin`` group's commands to ``parser`` (called by the ``trisystem`` console script)."""
    sub = parser.add_subparsers(dest="twin_command", metavar="COMMAND", required=True)

    p = sub.add_parser("expert-eval", help="success rate of the scripted expert per scenario (faults off)",
                       description="Run the scripted expert on seeded episodes and print a success table.")
    _common(p)
    p.add_argument("--episodes", required=True, type=_positive_int, metavar="N", help="episodes per scenario")
    p.add_argument("--seed-start", type=_seed, default=0, metavar="S", help="first seed (default 0)")
    p.add_argument("--json", required=True, type=home_path, metavar="OUT",
                   help="write the table here as JSON (relative: under $TRISYSTEM_HOME if set)")
    p.set_defaults(func=_cmd_expert_eval)

    p = sub.add_parser("collect", help="record expert episodes as a LeRobot v3.0 dataset",
                       description="Record expert episodes (three cameras, state, action, ground truth).")
    _common(p)
    p.add_argument("--episodes", required=True, type=_positive_int, metavar="N", help="episodes per scenario")
    p.add_argument("--seed-start", type=_seed, default=0, metavar="S", help="first seed (default 0)")
    p.add_argument("--out", required=True, type=home_path, metavar="DIR",
                   help="dataset directory (relative: under $TRISYSTEM_HOME if set)")
    p.add_argument("--faults", type=_rate, default=0.0, metavar="RATE",
                   help="probability of an injected fault per subtask (missed grasp, drop, hesitation, jitter)")
    p.add_argument("--cups-right-only", action="store_true",
                   help="lay cups out only on the right (the paper's training restriction; left_cup stays OOD)")
    p.add_argument("--append", action="store_true", help="add episodes to an existing dataset in DIR")
    p.add_argument("--resume", action="store_true",
                   help="skip the (scenario, seed) pairs DIR already holds and append the rest")
    p.add_argument("--batch", type=_positive_int, default=10, metavar="N",
                   help="episodes that share the dataset's files (a killed collection keeps every finished one)")
    p.add_argument("--takeover", default="", metavar="HOST:PORT",
                   help="a Cerebellum server that drives the start of some first attempts before the expert takes "
                        "over (recoveries from a learned policy's states; its frames are labelled 'policy')")
    p.add_argument("--takeover-rate", type=_rate, default=0.5, metavar="RATE",
                   help="share of fault-free first attempts the policy starts (default 0.5)")
    p.add_argument("--takeover-frames", type=_positive_int, nargs=2, default=(40, 200), metavar=("LO", "HI"),
                   help="frames the policy drives, drawn in [LO, HI] (default 40 200: 2-10 s)")
    p.add_argument("--park", type=_rate, default=0.0, metavar="RATE",
                   help="share of attempts after a completion that start with both arms parked at home (frames "
                        "labelled 'park', with the next subtask: the scene after a stagnation reset; default off)")
    p.add_argument("--park-frames", type=_positive_int, nargs=2, default=(20, 60), metavar=("LO", "HI"),
                   help="frames the arms stay parked, drawn in [LO, HI] (default 20 60: 1-3 s)")
    p.add_argument("--late-right", type=_rate, default=0.0, metavar="RATE",
                   help="share of cups knocked over beside the running subtask that lie until it is done and are "
                        "righted after it, not at once (frames keep their fault label; default off)")
    p.add_argument("--stall", type=_rate, default=0.0, metavar="RATE",
                   help="share of attempts cut short partway by a reset to home (the runtime's stagnation reset), "
                        "parked for --park-frames and then resumed (frames labelled 'park'; default off)")
    p.set_defaults(func=_cmd_collect)

    p = sub.add_parser("render", help="mp4 and contact sheet of one expert episode",
                       description="Render one expert episode: an mp4 of the three cameras and a PNG contact sheet "
                                   "of head-camera frames with subtask and time.")
    _common(p, all_allowed=False)
    p.add_argument("--seed", required=True, type=_seed, metavar="S")
    p.add_argument("--out", required=True, type=home_path, metavar="DIR", help="where the mp4 and PNG go")
    p.add_argument("--faults", type=_rate, default=0.0, metavar="RATE", help="fault injection rate (default off)")
    p.add_argument("--cells", type=_positive_int, default=24, metavar="N", help="frames on the contact sheet")
    p.set_defaults(func=_cmd_render)
