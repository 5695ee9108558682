"""A goal curriculum for PPO experts: success starts at a fraction of the task's goal and rises with success.

Written here because stable-baselines3 has none; it is the practice of dexterous-reorientation PPO (a target
angle that grows as the policy masters the last one). The trainer's callback records each finished
training episode; once ``window`` episodes at the current scale succeed at ``promote`` or more, the scale
rises by ``step`` (at most 1, the task as specified) and every env is told
(:meth:`~vtpolicy.envs.base.DexTaskEnv.set_goal_scale`). Evaluation never sees a scale: it is not part of
the env config a policy records, so ``vtpolicy eval`` always runs the full goal.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field


@dataclass
class GoalCurriculum:
    start: float
    """The first scale (fraction of the task's goal), in (0, 1]."""
    step: float = 0.1
    promote: float = 0.5
    """Success rate over the last ``window`` episodes at the current scale that raises it."""
    window: int = 100
    scale: float = field(init=False)
    _results: deque = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not 0.0 < self.start <= 1.0:
            raise ValueError(f"goal curriculum: the start must be a fraction of the goal in (0, 1], got {self.start}")
        if not self.step > 0.0:
            raise ValueError(f"goal curriculum: the step must be positive, got {self.step}")
        if not 0.0 < self.promote <= 1.0:
            raise ValueError(f"goal curriculum: the promotion rate must be in (0, 1], got {self.promote}")
        if self.window <= 0:
            raise ValueError(f"goal curriculum: the window must be positive, got {self.window}")
        self.scale = float(self.start)
        self._results = deque(maxlen=self.window)

    @property
    def done(self) -> bool:
        return self.scale >= 1.0

    def record(self, success: bool) -> None:
        """One finished training episode at the current scale."""
        if not self.done:
            self._results.append(bool(success))

    def update(self) -> bool:
        """Raise the scale when the window is full and its success rate reaches ``promote``; True if raised."""
        if self.done or len(self._results) < self.window:
            return False
        if sum(self._results) < self.promote * self.window:
            return False
        self.scale = min(1.0, round(self.scale + self.step, 6))
        self._results.clear()
        return True

    def state(self) -> dict:
        return {"scale": self.scale, "results": [int(r) for r in self._results]}

    def load(self, state: dict) -> None:
        scale = float(state["scale"])
        if not 0.0 < scale <= 1.0:
            raise ValueError(f"goal curriculum state: scale {scale} is not in (0, 1]")
        self.scale = scale
        self._results = deque((bool(r) for r in state.get("results", [])), maxlen=self.window)
