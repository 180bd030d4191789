"""What a task is, as data from its one YAML file under ``trisystem/tasks``: the instruction, the subtask
vocabulary in both phrasings, the memory templates and the scenarios an episode can start from."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import yaml

TASKS_DIR = Path(__file__).parent / "tasks"


@dataclass(frozen=True)
class Subtask:
    """One subtask string and what it means for the task."""

    text: str
    object: str
    target: str | None = None
    recovery: bool = False
    arm: str | None = None  # set for arm-explicit phrasing: "left" or "right"
    side: str | None = None  # which of two like objects, by position: "left" or "right"
    base: str | None = None  # the default-phrasing subtask this one refines


@dataclass(frozen=True)
class Scenario:
    """One starting layout of a task: its name (what an API takes) and what it shows."""

    name: str
    text: str


@dataclass(frozen=True)
class Vocabulary:
    """Every string a task's Brain may emit, its Critic may be asked about, and the memory templates."""

    task: str
    instruction: str
    terminal: str
    memory_completed: str
    memory_accident: str
    memory_stagnation: str
    subtasks: tuple[Subtask, ...]
    arm_explicit: tuple[Subtask, ...]
    scenario_list: tuple[Scenario, ...] = ()

    @property
    def scenarios(self) -> tuple[str, ...]:
        """The scenario names, in the task file's order."""
        return tuple(s.name for s in self.scenario_list)

    @property
    def all_texts(self) -> tuple[str, ...]:
        """Every subtask string, both phrasings, terminal last."""
        return tuple(s.text for s in self.subtasks + self.arm_explicit) + (self.terminal,)

    def get(self, text: str) -> Subtask:
        """The subtask named ``text``; ``KeyError`` naming the string if it is not in the vocabulary."""
        for s in self.subtasks + self.arm_explicit:
            if s.text == text:
                return s
        raise KeyError(f"subtask {text!r} is not in the {self.task} vocabulary")

    def base_of(self, text: str) -> Subtask:
        """The default-phrasing subtask behind ``text`` (itself if it already is one)."""
        s = self.get(text)
        return self.get(s.base) if s.base else s

    def completed(self, subtask: str) -> str:
        """The memory string m after ``subtask`` succeeded."""
        return self.memory_completed.format(subtask=subtask)


@functools.cache
def load(task: str = "arrange_tableware") -> Vocabulary:
    """Load a task's vocabulary by name."""
    path = TASKS_DIR / f"{task}.yaml"
    if not path.exists():
        known = sorted(p.stem for p in TASKS_DIR.glob("*.yaml"))
        raise FileNotFoundError(f"no vocabulary for task {task!r}; known tasks: {known}")
    raw = yaml.safe_load(path.read_text())
    base = {s["text"]: s for s in raw["subtasks"]}
    explicit = []
    for e in raw.get("arm_explicit", []):
        parent = base[e["base"]]
        explicit.append(Subtask(text=e["text"], object=parent["object"], target=parent.get("target"),
                                recovery=parent.get("recovery", False), arm=e["arm"], side=e.get("side"),
                                base=e["base"]))
    return Vocabulary(
        task=raw["task"],
        instruction=raw["instruction"],
        terminal=raw["terminal"],
        memory_completed=raw["memory"]["completed"],
        memory_accident=raw["memory"]["accident"],
        memory_stagnation=raw["memory"]["stagnation"],
        subtasks=tuple(Subtask(**s) for s in raw["subtasks"]),
        arm_explicit=tuple(explicit),
        scenario_list=tuple(Scenario(**s) for s in raw.get("scenarios", [])),
    )
