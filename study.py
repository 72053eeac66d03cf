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

import functools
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
            names = (
                [getattr(t, "id", None) for t in node.targets[0].elts]
                if isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Tuple)
                else []
            )
            if names[:2] == ["OBJECTIVE", "TOKENIZATION"]:
                objective, tokenization = ast.literal_eval(node.value)[:2]
                if objective in found:
                    raise SystemExit(
                        f"error: {os.path.basename(path)} and {found[objective][0]} both pre-train objective {objective!r}"
                    )
                found[objective] = (os.path.basename(path), tokenization)
    rank = {o: i for i, o in enumerate(PAPER_OBJECTIVES)}
    return {o: found[o] for o in sorted(found, key=lambda o: (rank.get(o, len(rank)), o))}


SCRIPTS = pretraining_scripts(os.path.dirname(os.path.abspath(__file__)))  # read once, when the study starts
PRETRAIN = {objective: name for objective, (name, _) in SCRIPTS.items()}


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
    domains: str = "all"
    """domains of the downstream tasks and single-domain pre-training, comma-separated, or all (the paper's four)"""
    detail_domains: str = "hopper"
    """domains that get the pre-training budget curve's fine-tuning (the first), no pre-training's budget check and the sensor protocols
    of every saved policy (elsewhere: SENSOR_ELSEWHERE's); the first also runs the transformers' first TD3-BC (TD3BC_MARGIN). Every
    domain gets every downstream policy: the objectives, C-BERT's three fine-tuning modes, single-domain, no pre-training, the MLP"""
    data_dir: str = "data/demo"
    """datasets for every step"""
    runs_dir: str | None = None
    """where every step writes its run folder (each script's --runs-dir); default: study_runs (demo scale: its small outputs are kept in the
    repository), study_runs_<scale> for the other scales, so that scales never share a run"""
    report_dir: str | None = None
    """where the report goes; default: report (demo scale), report_<scale> for the other scales"""
    objectives: str = "c-gpt,c-bert,c-mtm,c-smart,mtm,smart"
    """pre-training objectives to include, comma-separated (the paper's six, the default, or the OBJECTIVE of any other pasta_*.py beside
    study.py), or all (every pasta_*.py beside study.py)"""
    tasks: str = "pretrain,pretrain-budget,zeroshot,mlp-tuning,bc,td3bc,bc-budget,sensor-protocol,single-domain,copycat"
    """parts of the study to include (the report always runs last). pretrain-budget: the pre-training budget curve, C-BERT pre-trained at each of
    the scale's `curve` epochs (the last only if the two before it are not flat), each evaluated zero-shot and fully fine-tuned (BC, seed 1);
    mlp-tuning: the raw MLP at 2 and 3 hidden layers of 256, 5 seeds, the standard task (its depth per domain: `MLP_LAYERS`);
    bc: C-BERT fully fine-tuned, last-layer and probed, no pre-training, every other objective fully fine-tuned, the raw MLP (at its own budget
    and at the transformers'); td3bc: TD3-BC where the scale budgets it; bc-budget: C-BERT full and no pre-training, one seed at twice the
    study's BC steps (is the study's budget flat?); sensor-protocol: the saved BC policies (C-BERT's, MTM's and the MLP's on every domain,
    every policy of the detail domains) evaluated with the failed sensor reading the dataset mean, and MASK at the component level
    (`--load-model`; 'blocked' where the policies are not in the checkout); single-domain: C-BERT pre-trained on each downstream domain
    alone at the multi-domain run's steps, fully fine-tuned (Table 2); copycat: C-BERT's saved policies driven with the raw MLP's or the
    dataset's mean action as their past actions (`--window-actions`, the standard task), then C-BERT and MTM fine-tuned with their past
    actions masked and C-BERT with them dropped out (COPYCAT_FIRST, COPYCAT_GAP). Not by default: recipe (the fully fine-tuned C-BERT
    under each fine-tuning recipe at equal steps: how the study's recipe was chosen, docs/results-history.md), budget (one longer C-GPT
    and C-BERT pre-training each, its kept checkpoints evaluated zero-shot)"""
    dry_run: bool = False
    """list the steps, whether each is done and what it needs, run nothing"""
    rerun_for_policies: bool = False
    """run again each finished BC step whose saved policies (policy_seed<k>.pt) are not in this checkout, so that its sensor steps can
    load them: a new run of the same command, which replaces the old one in the report once it is done"""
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


# downstream_bc.py's defaults are the study's recipe for every transformer policy (docs/results.md, "The fine-tuning recipe"):
# warm-up + cosine, AdamW 0.01, betas (0.9, 0.95), clip 1.0; the raw MLP keeps the paper's constant Adam, PAPER_RECIPE
PAPER_RECIPE = "--lr-schedule constant --weight-decay 0 --adam-betas 0.9 0.999 --grad-clip 0".split()
RECIPES = {"constant": PAPER_RECIPE, "cosine": [], "cosine-mask-past-actions": ["--past-actions", "mask"]}  # at equal steps
MLP_TUNING = (
    2,
    3,
)  # hidden layers of 256 the raw MLP is tried with on each domain (the paper tuned its MLP per domain and task)
# domain -> the depth the tuning chose (docs/implementation-notes.md, "The raw MLP"); a domain not here: the script's 3
MLP_LAYERS = {"hopper": 3, "halfcheetah": 3, "walker2d": 2, "ant": 3}
# the demo study's BC steps (batch 64) for a transformer that trains (docs/results.md: C-BERT full hops at 6000, not at 3000),
# downstream_bc.py's default; bc-budget checks them against twice as many
BC_STEPS = 6000
# options the downstream scripts no longer have, at the value their code now fixes: a run recorded with another is not the plan's
REMOVED_OPTIONS = {"head_lr": None, "dropout": 0.0, "mlp_input": "raw", "warmup_fraction": 0.05, "num_sensors": 11}
REMOVED_OPTIONS |= {"gravities": [0.1, 0.25, 4.0, 10.0], "head_hidden": 512, "mlp_hidden": 256, "critic_hidden": 256}
REMOVED_OPTIONS |= {"tau": 0.005, "policy_noise": 0.2, "noise_clip": 0.5, "policy_freq": 2, "alpha": 2.5}
# a transformer's TD3-BC runs first on the first detail domain with C-BERT; every other transformer TD3-BC step waits until that one's
# mean standard score clears both references' (zero torques, the dataset's mean action) by TD3BC_MARGIN (expert-normalised)
TD3BC_MARGIN = 0.2
# the copycat task: C-BERT's saved policies driven with another policy's actions as their past actions (--window-actions); on
# COPYCAT_FIRST C-BERT and MTM are then fine-tuned with their past actions masked, and C-BERT with them dropped out; on another
# domain masked only once the raw MLP's actions in the windows raise a seed's standard score by COPYCAT_GAP
COPYCAT_FIRST, COPYCAT_GAP = "walker2d", 0.1
# outside the detail domains, the policies whose saved BC runs get the sensor protocols (the paper's Table 1 policies)
SENSOR_ELSEWHERE = ("c-bert (all, full)", "mtm (all, full)", "mlp", "mlp at the transformers' budget")


def flags(text: str) -> list:
    return text.split()


MLP = PAPER_RECIPE + flags("--num-steps 20000 --batch-size 256 --val-interval 1000 --val-samples 2048")  # the raw MLP's own
STANDARD = flags("--no-sensor-failure --no-dynamics-change")  # the standard task only
SMOKE = "--batch-size 8 --episode-length 20 --wandb-mode disabled"
# per scale: pre-training (--epochs: replaced by the budget curve's verdict, study_epochs, where a scale has a curve), zero-shot, the
# budget task (steps of the longer run, steps between its kept checkpoints), the downstream steps per (script, policy: a raw MLP, a
# probe with its cheap steps, a transformer that trains; None: not run at this scale), the pre-training budget curve (epochs: the
# last only if the one before it is not flat) and its BC runs, the bc-budget check (twice the BC steps) and the recipe task
BUDGETS = {
    "demo": {
        "pretrain": flags("--epochs 4"),
        "zeroshot": flags("--num-samples 64"),
        "budget": (2500, 500),
        "downstream": {
            "bc mlp": MLP + flags("--seeds 20 --save-model"),
            "bc probe": flags("--num-steps 20000 --batch-size 256 --val-interval 1000 --save-model"),
            "bc trained": flags("--save-model"),  # the script's defaults: 6000 x 64, 3 seeds, 16 rollouts per setting
            "bc mlp tuning": MLP + flags("--seeds 5") + STANDARD,  # the MLP's budget, 5 seeds, the standard task
            "bc mlp equal budget": PAPER_RECIPE + flags("--val-samples 2048 --save-model"),  # at the transformers' budget
            "td3bc mlp": flags("--num-steps 20000 --batch-size 256 --val-interval 100 --val-samples 2048"),
            "td3bc trained": flags("--save-model"),  # the script's defaults: 6000 x 64, 3 seeds, 16 rollouts per setting
        },
        "curve": (4, 8, 16, 32),
        "curve-bc": flags("--seeds 1 --save-model"),  # "bc trained", seed 1
        "bc-budget": flags(f"--num-steps {2 * BC_STEPS} --seeds 1 --val-interval {BC_STEPS // 15}") + STANDARD,
        "recipe": (flags("--num-steps 1500 --num-eval-envs 8 --val-interval 100") + STANDARD, RECIPES),
    },
    "paper": {  # the paper's budgets, and its BC recipe (constant Adam) for every policy; no recipe task, no curve
        "pretrain": flags("--n-layer 10 --n-embd 256 --batch-size 4096 --epochs 3"),
        "zeroshot": flags("--num-samples 2048"),
        "budget": (100000, 10000),
        "downstream": {
            f"{s} {p}": (PAPER_RECIPE if s == "bc" else [])
            + flags(f"--num-eval-envs 256 --seeds 5 --batch-size 1024 --num-steps {n}")
            for s, n in (("bc", "80000"), ("td3bc", "140000"))
            for p in ("mlp", "probe", "trained")
        },
        "bc-budget": PAPER_RECIPE
        + STANDARD
        + flags("--num-steps 160000 --batch-size 1024 --seeds 1 --num-eval-envs 256 --val-interval 2000"),
        "recipe": None,
        "curve": None,
    },
    "smoke": {
        "pretrain": flags(
            "--n-layer 1 --n-head 2 --n-embd 32 --batch-size 8 --eval-batches 1 --epochs 0.05 --wandb-mode disabled"
        ),
        "zeroshot": flags("--num-samples 8 --wandb-mode disabled"),
        "budget": (4, 2),
        "downstream": {  # policies saved, for the sensor and copycat steps
            f"{s} {p}": flags(f"--num-steps 5 --num-eval-envs 2 --seeds 2 --save-model {SMOKE}")
            for s in ("bc", "td3bc")
            for p in ("mlp", "probe", "trained")
        },
        "bc-budget": flags(f"--num-steps 10 --seeds 1 --num-eval-envs 1 --val-interval 2 {SMOKE}") + STANDARD,
        "recipe": (
            flags(f"--num-steps 6 --seeds 1 --num-eval-envs 1 --val-interval 2 {SMOKE}") + STANDARD,
            dict(list(RECIPES.items())[:2]),
        ),
        "curve": (0.025, 0.05),
        "curve-bc": flags(f"--num-steps 5 --num-eval-envs 1 --seeds 1 {SMOKE}"),
    },
}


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


def find_run(runs_dir: str, exp_name: str, prefix: str = "*"):
    """The latest run folder named for `exp_name` (its name says nothing of how it was made: see `match_run`); `prefix`: the name's first
    part (a downstream run's domain)."""
    found = sorted(glob.glob(os.path.join(runs_dir, f"{prefix}__{exp_name}__*")), key=lambda p: (p.rsplit("__", 1)[-1], p))
    return found[-1] if found else None


# fields that change no result (env_chunk: the rollouts' float rounding only)
IGNORED = {"exp_name", "runs_dir", "resume", "wandb_mode", "wandb_project", "wandb_entity", "compile", "save_interval"}
IGNORED |= {"cache_gb", "env_chunk"}


@functools.lru_cache(maxsize=None)
def script_defaults(path: str) -> dict:
    """The literal defaults of a script's `Args` fields (read, not imported)."""
    import ast

    for node in ast.parse(open(path).read()).body:
        if isinstance(node, ast.ClassDef) and node.name == "Args":
            out = {}
            for item in node.body:
                if isinstance(item, ast.AnnAssign) and item.value is not None:
                    try:
                        out[item.target.id] = ast.literal_eval(item.value)
                    except ValueError:
                        pass  # not a literal (exp_name: the script's file name)
            return out
    return {}


def command_args(cmd: list) -> dict:
    """The Args a step's command line asks for: the script's defaults, then its flags (tyro's: --num-steps 5, --save-model,
    --no-sensor-failure, --adam-betas 0.9 0.95). Values stay strings; `same` compares them with a run's recorded ones."""
    defaults = script_defaults(cmd[1])
    out, i = dict(defaults), 2
    while i < len(cmd):
        name, values = cmd[i][2:].replace("-", "_"), []
        i += 1
        while i < len(cmd) and not cmd[i].startswith("--"):
            values.append(cmd[i])
            i += 1
        if not values:  # a boolean flag
            name, values = (name[3:], False) if name.startswith("no_") and name[3:] in defaults else (name, True)
        out[name] = (
            values if isinstance(values, bool) or len(values) > 1 or isinstance(defaults.get(name), tuple) else values[0]
        )
    return out


def same(a, b) -> bool:
    """A planned value (a string from the command, or a default) against a recorded one (JSON): numbers as numbers, paths as paths."""
    if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)):
        a, b = (list(x) if isinstance(x, (list, tuple)) else [x] for x in (a, b))
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, bool) or isinstance(b, bool) or a is None or b is None:
        return str(a) == str(b)
    try:
        return math.isclose(float(a), float(b), rel_tol=1e-9)
    except (TypeError, ValueError):
        return os.path.abspath(str(a)) == os.path.abspath(str(b)) if "/" in str(a) + str(b) else str(a) == str(b)


def run_record(run: str):
    """What a run recorded of itself: config.json (pre-training, BC, TD3-BC) or zeroshot.json; None if neither."""
    for name in ("config.json", "zeroshot.json"):
        if os.path.exists(path := os.path.join(run, name)):
            try:
                return json.load(open(path))
            except json.JSONDecodeError:
                return None
    return None


def first_difference(run: str, cmd: list, ignore=()):
    """None when `run` was made by the command `cmd` asks for (same script, same Args but bookkeeping), else the first difference
    as a phrase. A field the run predates counts as its default; no pre-training reads only the architecture from its checkpoint."""
    record = run_record(run)
    if record is None or "args" not in record:
        return "it recorded no config"
    script_there = (record.get("command") or "").split(" ")[0]
    if script_there and os.path.basename(script_there) != os.path.basename(cmd[1]):
        return f"it ran {os.path.basename(script_there)}, the plan runs {os.path.basename(cmd[1])}"
    recorded, defaults = record["args"], dict(script_defaults(cmd[1]))
    for key, want in command_args(cmd).items():
        if key in IGNORED or key in ignore:
            continue
        have = recorded.get(key, defaults.get(key))
        if key not in recorded and key not in defaults:
            return f"it has no {key} (the plan asks for {want})"
        if not same(want, have):
            return f"{key} is {have} there, {want if not isinstance(want, list) else ' '.join(want)} in the plan"
    if "downstream_" in cmd[1] and (
        gone := [k for k, v in REMOVED_OPTIONS.items() if k in recorded and not same(v, recorded[k])]
    ):
        return f"{gone[0]} is {recorded[gone[0]]} there, which the script no longer offers (it is always {REMOVED_OPTIONS[gone[0]]})"
    return None


def match_run(runs_dir: str, exp_name: str, cmd: list, ignore=(), holding=""):
    """(run, note): the latest run in `runs_dir` made by the command `cmd` asks for, whatever its name (and holding the file `holding`,
    if given), and '' (or None); when none is but a run of `exp_name` exists, (None, the one line that says why that run is stale)."""
    runs = sorted(glob.glob(os.path.join(runs_dir, "*__*__*")), key=lambda p: (p.rsplit("__", 1)[-1], p))
    for run in reversed(runs):
        if (not holding or os.path.exists(os.path.join(run, holding))) and first_difference(run, cmd, ignore) is None:
            return run, ""
    # another domain's run is not stale
    named = find_run(runs_dir, exp_name, cmd[cmd.index("--domain") + 1] if "--domain" in cmd else "*")
    return None, (
        f"stale: {os.path.basename(named)} was made differently ({first_difference(named, cmd, ignore)}); a new run is planned"
        if named
        else ""
    )


def downstream_step(run, cmd: list):
    """(command, state) of a BC / TD3-BC step on its matched run: 'partial' (resumed with --resume) when it started and did not finish."""
    if run and os.path.exists(os.path.join(run, "scores.json")):
        return cmd, "done"
    if run and os.path.exists(os.path.join(run, "config.json")):
        return cmd + ["--resume", run], "partial"
    return cmd, "todo"


def saved_policies(run, cmd: list) -> bool:
    """Does `run` hold a saved policy (policy_seed<k>.pt) for every seed `cmd` runs, as --load-model and --window-actions need?"""
    first, n = int(command_args(cmd)["seed"]), int(command_args(cmd)["seeds"])
    return bool(run) and all(os.path.exists(os.path.join(run, f"policy_seed{k}.pt")) for k in range(first, first + n))


def standard_scores(run, key: str = "scores"):
    """({seed: standard-task score} of a finished downstream run's `key` rows, the better reference's standard-task score)."""
    out = json.load(open(os.path.join(run, "scores.json")))
    scores = {s["seed"]: s["score"] for s in out[key] if s["task"] == "standard"}
    return scores, max(r["standard/standard"]["score"] for r in out["references"].values())


def without_resume(cmd: list) -> list:
    return cmd[: cmd.index("--resume")] + cmd[cmd.index("--resume") + 2 :] if "--resume" in cmd else list(cmd)


def renamed(cmd: list, prefix: str) -> list:
    """`cmd` without its --resume, its --exp-name study-X made study-<prefix>-X: another step on the same policy's command."""
    cmd = without_resume(cmd)
    i = cmd.index("--exp-name") + 1
    return [*cmd[:i], f"study-{prefix}-{cmd[i][len('study-') :]}", *cmd[i + 1 :]]


def seeds_done(cmd: list) -> str:
    """' (2 of 3 seeds done)' for a partial downstream step (the seed<k>.json its run wrote), else ''."""
    if "downstream_" not in cmd[1] or "--resume" not in cmd or not os.path.isdir(run := cmd[cmd.index("--resume") + 1]):
        return ""
    done = glob.glob(os.path.join(run, "seed[0-9]*.json"))
    return f" ({len(done)} of {command_args(cmd)['seeds']} seeds done)"


def pretrain_state(run_dir):
    """'done', 'partial' (a checkpoint to resume) or 'todo'."""
    if run_dir is None or not os.path.exists(os.path.join(run_dir, "checkpoint.pt")):
        return "todo"
    total = json.load(open(os.path.join(run_dir, "config.json")))["total_steps"]
    lines = (
        open(os.path.join(run_dir, "metrics.jsonl")).read().splitlines()
        if os.path.exists(os.path.join(run_dir, "metrics.jsonl"))
        else []
    )
    return "done" if lines and json.loads(lines[-1])["step"] >= total else "partial"


class Step(NamedTuple):
    """One step of the study: its `name` (its id: `needs` and the launchers' records refer to it), the command line, its state
    ('done', 'partial', 'todo' or 'always'), the names of the steps it needs done first, its `stage` (pretrain, zeroshot,
    downstream or report: which resources a job of it gets), the run folder made by its command (None before there is one),
    a `note` (why a run of its name is not used: stale), and `newer`: an unfinished run of the same command, newer than the finished
    `run` the step is done on (a run again for its policies, which --rerun-for-policies resumes)."""

    name: str
    command: list
    state: str
    needs: list
    stage: str
    run: str | None = None
    note: str = ""
    newer: str | None = None


def tag(epochs) -> str:
    return f"e{float(epochs):g}"


def curve_budgets(args: Args, b: dict) -> list:
    """The budget curve's epochs that the study runs: its first three, and the fourth only once the third is known not flat against the second."""
    full = list(b.get("curve") or ())
    return full[:3] + (full[3:4] if len(full) > 3 and curve_flat(args, full[1], full[2]) is False else [])


def study_epochs(args: Args, b: dict, budgets: list) -> str:
    """The pre-training epochs of the study, every objective's: the scale's --epochs, or where the scale has a budget curve, the curve's
    first flat budget (the first whose doubling is flat: `curve_flat`), else its last. Until the curve says so, the largest budget it runs:
    the study's runs are planned at that budget and need not wait (demo: 4 and 8 are not flat, so 32 until 16 is measured
    against it; should 16 prove flat, the study's budget becomes 16 and its 32-epoch runs a point of the curve). `budgets`: `curve_budgets`."""
    if not budgets:
        return b["pretrain"][b["pretrain"].index("--epochs") + 1]
    for e1, e2 in zip(budgets, budgets[1:]):
        flat = curve_flat(args, e1, e2)
        if flat is None:
            break
        if flat:
            return str(e1)
    return str(budgets[-1])


def pretrain_command(args: Args, obj: str, dom: str, epochs) -> list:
    flags = list(BUDGETS[args.scale]["pretrain"])
    flags[flags.index("--epochs") + 1] = str(epochs)
    exp = f"study-{obj}-{'multi' if dom == 'all' else dom}-{tag(epochs)}"
    run = ["--data-dir", args.data_dir, "--exp-name", exp, "--runs-dir", args.runs_dir]
    return [sys.executable, script(PRETRAIN[obj]), "--domains", dom, *run, *flags]


def final_val_loss(run):
    lines = [json.loads(line) for line in open(os.path.join(run, "metrics.jsonl")) if "val/loss" in line]
    return lines[-1]["val/loss"] if lines else None


def bc_held_out(runs_dir: str, checkpoint: str, domain: str, num_steps: int = BC_STEPS):
    """Seed 1's final held-out action error of fully fine-tuned BC on `checkpoint` at `num_steps` (the study's BC steps unless given), from any
    run that trained it: a finished run's scores.json or an unfinished one's seed1.json (None: not yet)."""
    for path in sorted(glob.glob(os.path.join(runs_dir, "*", "config.json"))):
        run = os.path.dirname(path)
        found = [p for p in (os.path.join(run, "scores.json"), os.path.join(run, "seed1.json")) if os.path.exists(p)]
        if not found:
            continue
        record = json.load(open(found[0]))
        a = record.get("args") or json.load(open(path)).get("args", {})
        if (
            a.get("checkpoint")
            and same(checkpoint, a["checkpoint"])
            and a.get("finetune") == "full"
            and a.get("baseline") == "none"
            and a.get("domain", record.get("domain")) == domain
            and a.get("num_steps") == num_steps
            and not a.get("load_model")
        ):
            errors = [
                s["held_out_mse"] for s in record.get("scores", []) if s["seed"] == 1 and s.get("held_out_mse") is not None
            ]
            if errors:
                return errors[0]
    return None


def bc_doubled(args: Args, b: dict, domain: str, checkpoint) -> bool:
    """Does `domain`'s transformer BC take the bc-budget check's steps (twice the study's): C-BERT full, seed 1, on the study's checkpoint, ends
    with a held-out error at least 5% below the study's run at its own steps? False until both are measured, so the study's steps stand until
    the check says otherwise (each domain's budget is checked as hopper's was)."""
    if not checkpoint or not b.get("bc-budget") or not b["downstream"].get("bc trained"):
        return False
    steps = lambda flags: int(command_args([sys.executable, script("downstream_bc.py"), *flags])["num_steps"])  # noqa: E731
    short, long = (
        bc_held_out(args.runs_dir, checkpoint, domain, steps(f)) for f in (b["downstream"]["bc trained"], b["bc-budget"])
    )
    return None not in (short, long) and long <= 0.95 * short


def doubled(trained: list, check: list) -> list:
    """The study's transformer BC flags `trained` with the bc-budget check's --num-steps and --val-interval: a doubled domain's budget."""
    out = list(trained)
    for name in ("--num-steps", "--val-interval"):
        if name in check:
            out = out[: out.index(name)] + out[out.index(name) + 2 :] if name in out else out
            out += [name, check[check.index(name) + 1]]
    return out


def curve_flat(args: Args, e1, e2):
    """Is the pre-training budget flat from e1 to 2 x e1 = e2 epochs: validation CE down less than 2% and BC's held-out error (seed 1, the
    first detail domain) down less than 3%? False as soon as CE alone says no; None while a point it needs is missing."""
    points = []
    for epochs in (e1, e2):
        run, _ = match_run(args.runs_dir, "", pretrain_command(args, "c-bert", "all", epochs))
        if run is None or pretrain_state(run) != "done":
            return None
        points.append(
            (
                final_val_loss(run),
                bc_held_out(args.runs_dir, os.path.join(run, "checkpoint.pt"), args.detail_domains.split(",")[0]),
            )
        )
    (ce1, bc1), (ce2, bc2) = points
    if None not in (ce1, ce2) and ce2 <= ce1 * 0.98:
        return False
    if None in (ce1, bc1, ce2, bc2):
        return None
    return bc2 > bc1 * 0.97


def with_folders(args: Args) -> Args:
    """`args` with its run and report folders set: each scale has its own unless given."""
    import dataclasses

    own = "" if args.scale == "demo" else f"_{args.scale}"
    return dataclasses.replace(
        args, runs_dir=args.runs_dir or f"study_runs{own}", report_dir=args.report_dir or f"report{own}"
    )


def plan(args: Args):
    """Every step of the study, in order (`Step`); commands that need a checkpoint name it by its run folder. A step is done when
    a run in `--runs-dir` was made by its command (`match_run`), whatever that run's name."""
    args = with_folders(args)
    b = BUDGETS[args.scale]
    budgets = curve_budgets(args, b)  # each point's verdict reads the runs: asked once per plan
    runs_dir, epochs_study = args.runs_dir, study_epochs(args, b, budgets)
    domains = list(DOMAINS) if args.domains == "all" else [d for d in args.domains.split(",") if d]
    detail = set(args.detail_domains.split(","))
    objectives = list(PRETRAIN) if args.objectives == "all" else [o for o in args.objectives.split(",") if o]
    tasks = set(args.tasks.split(","))
    steps, checkpoints = [], {}  # checkpoints: (objective, domains, epochs) -> the checkpoint's path

    def pretrain(obj, dom, epochs, name, always=True):
        cmd = pretrain_command(args, obj, dom, epochs)
        run, note = match_run(runs_dir, cmd[cmd.index("--exp-name") + 1], cmd)
        state = pretrain_state(run)
        if always or state == "done":
            resume = ["--resume", os.path.join(run, "checkpoint.pt")] if state == "partial" else []
            steps.append(Step(name, cmd + resume, state, [], "pretrain", run, note))
            exp = cmd[cmd.index("--exp-name") + 1]
            checkpoints[(obj, dom, str(epochs))] = os.path.join(run, "checkpoint.pt") if run else f"<{exp} checkpoint>"

    def zeroshot(key, exp, name, needs):
        cmd = [sys.executable, script("zeroshot_eval.py"), "--checkpoint", checkpoints[key], "--exp-name", exp]
        cmd += ["--runs-dir", runs_dir, *b["zeroshot"]]
        run, note = match_run(runs_dir, exp, cmd)
        state = "done" if run and os.path.exists(os.path.join(run, "zeroshot.json")) else "todo"
        steps.append(Step(name, cmd, state, needs, "zeroshot", run, note))

    def downstream(name, script_name, domain, exp, finetune, baseline, budget, key, needs, also=None):
        """`also`: another budget whose finished run holds this step's (the study's 3-seed run holds the curve's seed 1)."""

        def make(flags):
            where = ["--domain", domain, "--data-dir", args.data_dir, "--exp-name", exp, "--runs-dir", runs_dir]
            policy = [
                "--finetune",
                finetune,
                "--baseline",
                baseline,
                *flags,
                *(["--checkpoint", checkpoints[key]] if key else []),
            ]
            return [sys.executable, script(script_name), *where, *policy]

        plain, ignore = make(budget), {"checkpoint"} if baseline == "scratch" else ()  # scratch reads only the architecture
        run, note = match_run(runs_dir, exp, plain, ignore)
        other = match_run(runs_dir, "", make(also))[0] if run is None and also else None
        if other and downstream_step(other, make(also))[1] == "done":
            run, note = other, ""
        cmd, state = downstream_step(run, plain)
        finished = match_run(runs_dir, exp, plain, ignore, holding="scores.json")[0] if state == "partial" else None
        if finished:  # a run again does not hide the finished one
            note = (
                f"done; {os.path.basename(run)}, a newer run of its command, is unfinished (--rerun-for-policies resumes it)"
            )
            steps.append(Step(name, plain, "done", needs, "downstream", finished, note, newer=run))
            return
        steps.append(Step(name, cmd, state, needs, "downstream", run, note))

    for obj in objectives:
        pretrain(obj, "all", epochs_study, f"pretrain {obj} on all", "pretrain" in tasks)
    for d in domains if "c-bert" in objectives and "single-domain" in tasks else []:  # at the multi-domain model's steps
        epochs = (
            matched_epochs(args.data_dir, d, float(epochs_study))
            if os.path.exists(f"{args.data_dir}/{d}.npz")
            else epochs_study
        )
        pretrain("c-bert", d, epochs, f"pretrain c-bert on {d}", "pretrain" in tasks)
    curve = []  # the pre-training budget curve: C-BERT at each budget (the study's own budget is its run above), the last only if not flat before it
    if "pretrain-budget" in tasks and "c-bert" in PRETRAIN:
        curve = [e for e in budgets if str(e) != epochs_study]
    for epochs in curve:
        pretrain("c-bert", "all", epochs, f"pretrain c-bert budget {epochs} epochs")
    total, every = b["budget"]
    for obj in [o for o in ("c-gpt", "c-bert") if o in objectives and "budget" in tasks]:  # one longer run, checkpoints kept
        exp = f"study-budget-{obj}"
        longer = f"--steps {total} --save-interval {every} --keep-checkpoints --eval-interval {math.gcd(100, every)}".split()
        cmd = [sys.executable, script(PRETRAIN[obj]), "--domains", "all", "--data-dir", args.data_dir, "--exp-name", exp]
        cmd += ["--runs-dir", runs_dir, *b["pretrain"], *longer]
        run, note = match_run(runs_dir, exp, cmd)
        state = pretrain_state(run)
        resume = ["--resume", os.path.join(run, "checkpoint.pt")] if state == "partial" else []
        steps.append(Step(f"pretrain {obj} budget", cmd + resume, state, [], "pretrain", run, note))
        for k in [*range(every, total, every), total]:
            checkpoints[(obj, "budget", str(k))] = (
                os.path.join(run, f"checkpoint_{k}.pt") if run else f"<{exp} checkpoint_{k}>"
            )
            key, name = (obj, "budget", str(k)), f"zero-shot {obj} budget step {k}"
            zeroshot(key, f"study-budget-zeroshot-{obj}-{k}", name, [f"pretrain {obj} budget"])
    for obj, dom, epochs in [k for k in checkpoints if k[1] != "budget"]:
        exp = f"study-zeroshot-{obj}-{dom}-{tag(epochs)}"
        if obj == "c-bert" and dom == "all" and epochs != epochs_study:
            zeroshot(
                (obj, dom, epochs),
                exp,
                f"zero-shot c-bert budget {epochs} epochs",
                [f"pretrain c-bert budget {epochs} epochs"],
            )
        elif "zeroshot" in tasks:
            zeroshot((obj, dom, epochs), exp, f"zero-shot {obj} ({dom})", [f"pretrain {obj} on {dom}"])
    for d in domains:
        # this domain's transformers train twice the steps
        double = bc_doubled(args, b, d, checkpoints.get(("c-bert", "all", epochs_study)))
        # wait: this domain's steps whose steps the check decides, C-BERT full's own aside (the check compares with it)
        first, wait = len(steps), set()
        jobs = [("downstream_bc.py", obj, "all", "full", "none") for obj in PRETRAIN]  # Figure 2a, Table 1
        jobs += [("downstream_bc.py", "c-bert", "all", ft, "none") for ft in ("probe", "last-layer")]  # Figure 3a
        jobs += [
            ("downstream_bc.py", "c-bert", d, "full", "none"),
            ("downstream_bc.py", "c-bert", "all", "full", "scratch"),
            ("downstream_bc.py", None, None, "full", "mlp"),
        ]  # Table 2 (with --tasks single-domain), Figure 3b
        jobs += [("downstream_td3bc.py", obj, "all", "full", "none") for obj in ("c-bert", "mtm")] + [
            ("downstream_td3bc.py", None, None, "full", "mlp")
        ]
        for name, obj, dom, ft, baseline in jobs:
            task = name[len("downstream_") : -3]
            budget = b["downstream"][
                f"{task} {'mlp' if baseline == 'mlp' else 'probe' if ft == 'probe' else 'trained'}"
            ]  # the random-feature control is a probe
            checked = task == "bc" and budget and budget is b["downstream"].get("bc trained")
            if checked and double:
                budget = doubled(budget, b["bc-budget"])  # this domain's bc-budget check asked for twice the steps
            if budget and name == "downstream_bc.py" and baseline == "mlp" and d in MLP_LAYERS:
                budget = [*budget, "--mlp-layers", str(MLP_LAYERS[d])]
            key = (
                None
                if baseline == "mlp"
                else next(
                    (k for k in checkpoints if k[:2] == (obj, dom) and (dom != "all" or k[2] == epochs_study)), "missing"
                )
            )
            if task not in tasks or budget is None or key == "missing":
                continue
            policy = baseline if baseline != "none" else f"{obj}-{dom}-{tag(key[2])}-{ft}"
            step_name = f"{name[:-3]} {d}: {baseline if baseline != 'none' else obj + ' (' + dom + ', ' + ft + ')'}"
            if checked and step_name != f"downstream_bc {d}: c-bert (all, full)":
                wait.add(step_name)
            needs = [] if baseline == "mlp" else [f"pretrain {obj} on {dom}"]
            downstream(step_name, name, d, f"study-{task}-{policy}", ft, baseline, budget, key, needs)
        # the MLP's depth, chosen per domain
        for layers in MLP_TUNING if "mlp-tuning" in tasks and b["downstream"].get("bc mlp tuning") else ():
            name, budget = (
                f"downstream_bc {d}: mlp tuning {layers} x 256",
                [*b["downstream"]["bc mlp tuning"], "--mlp-layers", str(layers)],
            )
            downstream(name, "downstream_bc.py", d, f"study-bc-mlp-tuning-{layers}x256", "full", "mlp", budget, None, [])
        if "bc" in tasks and (equal := b["downstream"].get("bc mlp equal budget")):  # the MLP at the transformers' samples
            equal = (doubled(equal, b["bc-budget"]) if double else equal) + (
                ["--mlp-layers", str(MLP_LAYERS[d])] if d in MLP_LAYERS else []
            )
            name = f"downstream_bc {d}: mlp at the transformers' budget"  # how much of its lead is its budget
            downstream(name, "downstream_bc.py", d, "study-bc-mlp-equal-budget", "full", "mlp", equal, None, [])
            wait.add(name)
        # the curve's fine-tuning: C-BERT full, seed 1 (the study's budget: its C-BERT full run's seed 1)
        for epochs in curve if d == args.detail_domains.split(",")[0] else ():
            name, exp, key = (
                f"downstream_bc {d} budget {epochs} epochs: c-bert (all, full)",
                f"study-pretrain-budget-bc-{tag(epochs)}",
                ("c-bert", "all", str(epochs)),
            )
            needs = [f"pretrain c-bert budget {epochs} epochs"]
            downstream(
                name, "downstream_bc.py", d, exp, "full", "none", b["curve-bc"], key, needs, also=b["downstream"]["bc trained"]
            )
        key = ("c-bert", "all", epochs_study)
        if key in checkpoints and "bc-budget" in tasks:  # twice the BC steps, one seed: is the budget flat?
            for baseline in ("none", "scratch") if d in detail else ("none",):
                exp = f"study-bc-budget-{'c-bert-' + tag(epochs_study) + '-full' if baseline == 'none' else baseline}"
                name = f"downstream_bc {d} budget: {'c-bert (all, full)' if baseline == 'none' else baseline}"
                downstream(name, "downstream_bc.py", d, exp, "full", baseline, b["bc-budget"], key, ["pretrain c-bert on all"])
        if key in checkpoints and "recipe" in tasks and b["recipe"]:  # the fine-tuning recipes at equal steps
            flags, recipes = b["recipe"]
            for recipe, extra in recipes.items():
                name, exp, budget = f"downstream_bc {d} recipe: {recipe}", f"study-recipe-{recipe}", [*flags, *extra]
                downstream(name, "downstream_bc.py", d, exp, "full", "none", budget, key, ["pretrain c-bert on all"])
        verdict = [
            n
            for n in (f"downstream_bc {d} budget: c-bert (all, full)", f"downstream_bc {d}: c-bert (all, full)")
            if any(st.name == n for st in steps[first:])
        ]
        if len(verdict) == 2:  # the check's verdict reads both runs: a launcher starts the steps it decides only once it is in
            steps[first:] = [st._replace(needs=[*st.needs, *verdict]) if st.name in wait else st for st in steps[first:]]
    # the saved BC policies evaluated with a failed sensor reading its dataset mean, or MASK (component level)
    if "sensor-protocol" in tasks:
        for st in [
            st
            for st in steps
            if st.stage == "downstream"
            and st.name.startswith("downstream_bc ")
            and "--save-model" in st.command
            and ": " in st.name
            and " budget" not in st.name.split(":")[0]
            and (st.name.split(" ")[1].rstrip(":") in detail or st.name.split(": ", 1)[1] in SENSOR_ELSEWHERE)
        ]:
            cmd = without_resume(st.command)
            modality = any(SCRIPTS[o][1] == "modality" for o in PRETRAIN if f": {o} (" in st.name)
            policies = saved_policies(st.run, cmd)  # every seed's, as --load-model needs
            values = [
                v
                for v in ("mean", "mask")
                if v == "mean" or not (modality or "--baseline" in cmd and cmd[cmd.index("--baseline") + 1] == "mlp")
            ]
            evals = []  # (step name, command without its run, full command, state, matched run, note) per value; MASK: component-level tokens only
            for value in values:
                base = renamed(cmd, f"sensor-{value}")
                full = [*base, "--load-model", str(st.run), "--sensor-value", value, "--no-dynamics-change"]
                run, note = match_run(runs_dir, command_args(base)["exp_name"], full) if st.state == "done" else (None, "")
                evals.append(
                    (st.name.replace("downstream_bc ", f"sensor {value} ", 1), base, *downstream_step(run, full), run, note)
                )
            if (
                st.state == "done" and not policies and args.rerun_for_policies and any(e[3] != "done" for e in evals)
            ):  # the BC step again, a new run
                i = steps.index(st)
                st = steps[i] = st._replace(
                    state="partial" if st.newer else "todo",
                    run=st.newer,
                    command=st.command + (["--resume", st.newer] if st.newer else []),
                    note=f"run again for its saved policies (--rerun-for-policies): {st.run} has none",
                    newer=None,
                )
            for name, base, full, state, run, note in evals:
                if st.state == "done" and (
                    policies or state == "done"
                ):  # a finished evaluation counts even where the policies it read are gone
                    steps.append(Step(name, full, state, [st.name], "downstream", run, note))
                    continue
                note = f"needs {st.name!r} done with its saved policies" + (
                    ""
                    if st.state != "done"
                    else f" (policy_seed<k>.pt in {st.run}: not in this checkout; "
                    "python study.py --rerun-for-policies runs that step again)"
                )
                steps.append(
                    Step(
                        name,
                        base,
                        "blocked" if st.state == "done" else "todo",
                        [st.name],
                        "downstream",
                        None,
                        note if st.state == "done" else "",
                    )
                )
    first_td3bc = f"downstream_td3bc {args.detail_domains.split(',')[0]}: c-bert (all, full)"
    gate = next((st for st in steps if st.name == first_td3bc), None)
    for i, st in enumerate(steps if gate else []):  # a transformer's TD3-BC: the gate's first, the others once it learns
        if st.name.startswith("downstream_td3bc ") and not st.name.endswith(": mlp") and st is not gate and st.state != "done":
            if gate.state != "done":
                steps[i] = st._replace(needs=[*st.needs, gate.name], note=f"waits for {gate.name!r} to clear the references")
                continue
            scores, reference = standard_scores(gate.run)
            if (mean := np.mean(list(scores.values()))) < reference + TD3BC_MARGIN:
                why = f"{gate.name!r} scores {mean:.3f} on the standard task, the better reference {reference:.3f}"
                steps[i] = st._replace(state="blocked", note=f"not run: {why}, closer than TD3BC_MARGIN; find out why first")
    named = {st.name: st for st in steps}
    for d in (
        domains if "copycat" in tasks else []
    ):  # closed-loop feedback through the windows' past actions, then two remedies
        st, mlp = named.get(f"downstream_bc {d}: c-bert (all, full)"), named.get(f"downstream_bc {d}: mlp")
        if st is None or mlp is None or "--save-model" not in st.command:
            continue
        gap = None  # by how much the MLP's actions in the windows raise a seed's standard score, at most
        for writer, source in (("mlp", mlp), ("mean", None)):
            base, needs = renamed(st.command, f"copycat-{writer}") + STANDARD, [st.name] + ([source.name] if source else [])
            full = [*base, "--load-model", str(st.run), "--window-actions", str(source.run) if source else "mean"]
            if all(s.state == "done" and saved_policies(s.run, st.command) for s in (st, source) if s):
                run, note = match_run(runs_dir, command_args(full)["exp_name"], full)
                cmd, state = downstream_step(run, full)
            else:
                run, note, cmd, state = None, f"needs {' and '.join(map(repr, needs))} done with saved policies", base, "todo"
            steps.append(Step(f"copycat {writer} {d}: c-bert (all, full)", cmd, state, needs, "downstream", run, note))
            if source and state == "done":
                own, window = standard_scores(run)[0], standard_scores(run, "window_actions_scores")[0]
                gap = max(window[k] - own[k] for k in own)
        for mode, obj in [("mask", "c-bert"), ("mask", "mtm")] + [("dropout", "c-bert")] * (d == COPYCAT_FIRST):
            if (src := named.get(f"downstream_bc {d}: {obj} (all, full)")) is None:
                continue
            plain = [*renamed(src.command, f"past-actions-{mode}"), "--past-actions", mode]
            run, note = match_run(runs_dir, command_args(plain)["exp_name"], plain)
            cmd, state = downstream_step(run, plain)
            needs = src.needs + ([] if d == COPYCAT_FIRST else [f"copycat mlp {d}: c-bert (all, full)"])
            if d != COPYCAT_FIRST and state != "done":
                note = (
                    f"runs where the MLP's past actions raise a seed's standard score by COPYCAT_GAP ({COPYCAT_GAP}) or more"
                )
                if gap is not None and gap < COPYCAT_GAP:
                    state, note = (
                        "blocked",
                        f"not needed: the MLP's past actions raise a seed's standard score by {gap:.3f} at most",
                    )
            name = f"downstream_bc {d} past-actions {mode}: {obj} (all, full)"
            steps.append(Step(name, cmd, state, needs, "downstream", run, note))
    kinds = {kind: [] for kind in ("run", "curve", "budget", "recipe", "tuning", "control", "sensor", "copycat")}
    for st in steps:
        if st.state == "done" and st.run:
            kinds[check_kind(st.name)].append(st.run)
    needs = [step.name for step in steps if step.state != "blocked"]
    common = ["--runs", runs_dir, "--out", args.report_dir, *(["--run-dirs", *kinds["run"]] if kinds["run"] else [])]
    checks = [flag for kind, runs in kinds.items() if kind != "run" and runs for flag in (f"--{kind}-dirs", *runs)]
    steps.append(Step("report", [sys.executable, script("report.py"), *common], "always", needs, "report"))
    steps.append(
        Step("report checks", [sys.executable, script("report_checks.py"), *common, *checks], "always", needs, "report")
    )
    return steps


def check_kind(name: str) -> str:
    """Which part of the report a step's run feeds, by the plan's own names for its steps: 'run' (the paper's tables and figures,
    report.py) or one of report_checks.py's (the pre-training budget curve, the downstream budget check, the recipes, the MLP's
    tuning, the MLP at the transformers' budget, the sensor protocols, the copycat diagnostic and its remedies)."""
    head = name.split(":")[0]
    if " budget " in name and head.endswith(" epochs"):
        return "curve"
    checks = {"sensor": name.startswith("sensor "), "budget": head.endswith(" budget"), "recipe": " recipe" in head}
    checks |= {"copycat": name.startswith("copycat ") or " past-actions " in head}
    checks |= {"tuning": ": mlp tuning " in name, "control": name.endswith("mlp at the transformers' budget")}
    return next((kind for kind, yes in checks.items() if yes), "run")


def missing_output(args: Args, name: str):
    """After a step's command succeeded: None if the study now counts the step done, else the one line that says it is not."""
    step = next((s for s in plan(args) if s.name == name), None)
    if step is None or step.state in ("done", "always"):
        return None
    return (
        f"step {name!r} succeeded but its output is not where the study looks ({with_folders(args).runs_dir}/); it is not run again: "
        f"check that its command writes there: {' '.join(step.command[1:])}"
    )


def job_command(step: Step, gpus: int) -> list:
    """The command a job of `step` runs with `gpus` GPUs: a pre-training on more than one runs under torchrun (DistributedDataParallel)."""
    if step.stage == "pretrain" and gpus > 1:
        return [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={gpus}", *step.command[1:]]
    return step.command


def shown(cmd: list) -> str:
    """A command as the study prints it: the report's list of run folders counted, not spelled out."""
    out, i = [], 0
    while i < len(cmd):
        out.append(cmd[i])
        if cmd[i].endswith("-dirs"):
            j = next((k for k in range(i + 1, len(cmd)) if cmd[k].startswith("--")), len(cmd))
            out.append(f"<{j - i - 1} run folders: the steps done>")
            i = j
            continue
        i += 1
    return " ".join(out[1:])


def run_local(args: Args):
    """The local launcher: one step after another, the first whose `needs` are done, the plan made again before each, so steps
    that appear on the way (those on a pre-training another process finished meanwhile) run too. The report runs last, once
    nothing else can: a step whose need cannot run here (blocked) is named and left."""
    t0, ran = time.time(), set()
    while True:
        steps = plan(args)
        done = {step.name for step in steps if step.state == "done"}
        todo = [(i, step) for i, step in enumerate(steps, 1) if step.state not in ("done", "blocked") and step.name not in ran]
        ready = [(i, step) for i, step in todo if all(n in done for n in step.needs)]
        if not ready and (report := [(i, step) for i, step in todo if step.stage == "report"]):
            if left := [step.name for _, step in todo if step.stage != "report"]:
                print(f"\nnot run, each waits for a step that cannot run here: {', '.join(left)}", flush=True)
            ready = report
        if not ready:
            break
        i, (name, cmd) = ready[0][0], ready[0][1][:2]
        ran.add(name)
        print(f"\n[{i}/{len(steps)}] {name}  ({(time.time() - t0) / 60:.1f} min into the study)\n$ {shown(cmd)}", flush=True)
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
    args = study.with_folders(args)
    if args.launcher not in ("local", "submitit"):
        raise SystemExit(f"error: unknown --launcher {args.launcher!r}; valid: local, submitit")
    if args.cluster not in ("auto", "slurm", "local"):
        raise SystemExit(f"error: unknown --cluster {args.cluster!r}; valid: auto, slurm, local")
    if unknown := [o for o in args.objectives.split(",") if o not in PRETRAIN and args.objectives != "all"]:
        raise SystemExit(f"error: unknown objective {unknown[0]!r}; valid: {', '.join(PRETRAIN)} or all")
    valid = (
        "pretrain",
        "pretrain-budget",
        "zeroshot",
        "mlp-tuning",
        "sensor-protocol",
        "bc",
        "td3bc",
        "bc-budget",
        "recipe",
        "budget",
        "single-domain",
        "copycat",
    )
    if unknown := [t for t in args.tasks.split(",") if t not in valid]:
        raise SystemExit(f"error: unknown task {unknown[0]!r}; valid: {', '.join(valid)}")
    if bad := [kv for kv in args.slurm_extra if "=" not in kv]:
        raise SystemExit(f"error: --slurm-extra takes KEY=VALUE, got {bad[0]!r}")
    steps = plan(args)
    done = sum(step.state == "done" for step in steps)
    print(f"{len(steps)} steps, {done} done already")
    for i, step in enumerate(steps, 1):
        name, state, needs = step.name, step.state, step.needs
        # what the step's job really runs
        cmd = job_command(step, getattr(args, step.stage).gpus if args.launcher == "submitit" else 0)
        print(
            f"[{i:>2}/{len(steps)}] {state:<7} {name}{seeds_done(step.command)}"
            + (f"\n          {step.note}" if step.note else "")
            + (f"\n          {shown(cmd)}" if args.dry_run and state != "done" else "")
            + (
                f"\n          needs: {', '.join(needs) if len(needs) <= 3 else f'the {len(needs)} steps above'}"
                if args.dry_run and needs and state != "done"
                else ""
            )
        )
    if args.dry_run:
        sys.exit(0)
    # glibc: keep freed memory for the next training step instead of handing it back and faulting it in again (the page
    # faults cost 2-5% of a CPU pre-training step; benchmarks/RESULTS.md, "Freed memory kept"); every step inherits it
    os.environ.setdefault("MALLOC_MMAP_MAX_", "0")
    os.environ.setdefault("MALLOC_TRIM_THRESHOLD_", str(2**34))
    if args.launcher == "submitit":
        import study_submitit

        sys.exit(study_submitit.launch_submitit(args, study.plan, study.job_command, study.missing_output))
    study.run_local(args)
