"""``vtpolicy budget``: success against the label budget, online vs offline, on constructed distill runs."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from tests.cli import run as run_cli


def _student(root, mode: str, steps: int, seed: int, frames: int):
    run = root / f"{mode}_{steps}_s{seed}"
    run.mkdir()
    beta = [1.0] if mode == "offline" else [1.0, 0.5, 0.0]
    (run / "distill_config.json").write_text(json.dumps({"beta": beta, "rounds": 3, "steps_per_round": steps, "seed": seed}))
    (run / "metrics.csv").write_text(f"round,frames\n0,{frames // 3}\n2,{frames}\n")
    return run


def _episodes(run, seed: int, wins: int, n: int = 10) -> list[dict]:
    return [dict(policy=str(run / "checkpoints" / "round_002"), config=run.name.split("_s")[0], task="lever",
                 split="train", object="lever_a", seed=0, episode=e, reset_seed=1000 + e, sweep="nominal",
                 success=int(e < wins), steps=10, train_seed=99) for e in range(n)]


def test_budget_points_intervals_and_the_paired_difference(tmp_path):
    evals = []
    for mode, steps, wins in (("online", 1000, (6, 8)), ("offline", 1000, (2, 4)), ("online", 4000, (9, 9)),
                              ("offline", 4000, (9, 9))):
        folder = tmp_path / f"eval_{mode}_{steps}"
        folder.mkdir()
        rows = []
        for seed in (0, 1):
            rows += _episodes(_student(tmp_path, mode, steps, seed, frames=3 * steps - 10 * seed), seed, wins[seed])
        pd.DataFrame(rows).to_csv(folder / "episodes.csv", index=False)
        evals.append(folder)
    r = run_cli("vtpolicy", "budget", *evals, "--out", tmp_path / "out")
    assert r.returncode == 0, r.stderr
    pts = pd.read_csv(tmp_path / "out" / "budget.csv")
    small_on = pts[(pts["mode"] == "online") & (pts["budget"] == 3000)].iloc[0]
    assert (small_on.seeds, small_on.episodes, small_on.labels) == (2, 20, 2995)
    assert small_on.success == pytest.approx(0.7)
    assert small_on.high - small_on.success == pytest.approx(12.7062 * 0.1, rel=1e-4)  # t(0.975, 1) * s / sqrt(2)
    diffs = pd.read_csv(tmp_path / "out" / "differences.csv")
    small = diffs[diffs["budget"] == 3000].iloc[0]
    assert small["diff"] == pytest.approx(0.4) and small.runs == 2 and small.episodes == 20
    assert diffs[diffs["budget"] == 12000].iloc[0]["diff"] == 0
    assert "| train | 3000 | offline 2995, online 2995 |" in r.stdout and (tmp_path / "out" / "budget.png").stat().st_size > 5000


def test_a_policy_outside_a_distill_run_is_one_line(tmp_path):
    (tmp_path / "e").mkdir()
    pd.DataFrame(_episodes(tmp_path / "nowhere", 0, 3)).to_csv(tmp_path / "e" / "episodes.csv", index=False)
    r = run_cli("vtpolicy", "budget", tmp_path / "e", "--out", tmp_path / "out")
    assert r.returncode == 2 and "not inside a vtpolicy distill run" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "out").exists()
