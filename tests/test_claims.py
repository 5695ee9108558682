"""python -m vtmae.claims: a study folder's claims, each with its paired-seed interval and verdict."""

from __future__ import annotations

import json

from vtmae.claims import main, study_claims


def _study(root, vt_acc, t_acc, vt_probe, v_probe):
    header = "split,step,tactile_acc,train_prior_majority_acc\n"
    for s, (a, b, p, q) in enumerate(zip(vt_acc, t_acc, vt_probe, v_probe)):
        for mod, acc in (("VT", a), ("T", b), ("V", None)):
            run = root / f"run_{mod}_s{s}"
            run.mkdir(parents=True)
            rows = "train,1500,,\n" + (f"val,1500,{acc},0.80\n" if acc is not None else "val,1500,,\n")
            (run / "metrics.csv").write_text(header + "val,0,0.2,0.80\n" + rows)
            (run / "summary.json").write_text("{}")
        for name, auc in ((f"vt_drop_s{s}", p), (f"v_s{s}", q)):
            (root / "probe" / name).mkdir(parents=True)
            (root / "probe" / name / "probe.json").write_text(json.dumps({"contact": {"mean_auroc": auc}}))


def test_verdicts_follow_the_interval(tmp_path, capsys):
    _study(tmp_path, vt_acc=[0.85, 0.86, 0.84], t_acc=[0.79, 0.81, 0.80], vt_probe=[0.60, 0.58, 0.61],
           v_probe=[0.70, 0.70, 0.70])
    r = study_claims(tmp_path)
    verdicts = {c["claim"].split(":")[0].split(" ")[0]: c["verdict"] for c in r["claims"]}
    assert r["seeds"] == [0, 1, 2]
    assert verdicts["VT"] == "holds"  # +0.04 to +0.06 over the majority at every seed
    assert verdicts["T"] == "does not hold (not established: the interval spans 0)"  # -0.01, +0.01, 0.00
    assert r["claims"][2]["verdict"] == "does not hold (the opposite: the interval is below 0)"  # VT below V, every seed
    assert any("attention_lift.json" in n for n in r["notes"]) and any("headroom" in n for n in r["notes"])
    (tmp_path / "run_T_s2" / "summary.json").unlink()  # a run still going: its last val row is not its result
    assert [r["seed"] for r in study_claims(tmp_path)["claims"][1]["per_seed"]] == [0, 1]
    assert main([str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "| VT: masked tactile beyond the per-sensor majority | +0.050 |" in out and (tmp_path / "claims.md").is_file()


def test_a_folder_without_runs_is_one_line(tmp_path, capsys):
    assert main([str(tmp_path)]) == 2
    assert "no run_VT_sS folders" in capsys.readouterr().err
