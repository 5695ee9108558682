"""vtpolicy eval: metrics on policies of known outcome, the tables and charts, bad inputs."""

from __future__ import annotations

import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402

from tests.cli import run as run_cli
from vtpolicy.evaluation import report, rollout  # noqa: E402
from vtpolicy.evaluation.run import evaluate  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


class Hold:
    """A constructed policy: every joint target at the middle of its range (never succeeds; return computable)."""

    name, image_size, obs_type, tasks = "hold", 0, "state", ["lever", "faucet"]

    def reset(self, mask=None):
        pass

    def act(self, obs):
        return np.zeros((len(obs["proprio"]), 20), np.float32)


def test_report_metrics_on_known_episodes():
    rows = []
    # run a: seed 0 -> 2/2 succeed (steps 100, 200), seed 1 -> 0/2; run b: 1/2 on both seeds
    for seed, succ, steps in ((0, [1, 1], [100, 200]), (1, [0, 0], [600, 600])):
        rows += [{"policy": "a", "task": "lever", "split": "train", "seed": seed, "success": s, "steps": t,
                  "return": 1.0} for s, t in zip(succ, steps)]
    for seed in (0, 1):
        rows += [{"policy": "b", "task": "lever", "split": "train", "seed": seed, "success": s, "steps": t,
                  "return": 3.0} for s, t in ((1, 300), (0, 600))]
    runs = report.per_run(pd.DataFrame(rows).assign(config="cfg"), episode_steps=600)
    a, b = runs.iloc[0], runs.iloc[1]
    assert a.success == pytest.approx(0.5) and a.success_se == pytest.approx(0.5)  # std(1, 0) / sqrt 2
    assert a.completion_steps == pytest.approx(150) and a.completion_s == pytest.approx(2.5)
    assert b.success == pytest.approx(0.5) and b.success_se == pytest.approx(0.0) and b.completion_steps == 300
    agg = report.across_runs(runs).iloc[0]
    assert agg.runs == 2 and agg.success == pytest.approx(0.5) and agg.success_std_runs == pytest.approx(0.0)
    assert agg.mean_return == pytest.approx(2.0)
    assert agg.success_se == pytest.approx(np.sqrt(0.5 ** 2 + 0.0 ** 2) / 2)  # SE of the mean of two runs
    none = report.per_run(pd.DataFrame([{**rows[2], "policy": "c"}]), episode_steps=600).iloc[0]
    assert none.success == 0 and none.completion_steps == 600  # no success: the episode length


def test_success_chart_names_runs_shortly_and_gives_experts_only_their_task(tmp_path):
    rows = [dict(config=f"/w/sim/students/{n}", task=t, split=sp, success=0.5, success_se=0.1, success_std_runs=np.nan)
            for n in ("state", "vt") for t in ("lever", "faucet") for sp in ("train", "heldout")]
    rows += [dict(config="/w/sim/experts/lever", task="lever", split=sp, success=0.0, success_se=0.0,
                  success_std_runs=np.nan) for sp in ("train", "heldout")]
    agg = pd.DataFrame(rows)
    names = report.short_names(list(agg["config"]))
    assert names["/w/sim/experts/lever"] == "experts/lever" and names["/w/sim/students/vt"] == "students/vt"
    assert report.short_names(["/w/sim/students/vt"]) == {"/w/sim/students/vt": "vt"}
    bars, centres = report.bar_layout(agg)
    assert [(t, c) for _, t, c, _ in bars if "experts" in c] == [("lever", "/w/sim/experts/lever")] * 2
    assert len(bars) == 10 and len(centres) == 2 and centres[0] < bars[6][0] < centres[1]  # 6 lever bars, 4 faucet
    report.success_chart(agg, tmp_path / "s.png", "students and an expert")
    assert (tmp_path / "s.png").stat().st_size > 1000


def test_jobs_are_seeded_and_objects_cycled():
    jobs = rollout.plan(["lever"], ["train", "heldout"], [0, 1], 3)
    assert len(jobs) == 12 and len({j.reset_seed for j in jobs}) == 12
    assert [j.object for j in jobs[:3]] == ["knob_12", "stick_10", "paddle"]


def test_episodes_do_not_depend_on_the_number_of_envs(tmp_path):
    """Lock-stepped episodes of different lengths and padded chunks (5 episodes over 2 objects, 1 or 3
    envs) give the same per-episode results."""
    from vtpolicy.evaluation.policies import ScriptedPolicy

    out = {}
    for envs in (1, 3):
        evaluate([ScriptedPolicy()], ["faucet"], ["train"], [0], 5, tmp_path / str(envs), envs=envs,
                 episode_steps=150, progress=False)
        out[envs] = pd.read_csv(tmp_path / str(envs) / "episodes.csv")
    pd.testing.assert_frame_equal(out[1], out[3])
    assert out[1]["steps"].nunique() > 1  # some episodes ended early (success), others ran out


def test_eval_of_a_constructed_policy_matches_a_direct_rollout(tmp_path):
    from vtpolicy.envs import make

    pol = Hold()
    summary = evaluate([pol], ["lever"], ["train"], [0, 1], 3, tmp_path, envs=2, episode_steps=25,
                       progress=False)
    eps = pd.read_csv(tmp_path / "episodes.csv")
    assert len(eps) == 6 and (eps["success"] == 0).all() and (eps["steps"] == 25).all()
    row = summary["results"][0]
    assert row["success"] == 0 and row["completion_s"] == pytest.approx(25 / 60)
    for r in eps.to_dict("records"):  # each episode's return, recomputed in this process from its reset seed
        env = make("lever", image_size=0, object=r["object"], episode_steps=25)
        obs, _ = env.reset(seed=int(r["reset_seed"]))
        total = 0.0
        for _ in range(25):
            obs, rew, *_ = env.step(pol.act({k: np.asarray(v)[None] for k, v in obs.items()})[0])
            total += rew
        assert r["return"] == pytest.approx(total, abs=1e-3)
    assert (tmp_path / "success.png").stat().st_size > 1000
    md = (tmp_path / "results.md").read_text()
    assert "| lever | train | 1 | 2 | 6 | 0.00 ± 0.00 |" in md
    strict = json.loads((tmp_path / "summary.json").read_text(), parse_constant=lambda c: pytest.fail(f"JSON has {c}"))
    assert strict["results"][0]["success_std_runs"] is None  # one run: no spread, written as null (never NaN)


def test_eval_scripted_video_and_lighting_sweep(tmp_path):
    from vtpolicy.evaluation.policies import ScriptedPolicy

    evaluate([ScriptedPolicy()], ["lever"], ["heldout"], [0], 1, tmp_path, envs=1, episode_steps=12,
             lighting=True, video=True, progress=False)
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000
    light = pd.read_csv(tmp_path / "lighting.csv")
    assert set(light["sweep"]) == {"azimuth", "elevation", "intensity"}
    assert (tmp_path / "lighting.png").stat().st_size > 1000


def _cli(*args):
    return run_cli("vtpolicy", "eval", *args)


def test_eval_bad_inputs_get_one_line(tmp_path):
    r = _cli("--policy", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "nowhere" in r.stderr and r.stderr.count("\n") == 1
    r = _cli("--policy", "scripted", "--seeds", "a,b", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "--seeds" in r.stderr and r.stderr.count("\n") == 1


def test_eval_of_the_scripted_hand_matches_direct_rollouts_with_successes(tmp_path):
    """A policy of known success: each episode's outcome and length equal an in-process rollout of the
    scripted hand from the same reset seed, and the table's completion time is their mean."""
    from vtpolicy.envs import make
    from vtpolicy.evaluation.policies import ScriptedPolicy
    from vtpolicy.scripted import ScriptedHand

    summary = evaluate([ScriptedPolicy()], ["faucet"], ["train"], [0], 2, tmp_path, envs=2, progress=False)
    eps = pd.read_csv(tmp_path / "episodes.csv").to_dict("records")
    for r in eps:
        env = make("faucet", image_size=0, object=r["object"])
        hand = ScriptedHand(env)
        obs, _ = env.reset(seed=int(r["reset_seed"]))
        steps, done = 0, False
        while not done:
            obs, _, term, trunc, info = env.step(hand(obs))
            steps, done = steps + 1, term or trunc
        assert (bool(r["success"]), int(r["steps"])) == (bool(info["is_success"]), steps)
    wins = [r["steps"] for r in eps if r["success"]]
    assert wins, "the scripted faucet cycle is expected to succeed on these seeds"
    row = summary["results"][0]
    assert row["success"] == pytest.approx(len(wins) / len(eps))
    assert row["completion_s"] == pytest.approx(np.mean(wins) / 60)


def test_eval_on_ray_gives_the_episodes_of_one_machine(tmp_path):
    """Each (task, object) group as a Ray task on a local 2-CPU cluster: the same episodes."""
    from vtpolicy.evaluation.policies import ScriptedPolicy

    out = {}
    for ray in (False, True):
        evaluate([ScriptedPolicy()], ["faucet"], ["train", "heldout"], [0], 3, tmp_path / str(ray), envs=2,
                 episode_steps=120, progress=False, ray=ray)
        out[ray] = pd.read_csv(tmp_path / str(ray) / "episodes.csv")
    pd.testing.assert_frame_equal(out[False], out[True])
    assert out[True]["object"].nunique() > 1  # several groups, several tasks


def test_wilson_intervals_and_paired_comparisons(tmp_path):
    from vtpolicy.evaluation.intervals import paired_bootstrap, wilson

    lo, hi = wilson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)  # not empty at 0 of 10
    assert wilson(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    assert wilson(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert all(np.isnan(wilson(0, 0)))
    mean, lo, hi = paired_bootstrap(np.zeros(20), np.repeat([0, 1], 10))
    assert (mean, lo, hi) == (0.0, 0.0, 0.0)
    # two policies on the same 2 seeds x 10 episodes: a succeeds on 15, b on 5, always where a did too
    base = [dict(task="lever", split="train", object="lever_a", seed=s, episode=e, reset_seed=100 * s + e,
                 sweep="nominal", steps=10, **{"return": 0.0}) for s in (0, 1) for e in range(10)]
    a = pd.DataFrame([dict(r, policy="a", config="runs/a", success=int(r["episode"] < 8 or r["seed"] == 0)) for r in base])
    b = pd.DataFrame([dict(r, policy="b", config="runs/b", success=int(r["episode"] < 3 and r["seed"] == 1)
                           or int(r["episode"] < 2 and r["seed"] == 0)) for r in base])
    for name, df in (("ea", a), ("eb", b)):
        (tmp_path / name).mkdir()
        df.to_csv(tmp_path / name / "episodes.csv", index=False)
    r = run_cli("vtpolicy", "compare", tmp_path / "ea", tmp_path / "eb", "--out", tmp_path / "cmp.csv")
    assert r.returncode == 0, r.stderr
    row = pd.read_csv(tmp_path / "cmp.csv").iloc[0]
    assert row.episodes == 20 and row.success_a == pytest.approx(0.9) and row.success_b == pytest.approx(0.25)
    assert row["diff"] == pytest.approx(0.65) and 0 < row.diff_lo < 0.65 < row.diff_hi <= 1 and row.verdict == "a better"
    assert "| lever | train | 1 | 2 | 20 | 0.90 | 0.25 | +0.65 (" in r.stdout
    same = run_cli("vtpolicy", "compare", tmp_path / "ea", tmp_path / "ea")
    assert "+0.00 (+0.00 to +0.00) | no difference measured |" in same.stdout
    # episodes that are not the same episodes: refused in one line
    other = a.assign(reset_seed=a.reset_seed + 1)
    other.to_csv(tmp_path / "eb" / "episodes.csv", index=False)
    r = run_cli("vtpolicy", "compare", tmp_path / "ea", tmp_path / "eb")
    assert r.returncode == 1 and "share no episode" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    # several training runs a side: paired by training seed (not every run with every run), the bootstrap
    # over the training seeds
    runs_a = pd.concat([a.assign(policy=f"a_s{t}", train_seed=t, success=a.success if t else 1) for t in (0, 1)])
    runs_b = pd.concat([b.assign(policy=f"b_s{t}", train_seed=t) for t in (0, 1)])
    runs_a.to_csv(tmp_path / "ea" / "episodes.csv", index=False)
    runs_b.to_csv(tmp_path / "eb" / "episodes.csv", index=False)
    r = run_cli("vtpolicy", "compare", tmp_path / "ea", tmp_path / "eb", "--out", tmp_path / "cmp.csv")
    assert r.returncode == 0, r.stderr
    row = pd.read_csv(tmp_path / "cmp.csv").iloc[0]
    assert (row.runs, row.episodes) == (2, 40) and row["diff"] == pytest.approx((0.75 + 0.65) / 2)
    assert 0 < row.diff_lo < 0.65 and 0.75 < row.diff_hi <= 1  # wider than the two runs' means: episodes resampled
    runs_b.drop(columns="train_seed").to_csv(tmp_path / "eb" / "episodes.csv", index=False)
    r = run_cli("vtpolicy", "compare", tmp_path / "ea", tmp_path / "eb")
    assert r.returncode == 1 and "carry no training seed" in r.stderr and len(r.stderr.strip().splitlines()) == 1
