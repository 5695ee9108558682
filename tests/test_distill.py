"""vtpolicy distill: rounds written as stores and read back, labels equal to the experts', the aggregate
growing, the beta schedule, the student's network, resume after a crash, bad runs refused."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

import vtdata  # noqa: E402
import vtpolicy  # noqa: E402
from tests.cli import run as run_cli
from vtdata.store.validate import validate_store  # noqa: E402
from vtdata.tasks import task_names  # noqa: E402
from vtpolicy import policy as policy_io  # noqa: E402
from vtpolicy.distill.command import parse_beta  # noqa: E402
from vtpolicy.distill.run import DistillConfig, RunMismatch, distill, read_metrics  # noqa: E402
from vtpolicy.nets import MLP  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TASKS = ("bottle_cap", "lever")
STEPS = 12  # episode length: 12 steps, 2 episodes per task per round


def _expert(root: Path, task: str, seed: int) -> Path:
    """A state 'expert' with fixed random weights: a deterministic function of the observation."""
    torch.manual_seed(seed)
    net = MLP(62, [16], 20, "tanh")
    with torch.no_grad():
        net.head.weight.mul_(5.0)  # actions far from zero, different per observation
    config = {"format": "vtpolicy-policy", "schema_version": 1, "kind": "expert",
              "obs": {"type": "state", "image_size": 0, "features": ["proprio", "state"], "dim": 62, "encoder": None},
              "net": {"in_dim": 62, "hidden": [16], "out_dim": 20, "activation": "tanh"},
              "normalization": {"obs": True, "clip": 10.0, "epsilon": 1e-8},
              "action": {"mode": "absolute", "low": -1.0, "high": 1.0},
              "tasks": [task], "task_ids": [task_names().index(task)], "task_input": "none"}
    rng = np.random.default_rng(seed)
    return policy_io.save_policy(root / task, config, net, rng.normal(0, 0.1, 62), np.ones(62), {"test": True})


@pytest.fixture(scope="module")
def experts(tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("experts")
    return [_expert(root, t, k) for k, t in enumerate(TASKS)]


def _cfg(out: Path, experts, **kw) -> DistillConfig:
    base = dict(experts=[str(e) for e in experts], out=str(out), rounds=2, steps_per_round=2 * len(TASKS) * STEPS,
                envs=2, hidden="32,32", train_steps=6, batch_size=8, env={"episode_steps": STEPS}, workers=0,
                progress=False)
    base.update(kw)
    return DistillConfig(**base)


@pytest.fixture(scope="module")
def run(experts, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("distill") / "run"
    distill(_cfg(out, experts), command=["test"], log=lambda *_: None)
    return out


def test_rounds_are_stores_with_the_experts_labels(run, experts):
    for r in range(2):
        store = run / "rounds" / f"round_{r:03d}"
        assert validate_store(store) == []
        ds = vtdata.open(store)
        s = ds.sessions
        assert len(s) == 2 * len(TASKS) and sorted(set(s.task)) == sorted(TASKS)
        assert (s["round"] == r).all() and (s.kind == "dagger").all() and s.object.notna().all()
        assert s["seed"].nunique() == len(s) and s["success"].notna().all()
        f = ds.frames(pandas=True)
        assert len(f) == s.n_frames.sum() == 2 * len(TASKS) * STEPS
        assert (f["round"] == r).all() and f.is_first.sum() == len(s) and f.is_last.sum() == len(s)
        assert (f.image_bytes == 0).all() and f.h_ipl.isna().all()  # a state student: no camera, no h_IPL
        for task, path in zip(TASKS, experts):  # the labels are what the expert returns for the stored observation
            expert = vtpolicy.load(path)
            rows = f[f.task_id == task_names().index(task)]
            obs = {"proprio": np.stack(rows.proprio.to_numpy()), "state": np.stack(rows.state.to_numpy())}
            np.testing.assert_allclose(np.stack(rows.expert_action.to_numpy()), expert.act(obs), atol=1e-5)
        ds.close()


def test_the_aggregate_grows_and_each_round_is_a_loadable_student(run):
    rows = read_metrics(run)
    assert [int(r["round"]) for r in rows] == [0, 1]
    assert [int(r["frames"]) for r in rows] == [2 * len(TASKS) * STEPS, 4 * len(TASKS) * STEPS]
    assert all(f"success_{t}" in rows[0] for t in TASKS)
    assert (run / "rounds.png").stat().st_size > 1000 and any((run / "tb").iterdir())
    pol = vtpolicy.load(run)
    assert pol.config["kind"] == "student" and pol.config["task_input"] == "one_hot"
    assert policy_io.resolve(run).name == "round_001"
    obs = {"proprio": np.zeros((3, 48), np.float32), "state": np.zeros((3, 14), np.float32),
           "task_id": np.array([0, 2, 4])}
    assert pol.act(obs).shape == (3, 20)
    a0, a1 = (vtpolicy.load(run / "checkpoints" / f"round_{r:03d}").act(obs) for r in (0, 1))
    assert not np.allclose(a0, a1)  # retrained after round 1


def test_student_network_is_the_papers_by_default():
    from vtpolicy.distill.student import StudentSpec, new_net
    from vtpolicy.features import Features
    from vtpolicy.nets import parse_hidden

    net = new_net(Features("state"), StudentSpec("state", parse_hidden("paper")), 20, seed=0)
    linear = [m for m in net.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linear] == [(62 + 5, 1024), (1024, 1024), (1024, 512), (512, 20)]
    assert sum(isinstance(m, torch.nn.ELU) for m in net.modules()) == 3
    assert DistillConfig(experts=[], out="x").hidden == "paper"


def test_beta_schedule_decides_who_acts(experts, tmp_path):
    assert parse_beta("1,0.5,0") == [1.0, 0.5, 0.0]
    cfg = DistillConfig(experts=[], out="x", beta=[1.0, 0.5, 0.0])
    assert [cfg.beta_of(r) for r in range(5)] == [1.0, 0.5, 0.0, 0.0, 0.0]
    for bad in ("2", "a", "-0.1"):
        with pytest.raises(ValueError, match="--beta"):
            parse_beta(bad)
    out = tmp_path / "b"
    distill(_cfg(out, experts, rounds=2, beta=[1.0, 0.0]), log=lambda *_: None)
    for r, expected in ((0, STEPS), (1, 0)):
        s = vtdata.open(out / "rounds" / f"round_{r:03d}").sessions
        assert [json.loads(o)["expert_steps"] for o in s.options] == [expected] * len(s)
    # beta = 1: the executed action is the expert's, so the student's own action (stored) is not what ran
    f = vtdata.open(out / "rounds" / "round_000").frames(pandas=True)
    assert not np.allclose(np.stack(f.action.to_numpy()), np.stack(f.expert_action.to_numpy()))


def test_resume_reuses_finished_rounds_and_redoes_a_broken_one(run, experts, tmp_path):
    import shutil

    out = tmp_path / "resumed"
    shutil.copytree(run, out)
    cfg_path = out / "distill_config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["out"] = str(out)
    cfg_path.write_text(json.dumps(cfg))
    before = (out / "rounds" / "round_000" / "manifest.json").read_bytes()
    shutil.rmtree(out / "checkpoints" / "round_001")  # a crash after round 1 was collected, before its checkpoint
    shard = next((out / "rounds" / "round_001" / "shards").iterdir())
    shard.write_bytes(shard.read_bytes()[:-700])  # ... and its store damaged
    (out / "rounds" / "round_002.tmp").mkdir()  # ... and a half-written round from a kill -9
    logs: list[str] = []
    distill(_cfg(out, experts, rounds=3), log=logs.append)
    assert (out / "rounds" / "round_000" / "manifest.json").read_bytes() == before
    assert any("round 1" in m and "not a valid store" in m for m in logs)
    assert not (out / "rounds" / "round_002.tmp").exists()
    assert [int(r["round"]) for r in read_metrics(out)] == [0, 1, 2]
    assert validate_store(out / "rounds" / "round_001") == []
    with pytest.raises(RunMismatch, match="lr"):
        distill(_cfg(out, experts, rounds=3, lr=0.5), log=lambda *_: None)


def test_kill9_during_a_round_then_the_same_command_continues(experts, tmp_path):
    out = tmp_path / "k"
    args = [sys.executable, "-m", "vtpolicy.cli", "distill", "--experts", *map(str, experts), "--out", str(out),
            "--rounds", "2", "--steps-per-round", str(40 * len(TASKS) * 3), "--episode-steps", "40",
            "--hidden", "32,32", "--train-steps", "5", "--batch-size", "8", "--no-progress"]
    env = {**os.environ, "MUJOCO_GL": "egl"}
    proc = subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    deadline = time.monotonic() + 120
    while not (out / "rounds" / "round_001.tmp").exists() and time.monotonic() < deadline:  # round 1 collecting
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert (out / "checkpoints" / "round_000").is_dir() and not (out / "checkpoints" / "round_001").exists()
    done = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "reusing" not in done.stderr  # round 0 was finished: not even reopened
    assert [int(r["round"]) for r in read_metrics(out)] == [0, 1]
    assert validate_store(out / "rounds" / "round_001") == []


def test_bad_inputs_get_one_line(experts, tmp_path):
    def cli(*a):
        return run_cli("vtpolicy", "distill", *a)

    r = cli("--experts", str(experts[0]), str(experts[0]), "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "two experts for task bottle_cap" in r.stderr
    r = cli("--experts", str(tmp_path / "nothing"), "--out", str(tmp_path / "y"))
    assert r.returncode == 2 and "no such policy run" in r.stderr and "Traceback" not in r.stderr
    r = cli("--experts", str(experts[0]), "--obs", "vt", "--out", str(tmp_path / "z"))
    assert r.returncode == 2 and "needs --encoder" in r.stderr
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "precious.txt").write_text("x")
    r = cli("--experts", str(experts[0]), "--out", str(tmp_path / "full"), "--overwrite")
    assert r.returncode == 2 and "holds no distill run" in r.stderr and (tmp_path / "full" / "precious.txt").exists()


def test_a_vt_student_stores_images_and_h_ipl_and_never_re_encodes_in_training(experts, tmp_path, monkeypatch):
    from tests.test_experts import _tiny_encoder
    from vtmae.model import FusionMAE

    enc = _tiny_encoder(tmp_path)
    calls = []
    real = FusionMAE.encode

    def counting(self, images=None, tactile=None):
        calls.append(0 if images is None else images.shape[0])
        return real(self, images, tactile)

    monkeypatch.setattr(FusionMAE, "encode", counting)
    out = tmp_path / "vt"
    distill(_cfg(out, experts, rounds=1, obs="vt", encoder=str(enc), train_steps=4), log=lambda *_: None)
    collected = len(calls)
    assert collected == len(TASKS) * STEPS  # one batched forward per lock-step (2 envs each)
    ds = vtdata.open(out / "rounds" / "round_000")
    f = ds.frames(pandas=True)
    assert (f.image_bytes > 0).all() and np.stack(f.h_ipl.to_numpy()).shape == (len(f), 32)
    sid = ds.sessions.session_id.iloc[0]
    assert ds.image(sid, 0).shape == (32, 32, 3)  # the egocentric frame at the encoder's size
    pol = vtpolicy.load(out)
    assert pol.obs_type == "vt" and pol.image_size == 32 and pol.config["net"]["in_dim"] == 32 + 48 + 5
    # training read h_IPL from the store: no encoder call after the round was written
    from vtmae.checkpoint import open_encoder
    from vtpolicy.distill.student import StudentSpec, feature_stats, fit, new_net
    from vtpolicy.features import Features

    feats = Features("vt", open_encoder(enc))
    calls.clear()
    mean, var = feature_stats(ds, "vt")
    fit(new_net(feats, StudentSpec("vt", (16,)), 20, 0), ds, "vt", mean, var, steps=3, batch_size=8, lr=1e-3, seed=0)
    assert calls == []


def test_kde_mse_is_zero_for_identical_inputs_and_grows_with_a_shift():
    from vtpolicy.humanlike import kde_mse

    rng = np.random.default_rng(0)
    a = rng.gamma(2.0, 0.1, 300)
    assert kde_mse(a, a.copy()) == 0.0
    shifts = [kde_mse(a, a + d) for d in (0.02, 0.1, 0.3)]
    assert 0 < shifts[0] < shifts[1] < shifts[2]
    assert kde_mse(a, np.full(5, 0.2)) is None  # one distinct value: no density


def test_humanlike_compares_rounds_with_a_reference_store(run, tmp_path, capsys):
    from vtpolicy.cli import main

    reference = str(ROOT / "tests" / "fixtures" / "store_v1")  # synthetic glove sessions: faucet and lever
    rounds = [str(run / "rounds" / f"round_{r:03d}") for r in range(2)]
    assert main(["humanlike", "--rollouts", *rounds, "--reference", reference, "--out", str(tmp_path / "h")]) == 0
    r = json.loads((tmp_path / "h" / "humanlike.json").read_text())
    assert list(r) == ["lever"] and len(r["lever"]["sensors"]) == 3  # the one task both hold
    ref = vtdata.open(reference).stats(task="lever")["activation_frequency"].sort_values(ascending=False)
    assert [s["sensor"] for s in r["lever"]["sensors"]] == list(ref.index[:3])
    assert (tmp_path / "h" / "humanlike.png").stat().st_size > 1000
    assert "lever: KDE MSE" in capsys.readouterr().out
    assert main(["humanlike", "--rollouts", rounds[0], "--reference", rounds[0].replace("round_000", "nothing"),
                 "--out", str(tmp_path / "x")]) == 2


def test_rollouts_on_ray_write_the_same_round_stores(run, experts, tmp_path):
    """--ray: each task's episodes as a Ray task on a local cluster; the round stores are the bytes of
    the one-machine run's (the first round: same student, same seeds)."""
    out = tmp_path / "ray"
    distill(_cfg(out, experts, rounds=1, ray=True), command=["test"], log=lambda *_: None)
    mine, theirs = out / "rounds" / "round_000", run / "rounds" / "round_000"
    files = sorted(p.relative_to(mine) for p in mine.rglob("*") if p.is_file() and p.name != ".vtdata.lock")
    assert files and files == sorted(p.relative_to(theirs) for p in theirs.rglob("*") if p.is_file() and p.name != ".vtdata.lock")
    for f in files:
        assert (mine / f).read_bytes() == (theirs / f).read_bytes(), f


def test_the_rounds_run_the_hand_the_experts_were_trained_on():
    """Experts trained under a joint speed limit label rounds run under it; mixed limits are one error."""
    from types import SimpleNamespace

    from vtpolicy.distill.run import experts_joint_speed

    def expert(speed):
        return SimpleNamespace(config={"env": {} if speed is None else {"max_joint_speed": speed}})

    assert experts_joint_speed({"lever": expert(None), "faucet": expert(None)}) is None
    assert experts_joint_speed({"lever": expert(8.0), "faucet": expert(8.0)}) == 8.0
    with pytest.raises(ValueError, match="different --max-joint-speed: faucet none, lever 8.0"):
        experts_joint_speed({"lever": expert(8.0), "faucet": expert(None)})
