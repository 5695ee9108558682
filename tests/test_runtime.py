"""vtpolicy.Runtime and vtpolicy replay: raw sensor messages through the training-time preprocessing give
the actions the policy chose on the env's own observations (parity), holds on stale inputs."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from tests.cli import run  # noqa: E402
from tests.test_experts import _tiny_encoder  # noqa: E402
from vtdata.layout import load_layout  # noqa: E402
from vtdata.recording import RecordingWriter  # noqa: E402
from vtdata.tasks import task_names  # noqa: E402
from vtpolicy import policy as policy_io  # noqa: E402
from vtpolicy.nets import MLP  # noqa: E402

STEPS, T0, PERIOD = 10, 1_700_000_000 * 10**9, 50_000_000


def _policy(root, obs_type: str, encoder) -> policy_io.Policy:
    """A vt/v/t policy with fixed random weights on a tiny random encoder: a deterministic function."""
    from vtmae.checkpoint import open_encoder

    ref = open_encoder(encoder)
    dim = ref.embed_dim + 48
    torch.manual_seed(3)
    net = MLP(dim, [16], 20, "tanh")
    with torch.no_grad():
        net.head.weight.mul_(4.0)
    config = {"format": "vtpolicy-policy", "schema_version": 1, "kind": "expert",
              "obs": {"type": obs_type, "image_size": 32 if obs_type != "t" else 0, "features": ["h_ipl", "proprio"],
                      "dim": dim, "encoder": ref.as_dict()},
              "net": {"in_dim": dim, "hidden": [16], "out_dim": 20, "activation": "tanh"},
              "normalization": {"obs": True, "clip": 10.0, "epsilon": 1e-8},
              "action": {"mode": "absolute", "low": -1.0, "high": 1.0},
              "tasks": ["lever"], "task_ids": [task_names().index("lever")], "task_input": "none"}
    rng = np.random.default_rng(1)
    path = policy_io.save_policy(root / f"pol_{obs_type}", config, net, rng.normal(0, 0.1, dim), np.ones(dim), {"test": True})
    return policy_io.load(path)


def _episode(pol, path):
    """A lever episode of ``pol`` on the env's observations, recorded as the robot would publish it: raw
    RGB frames, tactile volts (the force through the glove law), joint states; returns its actions."""
    from vtpolicy.envs import make

    env = make("lever", image_size=32, episode_steps=STEPS)
    law = load_layout("glove20").calibration
    obs, _ = env.reset(seed=4)
    actions, seen = [], []
    with RecordingWriter(path, "mcap") as rec:
        rec.session_info({"task": "lever", "kind": "sim", "tactile_threshold_n": float(env._threshold)})
        for k in range(STEPS):
            t = T0 + k * PERIOD
            rec.raw_image(t, obs["image"].tobytes(), 32, 32, "rgb8")
            rec.tactile(t, law.volts(obs["tactile_force"]).astype(np.float32))
            n = len(env.joint_names)
            rec.joints(t, env.joint_names, obs["proprio"][:n], obs["proprio"][n:])
            a = pol.act(obs)
            actions.append(a)
            seen.append({k: np.copy(obs[k]) for k in ("image", "tactile", "proprio")})
            obs, *_ = env.step(a)
    env.close()
    return np.stack(actions), seen


@pytest.mark.parametrize("obs_type", ["vt", "t"])
def test_replay_gives_the_actions_the_policy_chose_in_the_env(tmp_path, obs_type):
    from vtpolicy.replay import replay

    enc = _tiny_encoder(tmp_path, {"vt": "VT", "t": "T"}[obs_type])
    pol = _policy(tmp_path, obs_type, enc)
    want, seen = _episode(pol, tmp_path / "ep.mcap")
    got = replay(pol, tmp_path / "ep.mcap", keep_observations=True)
    assert len(got.commands) == STEPS and not any(c.held for c in got.commands)
    for k, (live, rt) in enumerate(zip(seen, got.observations)):  # stage by stage: which one parts, if any
        assert np.array_equal(rt["proprio"], live["proprio"]), f"step {k}: joints (order, positions, velocities)"
        assert np.array_equal(rt["tactile"], live["tactile"]), f"step {k}: touch (binarisation, window)"
        if obs_type == "vt":
            assert np.array_equal(rt["image"], live["image"]), f"step {k}: picture (decode, crop, resize, colour)"
    np.testing.assert_allclose(np.stack([c.targets for c in got.commands]), want, atol=1e-5,
                               err_msg="the policy on equal inputs (encoder, normalisation, network)")
    # the command: a summary, and the targets beside the inputs
    r = run("vtpolicy", "replay", "--policy", pol.path, "--recording", tmp_path / "ep.mcap", "--out", tmp_path / "out.mcap")
    assert r.returncode == 0, r.stderr
    assert f"{STEPS} frames at 20.0 Hz; {STEPS} steps" in r.stdout and "0 held" in r.stdout
    from mcap.reader import make_reader

    with open(tmp_path / "out.mcap", "rb") as fh:
        topics = {c.topic for c in make_reader(fh).get_summary().channels.values()}
    assert "/policy/joint_targets" in topics and "/glove/tactile" in topics


def test_the_joint_schema_is_the_sim_hands_order_and_the_shadow_names(tmp_path):
    from vtdata.synth.motion import JOINT_NAMES
    from vtpolicy.envs import make
    from vtpolicy.runtime import hand_joints

    env = make("lever", image_size=0)
    assert [j["sim"] for j in hand_joints()] == list(env.joint_names)
    env.close()
    assert [j["shadow"] for j in hand_joints()] == list(JOINT_NAMES)  # the synthetic glove names them so


def test_replay_of_a_synthetic_glove_recording(tmp_path):
    """A recording that was never a simulation: a 64x48 JPEG camera, glove volts at 200 Hz, joints by the
    Shadow Hand's names at their own rate: every frame after the first inputs gives a step."""
    enc = _tiny_encoder(tmp_path)
    pol = _policy(tmp_path, "vt", enc)
    run("vtdata", "synth", "--sessions", 1, "--seconds", 1, "--size", "64x48", "--seed", 2, "--task", "lever",
        "--out", tmp_path / "rec", check=True)
    rec = next((tmp_path / "rec").glob("*.mcap"))
    r = run("vtpolicy", "replay", "--policy", pol.path, "--recording", rec)
    assert r.returncode == 0, r.stderr
    frames, steps = (int(x) for x in __import__("re").search(r"(\d+) frames at .*?; (\d+) steps", r.stdout).groups())
    assert frames >= 25 and steps >= frames - 3, r.stdout  # a hold only before the first touch and joint messages


def test_stale_or_missing_inputs_hold(tmp_path):
    from vtpolicy.runtime import Runtime

    enc = _tiny_encoder(tmp_path)
    pol = _policy(tmp_path, "vt", enc)
    names = [f"j{i}" for i in range(24)]
    rt = Runtime(pol, "lever", names, tolerance_s=0.1)
    c = rt.step(T0)
    assert c.held and c.targets is None and c.why == "no joints message yet"
    rt.joints(T0, names[::-1], np.zeros(24), np.zeros(24))  # another order: reordered by name
    import cv2

    jpg = cv2.imencode(".jpg", np.full((48, 64, 3), 128, np.uint8))[1].tobytes()
    rt.image(T0, jpg, "bgr8; jpeg compressed bgr8")  # a CompressedImage's format, 64x48: fitted to 32 px as ingest does
    rt.tactile(T0, np.full(20, 0.05, np.float32))
    c = rt.step(T0 + 10_000_000)
    assert not c.held and c.targets.shape == (20,) and np.abs(c.targets).max() <= 1
    c2 = rt.step(T0 + 300_000_000)  # everything 0.3 s old
    assert c2.held and "old (tolerance 100 ms)" in c2.why and np.array_equal(c2.targets, c.targets)
    # touch as the env sees it: a pad's force above the env's threshold, from the glove law's volts
    law = load_layout("glove20").calibration
    sim = Runtime(pol, "lever", names, tactile_threshold_n=0.01)
    force = np.linspace(0.0, 0.03, 20).astype(np.float32)
    assert np.array_equal(sim.binarize(law.volts(force)[None].astype(np.float32))[0], force > 0.01)
    with pytest.raises(ValueError, match="no 'j0'"):
        rt.joints(T0, names[1:], np.zeros(23))
    with pytest.raises(ValueError, match="19 values; layout glove20 has 20"):
        rt.tactile(T0, np.zeros(19))
    with pytest.raises(ValueError, match="expert of lever, not of faucet"):
        Runtime(pol, "faucet", names)
