"""The PASTA study in one command: pre-training, zero-shot, downstream tasks, then the report.

Runs every step as its own script (a subprocess, so each one is the same command a person would type),
skips the steps already complete, resumes an interrupted pre-training from its checkpoint, and prints
where it stands. `--dry-run` lists the steps and their state without running anything.

    python study.py --dry-run
    python study.py                      # demo scale, on the shipped dataset
    python study.py --scale paper --data-dir data/paper
"""

import glob
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np
import tyro

from common import DOMAINS

PRETRAIN = {"c-gpt": "pasta_cgpt.py", "c-bert": "pasta_cbert.py", "c-mtm": "pasta_cmtm.py", "c-smart": "pasta_csmart.py",
            "mtm": "pasta_mtm.py", "smart": "pasta_smart.py"}


@dataclass
class Args:
    scale: str = "demo"
    """demo (CPU-sized budgets) or paper (the paper's budgets)"""
    domains: str = "hopper"
    """domains of the downstream tasks and single-domain pre-training (paper: all four)"""
    data_dir: str = "data/demo"
    """datasets for every step"""
    runs_dir: str = "runs"
    """where the scripts write their runs (each script writes runs/ in the working directory)"""
    report_dir: str = "report"
    """where the report goes"""
    dry_run: bool = False
    """list the steps and whether each is done, run nothing"""


BUDGETS = {
    "demo": {"pretrain": ["--epochs", "2"], "downstream": ["--num-steps", "200", "--batch-size", "64", "--num-eval-envs", "1", "--seeds", "2"],
             "zeroshot": ["--num-samples", "64"]},
    "paper": {"pretrain": ["--n-layer", "10", "--n-embd", "256", "--batch-size", "4096", "--epochs", "3"],
              "downstream": ["--num-eval-envs", "256", "--seeds", "5", "--batch-size", "1024"], "zeroshot": ["--num-samples", "2048"]},
}
PAPER_STEPS = {"downstream_bc.py": ["--num-steps", "80000"], "downstream_td3bc.py": ["--num-steps", "140000"]}


def matched_epochs(data_dir: str, domain: str, epochs: float) -> float:
    """Epochs of one domain's data that give as many optimizer steps as `epochs` of all four domains:
    single-domain pre-training gets the multi-domain model's compute, so Table 2 compares data, not budget."""
    def tokens(d):
        with np.load(os.path.join(data_dir, f"{d}.npz")) as f:
            return json.loads(str(f["metadata"]))["num_transitions"] * DOMAINS[d].step_len
    return round(epochs * sum(tokens(d) for d in DOMAINS) / tokens(domain), 2)


def find_run(runs_dir: str, exp_name: str):
    found = sorted(glob.glob(os.path.join(runs_dir, f"*__{exp_name}__*")))
    return found[-1] if found else None


def pretrain_state(run_dir):
    """'done', 'partial' (a checkpoint to resume) or 'todo'."""
    if run_dir is None or not os.path.exists(os.path.join(run_dir, "checkpoint.pt")):
        return "todo"
    total = json.load(open(os.path.join(run_dir, "config.json")))["total_steps"]
    lines = open(os.path.join(run_dir, "metrics.jsonl")).read().splitlines() if os.path.exists(os.path.join(run_dir, "metrics.jsonl")) else []
    return "done" if lines and json.loads(lines[-1])["step"] >= total else "partial"


def plan(args: Args):
    """Every step as (name, command, state); commands that need a checkpoint name it by its run folder."""
    b = BUDGETS[args.scale]
    domains = [d for d in args.domains.split(",") if d]
    steps, checkpoints = [], {}
    pretrains = [(obj, "all", f"study-{obj}-multi") for obj in PRETRAIN] + [("c-bert", d, f"study-c-bert-{d}") for d in domains]
    for obj, dom, exp in pretrains:
        run = find_run(args.runs_dir, exp)
        state = pretrain_state(run)
        cmd = [sys.executable, PRETRAIN[obj], "--domains", dom, "--data-dir", args.data_dir, "--exp-name", exp, *b["pretrain"]]
        if dom != "all" and os.path.exists(os.path.join(args.data_dir, f"{dom}.npz")):
            cmd[cmd.index("--epochs") + 1] = str(matched_epochs(args.data_dir, dom, float(cmd[cmd.index("--epochs") + 1])))
        if state == "partial":
            cmd += ["--resume", os.path.join(run, "checkpoint.pt")]
        steps.append((f"pretrain {obj} on {dom}", cmd, state))
        checkpoints[(obj, dom)] = os.path.join(run, "checkpoint.pt") if run else f"<{exp} checkpoint>"
    for (obj, dom), ckpt in checkpoints.items():
        exp = f"study-zeroshot-{obj}-{dom}"
        steps.append((f"zero-shot {obj} ({dom})", [sys.executable, "zeroshot_eval.py", "--checkpoint", ckpt, "--exp-name", exp, *b["zeroshot"]],
                      "done" if find_run(args.runs_dir, exp) and os.path.exists(os.path.join(find_run(args.runs_dir, exp), "zeroshot.json")) else "todo"))
    for d in domains:
        jobs = [("downstream_bc.py", obj, "all", "full", "none") for obj in PRETRAIN]  # Figure 2a, Table 1
        jobs += [("downstream_bc.py", "c-bert", "all", ft, "none") for ft in ("probe", "last-layer")]  # Figure 3a
        jobs += [("downstream_bc.py", "c-bert", d, "full", "none"), ("downstream_bc.py", "c-bert", "all", "full", "scratch"),
                 ("downstream_bc.py", None, None, "full", "mlp")]  # Table 2, Figure 3b
        jobs += [("downstream_td3bc.py", obj, "all", "full", "none") for obj in ("c-bert", "mtm")] + [("downstream_td3bc.py", None, None, "full", "mlp")]
        for script, obj, dom, ft, baseline in jobs:
            exp = f"study-{script[len('downstream_'):-3]}-{baseline if baseline != 'none' else obj + '-' + dom + '-' + ft}"
            cmd = [sys.executable, script, "--domain", d, "--data-dir", args.data_dir, "--exp-name", exp, "--finetune", ft, "--baseline", baseline,
                   *b["downstream"], *(PAPER_STEPS[script] if args.scale == "paper" else [])]
            if baseline != "mlp":
                cmd += ["--checkpoint", checkpoints[(obj, dom)]]
            run = find_run(args.runs_dir, exp)
            steps.append((f"{script[:-3]} {d}: {baseline if baseline != 'none' else obj + ' (' + dom + ', ' + ft + ')'}", cmd,
                          "done" if run and os.path.exists(os.path.join(run, "scores.json")) else "todo"))
    steps.append(("report", [sys.executable, "report.py", "--runs", args.runs_dir, "--out", args.report_dir, "--exp-prefix", "study-"], "always"))
    return steps


if __name__ == "__main__":
    args = tyro.cli(Args)
    if args.scale not in BUDGETS:
        raise SystemExit(f"error: unknown --scale {args.scale!r}; valid: demo, paper")
    steps = plan(args)
    done = sum(s == "done" for _, _, s in steps)
    print(f"{len(steps)} steps, {done} done already")
    for i, (name, cmd, state) in enumerate(steps, 1):
        print(f"[{i:>2}/{len(steps)}] {state:<7} {name}" + (f"\n          {' '.join(cmd[1:])}" if args.dry_run and state != "done" else ""))
    if args.dry_run:
        sys.exit(0)
    t0 = time.time()
    for i in range(len(steps)):
        name, cmd, state = plan(args)[i]  # re-planned: checkpoint paths exist once their pre-training ran
        if state == "done":
            continue
        print(f"\n[{i + 1}/{len(steps)}] {name}  ({(time.time() - t0) / 60:.1f} min into the study)\n$ {' '.join(cmd[1:])}", flush=True)
        if subprocess.run(cmd).returncode != 0:
            raise SystemExit(f"error: step {i + 1} ({name}) failed; fix it and rerun `python study.py` to continue from there")
    print(f"\nstudy complete in {(time.time() - t0) / 60:.1f} min; report in {args.report_dir}/")
