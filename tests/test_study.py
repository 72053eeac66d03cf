"""study.py: the dry run lists every step, marks what is complete, and resumes a partial pre-training."""

import json

import study
from conftest import run_script


def fake_pretrain(runs, exp, step, total):
    d = runs / f"all__{exp}__1__123"
    d.mkdir(parents=True)
    (d / "checkpoint.pt").write_bytes(b"x")
    json.dump({"total_steps": total}, open(d / "config.json", "w"))
    (d / "metrics.jsonl").write_text(json.dumps({"step": step}) + "\n")
    return d


def test_dry_run_lists_and_skips(tmp_path):
    runs = tmp_path / "runs"
    args = study.Args(runs_dir=str(runs), domains="hopper")
    steps = study.plan(args)
    names = [n for n, _, _ in steps]
    # 6 multi-domain objectives + 1 single-domain C-BERT, a zero-shot for each, 14 downstream runs, the report
    assert len(steps) == 7 + 7 + 14 + 1 and names[-1] == "report"
    assert all(s == "todo" for _, _, s in steps[:-1])
    done = fake_pretrain(runs, "study-c-bert-multi", 10, 10)
    partial = fake_pretrain(runs, "study-c-gpt-multi", 4, 10)
    bc = runs / "hopper__study-bc-c-bert-all-full__c-bert-full__1__124"
    bc.mkdir()
    (bc / "scores.json").write_text("{}")
    steps = {n: (c, s) for n, c, s in study.plan(args)}
    assert steps["pretrain c-bert on all"][1] == "done"
    cmd, state = steps["pretrain c-gpt on all"]
    assert state == "partial" and cmd[-2:] == ["--resume", str(partial / "checkpoint.pt")]
    assert steps["downstream_bc hopper: c-bert (all, full)"][1] == "done"
    assert str(done / "checkpoint.pt") in steps["downstream_bc hopper: c-bert (all, probe)"][0]
    assert steps["downstream_bc hopper: mlp"][1] == "todo" and "--checkpoint" not in steps["downstream_bc hopper: mlp"][0]
    proc = run_script("study.py", "--runs-dir", str(runs), "--domains", "hopper", "--dry-run", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "29 steps, 2 done already" in proc.stdout and "partial pretrain c-gpt on all" in proc.stdout


def test_single_domain_pretraining_gets_the_multi_domain_steps(synthetic_data, tmp_path):
    import numpy as np

    import common

    tokens = {}
    for d in common.DOMAINS:
        with np.load(synthetic_data / f"{d}.npz") as f:
            tokens[d] = f["observations"].size + f["actions"].size  # one token per component
    expected = 2.0 * sum(tokens.values()) / tokens["hopper"]
    assert abs(study.matched_epochs(str(synthetic_data), "hopper", 2.0) - expected) < 0.01
    steps = {n: c for n, c, _ in study.plan(study.Args(runs_dir=str(tmp_path / "runs"), data_dir=str(synthetic_data), domains="hopper"))}
    single, multi = steps["pretrain c-bert on hopper"], steps["pretrain c-bert on all"]
    assert multi[multi.index("--epochs") + 1] == "2" and float(single[single.index("--epochs") + 1]) == study.matched_epochs(str(synthetic_data), "hopper", 2.0)
