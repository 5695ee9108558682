"""The experts shipped under assets/experts/: they load, are small, carry their evaluation, act, and run under
the joint speed they were trained with; `vtpolicy ship-expert` refuses what it must not ship."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

import vtpolicy  # noqa: E402
from vtpolicy import policy as policy_io  # noqa: E402
from vtpolicy.experts.ship import EVAL_JSON, FILES, MAX_BYTES, ShipError, ship  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT / "assets" / "experts"


def _shipped() -> list[Path]:
    return sorted(p for p in ASSETS.iterdir() if (p / policy_io.POLICY_JSON).is_file())


def test_every_shipped_expert_loads_is_small_and_carries_its_evaluation():
    shipped = _shipped()
    assert {"bottle_cap", "faucet", "lever"} <= {d.name for d in shipped}
    assert all(p.is_dir() for p in ASSETS.iterdir())  # assets/experts/* names policies only (distill's glob)
    index = (ASSETS.parent / "experts.md").read_text()
    for d in shipped:
        p = vtpolicy.load(d)
        assert p.tasks == [d.name] and p.config["kind"] == "expert"
        assert sum((d / f).stat().st_size for f in FILES) < MAX_BYTES
        ev = json.loads((d / EVAL_JSON).read_text())
        assert ev["policies"] == [d.name] and len(ev["seeds"]) >= 4 and ev["episodes"] >= 10
        assert ev["shipped_from"]["step"] > 0  # the checkpoint it came from
        train = [r for r in ev["results"] if r["task"] == d.name and r["split"] == "train"]
        assert len(train) == 1 and train[0]["episodes"] == len(ev["seeds"]) * ev["episodes"]
        prov = json.loads((d / policy_io.PROVENANCE).read_text())
        assert prov["command"][:2] == ["vtpolicy", "train-expert"] and prov["commit"]
        assert f"| `{d.name}` |" in index


def test_a_shipped_expert_acts_and_eval_runs_it_under_its_joint_speed(monkeypatch):
    """The lever expert pushes the lever home in one evaluation episode, in an env built with the speed
    limit recorded in its policy.json (the real make_vec, its arguments recorded)."""
    from vtpolicy.evaluation import rollout

    policy = vtpolicy.load(ASSETS / "lever")
    speed = policy.config["env"]["max_joint_speed"]
    assert speed > 0
    seen = []
    real = rollout.make_vec

    def spy(task, n, **kwargs):
        seen.append(kwargs)
        return real(task, n, **kwargs)

    monkeypatch.setattr(rollout, "make_vec", spy)
    [episode] = rollout.run(policy, rollout.plan(["lever"], ["train"], [0], 1), rollout.RolloutOptions(envs=1))
    assert seen and seen[0]["max_joint_speed"] == speed
    assert episode.success and episode.steps < 300
    # the speeds evaluation reports: the lever moved, and no joint went much past the limit (the PD servo
    # overshoots its rate-limited target by up to ~1.5x, test_envs measures it)
    assert episode.peak_part_speed > 0.0 and 0.0 < episode.peak_hand_speed < 1.6 * speed
    row = episode.row()
    assert row["peak_part_speed"] == pytest.approx(episode.peak_part_speed, abs=1e-4)


def _eval_dir(tmp_path: Path, policy_dir: Path, name: str = "ev") -> Path:
    """A `vtpolicy eval --out` folder's summary of ``policy_dir`` (its shipped evaluation, re-pointed)."""
    ev = tmp_path / name
    ev.mkdir()
    summary = json.loads((policy_dir / EVAL_JSON).read_text())
    summary["policies"] = [str(policy_dir)]
    (ev / "summary.json").write_text(json.dumps(summary))
    (ev / "results.md").write_text("# Evaluation\n")
    return ev


def test_ship_refuses_another_policys_evaluation_and_never_replaces_other_files(tmp_path):
    lever, cap = ASSETS / "lever", ASSETS / "bottle_cap"
    out = tmp_path / "experts" / "lever"
    with pytest.raises(ShipError, match="not .*lever alone"):
        ship(lever, _eval_dir(tmp_path, cap, "cap_ev"), out)
    assert not out.exists()
    with pytest.raises(ShipError, match="expected the summary"):
        ship(lever, tmp_path, out)
    ev = _eval_dir(tmp_path, lever)
    assert ship(lever, ev, out) == out
    assert vtpolicy.load(out).tasks == ["lever"]
    shipped = json.loads((out / EVAL_JSON).read_text())
    assert shipped["policies"] == ["lever"] and shipped["shipped_from"] == {"policy": str(lever), "step": None}
    assert "| `lever` | lever | state |" in (tmp_path / "experts.md").read_text()
    with pytest.raises(ShipError, match="exists: pass --overwrite"):
        ship(lever, ev, out)
    other = tmp_path / "experts" / "notes"
    other.mkdir()
    (other / "mine.txt").write_text("keep")
    with pytest.raises(ShipError, match="holds no policy"):
        ship(lever, ev, other, overwrite=True)
    assert (other / "mine.txt").read_text() == "keep"
    big = tmp_path / "big"
    shutil.copytree(lever, big)
    with open(big / policy_io.PROVENANCE, "a") as fh:
        fh.write(" " * MAX_BYTES)
    with pytest.raises(ShipError, match="over the 2000000-byte limit"):
        ship(big, _eval_dir(tmp_path, big, "big_ev"), tmp_path / "experts" / "big")
