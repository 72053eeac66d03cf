"""The PASTA study in one command: pre-training, zero-shot, downstream tasks, then the report.

Runs every step as its own script (a subprocess, so each one is the same command a person would type),
skips the steps already complete, resumes an interrupted pre-training from its checkpoint, and prints
where it stands. `--dry-run` lists the steps, their state and what each needs, without running anything.
`--launcher submitit` hands every step that is not done to submitit as its own job (SLURM on a
cluster, submitit's local executor elsewhere), each submitted once the steps it needs are done, so
independent steps run at the same time.

    python study.py --dry-run
    python study.py                      # demo scale, on the shipped dataset, one step after another
    python study.py --launcher submitit --slurm-partition gpu --scale paper --data-dir data/paper
"""

import glob
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import tyro

from common import DOMAINS

PAPER_OBJECTIVES = ("c-gpt", "c-bert", "c-mtm", "c-smart", "mtm", "smart")


def pretraining_scripts(folder: str) -> dict:
    """{objective: (script file, tokenization)} of every pasta_*.py in `folder` that states `OBJECTIVE, TOKENIZATION, ...` at its
    top (read, not imported): a copied script under a new objective name is a new objective of the study. The paper's six first."""
    import ast

    found = {}
    for path in sorted(glob.glob(os.path.join(folder, "pasta_*.py"))):
        for node in ast.parse(open(path).read()).body:
            names = [getattr(t, "id", None) for t in node.targets[0].elts] if isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Tuple) else []
            if names[:2] == ["OBJECTIVE", "TOKENIZATION"]:
                objective, tokenization = ast.literal_eval(node.value)[:2]
                if objective in found:
                    raise SystemExit(f"error: {os.path.basename(path)} and {found[objective][0]} both pre-train objective {objective!r}")
                found[objective] = (os.path.basename(path), tokenization)
    rank = {o: i for i, o in enumerate(PAPER_OBJECTIVES)}
    return {o: found[o] for o in sorted(found, key=lambda o: (rank.get(o, len(rank)), o))}


PRETRAIN = {objective: name for objective, (name, _) in pretraining_scripts(os.path.dirname(os.path.abspath(__file__))).items()}


@dataclass
class Resources:
    gpus: int = 0
    """GPUs per job (a pre-training with more than one runs under torchrun)"""
    cpus: int = 4
    """CPUs per job"""
    mem_gb: int = 16
    """memory per job, GB"""
    hours: float = 4.0
    """time limit per job, hours"""


@dataclass
class Args:
    scale: str = "demo"
    """demo (CPU-sized budgets), paper (the paper's budgets) or smoke (seconds per step: a test of the pipeline)"""
    domains: str = "hopper"
    """domains of the downstream tasks and single-domain pre-training (paper: all four)"""
    data_dir: str = "data/demo"
    """datasets for every step"""
    runs_dir: str = "study_runs"
    """where every step writes its run folder (each script's --runs-dir); the demo study's small outputs are kept in the repository"""
    report_dir: str = "report"
    """where the report goes"""
    objectives: str = "c-gpt,c-bert,mtm"
    """pre-training objectives to include, comma-separated (the paper's c-gpt, c-bert, c-mtm, c-smart, mtm, smart, or the OBJECTIVE of any other
    pasta_*.py beside study.py), or all (default: the three the study fine-tunes: component level causal and bidirectional, modality level)"""
    tasks: str = "pretrain,zeroshot,bc,td3bc,bc-budget,recipe"
    """parts of the study to include (the report always runs last). bc: C-BERT fully fine-tuned, last-layer and probed, no pre-training,
    every other objective fully fine-tuned, the raw MLP; td3bc: TD3-BC where the scale budgets it; bc-budget: C-BERT full and no pre-training,
    one seed at twice the study's BC steps (is the study's budget flat?); recipe: the fully fine-tuned C-BERT under each fine-tuning recipe at
    equal steps (the choice of the study's recipe). Not by default: budget (one longer C-GPT and C-BERT pre-training each, its kept checkpoints
    evaluated zero-shot), single-domain (C-BERT pre-trained on each downstream domain alone, fully fine-tuned: Table 2), controls (a probe
    on C-BERT's architecture with random weights)"""
    dry_run: bool = False
    """list the steps, whether each is done and what it needs, run nothing"""
    launcher: str = "local"
    """local (one step after another in this process) or submitit (one job per step, dependencies respected)"""

    # submitit launcher
    cluster: str = "auto"
    """submitit's cluster: auto (SLURM where sbatch exists, else local processes), slurm or local"""
    log_dir: str = "study_logs"
    """submitit's job folders and logs, the step records (steps/) and the claims that stop two submissions running one step twice"""
    max_jobs: int = 0
    """jobs running at once; 0: no limit on SLURM, 2 with the local executor"""
    poll_seconds: float = 5.0
    """how often the launcher looks at its jobs"""
    slurm_partition: str | None = None
    """SLURM partition"""
    slurm_extra: tuple[str, ...] = ()
    """more sbatch parameters as KEY=VALUE (e.g. account=myproject qos=high constraint=a100)"""
    pretrain: Resources = field(default_factory=lambda: Resources(gpus=1, cpus=10, mem_gb=64, hours=24.0))
    """resources of a pre-training job"""
    zeroshot: Resources = field(default_factory=lambda: Resources(gpus=1, cpus=4, mem_gb=32, hours=2.0))
    """resources of a zero-shot job"""
    downstream: Resources = field(default_factory=lambda: Resources(gpus=1, cpus=8, mem_gb=32, hours=12.0))
    """resources of a BC or TD3-BC job"""
    report: Resources = field(default_factory=lambda: Resources(gpus=0, cpus=2, mem_gb=8, hours=1.0))
    """resources of the report job"""


STANDARD_RECIPE = ["--lr-schedule", "cosine", "--warmup-fraction", "0.05", "--grad-clip", "1.0", "--weight-decay", "0.01", "--adam-betas", "0.9", "0.95"]
RECIPES = {  # BC fine-tuning recipes compared at equal steps: the paper's constant Adam, then a warm-up + cosine schedule, alone and with more
    "constant": [],
    "cosine": STANDARD_RECIPE,
    "cosine-head-lr": STANDARD_RECIPE + ["--head-lr", "1e-3"],
    "cosine-dropout": STANDARD_RECIPE + ["--dropout", "0.1"],
    "cosine-mask-past-actions": STANDARD_RECIPE + ["--past-actions", "mask"],  # the remedy for the own-action gap: no past action is read
}

BC_RECIPE = RECIPES["cosine"]  # the study's BC recipe for every transformer policy (docs/results.md, "The fine-tuning recipe"); the MLP keeps the paper's
BC_STEPS = 6000  # the demo study's BC steps (batch 64) for a transformer that trains (docs/results.md: C-BERT full hops at 6000, not at 3000); bc-budget checks them against twice as many

BUDGETS = {
    "demo": {"pretrain": ["--epochs", "4"], "zeroshot": ["--num-samples", "64"], "budget": (2500, 500),
             "downstream": {  # per (script, policy): a raw-observation MLP, a probe (frozen features: cheap steps), a transformer that trains
                 "bc mlp": ["--num-steps", "20000", "--batch-size", "256", "--seeds", "20", "--num-eval-envs", "16", "--val-interval", "1000", "--save-model"],
                 "bc probe": ["--num-steps", "20000", "--batch-size", "256", "--seeds", "3", "--num-eval-envs", "16", "--val-interval", "1000",
                              "--val-samples", "512", "--save-model", *BC_RECIPE],
                 "bc trained": ["--num-steps", str(BC_STEPS), "--batch-size", "64", "--seeds", "3", "--num-eval-envs", "16", "--val-interval",
                                str(BC_STEPS // 30), "--val-samples", "512", "--save-model", *BC_RECIPE],
                 "td3bc mlp": ["--num-steps", "20000", "--batch-size", "256", "--seeds", "3", "--num-eval-envs", "8"],
                 "td3bc trained": None},  # None: not run at this scale (a transformer's TD3-BC does not fit the demo's CPU budget)
             "bc-budget": ["--num-steps", str(2 * BC_STEPS), "--batch-size", "64", "--seeds", "1", "--num-eval-envs", "16", "--no-sensor-failure",
                           "--no-dynamics-change", "--val-interval", str(BC_STEPS // 15), "--val-samples", "512", *BC_RECIPE],
             "recipe": (["--num-steps", "1500", "--batch-size", "64", "--seeds", "3", "--num-eval-envs", "8", "--no-sensor-failure", "--no-dynamics-change",
                         "--val-interval", "100", "--val-samples", "512"], RECIPES)},
    "paper": {"pretrain": ["--n-layer", "10", "--n-embd", "256", "--batch-size", "4096", "--epochs", "3"], "zeroshot": ["--num-samples", "2048"],
              "budget": (100000, 10000),
              "downstream": {f"{s} {p}": ["--num-eval-envs", "256", "--seeds", "5", "--batch-size", "1024", "--num-steps", n]
                             for s, n in (("bc", "80000"), ("td3bc", "140000")) for p in ("mlp", "probe", "trained")},
              "bc-budget": ["--num-steps", "160000", "--batch-size", "1024", "--seeds", "1", "--num-eval-envs", "256", "--no-sensor-failure",
                            "--no-dynamics-change", "--val-interval", "2000"],  # twice the paper's BC steps
              "recipe": None},  # None: not run (the paper's BC recipe is given)
    "smoke": {"pretrain": ["--n-layer", "1", "--n-head", "2", "--n-embd", "32", "--batch-size", "8", "--eval-batches", "1", "--epochs", "0.05",
                           "--wandb-mode", "disabled"],
              "zeroshot": ["--num-samples", "8", "--wandb-mode", "disabled"], "budget": (4, 2),
              "downstream": {f"{s} {p}": ["--num-steps", "5", "--batch-size", "8", "--num-eval-envs", "1", "--seeds", "2", "--episode-length", "20",
                                          "--wandb-mode", "disabled"] for s in ("bc", "td3bc") for p in ("mlp", "probe", "trained")},
              "bc-budget": ["--num-steps", "10", "--batch-size", "8", "--seeds", "1", "--num-eval-envs", "1", "--episode-length", "20", "--no-sensor-failure",
                            "--no-dynamics-change", "--val-interval", "2", "--wandb-mode", "disabled"],
              "recipe": (["--num-steps", "6", "--batch-size", "8", "--seeds", "1", "--num-eval-envs", "1", "--episode-length", "20", "--no-sensor-failure",
                          "--no-dynamics-change", "--val-interval", "2", "--wandb-mode", "disabled"], {k: v for k, v in RECIPES.items() if k in ("constant", "cosine")})},
}  # budget: (steps of the longer run, steps between its kept checkpoints)


def script(name: str) -> str:
    """A script of this repository as a command names it: relative when run from the repository, else absolute."""
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), name)
    return os.path.relpath(path) if not os.path.relpath(path).startswith("..") else path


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


def output_state(runs_dir: str, exp_name: str, output: str) -> str:
    """'done' when the latest run of `exp_name` wrote `output` (scores.json, zeroshot.json), else 'todo'."""
    run = find_run(runs_dir, exp_name)
    return "done" if run and os.path.exists(os.path.join(run, output)) else "todo"


def downstream_step(runs_dir: str, exp_name: str, cmd: list):
    """(command, state) of a BC / TD3-BC step: 'partial' (resumed with --resume) when its latest run started and did not finish.
    A run of other --num-steps (made before the study's budget changed) is not the step's: a new run is planned."""
    run = find_run(runs_dir, exp_name)
    if run and os.path.exists(os.path.join(run, "config.json")) and "--num-steps" in cmd:
        steps = json.load(open(os.path.join(run, "config.json"))).get("args", {}).get("num_steps")
        if steps is not None and str(steps) != cmd[cmd.index("--num-steps") + 1]:
            run = None
    if run and os.path.exists(os.path.join(run, "scores.json")):
        return cmd, "done"
    if run and os.path.exists(os.path.join(run, "config.json")):
        return cmd + ["--resume", run], "partial"
    return cmd, "todo"


def seeds_done(cmd: list) -> str:
    """' (2 of 3 seeds done)' for a partial downstream step (the seed<k>.json its run wrote), else ''."""
    if "--seeds" not in cmd or "--resume" not in cmd or not os.path.isdir(run := cmd[cmd.index("--resume") + 1]):
        return ""
    done = glob.glob(os.path.join(run, "seed[0-9]*.json"))
    return f" ({len(done)} of {cmd[cmd.index('--seeds') + 1]} seeds done)"


def pretrain_state(run_dir):
    """'done', 'partial' (a checkpoint to resume) or 'todo'."""
    if run_dir is None or not os.path.exists(os.path.join(run_dir, "checkpoint.pt")):
        return "todo"
    total = json.load(open(os.path.join(run_dir, "config.json")))["total_steps"]
    lines = open(os.path.join(run_dir, "metrics.jsonl")).read().splitlines() if os.path.exists(os.path.join(run_dir, "metrics.jsonl")) else []
    return "done" if lines and json.loads(lines[-1])["step"] >= total else "partial"


class Step(NamedTuple):
    """One step of the study: its `name` (its id: `needs` and the launchers' records refer to it), the command line, its state
    ('done', 'partial', 'todo' or 'always'), the names of the steps it needs done first, and its `stage` (pretrain, zeroshot,
    downstream or report: which resources a job of it gets)."""

    name: str
    command: list
    state: str
    needs: list
    stage: str


def plan(args: Args):
    """Every step of the study, in order (`Step`); commands that need a checkpoint name it by its run folder."""
    b = BUDGETS[args.scale]
    domains = [d for d in args.domains.split(",") if d]
    objectives = list(PRETRAIN) if args.objectives == "all" else [o for o in args.objectives.split(",") if o]
    tasks = set(args.tasks.split(","))
    steps, checkpoints = [], {}
    pretrains = [(obj, "all", f"study-{obj}-multi") for obj in objectives] + [("c-bert", d, f"study-c-bert-{d}") for d in domains
                                                                               if "c-bert" in objectives and "single-domain" in tasks]
    for obj, dom, exp in pretrains:
        run = find_run(args.runs_dir, exp)
        state = pretrain_state(run)
        cmd = [sys.executable, script(PRETRAIN[obj]), "--domains", dom, "--data-dir", args.data_dir, "--exp-name", exp, "--runs-dir", args.runs_dir, *b["pretrain"]]
        if dom != "all" and os.path.exists(os.path.join(args.data_dir, f"{dom}.npz")):
            cmd[cmd.index("--epochs") + 1] = str(matched_epochs(args.data_dir, dom, float(cmd[cmd.index("--epochs") + 1])))
        if state == "partial":
            cmd += ["--resume", os.path.join(run, "checkpoint.pt")]
        if "pretrain" in tasks or state == "done":
            steps.append(Step(f"pretrain {obj} on {dom}", cmd, state, [], "pretrain"))
            checkpoints[(obj, dom)] = os.path.join(run, "checkpoint.pt") if run else f"<{exp} checkpoint>"
    total, every = b["budget"]
    for obj in [o for o in ("c-gpt", "c-bert") if o in objectives and "budget" in tasks]:  # one longer run, its checkpoints kept
        exp = f"study-budget-{obj}"
        run = find_run(args.runs_dir, exp)
        state = pretrain_state(run)
        cmd = [sys.executable, script(PRETRAIN[obj]), "--domains", "all", "--data-dir", args.data_dir, "--exp-name", exp, "--runs-dir", args.runs_dir, *b["pretrain"],
               "--steps", str(total), "--save-interval", str(every), "--keep-checkpoints", "--eval-interval", str(math.gcd(100, every))]  # val CE at each kept step
        steps.append(Step(f"pretrain {obj} budget", cmd + (["--resume", os.path.join(run, "checkpoint.pt")] if state == "partial" else []), state, [], "pretrain"))
        for k in [*range(every, total, every), total]:
            zexp = f"study-budget-zeroshot-{obj}-{k}"
            steps.append(Step(f"zero-shot {obj} budget step {k}", [sys.executable, script("zeroshot_eval.py"), "--checkpoint",
                          os.path.join(run, f"checkpoint_{k}.pt") if run else f"<{exp} checkpoint_{k}>", "--exp-name", zexp, "--runs-dir", args.runs_dir,
                          *b["zeroshot"]],
                              output_state(args.runs_dir, zexp, "zeroshot.json"), [f"pretrain {obj} budget"], "zeroshot"))
    for (obj, dom), ckpt in checkpoints.items():
        exp = f"study-zeroshot-{obj}-{dom}"
        if "zeroshot" in tasks:
            steps.append(Step(f"zero-shot {obj} ({dom})", [sys.executable, script("zeroshot_eval.py"), "--checkpoint", ckpt, "--exp-name", exp, "--runs-dir",
                                                            args.runs_dir, *b["zeroshot"]],
                              output_state(args.runs_dir, exp, "zeroshot.json"), [f"pretrain {obj} on {dom}"], "zeroshot"))
    for d in domains:
        jobs = [("downstream_bc.py", obj, "all", "full", "none") for obj in PRETRAIN]  # Figure 2a, Table 1
        jobs += [("downstream_bc.py", "c-bert", "all", ft, "none") for ft in ("probe", "last-layer")]  # Figure 3a
        jobs += [("downstream_bc.py", "c-bert", d, "full", "none"), ("downstream_bc.py", "c-bert", "all", "full", "scratch"),
                 ("downstream_bc.py", None, None, "full", "mlp")]  # Table 2 (with --tasks single-domain), Figure 3b
        jobs += [("downstream_bc.py", "c-bert", "all", "probe", "random")] if "controls" in tasks else []  # the representation control
        jobs += [("downstream_td3bc.py", obj, "all", "full", "none") for obj in ("c-bert", "mtm")] + [("downstream_td3bc.py", None, None, "full", "mlp")]
        for name, obj, dom, ft, baseline in jobs:
            task = name[len("downstream_"):-3]
            budget = b["downstream"][f"{task} {'mlp' if baseline == 'mlp' else 'probe' if ft == 'probe' else 'trained'}"]  # the random-feature control is a probe
            if task not in tasks or budget is None or (baseline != "mlp" and (obj, dom) not in checkpoints):
                continue
            exp = f"study-{task}-{baseline if baseline != 'none' else obj + '-' + dom + '-' + ft}"
            cmd = [sys.executable, script(name), "--domain", d, "--data-dir", args.data_dir, "--exp-name", exp, "--runs-dir", args.runs_dir, "--finetune", ft,
                   "--baseline", baseline, *budget]
            if baseline != "mlp":
                cmd += ["--checkpoint", checkpoints[(obj, dom)]]
            steps.append(Step(f"{name[:-3]} {d}: {baseline if baseline != 'none' else obj + ' (' + dom + ', ' + ft + ')'}", *downstream_step(args.runs_dir, exp, cmd),
                              [] if baseline == "mlp" else [f"pretrain {obj} on {dom}"], "downstream"))
    for d in domains if ("c-bert", "all") in checkpoints and "bc-budget" in tasks else []:  # twice the BC steps, one seed: is the budget flat?
        for ft, baseline in (("full", "none"), ("full", "scratch")):
            exp = f"study-bc-budget-{'c-bert-' + ft if baseline == 'none' else baseline}"
            cmd = [sys.executable, script("downstream_bc.py"), "--domain", d, "--data-dir", args.data_dir, "--exp-name", exp, "--runs-dir", args.runs_dir,
                   "--finetune", ft, "--baseline", baseline, *b["bc-budget"], "--checkpoint", checkpoints[("c-bert", "all")]]
            steps.append(Step(f"downstream_bc {d} budget: {'c-bert (all, ' + ft + ')' if baseline == 'none' else baseline}", *downstream_step(args.runs_dir, exp, cmd),
                              ["pretrain c-bert on all"], "downstream"))
    for d in domains if ("c-bert", "all") in checkpoints and "recipe" in tasks and b["recipe"] else []:  # the fine-tuning recipes at equal steps
        flags, recipes = b["recipe"]
        for recipe, extra in recipes.items():
            exp = f"study-recipe-{recipe}"
            cmd = [sys.executable, script("downstream_bc.py"), "--domain", d, "--data-dir", args.data_dir, "--exp-name", exp, "--runs-dir", args.runs_dir,
                   "--finetune", "full", *flags, *extra, "--checkpoint", checkpoints[("c-bert", "all")]]
            steps.append(Step(f"downstream_bc {d} recipe: {recipe}", *downstream_step(args.runs_dir, exp, cmd), ["pretrain c-bert on all"], "downstream"))
    steps.append(Step("report", [sys.executable, script("report.py"), "--runs", args.runs_dir, "--out", args.report_dir, "--exp-prefix", "study-"], "always",
                      [step.name for step in steps], "report"))
    return steps


def missing_output(args: Args, name: str):
    """After a step's command succeeded: None if the study now counts the step done, else the one line that says it is not."""
    step = next((s for s in plan(args) if s.name == name), None)
    if step is None or step.state in ("done", "always"):
        return None
    return (f"step {name!r} succeeded but its output is not where the study looks ({args.runs_dir}/); it is not run again: "
            f"check that its command writes there: {' '.join(step.command[1:])}")


def job_command(step: Step, gpus: int) -> list:
    """The command a job of `step` runs with `gpus` GPUs: a pre-training on more than one runs under torchrun (DistributedDataParallel)."""
    if step.stage == "pretrain" and gpus > 1:
        return [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={gpus}", *step.command[1:]]
    return step.command


def run_local(args: Args):
    """The local launcher: one step after another, the plan made again before each, so steps that appear on
    the way (those on a pre-training another process finished meanwhile) run too."""
    t0, ran = time.time(), set()
    while True:
        steps = plan(args)
        todo = [(i, step) for i, step in enumerate(steps, 1) if step.state != "done" and step.name not in ran]
        if not todo:
            break
        i, (name, cmd, _, _, _) = todo[0]
        ran.add(name)
        print(f"\n[{i}/{len(steps)}] {name}  ({(time.time() - t0) / 60:.1f} min into the study)\n$ {' '.join(cmd[1:])}", flush=True)
        if subprocess.run(cmd).returncode != 0:
            raise SystemExit(f"error: step {i} ({name}) failed; fix it and rerun `python study.py` to continue from there")
        if problem := missing_output(args, name):
            raise SystemExit(f"error: {problem}")
    print(f"\nstudy complete in {(time.time() - t0) / 60:.1f} min; report in {args.report_dir}/")


if __name__ == "__main__":
    import study  # submitit pickles the jobs' study.Args by reference to this module, not to the __main__ copy of it

    args = tyro.cli(study.Args)
    if args.scale not in BUDGETS:
        raise SystemExit(f"error: unknown --scale {args.scale!r}; valid: {', '.join(BUDGETS)}")
    if args.launcher not in ("local", "submitit"):
        raise SystemExit(f"error: unknown --launcher {args.launcher!r}; valid: local, submitit")
    if args.cluster not in ("auto", "slurm", "local"):
        raise SystemExit(f"error: unknown --cluster {args.cluster!r}; valid: auto, slurm, local")
    if unknown := [o for o in args.objectives.split(",") if o not in PRETRAIN and args.objectives != "all"]:
        raise SystemExit(f"error: unknown objective {unknown[0]!r}; valid: {', '.join(PRETRAIN)} or all")
    valid = ("pretrain", "zeroshot", "bc", "td3bc", "bc-budget", "recipe", "budget", "single-domain", "controls")
    if unknown := [t for t in args.tasks.split(",") if t not in valid]:
        raise SystemExit(f"error: unknown task {unknown[0]!r}; valid: {', '.join(valid)}")
    if bad := [kv for kv in args.slurm_extra if "=" not in kv]:
        raise SystemExit(f"error: --slurm-extra takes KEY=VALUE, got {bad[0]!r}")
    steps = plan(args)
    done = sum(step.state == "done" for step in steps)
    print(f"{len(steps)} steps, {done} done already")
    for i, step in enumerate(steps, 1):
        name, state, needs = step.name, step.state, step.needs
        cmd = job_command(step, getattr(args, step.stage).gpus if args.launcher == "submitit" else 0)  # what the step's job really runs
        print(f"[{i:>2}/{len(steps)}] {state:<7} {name}{seeds_done(step.command)}" + (f"\n          {' '.join(cmd[1:])}" if args.dry_run and state != "done" else "")
              + (f"\n          needs: {', '.join(needs) if len(needs) <= 3 else f'the {len(needs)} steps above'}" if args.dry_run and needs and state != "done" else ""))
    if args.dry_run:
        sys.exit(0)
    if args.launcher == "submitit":
        import study_submitit

        sys.exit(study_submitit.launch_submitit(args))
    study.run_local(args)
