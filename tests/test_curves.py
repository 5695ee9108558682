"""``vtpolicy curves``: learning curves over training seeds, steps to 50 % / 90 %, on constructed runs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.cli import run as run_cli
from vtpolicy.experts.curves import group_curve, steps_to
from vtpolicy.experts.monitor import COLUMNS


def _run(root, obs: str, seed: int, success: list[float], every: int = 1000):
    run = root / f"cap_{obs}_s{seed}"
    run.mkdir()
    (run / "expert_config.json").write_text(json.dumps({"task": "bottle_cap", "obs": obs, "seed": seed}))
    lines = [",".join(COLUMNS)]
    for i, s in enumerate(success):
        lines.append(f"{(i + 1) * every},{i},{s},0,0,0,0")
    (run / "metrics.csv").write_text("\n".join(lines) + "\n")
    return run


def test_steps_to_a_level_is_the_first_logged_step_reaching_it():
    step = np.array([1000.0, 2000, 3000, 4000])
    assert steps_to(step, np.array([0.1, 0.5, 0.4, 0.95]), 0.5) == 2000
    assert steps_to(step, np.array([0.1, 0.5, 0.4, 0.95]), 0.9) == 4000
    assert steps_to(step, np.array([0.1, np.nan, 0.4, 0.45]), 0.5) is None


def test_the_interval_is_students_t_over_seeds_on_the_shortest_runs_grid():
    runs = [{"step": np.array([0.0, 10.0]), "success": np.array([0.0, v])} for v in (0.2, 0.4, 0.6)]
    runs.append({"step": np.array([0.0, 5.0, 20.0]), "success": np.array([0.0, 0.1, 1.0])})
    c = group_curve(runs, points=3)
    assert c["end"] == 10.0 and c["grid"].tolist() == [0.0, 5.0, 10.0]
    ends = np.array([0.2, 0.4, 0.6, 0.1 + 0.9 * 5 / 15])
    assert c["mean"][-1] == pytest.approx(ends.mean())
    half = 3.182446 * ends.std(ddof=1) / 2  # t(0.975, 3) * s / sqrt(4)
    assert c["high"][-1] - c["mean"][-1] == pytest.approx(half, rel=1e-5)


def test_curves_table_figure_and_a_bad_run_named(tmp_path):
    runs = [_run(tmp_path, "vt", s, [0.0, 0.3, 0.6, 0.92, 0.95]) for s in range(3)]
    runs += [_run(tmp_path, "v", s, [0.0, 0.1, 0.2, 0.55 if s else 0.3, 0.6 if s else 0.4]) for s in range(3)]
    broken = tmp_path / "not_a_run"
    broken.mkdir()
    r = run_cli("vtpolicy", "curves", *runs, broken, "--out", tmp_path / "out")
    assert r.returncode == 1, r.stderr  # one run could not be read: the exit code says so
    assert r.stderr.count("\n") == 1 and "not_a_run: no expert_config.json" in r.stderr
    table = (tmp_path / "out" / "curves.md").read_text()
    assert "| bottle_cap | vt | 3 | 5k | 0.95, 0.95, 0.95 | 3k | 4k |" in table
    assert "| bottle_cap | v | 3 | 5k | 0.40, 0.60, 0.60 | 4k (2/3 seeds; the rest not reached) | not reached (0/3) |" in table
    assert (tmp_path / "out" / "curves_bottle_cap.png").stat().st_size > 5000
    rows = json.loads((tmp_path / "out" / "curves.json").read_text())
    assert [row["steps_to_50"] for row in rows if row["obs"] == "v"] == [[None, 4000.0, 4000.0]]
