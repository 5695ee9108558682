"""PPO experts: the policy-run format round trip without pickle, bad runs refused, resume after kill -9,
batched encoding for h_IPL experts, TensorBoard really written."""

from __future__ import annotations

import json
import os
import pickle
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

import vtpolicy  # noqa: E402
from tests.cli import run as run_cli
from vtpolicy import policy as policy_io  # noqa: E402
from vtpolicy.experts.train import ExpertConfig, RunExists, train_expert  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
QUICK = {"episode_steps": 40}


def _cfg(out: Path, **kw) -> ExpertConfig:
    base = dict(task="lever", out=str(out), steps=512, envs=2, n_steps=128, batch_size=128, n_epochs=1,
                hidden="32,32", checkpoint_every=256, env=dict(QUICK), progress=False)
    base.update(kw)
    return ExpertConfig(**base)


@pytest.fixture(scope="module")
def expert(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("experts") / "lever"
    train_expert(_cfg(out, subprocess=False), command=["test"])  # in-process envs (the CLI run below uses processes)
    return out


def _obs_batch(task: str, n: int, seed: int, image_size: int = 0) -> dict:
    from vtpolicy.envs import make

    env = make(task, image_size=image_size, **QUICK)
    obs = [env.reset(seed=seed + i)[0] for i in range(n)]
    for i in range(n):  # move away from the initial pose so that the observations differ
        env.reset(seed=seed + i)
        for _ in range(3):
            obs[i] = env.step(np.random.default_rng(i).uniform(-1, 1, 20).astype(np.float32))[0]
    return {k: np.stack([o[k] for o in obs]) for k in obs[0]}


def test_run_layout_and_learning_curve(expert):
    for name in ("expert_config.json", "metrics.csv", "learning_curve.png", "latest.json"):
        assert (expert / name).is_file(), name
    rows = (expert / "metrics.csv").read_text().splitlines()
    assert rows[0].split(",")[:3] == ["step", "episodes", "success_rate"] and len(rows) == 1 + 512 // 256
    final = policy_io.resolve(expert)
    assert final.name == "step_000000512"
    prov = json.loads((final / "provenance.json").read_text())
    assert prov["packages"]["stable_baselines3"] and prov["command"] == ["test"] and "commit" in prov
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(expert / "tb"))
    acc.Reload()
    assert "expert/return_mean" in acc.Tags()["scalars"] and "train/value_loss" in acc.Tags()["scalars"]


def _resumed_ppo(run: Path):
    """PPO rebuilt from a run's config with its last checkpoint's resume state (as --resume does)."""
    from vtpolicy.experts import resume, vecenv
    from vtpolicy.experts.train import CONFIG, _features, make_ppo

    cfg = ExpertConfig(**json.loads((run / CONFIG).read_text()))
    cfg.subprocess = False
    features = _features(cfg)
    venv = vecenv.build(cfg.task, features, cfg.envs, cfg.env_kwargs(features.image_size), cfg.seed, False, cfg.gamma)
    ppo = make_ppo(cfg, venv)
    resume.load(ppo, policy_io.resolve(run) / "resume")
    return ppo, venv


def _refuse_unpickling(monkeypatch) -> None:
    def refuse(*a, **k):
        raise AssertionError("nothing here may unpickle")

    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(torch, "load", refuse)


def test_loaded_policy_acts_as_ppo_deterministic_and_never_unpickles(expert, monkeypatch):
    final = policy_io.resolve(expert)
    assert not list(final.rglob("*.zip"))  # no stable-baselines3 zip (cloudpickle) is written at all
    _refuse_unpickling(monkeypatch)
    ppo, venv = _resumed_ppo(expert)
    venv.close()
    stats = __import__("safetensors.torch", fromlist=["load_file"]).load_file(str(final / "resume" / "norm.safetensors"))
    pol = vtpolicy.load(expert)
    obs = _obs_batch("lever", 4, seed=10)
    ours = pol.act(obs)
    monkeypatch.undo()
    x = np.concatenate([obs["proprio"], obs["state"]], axis=1)
    mean, var = stats["obs_rms.mean"].numpy(), stats["obs_rms.var"].numpy()
    xn = np.clip((x - mean) / np.sqrt(var + 1e-8), -10, 10).astype(np.float32)
    ref, _ = ppo.predict(xn, deterministic=True)
    np.testing.assert_allclose(ours, np.clip(ref, -1, 1), atol=1e-5)
    assert ours.shape == (4, 20) and pol.act({k: v[0] for k, v in obs.items()}).shape == (20,)
    assert not np.allclose(ours[0], ours[1])  # it reads its input


def test_bad_policy_runs_are_refused_with_the_field_named(expert, tmp_path):
    import shutil

    src = policy_io.resolve(expert)
    bad = tmp_path / "bad"
    shutil.copytree(src, bad)
    cfg = json.loads((bad / "policy.json").read_text())
    cfg["obs"]["type"] = "lidar"
    (bad / "policy.json").write_text(json.dumps(cfg))
    with pytest.raises(policy_io.PolicyError, match="obs/type"):
        vtpolicy.load(bad)
    cfg["obs"]["type"] = "state"
    cfg["net"]["hidden"] = [64, 64]  # weights are 32-32
    (bad / "policy.json").write_text(json.dumps(cfg))
    with pytest.raises(policy_io.PolicyError, match="the network in policy.json needs"):
        vtpolicy.load(bad)
    cfg["net"]["hidden"] = [32, 32]
    cfg["task_ids"] = [0]  # lever is task 2
    (bad / "policy.json").write_text(json.dumps(cfg))
    with pytest.raises(policy_io.PolicyError, match="task_ids"):
        vtpolicy.load(bad)
    (bad / "policy.json").write_text("{not json")
    with pytest.raises(policy_io.PolicyError, match="not valid JSON"):
        vtpolicy.load(bad)
    run = tmp_path / "run"
    run.mkdir()
    shutil.copytree(src, tmp_path / "outside")  # a real policy, but outside the run
    for name in ("../outside", str(tmp_path / "outside")):
        (run / "latest.json").write_text(json.dumps({"policy": name}))
        with pytest.raises(policy_io.PolicyError, match="outside the run folder"):
            vtpolicy.load(run)
    (run / "latest.json").write_text(json.dumps({"policy": 7}))
    with pytest.raises(policy_io.PolicyError, match="latest.json"):
        vtpolicy.load(run)
    with pytest.raises(FileNotFoundError):
        vtpolicy.load(tmp_path / "nowhere")


def _peak_rss_mb(code: str) -> tuple[subprocess.CompletedProcess, float]:
    """Run ``code`` in a fresh interpreter; its result and its peak RSS (MB)."""
    wrapped = code + "\nimport resource, sys\nprint('RSS', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)"
    r = subprocess.run([sys.executable, "-c", wrapped], capture_output=True, text=True, cwd=ROOT, timeout=120)
    rss = [float(line.split()[1]) / 1024 for line in r.stderr.splitlines() if line.startswith("RSS ")]
    return r, rss[-1] if rss else float("nan")


def test_a_huge_declared_network_is_refused_before_anything_is_allocated(expert, tmp_path):
    import shutil

    bad = tmp_path / "huge"
    shutil.copytree(policy_io.resolve(expert), bad)
    cfg = json.loads((bad / "policy.json").read_text())
    cfg["net"]["hidden"] = [16384, 16384]  # within the schema's bound: 1 GB of float32 if it were built
    (bad / "policy.json").write_text(json.dumps(cfg))
    code = f"import vtpolicy\ntry:\n    vtpolicy.load({str(bad)!r})\nexcept ValueError as e:\n    print(e)"
    r, rss = _peak_rss_mb(code)
    assert re.search(r"policy.safetensors: \S+ has shape \[.*\], the network in policy.json needs \[.*16384", r.stdout), r.stderr
    _, base = _peak_rss_mb(f"import vtpolicy\nvtpolicy.load({str(policy_io.resolve(expert))!r})")
    assert rss < base + 200, (rss, base)  # nothing of the declared 1 GB was allocated
    cfg["net"]["hidden"] = [25000, 25000]  # beyond the schema's bound: refused before the weights are opened
    (bad / "policy.json").write_text(json.dumps(cfg))
    with pytest.raises(policy_io.PolicyError, match="net/hidden/0"):
        vtpolicy.load(bad)


@pytest.mark.parametrize("content", ["pickle", "huge_header", "truncated"])
def test_a_weights_file_that_is_no_safetensors_is_one_line_from_load_and_eval(expert, tmp_path, content):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(policy_io.resolve(expert), bad)
    weights = bad / "policy.safetensors"
    data = weights.read_bytes()
    weights.write_bytes({"pickle": pickle.dumps({"net.0.weight": [1.0]}),
                         "huge_header": (2**62).to_bytes(8, "little") + data[8:],
                         "truncated": data[: len(data) // 2]}[content])
    with pytest.raises(policy_io.PolicyError, match="policy.safetensors"):
        vtpolicy.load(bad)
    if content != "pickle":
        return  # the command line's one line: once is enough (benchmarks/reliability.py class 11 runs each)
    r = run_cli("vtpolicy", "eval", "--policy", bad, "--out", tmp_path / "eval", "--episodes", "1", "--seeds", "1")
    assert r.returncode != 0 and "policy.safetensors" in r.stderr and "Traceback" not in r.stderr, r.stderr[-800:]
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_existing_run_is_refused_without_resume_or_overwrite(expert, tmp_path):
    with pytest.raises(RunExists, match="--resume"):
        train_expert(_cfg(expert))
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "precious.txt").write_text("keep")
    with pytest.raises(RunExists, match="holds no expert run"):
        train_expert(_cfg(tmp_path / "data"), overwrite=True)
    assert (tmp_path / "data" / "precious.txt").read_text() == "keep"
    before = (expert / "metrics.csv").read_text()
    assert train_expert(_cfg(expert), resume=True, steps_given=False) == policy_io.resolve(expert)  # complete
    assert (expert / "metrics.csv").read_text() == before
    r = run_cli("vtpolicy", "train-expert", "--task", "lever", "--out", expert)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "already holds a run" in r.stderr


def test_resume_after_kill9_continues_from_the_last_checkpoint(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "vtpolicy.cli", "train-expert", "--task", "lever", "--out", str(out),
           "--steps", "1536", "--envs", "2", "--n-steps", "128", "--batch-size", "128", "--epochs", "1",
           "--hidden", "32,32", "--episode-steps", "40", "--checkpoint-every", "256", "--no-progress"]
    proc = subprocess.Popen(cmd, cwd=ROOT, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    try:
        while time.time() < deadline and proc.poll() is None:
            # what latest.json points to (a checkpoint folder appears before latest.json names it)
            if (out / "latest.json").exists() and int(policy_io.resolve(out).name[5:]) >= 512:
                break
            time.sleep(0.2)
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    at_kill = policy_io.resolve(out)
    step_kill = int(at_kill.name[5:])
    assert 512 <= step_kill < 1536 and step_kill % 256 == 0
    vtpolicy.load(out)  # the killed run's last checkpoint is a usable policy
    rows = (out / "metrics.csv").read_text().splitlines()[1:]
    assert int(rows[-1].split(",")[0]) >= step_kill  # rows may be ahead of the checkpoint: cut on resume
    resume = [a for a in cmd if a not in ("--steps", "1536")] + ["--resume"]  # the run keeps its own --steps
    r = run_cli("vtpolicy", *resume[3:])  # the resumed run: in this process
    assert r.returncode == 0, r.stderr[-2000:]
    steps = [int(line.split(",")[0]) for line in (out / "metrics.csv").read_text().splitlines()[1:]]
    assert steps == sorted(set(steps)) and steps[-1] == 1536  # no row twice, in order, to the end
    assert steps == list(range(256, 1537, 256))
    assert policy_io.resolve(out).name == "step_000001536"
    state = json.loads((policy_io.resolve(out) / "resume" / "state.json").read_text())
    assert state["step"] == 1536


def _tiny_encoder(tmp_path: Path, modalities: str = "VT") -> Path:
    from vtmae.checkpoint import mark_latest, save_checkpoint
    from vtmae.model import FusionMAE, make_config

    cfg = make_config("tiny", image_size=32, patch_size=16, embed_dim=32, depth=1, num_heads=2,
                      decoder_embed_dim=32, decoder_depth=1, decoder_num_heads=2, modalities=modalities)
    torch.manual_seed(0)
    run = tmp_path / f"mae_{modalities}"
    path = save_checkpoint(run / "checkpoints" / "step_00000001", FusionMAE(cfg), cfg)
    mark_latest(run, path)
    return run


def test_vt_expert_encodes_all_envs_in_one_batched_forward(tmp_path, monkeypatch):
    from vtmae.model import FusionMAE

    enc = _tiny_encoder(tmp_path)
    calls = []
    real = FusionMAE.encode

    def counting(self, images=None, tactile=None):
        calls.append((None if images is None else images.shape[0], torch.is_inference_mode_enabled()))
        return real(self, images, tactile)

    monkeypatch.setattr(FusionMAE, "encode", counting)
    out = tmp_path / "vt"
    train_expert(_cfg(out, obs="vt", encoder=str(enc), envs=3, steps=384, checkpoint_every=10_000, subprocess=False))
    # one forward per vector step (batch = all 3 envs), plus the batched terminal observations
    full = [c for c in calls if c[0] == 3]
    assert len(full) >= 384 // 3 and all(inf for _, inf in calls)
    assert max(c[0] for c in calls) == 3
    monkeypatch.undo()
    pol = vtpolicy.load(out)
    assert pol.obs_type == "vt" and pol.image_size == 32
    cfg = json.loads((policy_io.resolve(out) / "policy.json").read_text())
    assert cfg["obs"]["features"] == ["h_ipl", "proprio"] and cfg["obs"]["dim"] == 32 + 48
    assert pol.act(_obs_batch("lever", 2, 0, image_size=32)).shape == (2, 20)
    # the policy refuses an encoder whose weights changed since training
    weights = Path(cfg["obs"]["encoder"]["path"]) / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="sha256"):
        vtpolicy.load(out)
    with pytest.raises(ValueError, match="differ from those the run was trained with"):
        train_expert(_cfg(out, obs="vt", encoder=str(enc), subprocess=False), resume=True)


class _Payload:
    """What a hostile ppo.zip would carry: unpickling it creates ``marker``."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_resume_never_unpickles_a_run_folder(expert, tmp_path, monkeypatch):
    import shutil
    import zipfile

    from vtpolicy.experts.resume import ResumeError

    run = tmp_path / "copied"
    shutil.copytree(expert, run)
    marker = tmp_path / "payload-ran"
    evil = pickle.dumps(_Payload(marker))
    resume_dir = policy_io.resolve(run) / "resume"
    with zipfile.ZipFile(resume_dir / "ppo.zip", "w") as z:  # a replaced stable-baselines3 zip
        z.writestr("data", evil)
        z.writestr("policy.pth", evil)
    _refuse_unpickling(monkeypatch)
    # with the safetensors state beside it, the zip is never opened: the run resumes (complete already)
    assert train_expert(_cfg(run), resume=True, steps_given=False).name == "step_000000512"
    assert not marker.exists()
    ppo, venv = _resumed_ppo(run)
    venv.close()
    assert ppo.num_timesteps == 512 and ppo._n_updates == 2
    assert all(len(s) == 3 for s in ppo.policy.optimizer.state_dict()["state"].values())  # Adam's moments back
    # a checkpoint holding only a zip (written before safetensors resume) is refused, not unpickled
    resume_dir = policy_io.resolve(run) / "resume"
    shutil.copy(policy_io.resolve(expert) / "resume" / "ppo.json", resume_dir / "ppo.json")
    (resume_dir / "ppo.safetensors").unlink()
    (resume_dir / "ppo.zip").write_bytes((policy_io.resolve(expert) / "resume" / "ppo.json").read_bytes())
    with pytest.raises(ResumeError, match="never unpickles.*--overwrite"):
        train_expert(_cfg(run, steps=1024, subprocess=False), resume=True)
    assert not marker.exists()


def test_resume_state_declaring_other_or_huge_tensors_is_refused_before_allocating(expert, tmp_path):
    import shutil
    import struct

    from vtpolicy.experts.resume import ResumeError

    run = tmp_path / "tampered"
    shutil.copytree(expert, run)
    path = policy_io.resolve(run) / "resume" / "ppo.safetensors"
    data = path.read_bytes()
    n = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8:8 + n])
    name = next(k for k in header if k.startswith("policy.") and "weight" in k)
    header[name]["shape"] = [100_000, 100_000]  # 40 GB if anyone believed it
    blob = json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(blob)) + blob + data[8 + n:])
    with pytest.raises(ResumeError, match="ppo.safetensors"):
        _resumed_ppo(run)
    path.write_bytes(struct.pack("<Q", 2**62) + data[8:])  # a header length no file has
    with pytest.raises(ResumeError, match="not a readable safetensors file"):
        _resumed_ppo(run)


def test_resume_before_the_first_checkpoint_starts_clean(tmp_path):
    out = tmp_path / "early"
    cfg = _cfg(out, steps=256, checkpoint_every=10_000, subprocess=False)
    from vtpolicy.experts.train import prepare_run

    prepare_run(cfg, resume=False, overwrite=False)
    (out / "metrics.csv").write_text("step,episodes\n999,1\n")  # rows of a run killed before checkpointing
    train_expert(cfg, resume=True)
    steps = [line.split(",")[0] for line in (out / "metrics.csv").read_text().splitlines()[1:]]
    assert steps == ["256"]


def test_obs_type_needs_a_matching_encoder(tmp_path):
    enc = _tiny_encoder(tmp_path, "V")
    with pytest.raises(ValueError, match="needs a VT encoder"):
        train_expert(_cfg(tmp_path / "x", obs="vt", encoder=str(enc), subprocess=False))
    r = run_cli("vtpolicy", "train-expert", "--task", "lever", "--obs", "vt", "--out", tmp_path / "y")
    assert r.returncode == 2 and "needs --encoder" in r.stderr


def test_runs_differing_only_in_seed_are_one_configuration(expert, tmp_path):
    import shutil

    from vtpolicy.evaluation.policies import ScriptedPolicy, config_key

    src = policy_io.resolve(expert)
    other = tmp_path / "seed1"
    shutil.copytree(src, other)
    cfg = json.loads((other / "policy.json").read_text())
    cfg["training"]["seed"] = 1
    cfg.pop("task_ids")  # written by newer runs only: not part of the configuration
    (other / "policy.json").write_text(json.dumps(cfg))
    assert config_key(vtpolicy.load(other)) == config_key(vtpolicy.load(src))
    cfg["training"]["lr"] = 1e-3
    (other / "policy.json").write_text(json.dumps(cfg))
    assert config_key(vtpolicy.load(other)) != config_key(vtpolicy.load(src))
    assert config_key(ScriptedPolicy()) != config_key(vtpolicy.load(src))


def test_goal_curriculum_raises_the_goal_the_envs_run_and_never_reaches_the_policy(tmp_path):
    """A near lever push (5 % of 0.15 m) succeeds in almost every episode: the scale rises to 55 % and the
    envs run it; the exported policy's env config carries no scale (eval runs the full goal); resume keeps it."""
    out = tmp_path / "curr"
    cfg = _cfg(out, subprocess=False, goal_curriculum=0.05, curriculum_step=0.5, curriculum_window=4)
    train_expert(cfg)
    from vtpolicy.experts.monitor import read_metrics

    m = read_metrics(out / "metrics.csv")
    assert m["goal_scale"][0] == pytest.approx(0.05) and m["goal_scale"][-1] == pytest.approx(0.55)
    assert np.all(np.diff(m["goal_scale"]) >= 0)
    final = policy_io.resolve(out)
    config = json.loads((final / policy_io.POLICY_JSON).read_text())
    assert config["training"]["goal_curriculum"] == {"start": 0.05, "step": 0.5, "promote": 0.5, "window": 4}
    assert not any("goal" in k for k in config["env"])
    state = json.loads((final / "resume" / "state.json").read_text())
    assert state["curriculum"]["scale"] == pytest.approx(0.55)
    with pytest.raises(ValueError, match="start must be a fraction"):
        train_expert(_cfg(tmp_path / "bad", subprocess=False, goal_curriculum=1.5))
    assert not (tmp_path / "bad").exists()  # refused before the run directory is made


def test_goal_curriculum_promotes_on_a_full_window_only():
    from vtpolicy.experts.curriculum import GoalCurriculum

    c = GoalCurriculum(0.3, step=0.4, promote=0.75, window=4)
    for r in (1, 1, 1):
        c.record(r)
    assert not c.update() and c.scale == 0.3  # 3 of a window of 4
    c.record(0)
    assert c.update() and c.scale == pytest.approx(0.7)  # 3/4 reaches 0.75: raised, and the window starts afresh
    for r in (1, 0, 1, 0):
        c.record(r)
    assert not c.update() and c.scale == pytest.approx(0.7)  # 2/4 stays
    c2 = GoalCurriculum(0.9, step=0.4, promote=0.5, window=2)
    c2.record(1), c2.record(1)
    assert c2.update() and c2.scale == 1.0 and c2.done
    c2.record(0)
    assert not c2.update() and c2.state() == {"scale": 1.0, "results": []}
    c3 = GoalCurriculum(0.1)
    c3.load({"scale": 0.7, "results": [1, 0]})
    assert c3.scale == 0.7 and c3.state()["results"] == [1, 0]
    with pytest.raises(ValueError, match="scale 2.0"):
        c3.load({"scale": 2.0})
