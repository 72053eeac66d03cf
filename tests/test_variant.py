"""A new variant is one copied file: a copy of pasta_cgpt.py under another objective name runs downstream exactly as the original."""

import glob
import json
import os
import runpy
import shutil
import sys

import pytest
import torch

import common
from conftest import ROOT, run_script

TINY = (
    "--n-layer 1 --n-head 2 --n-embd 32 --batch-size 16 --eval-interval 5 --eval-batches 2 --epochs 0.3 --wandb-mode disabled"
).split()
BC = (
    "--domain hopper --num-steps 6 --batch-size 8 --seeds 1 --num-eval-envs 2 --episode-length 20 --val-interval 3 "
    "--wandb-mode disabled"
).split()  # the evaluation batch of every downstream test (conftest.FAST): compiled once a session


@pytest.mark.slow
def test_a_copied_cgpt_under_a_new_name_runs_causally_downstream(synthetic_data, tmp_path):
    source = open(os.path.join(ROOT, "pasta_cgpt.py")).read()
    assert source.count('OBJECTIVE, TOKENIZATION, ATTENTION = "c-gpt",') == 1
    (tmp_path / "pasta_mygpt.py").write_text(
        source.replace('OBJECTIVE, TOKENIZATION, ATTENTION = "c-gpt",', 'OBJECTIVE, TOKENIZATION, ATTENTION = "my-gpt",')
    )
    out = {}
    for name, script in (("c-gpt", os.path.join(ROOT, "pasta_cgpt.py")), ("my-gpt", str(tmp_path / "pasta_mygpt.py"))):
        folder = tmp_path / name
        folder.mkdir()
        env = {"PYTHONPATH": ROOT}
        proc = run_script(
            script,
            "--domains",
            "hopper,ant",
            "--data-dir",
            str(synthetic_data),
            *TINY,
            "--exp-name",
            "pre",
            cwd=folder,
            env=env,
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
        (ckpt,) = folder.glob("runs/*__pre__*/checkpoint.pt")
        for argv in (
            [
                "zeroshot_eval.py",
                "--checkpoint",
                str(ckpt),
                "--num-samples",
                "12",
                "--bootstrap-reps",
                "50",
                "--wandb-mode",
                "disabled",
            ],
            ["downstream_bc.py", "--checkpoint", str(ckpt), "--data-dir", str(synthetic_data), "--finetune", "full", *BC],
        ):
            proc = run_script(*argv, cwd=folder, env=env)
            assert proc.returncode == 0, proc.stderr[-3000:]
            assert "notice" not in proc.stderr  # the checkpoint says its attention: nothing is guessed
        (z,) = folder.glob("runs/*zeroshot_eval*/zeroshot.json")
        (bc,) = folder.glob("runs/*downstream_bc*/scores.json")
        z, bc = json.load(open(z)), json.load(open(bc))
        assert z["objective"] == bc["objective"] == name
        out[name] = (z["results"], bc["held_out_curves"], bc["held_out_mse_own_actions"], [s["score"] for s in bc["scores"]])
    assert out["my-gpt"] == out["c-gpt"]  # the same numbers: the copy is run causally, as it was pre-trained
    # the report takes its objectives from the runs: the copy has its row in the zero-shot table and its bar in Figure 2b
    proc = run_script("report.py", "--runs", str(tmp_path), "--out", str(tmp_path / "report"), "--reps", "100", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    md = (tmp_path / "report" / "tables.md").read_text()
    zeroshot = md.split("## Figure 2b")[1].split("## ")[0]
    assert "| c-gpt |" in zeroshot and "| my-gpt |" in zeroshot and zeroshot.index("| c-gpt |") < zeroshot.index("| my-gpt |")
    assert (tmp_path / "report" / "fig2b_zeroshot.png").exists()


@pytest.mark.slow
def test_the_study_plans_a_copied_script(tmp_path):
    # a copy of the scripts, so that the copy below is never seen by a study another test runs in ROOT
    repo = tmp_path / "repo"
    repo.mkdir()
    for name in os.listdir(ROOT):
        if name.endswith(".py"):
            shutil.copy(os.path.join(ROOT, name), repo / name)
    source = (repo / "pasta_cgpt.py").read_text()
    (repo / "pasta_zz_test_variant.py").write_text(
        source.replace('OBJECTIVE, TOKENIZATION, ATTENTION = "c-gpt",', 'OBJECTIVE, TOKENIZATION, ATTENTION = "zz-gpt",')
    )
    proc = run_script(
        repo / "study.py", "--dry-run", "--objectives", "zz-gpt", "--runs-dir", str(tmp_path / "runs"), cwd=tmp_path
    )  # beside study.py
    assert proc.returncode == 0, proc.stderr[-3000:]
    for step in ("pretrain zz-gpt on all", "zero-shot zz-gpt (all)", "downstream_bc hopper: zz-gpt (all, full)"):
        assert step in proc.stdout, proc.stdout
    assert "pasta_zz_test_variant.py --domains all" in proc.stdout
    # two scripts, one objective: a clear error
    shutil.copy(repo / "pasta_zz_test_variant.py", repo / "pasta_zz_test_variant2.py")
    proc = run_script(repo / "study.py", "--dry-run", "--objectives", "zz-gpt", cwd=tmp_path)
    assert proc.returncode != 0 and "both pre-train objective 'zz-gpt'" in proc.stderr


def test_the_pretraining_scripts_differ_only_above_their_training_section():
    """Below `# --- training` the six scripts are one text: TOKENIZATION picks the model and ATTENTION the attention, so a copy
    that changes a constant changes what the shared code does."""
    scripts = sorted(glob.glob(os.path.join(ROOT, "pasta_*.py")))
    assert len(scripts) >= 6
    sections = {os.path.basename(p): open(p).read().split("# " + "-" * 94 + " training", 1) for p in scripts}
    assert all(len(parts) == 2 for parts in sections.values()), [name for name, parts in sections.items() if len(parts) != 2]
    reference = sections["pasta_cbert.py"][1]
    assert [name for name, parts in sections.items() if parts[1] != reference] == []


@pytest.mark.parametrize("attention", ["causal", "bidirectional"])
def test_a_copy_with_another_attention_trains_with_it(attention, synthetic_data, tmp_path, monkeypatch):
    """pasta_cbert.py copied with ATTENTION changed: every forward pass of its training and validation runs that attention."""
    source = open(os.path.join(ROOT, "pasta_cbert.py")).read()
    line = 'OBJECTIVE, TOKENIZATION, ATTENTION = "c-bert", "component", "bidirectional"'
    assert source.count(line) == 1
    copy = tmp_path / "pasta_mybert.py"
    copy.write_text(source.replace(line, line.replace('"bidirectional"', f'"{attention}"')))
    seen = []
    forward = common.SelfAttention.forward

    def spy(self, x, attn_mask, causal, rope, query=None):
        seen.append(causal)
        return forward(self, x, attn_mask, causal, rope, query)

    monkeypatch.setattr(common.SelfAttention, "forward", spy)
    argv = "--domains hopper --n-layer 1 --n-head 2 --n-embd 32 --batch-size 8 --steps 3 --eval-interval 2 --eval-batches 1 --wandb-mode disabled"
    monkeypatch.setattr(
        sys, "argv", [str(copy), *argv.split(), "--data-dir", str(synthetic_data), "--runs-dir", str(tmp_path)]
    )
    runpy.run_path(str(copy), run_name="__main__")
    assert len(seen) > 3 and set(seen) == {attention == "causal"}
    (ckpt,) = tmp_path.glob("hopper__pasta_mybert__*/checkpoint.pt")
    assert torch.load(ckpt, weights_only=False)["attention"] == attention
