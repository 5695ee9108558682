"""``vtpolicy lighting``: kinds of policy under the lighting sweep, intervals over runs, paired differences."""

from __future__ import annotations

import pandas as pd
import pytest

from tests.cli import run as run_cli

NOMINAL = {"azimuth": 0.0, "elevation": 60.0, "intensity": 1.0}


def _eval(folder, kind: str, wins) -> None:
    """A `vtpolicy eval --lighting sweep` folder: 2 runs (training seeds 0, 1), 10 episodes per condition;
    ``wins(seed, sweep, value)`` successes."""
    rows = []
    for seed in (0, 1):
        for sweep, value in (("nominal", None), ("intensity", 0.4), ("intensity", 1.6), ("azimuth", 90.0)):
            light = dict(NOMINAL, **({sweep: value} if value is not None else {}))
            for e in range(10):
                rows.append(dict(policy=f"runs/{kind}_s{seed}", config=f"runs/{kind}_s{seed}", task="lever", split="train",
                                 object="lever_a", seed=0, episode=e, reset_seed=1000 + e, success=int(e < wins(seed, sweep, value)),
                                 steps=10, train_seed=seed, sweep=sweep, **light))
    folder.mkdir()
    pd.DataFrame(rows).to_csv(folder / "episodes.csv", index=False)


def test_two_kinds_on_one_figure_with_intervals_and_paired_differences(tmp_path):
    _eval(tmp_path / "vt", "vt", lambda seed, sweep, value: 8 if value != 0.4 else 6 + 2 * seed)  # 0.6, 0.8 at 0.4x
    _eval(tmp_path / "v", "v", lambda seed, sweep, value: 8 if value != 0.4 else 0)  # blind in the dark
    r = run_cli("vtpolicy", "lighting", tmp_path / "vt", tmp_path / "v", "--names", "VT", "V", "--out", tmp_path / "out")
    assert r.returncode == 0, r.stderr
    t = pd.read_csv(tmp_path / "out" / "lighting.csv")
    dark = t[(t["kind"] == "VT") & (t["factor"] == "intensity") & (t["value"] == 0.4)].iloc[0]
    assert (dark.runs, dark.episodes, dark["mean"]) == (2, 20, pytest.approx(0.7))
    assert dark.high - dark["mean"] == pytest.approx(12.7062 * 0.1, rel=1e-4)  # t(0.975, 1) * s / sqrt(2)
    nominal = t[(t["kind"] == "V") & (t["factor"] == "nominal")].iloc[0]
    assert nominal["mean"] == pytest.approx(0.8) and nominal.low == nominal.high == pytest.approx(0.8)
    d = pd.read_csv(tmp_path / "out" / "differences_VT_minus_V.csv")
    dark_d = d[(d["factor"] == "intensity") & (d["value"] == 0.4)].iloc[0]
    assert dark_d["diff"] == pytest.approx(0.7) and dark_d.verdict == "a better" and dark_d.episodes == 20
    same = d[(d["factor"] == "intensity") & (d["value"] == 1.6)].iloc[0]
    assert same["diff"] == 0 and same.verdict == "no difference measured"
    assert "| lever | train | intensity 0.4 × | 0.70 [-0.57, 1.97] | 0.00 [0.00, 0.00] | +0.70" in r.stdout
    assert r.stdout.index("| nominal |") < r.stdout.index("azimuth 90") < r.stdout.index("intensity 0.4")
    assert (tmp_path / "out" / "lighting.png").stat().st_size > 5000


def test_an_evaluation_without_the_sweep_is_one_line(tmp_path):
    (tmp_path / "e").mkdir()
    pd.DataFrame([dict(policy="p", task="lever", split="train", object="a", seed=0, episode=0, reset_seed=1,
                       success=1, sweep="nominal", **NOMINAL)]).to_csv(tmp_path / "e" / "episodes.csv", index=False)
    r = run_cli("vtpolicy", "lighting", tmp_path / "e", "--out", tmp_path / "out")
    assert r.returncode == 2 and "no swept episodes" in r.stderr and str(tmp_path / "e") in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "out").exists()
    r = run_cli("vtpolicy", "lighting", tmp_path / "e", tmp_path / "nothing", "--names", "a", "a", "--out", tmp_path / "out")
    assert r.returncode == 2 and "--names" in r.stderr
