"""Task names and ids (``schemas/tasks.json``): the one-hot order shared by data and policies."""

from __future__ import annotations

from dataclasses import dataclass

from vtdata.contract import load_json


@dataclass(frozen=True)
class TaskInfo:
    id: int
    name: str
    title: str
    success: str
    episode_steps: int
    motion: str


def tasks() -> list[TaskInfo]:
    return [TaskInfo(**t) for t in load_json("tasks.json")["tasks"]]


def task_names() -> list[str]:
    return [t.name for t in tasks()]


def task_info(name: str) -> TaskInfo:
    for t in tasks():
        if t.name == name:
            return t
    raise KeyError(f"unknown task {name!r}; known tasks: {', '.join(task_names())}")
