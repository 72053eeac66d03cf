"""Turn many runs into the paper's tables and figures: Table 1, Table 2, Figures 2a, 2b, 3a and 3b, with
the references beside them (random-feature probe, zero action, dataset-mean action, dataset mean return),
behaviour cloning's held-out error beside its closed-loop score (a table and bc_held_out_curves.png), the
pre-training budget curve, the downstream budget curve (longer BC runs, named by `--bc-budget`: a table
and bc_budget.png) and the fine-tuning recipes compared at equal steps (named by `--recipe`: a table and
bc_recipes.png).

Reads every `scores.json` (downstream_bc.py, downstream_td3bc.py) and `zeroshot.json` (zeroshot_eval.py)
under `--runs`, groups them by what their configs say (never by run names), and writes markdown tables
and PNG figures to `--out`. Statistics come from rliable: means and IQMs with 95% stratified bootstrap
intervals, performance profiles. A cell with no runs is shown as missing, never filled in.

    python report.py --runs runs --out report
    python report.py --animate "SAC expert=videos/<collect run>/hopper_expert.mp4" "C-BERT=videos/<bc run>/standard_seed1.mp4" --out docs

The second form tiles --capture-video episodes side by side into one looping GIF (the README's animation).
"""

import glob
import json
import os
from dataclasses import dataclass

import numpy as np
import tyro

DOMAINS = ("halfcheetah", "hopper", "walker2d", "ant")
PAPER_OBJECTIVES = ("c-gpt", "c-bert", "c-mtm", "c-smart", "mtm", "smart")


def objective_colour(objective):
    """A bar's colour: the paper's six keep theirs, other objectives take the next ones (by name, stable across figures)."""
    import zlib

    i = (
        PAPER_OBJECTIVES.index(objective)
        if objective in PAPER_OBJECTIVES
        else len(PAPER_OBJECTIVES) + zlib.crc32(objective.encode()) % 4
    )
    return f"C{i}"


def objective_order(found):
    """The objectives of the runs found: the paper's six in the paper's order, then any other (a new variant's) by name."""
    found = {o for o in found if o}
    return [o for o in PAPER_OBJECTIVES if o in found] + sorted(found - set(PAPER_OBJECTIVES))


TASKS = {
    "IL": ("bc", "standard"),
    "Off-RL": ("td3bc", "standard"),
    "Sensor failure": ("bc", "sensor_failure"),
    "Dynamics change": ("bc", "dynamics_change"),
}


@dataclass
class Args:
    runs: str = "runs"
    """folder searched (recursively) for scores.json and zeroshot.json"""
    datasets: str | None = None
    """instead: a folder of collect_sac.py datasets, summarised as a table and learning curves"""
    out: str = "report"
    """where the tables (tables.md) and figures (PNG) go"""
    reps: int = 2000
    """bootstrap resamples"""
    seed: int = 0
    """seed of the bootstrap"""
    exp_prefix: str = ""
    """only runs whose configured --exp-name starts with this (study.py: "study-"); empty: every run"""
    curve_dirs: tuple[str, ...] = ()
    """the pre-training budget curve's own runs (study.py: its budgets other than the study's): read by the curve's table and figures only"""
    run_dirs: tuple[str, ...] = ()
    """only the runs in these folders (study.py: the runs its plan's steps were recognised in, so a run the plan no longer asks for, such
    as one on an earlier pre-training budget, stays out); empty: every run under --runs"""
    bc_budget: str = "study-bc-budget-"
    """runs whose --exp-name starts with this are downstream budget curves (study.py's bc-budget task): their held-out curves
    go to bc_budget.png and its table, their scores to no other table or figure"""
    paper: str = os.path.join(os.path.dirname(os.path.abspath(__file__)), "docs", "paper_results.csv")
    """the paper's Table 1 and Table 2 as data (means and the paper's +- intervals), printed beside ours; empty: left out"""
    recipe: str = "study-recipe-"
    """runs whose --exp-name starts with this compare fine-tuning recipes (study.py's recipe task): they go to bc_recipes.png
    and its table, their scores to no other table or figure"""
    animate: tuple[str, ...] = ()
    """instead: LABEL=VIDEO pairs (mp4s of --capture-video: collect_sac.py's expert, the downstream scripts' policies), played side by
    side from their first step, each under its label, as one looping GIF: <out>/<animation_name>"""
    animation_name: str = "hopper.gif"
    """the GIF's file name in --out"""
    animation_seconds: float = 8.0
    """seconds of each episode shown (from its start); an episode that ended sooner holds its last frame, marked with its end"""
    animation_fps: float = 12.5
    """frames per second of the GIF (each video is sampled at this rate)"""
    animation_scale: float = 0.5
    """each tile's size relative to its video (a 240 x 320 video: 120 x 160)"""


def load_runs(root: str, exp_prefix: str = "", run_dirs=()):
    """(downstream score rows, zero-shot results): one row per (run, task, variant, seed) with its held-out
    (open-loop) action error and curve, and rows of the references each run measured beside its policies
    (method 'zero-action', 'dataset-mean-action', and 'dataset-return': the dataset's mean return,
    normalised like a score)."""
    rows, zeroshot, n_runs = [], [], 0
    keep = {os.path.abspath(d) for d in run_dirs}
    wanted = lambda path: not keep or os.path.abspath(os.path.dirname(path)) in keep  # noqa: E731
    for path in sorted(glob.glob(os.path.join(root, "**", "scores.json"), recursive=True)):
        if not wanted(path):
            continue
        run = json.load(open(path))
        if not run.get("args", {}).get("exp_name", "").startswith(exp_prefix):
            continue
        pre = run.get("pretrain_domains") or []
        method = {"mlp": "mlp", "scratch": "scratch", "random": "random features"}.get(run["baseline"], "pretrained")
        # a control: in no MLP cell
        method = "mlp on bins" if method == "mlp" and run.get("args", {}).get("mlp_input", "raw") != "raw" else method
        curves = run.get("held_out_curves", {})

        def row(method, task, variant, seed, score, **policy):
            a = run.get("args", {})
            return dict(
                algorithm=run["algorithm"],
                domain=run["domain"],
                method=method,
                task=task,
                variant=variant,
                seed=seed,
                score=score,
                run=path,
                exp_name=a.get("exp_name", ""),
                checkpoint=a.get("checkpoint"),
                sensor_value=a.get("sensor_value", "zero"),
                mlp_layers=a.get("mlp_layers", 3),
                num_steps=a.get("num_steps"),
                batch_size=a.get("batch_size"),
                **(
                    dict(
                        objective=None,
                        tokenization=None,
                        finetune=None,
                        multi_domain=None,
                        held_out_mse=None,
                        held_out_mse_own=None,
                        curve=None,
                        recipe=None,
                    )
                    | policy
                ),
            )

        for s in run["scores"]:
            rows.append(
                row(
                    method,
                    s["task"],
                    s["variant"],
                    s["seed"],
                    s["score"],
                    objective=run.get("objective"),
                    tokenization=run.get("tokenization"),
                    finetune=run["finetune"] if method == "pretrained" else None,
                    multi_domain=len(pre) > 1 if method == "pretrained" else None,
                    held_out_mse=s.get("held_out_mse"),
                    held_out_mse_own=s.get("held_out_mse_own_actions"),
                    curve=curves.get(str(s["seed"])),
                    recipe=recipe_label(run.get("args", {})),
                )
            )
        # the reference policies of the run's own rollouts, a row each with the run as its "seed": every run re-measures them
        n_runs += 1
        for ref, results in run.get("references", {}).items():
            rows += [row(ref.replace("_", "-"), *key.split("/"), n_runs, r["score"]) for key, r in results.items()]
        if run.get("dataset_mean_return") is not None and run.get("expert_return") is not None:
            score = (run["dataset_mean_return"] - run["random_return"]) / (run["expert_return"] - run["random_return"])
            rows.append(row("dataset-return", "standard", "standard", n_runs, score))
    for path in sorted(glob.glob(os.path.join(root, "**", "zeroshot.json"), recursive=True)):
        if not wanted(path):
            continue
        z = json.load(open(path))
        if z.get("args", {}).get("exp_name", "").startswith(exp_prefix):
            zeroshot.append(z)
    return rows, zeroshot


KINDS = {
    "study-pretrain-budget-": "curve",
    "study-bc-mlp-tuning-": "mlp-tuning",
    "study-bc-mlp-equal-budget": "control",
    "study-sensor-": "sensor",
}
"""exp-name prefixes of study.py's runs that answer their own question: each goes to its own table, to no other table or figure"""


def pretraining_runs(root: str, run_dirs=()):
    """[(run folder, config, metrics records)] of the pre-training runs in `run_dirs` (every one under `root` when empty)."""
    folders = run_dirs or sorted(
        os.path.dirname(p) for p in glob.glob(os.path.join(root, "**", "metrics.jsonl"), recursive=True)
    )
    out = []
    for run in folders:
        config, metrics = os.path.join(run, "config.json"), os.path.join(run, "metrics.jsonl")
        if os.path.exists(config) and os.path.exists(metrics) and "objective" in (c := json.load(open(config))):
            out.append((run, c, [json.loads(line) for line in open(metrics) if line.strip()]))
    return out


def embedding_diagnostics(checkpoint: str):
    """What pre-training made of the value-bin embeddings of a component-level checkpoint (the bins share one embedding table across
    components): their mean norm against the initialisation's, the cosine between adjacent bins ((bins - 1,); its mean), the cosine
    between every two bins ((bins, bins)), and how often the pre-training data visits each bin ((bins,) fraction of value tokens, from
    the checkpoint's --data-dir when it is there). None for a modality-level checkpoint."""
    import torch

    ckpt = torch.load(checkpoint, map_location="cpu", weights_only=False)
    if ckpt.get("tokenization") != "component":
        return None
    bins = ckpt["model_config"].get("num_bins", 1024)
    unit = torch.nn.functional.normalize(ckpt["model"]["tok_emb.weight"][:bins].float(), dim=1)
    adjacent = (unit[:-1] * unit[1:]).sum(1).numpy()
    usage = None
    data_dir = ckpt.get("args", {}).get("data_dir")
    if data_dir and all(os.path.exists(os.path.join(data_dir, f"{d}.npz")) for d in ckpt["domains"]):
        import common

        tok, counts = common.Tokenizer(**ckpt["tokenizer"]), np.zeros(bins)
        for d in ckpt["domains"]:
            with np.load(os.path.join(data_dir, f"{d}.npz")) as f:
                counts += np.bincount(
                    common.step_tokens(tok, f["observations"], f["actions"]).ravel().astype(np.int64), minlength=bins
                )[:bins]
        usage = counts / counts.sum()
    weights = ckpt["model"]["tok_emb.weight"][:bins].float()
    return {
        "bin_norm": float(weights.norm(dim=1).mean()),
        "init_norm": 0.02 * weights.shape[1] ** 0.5,
        "zero_bin": bins // 2,
        "adjacent": adjacent,
        "adjacent_mean": float(adjacent.mean()),
        "similarity": (unit @ unit.T).numpy(),
        "usage": usage,
    }


def curve_points(pre_runs, rows, zeroshot):
    """The pre-training budget curve: [(epochs, run, steps, final val CE, marginal CE, {AP/FP/IP: MSE}, hopper BC seed 1 {standard score,
    sensor failure and dynamics change means, held-out MSE})] of the multi-domain C-BERT runs, by epochs. The other domains' BC runs on the
    same checkpoint are not on the curve."""
    points = []
    for run, config, records in pre_runs:
        if config["objective"] != "c-bert" or config["args"].get("domains") != "all" or config["args"].get("steps"):
            continue
        val = [r for r in records if "val/loss" in r]
        if not val or val[-1]["step"] < config["total_steps"]:
            continue  # not finished
        ckpt = os.path.join(run, "checkpoint.pt")
        zs = {}
        for z in zeroshot:
            if z.get("checkpoint") and os.path.abspath(z["checkpoint"]) == os.path.abspath(ckpt):
                for key, r in z["results"].items():
                    if key.endswith("/modality"):
                        zs.setdefault(key.split("/")[1], []).append(r["model"]["mse_mu_law"]["mean"])
        bc = [
            r
            for r in rows
            if r["checkpoint"]
            and os.path.abspath(r["checkpoint"]) == os.path.abspath(ckpt)
            and r["method"] == "pretrained"
            and r["domain"] == "hopper"
            and r["finetune"] == "full"
            and r["seed"] == 1
            and r["algorithm"] == "bc"
            and r["sensor_value"] == "zero"
        ]
        bc_out = {
            k: float(np.mean([r["score"] for r in bc if r["task"] == k]))
            for k in ("standard", "sensor_failure", "dynamics_change")
            if any(r["task"] == k for r in bc)
        }
        held = [r["held_out_mse"] for r in bc if r["task"] == "standard" and r["held_out_mse"] is not None]
        bc_out |= {"held_out_mse": held[0]} if held else {}
        points.append(
            (
                float(config["args"]["epochs"]),
                run,
                config["total_steps"],
                val[-1]["val/loss"],
                val[-1].get("val/marginal_ce"),
                {t: float(np.mean(v)) for t, v in zs.items()},
                bc_out,
            )
        )
    best = {}
    for p in sorted(points, key=lambda p: (p[0], p[1])):
        best[p[0]] = p  # of two runs at one budget, the later folder
    return [best[e] for e in sorted(best)]


def curve_table(points, diagnostics):
    """Markdown of the pre-training budget curve, after a blank line; empty without points."""
    if not points:
        return ""
    lines = [
        "",
        "## Pre-training budget curve: C-BERT on all four domains",
        "",
        "Each budget is its own run with the study's schedule for its length (warm-up, cosine decay to 10%). Validation CE against the "
        "marginal (each component's bin frequencies); zero-shot MSE of the modality predictions in mu-law space, mean over domains; hopper BC, "
        "C-BERT fully fine-tuned, seed 1, the study's recipe: held-out action MSE (open loop) and closed-loop scores (16 rollouts per setting). "
        "A doubling is flat when it lowers validation CE by under 2% and the BC held-out error by under 3%. Bin embeddings: mean norm of the "
        "1024 value-bin embeddings (initialisation: 0.02 x sqrt(width)) and the mean cosine between adjacent bins' embeddings "
        "(bin_embeddings.png draws both along the bins).",
        "",
        "| Epochs | Steps | Val CE (marginal) | vs half | AP | FP | IP | BC held-out | vs half | BC standard | sensor failure | gravity | bin norm | adjacent cosine | flat |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    prev = {}
    for epochs, run, steps, ce, marginal, zs, bc in points:
        half = prev.get(epochs / 2)
        dce = (ce / half[3] - 1) if half else None
        dbc = (
            (bc["held_out_mse"] / half[6]["held_out_mse"] - 1)
            if half and "held_out_mse" in bc and "held_out_mse" in half[6]
            else None
        )
        flat = "—" if dce is None or dbc is None else ("yes" if dce > -0.02 and dbc > -0.03 else "no")
        d = diagnostics.get(run)
        fmt = lambda v, f="{:.4f}": "—" if v is None else f.format(v)  # noqa: E731
        lines.append(
            f"| {epochs:g} | {steps} | {ce:.3f} ({fmt(marginal, '{:.3f}')}) | {fmt(dce, '{:+.1%}')} | "
            + " | ".join(fmt(zs.get(t)) for t in ("AP", "FP", "IP"))
            + f" | {fmt(bc.get('held_out_mse'))} | {fmt(dbc, '{:+.1%}')} | "
            + " | ".join(fmt(bc.get(k), "{:.3f}") for k in ("standard", "sensor_failure", "dynamics_change"))
            + f" | {fmt(d and d['bin_norm'], '{:.3f}')} | {fmt(d and d['adjacent_mean'], '{:.3f}')} | {flat} |"
        )
        prev[epochs] = (epochs, run, steps, ce, marginal, zs, bc)
    return "\n".join(lines) + "\n"


def sensor_protocol_table(rows, control_rows, sensor_rows, reps, seed):
    """Markdown of the sensor-failure score under each failed-sensor value (zero: the study's own runs and its controls; mean, mask:
    --load-model runs), a row per policy and training budget (steps x batch): the MLP at its own budget and at the transformers' apart."""
    if not sensor_rows:
        return ""
    lines = [
        "",
        "## Sensor failure, three ways",
        "",
        "Mean expert-normalised score over the 11 sensor failures [95% CI], the same saved policies evaluated with the failed sensor "
        "reading 0 (the paper's protocol), its dataset mean, or the MASK token (component level only) at every step of the episode; "
        "policies by their training steps x batch.",
        "",
        "| Domain | Policy | zero | mean | mask |",
        "| --- | --- | --- | --- | --- |",
    ]
    both = select(rows + control_rows + sensor_rows, task="sensor_failure", algorithm="bc")
    for domain in DOMAINS:
        for label, group in sorted(groups_of(select(both, domain=domain)).items()):
            references = label in ("zero-action", "dataset-mean-action")  # the same in every run's rollouts: one row
            for budget in [None] if references else sorted({(r["num_steps"], r["batch_size"]) for r in group}, key=str):
                sub = group if references else [r for r in group if (r["num_steps"], r["batch_size"]) == budget]
                cells = []
                for value in ("zero", "mean", "mask"):
                    m = score_matrix(select(sub, sensor_value=value))
                    cells.append(cell(None if m is None else estimate(m, "mean", reps, seed)))
                if any(c != "—" for c in cells[1:]):
                    name = label if references else f"{label}, {budget[0]} x {budget[1]}"
                    lines.append(f"| {domain} | {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def mlp_tuning_table(tuning_rows, reps, seed):
    """Markdown of the raw MLP's depth per domain: the standard task's score over the tuning's seeds, the held-out error; the higher mean chosen."""
    if not tuning_rows:
        return ""
    lines = [
        "",
        "## The raw MLP's depth per domain",
        "",
        "Behaviour cloning, 20000 steps of batch 256, the standard task, 16 rollouts per seed: mean score [95% CI] and held-out action MSE; "
        "the depth with the higher mean score is the study's for that domain (study.py's `MLP_LAYERS`).",
        "",
        "| Domain | Hidden layers of 256 | Seeds | Standard score | Held-out MSE | chosen |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for domain in DOMAINS:
        found = {}
        for layers in sorted({r["mlp_layers"] for r in select(tuning_rows, domain=domain)}):
            # not the run's references
            group = select(tuning_rows, domain=domain, mlp_layers=layers, task="standard", method="mlp")
            if (m := score_matrix(group)) is not None:
                found[layers] = (
                    estimate(m, "mean", reps, seed),
                    m.shape[0],
                    np.mean([r["held_out_mse"] for r in group if r["held_out_mse"] is not None]),
                )
        for layers, (est, n, mse) in found.items():
            chosen = "yes" if len(found) > 1 and layers == max(found, key=lambda k: found[k][0][0]) else ""
            lines.append(f"| {domain} | {layers} | {n} | {cell(est)} | {mse:.4f} | {chosen} |")
    return "\n".join(lines) + "\n"


def control_table(rows, control_rows, reps, seed):
    """Markdown of the raw MLP at the transformers' BC budget beside the MLP at its own and the fully fine-tuned C-BERT."""
    if not control_rows:
        return ""
    lines = [
        "",
        "## The raw MLP at the transformers' budget",
        "",
        "The same MLP and recipe trained for the transformers' steps and batch, against its own budget and C-BERT full fine-tuning: "
        "mean score [95% CI] per task, held-out action MSE.",
        "",
        "| Domain | Policy | Steps x batch | Seeds | Standard | Sensor failure | Dynamics change | Held-out MSE |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for domain in DOMAINS:
        if not select(control_rows, domain=domain):
            continue
        for label, group in (
            ("raw MLP", select(rows, domain=domain, method="mlp", algorithm="bc")),
            ("raw MLP", select(control_rows, domain=domain, algorithm="bc", method="mlp")),
            (
                "c-bert full",
                select(
                    rows,
                    domain=domain,
                    method="pretrained",
                    objective="c-bert",
                    finetune="full",
                    multi_domain=True,
                    algorithm="bc",
                ),
            ),
        ):
            if not group:
                continue
            cells = [
                cell(None if (m := score_matrix(select(group, task=t))) is None else estimate(m, "mean", reps, seed))
                for t in ("standard", "sensor_failure", "dynamics_change")
            ]
            mse = [r["held_out_mse"] for r in group if r["task"] == "standard" and r["held_out_mse"] is not None]
            lines.append(
                f"| {domain} | {label} | {group[0]['num_steps']} x {group[0]['batch_size']} | {len({r['seed'] for r in group})} | "
                + " | ".join(cells)
                + (f" | {np.mean(mse):.4f} |" if mse else " | — |")
            )
    return "\n".join(lines) + "\n"


def recipe_label(args: dict) -> str:
    """A BC run's fine-tuning recipe as its config gives it, e.g. 'cosine (warm-up 5%), AdamW wd 0.01, betas 0.9/0.95, clip 1, head lr 0.001'."""
    if not args:
        return "unknown"
    parts = [
        "constant"
        if args.get("lr_schedule", "constant") == "constant"
        else f"cosine (warm-up {100 * args.get('warmup_fraction', 0):g}%)",
        f"lr {args.get('learning_rate', 3e-4):g}",
    ]
    parts += [f"AdamW wd {args['weight_decay']:g}"] if args.get("weight_decay") else []
    parts += (
        [f"betas {args['adam_betas'][0]:g}/{args['adam_betas'][1]:g}"]
        if list(args.get("adam_betas", [0.9, 0.999])) != [0.9, 0.999]
        else []
    )
    parts += [f"clip {args['grad_clip']:g}"] if args.get("grad_clip") else []
    parts += [f"head lr {args['head_lr']:g}"] if args.get("head_lr") else []
    parts += [f"dropout {args['dropout']:g}"] if args.get("dropout") else []
    parts += ["past actions masked"] if args.get("past_actions", "keep") == "mask" else []
    return ", ".join(parts)


def score_matrix(rows):
    """(seeds, variants) matrix of the rows' scores, or None. A row of the matrix is one seed across every
    variant (of every run in `rows`: a BC and a TD3-BC run of one method share their seeds); seeds missing
    for a variant are dropped, keeping those every variant has, so the matrix is rectangular as rliable
    needs. Two runs of one configuration with the same seed: the later one (by path) counts."""
    if not rows:
        return None
    variants = sorted({(r["domain"], r["algorithm"], r["task"], r["variant"]) for r in rows})
    by = {}
    for r in rows:
        by.setdefault((r["domain"], r["algorithm"], r["task"], r["variant"]), {})[r["seed"]] = r["score"]
    seeds = sorted(set.intersection(*(set(v) for v in by.values())))
    if not seeds:
        return None
    return np.array([[by[v][s] for v in variants] for s in seeds])


def estimate(matrix, metric: str, reps: int, seed: int):
    """Point estimate and 95% stratified bootstrap interval (rliable) of `metric` ('mean' or 'iqm')."""
    from rliable import library as rly
    from rliable import metrics

    func = {"mean": metrics.aggregate_mean, "iqm": metrics.aggregate_iqm}[metric]
    np.random.seed(seed)  # rliable's stratified bootstrap draws from numpy's global generator
    point, interval = rly.get_interval_estimates({"x": matrix}, lambda x: np.array([func(x)]), reps=reps)
    return float(point["x"][0]), float(interval["x"][0, 0]), float(interval["x"][1, 0])


def select(rows, **want):
    return [r for r in rows if all(r[k] == v for k, v in want.items())]


def best(rows, key, metric, reps, seed):
    """The group (by `key`, e.g. objective and fine-tuning) with the highest point estimate, as in the
    paper's Table 1 ("the maximum performance obtained"), with its label."""
    groups = {}
    for r in rows:
        groups.setdefault(tuple(r[k] for k in key), []).append(r)
    found = [(estimate(m, metric, reps, seed), label) for label, g in groups.items() if (m := score_matrix(g)) is not None]
    return max(found, key=lambda x: x[0][0]) if found else (None, None)


def cell(est, label=None):
    """'mean [low, high]', the winning group's label after it where one was chosen; '—' for no runs."""
    return (
        "—"
        if est is None
        else f"{est[0]:.3f} [{est[1]:.3f}, {est[2]:.3f}]" + (f" ({', '.join(map(str, label))})" if label else "")
    )


PAPER_TASKS = {"IL": "IL", "Off-RL": "offline_rl", "Sensor failure": "sensor_failure", "Dynamics change": "dynamics_change"}


def paper_results(path):
    """{(table, domain, task, column): 'mean ± ci'} of the paper's Table 1 and Table 2 (docs/paper_results.csv), or {} without a file."""
    import csv

    if not path or not os.path.exists(path):
        return {}
    with open(path) as f:
        return {
            (r["table"], r["domain"], r["task"], r["column"]): f"{float(r['mean']):.3f} ± {float(r['ci']):.3f}"
            for r in csv.DictReader(f)
        }


def tables(rows, reps, seed, paper=None):
    """Markdown of Tables 1 and 2 (means with 95% CIs; '—' where no run exists), the paper's numbers beside them."""
    paper = paper or {}
    lines = [
        "## Table 1: raw-observation MLP vs modality-level vs component-level tokenisation",
        "",
        "Mean expert-normalised score [95% stratified bootstrap CI]; the best objective / fine-tuning per cell, as in the paper, named after it. "
        "The paper's: its Table 1 (10 x 256 models, 5 seeds x 256 rollouts), mean ± its interval.",
        "",
        "| Domain | Task | RL policy from raw obs | Modality-level | Component-level | Paper: raw obs / modality / component |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for domain in DOMAINS:
        for task, (algorithm, kind) in TASKS.items():
            sel = select(rows, domain=domain, algorithm=algorithm, task=kind)
            mlp = score_matrix(select(sel, method="mlp"))
            n = len({r["variant"] for r in sel}) or {"sensor_failure": 11, "dynamics_change": 4}.get(kind, 1)
            # the paper's Table 1: models pre-trained on all domains
            multi = select(sel, method="pretrained", multi_domain=True)
            mod = best(select(multi, tokenization="modality"), ("objective", "finetune"), "mean", reps, seed)
            comp = best(select(multi, tokenization="component"), ("objective", "finetune"), "mean", reps, seed)
            ref = " / ".join(
                paper.get(("table1", domain, PAPER_TASKS[task], c), "—")
                for c in ("mlp_raw_obs", "modality_level", "component_level")
            )
            lines.append(
                f"| {domain} | {task} [{n}] | {cell(None if mlp is None else estimate(mlp, 'mean', reps, seed))} | {cell(*mod)} | {cell(*comp)} | {ref} |"
            )
    steps = {}  # {domain: {(steps, batch): fine-tuning modes}}: study.py doubles a domain's transformer BC steps where its bc-budget check asks for it
    for r in select(rows, algorithm="bc", method="pretrained"):
        if r["num_steps"]:
            steps.setdefault(r["domain"], {}).setdefault((r["num_steps"], r["batch_size"]), set()).add(r["finetune"])
    if steps:
        lines += [
            "",
            "Behaviour cloning's steps x batch for the pre-trained transformers, per domain: "
            + "; ".join(
                f"{d} " + ", ".join(f"{n} x {bs} ({', '.join(sorted(modes))})" for (n, bs), modes in sorted(steps[d].items()))
                for d in DOMAINS
                if d in steps
            )
            + ".",
        ]
    lines += [
        "",
        "## Table 2: multi-domain vs single-domain pre-training (C-BERT), raw MLP, no pre-training",
        "",
        "The paper's Table 2 averages the four domains: "
        + "; ".join(
            f"{task}: multi-domain {paper.get(('table2', 'all', PAPER_TASKS[task], 'multi_domain_pretraining'), '—')}, single-domain "
            f"{paper.get(('table2', 'all', PAPER_TASKS[task], 'single_domain_pretraining'), '—')}, raw obs "
            f"{paper.get(('table2', 'all', PAPER_TASKS[task], 'mlp_raw_obs'), '—')}, no pre-training "
            f"{paper.get(('table2', 'all', PAPER_TASKS[task], 'no_pretraining'), '—')}"
            for task in ("Sensor failure", "Dynamics change")
        )
        + ".",
        "",
        "| Domain | Task | Multi-domain | Single-domain | RL policy from raw obs | No pre-training |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for domain in DOMAINS:
        for task in ("Sensor failure", "Dynamics change"):
            algorithm, kind = TASKS[task]
            sel = select(rows, domain=domain, algorithm=algorithm, task=kind)
            bert = select(sel, method="pretrained", objective="c-bert")
            common = {r["finetune"] for r in bert if r["multi_domain"]} & {
                r["finetune"] for r in bert if not r["multi_domain"]
            }
            bert = [r for r in bert if not common or r["finetune"] in common]  # compare the two in the same fine-tuning modes
            multi = cell(*best(select(bert, multi_domain=True), ("finetune",), "mean", reps, seed))
            single = cell(*best(select(bert, multi_domain=False), ("finetune",), "mean", reps, seed))
            others = [score_matrix(select(sel, method=m)) for m in ("mlp", "scratch")]
            others = [None if m is None else estimate(m, "mean", reps, seed) for m in others]
            lines.append(f"| {domain} | {task} | {multi} | {single} | {cell(others[0])} | {cell(others[1])} |")
    lines += [
        "",
        "## References and controls",
        "",
        "What a score means: the same normalised score for a probe on the transformer with random weights (frozen; the representation "
        "control), for zero torques and for the dataset's mean action held constant (measured in every run's own rollouts, an interval "
        "over runs), and the dataset's mean return (standard task).",
        "",
        "| Domain | Task | Random-feature probe | Zero action | Dataset-mean action | Dataset mean return |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for domain in DOMAINS:
        for task, (algorithm, kind) in TASKS.items():
            sel = select(rows, domain=domain, algorithm=algorithm, task=kind)
            mats = [
                score_matrix(select(sel, method=m))
                for m in ("random features", "zero-action", "dataset-mean-action", "dataset-return")
            ]
            lines.append(
                f"| {domain} | {task} | "
                + " | ".join(cell(None if m is None else estimate(m, "mean", reps, seed)) for m in mats)
                + " |"
            )
    lines += [
        "",
        "## Open loop and closed loop (behaviour cloning, standard task)",
        "",
        "The closed-loop score beside the policy's action MSE on held-out episodes (open loop, at the end of training, mean over seeds): "
        "with the dataset's past actions in each window, as in training, and with the policy's own past actions, as in a rollout "
        "(the same for the raw MLP, which reads no past actions).",
        "",
        "| Domain | Policy | Score | Held-out action MSE | with its own past actions |",
        "| --- | --- | --- | --- | --- |",
    ]
    for domain in DOMAINS:
        sel = [r for r in select(rows, domain=domain, algorithm="bc", task="standard") if r["held_out_mse"] is not None]
        for label, group in sorted(groups_of(sel).items()):
            m = score_matrix(group)
            own = [r["held_out_mse_own"] for r in group if r["held_out_mse_own"] is not None]
            lines.append(
                f"| {domain} | {label} | {cell(None if m is None else estimate(m, 'mean', reps, seed))} | "
                f"{np.mean([r['held_out_mse'] for r in group]):.4f} | {f'{np.mean(own):.4f}' if own else '—'} |"
            )
    return "\n".join(lines) + "\n"


def groups_of(rows):
    """{label: rows} of the policies in `rows`: 'objective fine-tuning' (plus 'single-domain') for pre-trained ones, else the baseline."""
    out = {}
    for r in rows:
        label = (
            r["method"]
            if r["method"] != "pretrained"
            else f"{r['objective']} {r['finetune']}" + ("" if r["multi_domain"] else " single-domain")
        )
        out.setdefault(label, []).append(r)
    return out


REFERENCES = ("dataset mean", "copy previous")


def zeroshot_errors(zeroshot):
    """{objective or reference: {task: (mean, ci_low, ci_high)}} of the multi-domain models' modality
    prediction (MSE in mu-law space): the mean over domains of the per-domain means and CI bounds; the
    references (dataset mean, copy previous) on the same samples. Kept intermediate checkpoints
    (checkpoint_<step>.pt, the pre-training budget curve) are left out."""
    found = {}
    for z in zeroshot:
        if len(z.get("pretrain_domains") or DOMAINS) < 2 or kept_step(z) is not None:  # multi-domain final models only
            continue
        for key, r in z["results"].items():
            _, task, form = key.split("/")
            if form == "modality":
                for field, name in (("model", z["objective"]), *((ref.replace(" ", "_"), ref) for ref in REFERENCES)):
                    if field in r:
                        found.setdefault(name, {}).setdefault(task, []).append(r[field]["mse_mu_law"])
    return {
        name: {
            task: tuple(float(np.mean([v[k] for v in ests])) for k in ("mean", "ci_low", "ci_high"))
            for task, ests in tasks.items()
        }
        for name, tasks in found.items()
    }


def kept_step(z):
    """The step of a zero-shot result's checkpoint if it is a kept one (checkpoint_<step>.pt), else None."""
    name = os.path.basename(z.get("checkpoint", "checkpoint.pt"))
    return int(name[len("checkpoint_") : -3]) if name.startswith("checkpoint_") else None


def budget_curves(zeroshot):
    """{(objective, run folder): [(step, val CE, {task: MSE} of the modality predictions, mean over domains)]} of the
    kept checkpoints of a pre-training run, the validation CE read from that run's metrics.jsonl at the same step."""
    curves = {}
    for z in zeroshot:
        if (step := kept_step(z)) is None:
            continue
        run = os.path.dirname(z["checkpoint"])
        records = (
            [json.loads(line) for line in open(os.path.join(run, "metrics.jsonl"))]
            if os.path.exists(os.path.join(run, "metrics.jsonl"))
            else []
        )
        val = next((r["val/loss"] for r in records if r.get("step") == step and "val/loss" in r), None)
        errs = {}
        for key, r in z["results"].items():
            if key.endswith("/modality"):
                errs.setdefault(key.split("/")[1], []).append(r["model"]["mse_mu_law"]["mean"])
        curves.setdefault((z["objective"], run), []).append((step, val, {t: float(np.mean(v)) for t, v in errs.items()}))
    return {k: sorted(v) for k, v in sorted(curves.items())}


def budget_table(zeroshot):
    """Markdown of the pre-training budget curve (`budget_curves`), after a blank line; empty without kept checkpoints."""
    if not (curves := budget_curves(zeroshot)):
        return ""
    lines = [
        "",
        "## Pre-training budget: validation CE and zero-shot error against pre-training steps",
        "",
        "Kept checkpoints of one longer run per objective (the learning rate there is mid-schedule); zero-shot MSE of the modality "
        "predictions in mu-law space, mean over domains.",
        "",
        "| Model | Step | Val CE | AP | FP | IP |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for (objective, _), curve in curves.items():
        for step, val, errs in curve:
            lines.append(
                f"| {objective} | {step} | {'—' if val is None else f'{val:.3f}'} | "
                + " | ".join(f"{errs[t]:.4f}" if t in errs else "—" for t in ("AP", "FP", "IP"))
                + " |"
            )
    return "\n".join(lines) + "\n"


def final_error(row):
    """A BC run's final held-out MSE for one seed: its `held_out_mse` (the one study.bc_doubled reads), its curve's last point where it has none."""
    return row["curve"][-1][2] if row["held_out_mse"] is None else row["held_out_mse"]


def bc_budget_curves(budget_rows):
    """{(domain, policy label): (curve [[step, training loss, held-out MSE]], standard-task score, seed, final held-out MSE)} of the
    downstream budget runs (one seed each; of two runs of one policy, the later by path counts)."""
    out = {}
    for domain in sorted({r["domain"] for r in budget_rows}):
        for label, group in sorted(
            groups_of([r for r in select(budget_rows, domain=domain, task="standard") if r["curve"]]).items()
        ):
            latest = max(r["run"] for r in group)
            last = [r for r in group if r["run"] == latest]
            out[(domain, label)] = (
                last[0]["curve"],
                float(np.mean([r["score"] for r in last])),
                last[0]["seed"],
                final_error(last[0]),
            )
    return out


def half_budget_error(rows, domain, label, seed, steps):
    """`final_error` of the study's BC run of the same policy and seed with half the steps, or None."""
    found = [
        r
        for r in groups_of(
            [r for r in select(rows, domain=domain, algorithm="bc", task="standard", seed=seed) if r["curve"]]
        ).get(label, [])
        if 2 * r["curve"][-1][0] == steps
    ]
    return final_error(found[-1]) if found else None


def last_doubling(curve):
    """(held-out MSE around the middle of a run, at its end, their relative fall) of a curve [[step, training loss, held-out MSE]]:
    the means of the evaluations in (0.4, 0.5] and (0.9, 1] of its steps, the last doubling of the steps; Nones where one is empty."""
    n = curve[-1][0]
    mid, end = ([m for step, _, m in curve if lo * n < step <= hi * n] for lo, hi in ((0.4, 0.5), (0.9, 1.0)))
    if not mid or not end:
        return None, None, None
    return float(np.mean(mid)), float(np.mean(end)), float((np.mean(mid) - np.mean(end)) / np.mean(mid))


def bc_budget_table(budget_rows, rows):
    """Markdown of the downstream budget curves (`bc_budget_curves`), after a blank line, with the raw MLP's curves (the study's
    BC runs, `rows`, mean over seeds) as the reference; empty without budget runs."""
    if not (curves := bc_budget_curves(budget_rows)):
        return ""
    lines = [
        "",
        "## Downstream budget: behaviour cloning's held-out error against BC steps",
        "",
        "One BC run per policy (one seed) at twice the study's steps. Within it: the held-out action MSE, the mean of the evaluations in "
        "0.4-0.5 of its steps and in its last tenth, and its fall over that last doubling (with a decaying learning rate the end of any "
        "curve flattens, so this says little there). Against the study: the final held-out MSE (each run's own, the one study.py's verdict "
        "reads) of the study's run of the same policy and seed with half the steps, and this run's final one's fall from it: the study's "
        "budget is flat when it is less than 5%. Score: the standard "
        "task, closed loop, that seed's rollouts.",
        "",
        "| Domain | Policy | Steps | Held-out MSE, middle | end | Fall over the last doubling | Flat | The study's run, half the steps | "
        "Fall from it | Study's budget flat | Score |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]

    def cells(mid, end, fall):
        return (
            " | ".join("—" if x is None else f"{x:.4f}" for x in (mid, end))
            + f" | {'—' if fall is None else f'{100 * fall:.1f}%'}"
            + f" | {'—' if fall is None else 'yes' if fall < 0.05 else 'no'}"
        )

    for (domain, label), (curve, score, seed, final) in curves.items():
        half = half_budget_error(rows, domain, label, seed, curve[-1][0])
        fall = None if half is None else (half - final) / half
        against = "— | — | —" if half is None else f"{half:.4f} | {100 * fall:.1f}% | {'yes' if fall < 0.05 else 'no'}"
        lines.append(f"| {domain} | {label} | {curve[-1][0]} | {cells(*last_doubling(curve))} | {against} | {score:.3f} |")
    for domain in sorted({d for d, _ in curves}):
        mlp = {
            (r["run"], r["seed"]): r["curve"]
            for r in select(rows, domain=domain, algorithm="bc", task="standard", method="mlp")
            if r["curve"]
        }
        if found := [x for x in map(last_doubling, mlp.values()) if x[0] is not None]:
            mid, end = np.mean([x[0] for x in found]), np.mean([x[1] for x in found])
            lines.append(
                f"| {domain} | mlp (the study's BC runs, mean of {len(found)} seeds) | {next(iter(mlp.values()))[-1][0]} | "
                f"{cells(mid, end, (mid - end) / mid)} | — | — | — | — |"
            )
    return "\n".join(lines) + "\n"


def recipe_curves(recipe_rows):
    """{(domain, policy, recipe): (steps, held-out MSE per step (mean over seeds), rows of the standard task)} of the recipe runs."""
    out = {}
    for r in select(recipe_rows, task="standard"):
        if r["curve"]:
            label = next(iter(groups_of([r])))
            out.setdefault((r["domain"], label, r["recipe"]), []).append(r)
    return {key: (*mean_curve(group), group) for key, group in sorted(out.items())}


def mean_curve(rows):
    """(steps, held-out MSE at each step, the mean over the rows' runs and seeds) of rows with a curve."""
    by_step = {}
    for r in {(r["run"], r["seed"]): r for r in rows}.values():
        for step, _, mse in r["curve"]:
            by_step.setdefault(step, []).append(mse)
    steps = sorted(by_step)
    return steps, [float(np.mean(by_step[k])) for k in steps]


def recipe_table(recipe_rows, reps, seed):
    """Markdown of the fine-tuning recipes at equal steps, after a blank line; empty without recipe runs."""
    if not (curves := recipe_curves(recipe_rows)):
        return ""
    lines = [
        "",
        "## Fine-tuning recipes at equal steps (behaviour cloning, standard task)",
        "",
        "Held-out action MSE at the end (mean over seeds; with the dataset's and with the policy's own past actions) and the closed-loop "
        "score, mean over seeds [95% CI].",
        "",
        "| Domain | Policy | Recipe | Steps | Seeds | Held-out MSE | with its own past actions | Score |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for (domain, label, recipe), (steps, mse, group) in curves.items():
        own = [r["held_out_mse_own"] for r in group if r["held_out_mse_own"] is not None]
        m = score_matrix(group)
        lines.append(
            f"| {domain} | {label} | {recipe} | {steps[-1]} | {len({r['seed'] for r in group})} | {mse[-1]:.4f} | "
            f"{f'{np.mean(own):.4f}' if own else '—'} | {cell(None if m is None else estimate(m, 'mean', reps, seed))} |"
        )
    return "\n".join(lines) + "\n"


def zeroshot_table(zeroshot):
    """Markdown of Figure 2b's numbers (`zeroshot_errors`)."""
    errs = zeroshot_errors(zeroshot)
    lines = [
        "## Figure 2b: zero-shot modality prediction, multi-domain models",
        "",
        "MSE in mu-law space, mean over domains [mean of the per-domain 95% bootstrap bounds].",
        "",
        "| Model | AP | FP | IP |",
        "| --- | --- | --- | --- |",
    ]
    for name in [o for o in objective_order(set(errs) - set(REFERENCES)) + list(REFERENCES) if o in errs]:
        lines.append(f"| {name} | {' | '.join(cell(errs[name].get(t)) for t in ('AP', 'FP', 'IP'))} |")
    return "\n".join(lines) + "\n"


AGGREGATE = {
    "component level (C-BERT full)": dict(method="pretrained", objective="c-bert", finetune="full", multi_domain=True),
    "modality level (MTM full)": dict(method="pretrained", objective="mtm", finetune="full", multi_domain=True),
    "no pre-training": dict(method="scratch"),
    "raw MLP": dict(method="mlp"),
}  # the aggregate's policies; Table 1's: all but scratch


def aggregate_rows(rows):
    """({policy: its rows}, [policies left out]): the aggregate compares policies on the same settings (domain, algorithm, task,
    variant) only, those that Table 1's three policies have all run; a policy that lacks some of them (no pre-training runs on
    hopper alone) is left out rather than set against policies scored on more domains."""
    setting = lambda r: (r["domain"], r["algorithm"], r["task"], r["variant"])  # noqa: E731
    found = {k: rs for k, want in AGGREGATE.items() if (rs := select(rows, **want))}
    core = [{setting(r) for r in rs} for k, rs in found.items() if AGGREGATE[k]["method"] != "scratch"]  # Table 1's three
    common = set.intersection(*core) if core else set()
    kept = {k: [r for r in rs if setting(r) in common] for k, rs in found.items() if common <= {setting(r) for r in rs}}
    return kept, [k for k in found if k not in kept]


def aggregate_table(rows, reps, seed):
    """Markdown of the aggregate over domains (`aggregate_rows`: the settings Table 1's three policies share), after a blank line: per
    policy, IQM and mean [95% stratified bootstrap CI] of each task's settings pooled over those domains, and of every setting (the figure's
    left panel); empty with fewer than two shared domains."""
    kept, left_out = aggregate_rows(rows)
    shared = sorted({r["domain"] for rs in kept.values() for r in rs})
    if len(shared) < 2:
        return ""
    lines = [
        "",
        "## Aggregate over domains (Figure 2a style)",
        "",
        f"Over {', '.join(shared)}: the BC settings Table 1's three policies have all run, pooled per task (a column of rliable's matrix is one "
        "domain's setting: 1 per domain for the standard task, 11 for sensor failure, 4 for dynamics change; a row one seed), IQM and mean "
        "[95% stratified bootstrap CI]. Every setting weighs each of them alike, so sensor failure holds 11 of its 16 columns per domain "
        "(aggregate.png's left panel)." + (f" Left out, run on fewer settings: {', '.join(left_out)}." if left_out else ""),
        "",
        "| Policy | Metric | Standard | Sensor failure | Dynamics change | Every setting |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, rs in kept.items():
        mats = [score_matrix(select(rs, task=task)) for task in ("standard", "sensor_failure", "dynamics_change")] + [
            score_matrix(rs)
        ]
        for metric in ("iqm", "mean"):
            lines.append(
                f"| {name} | {metric.upper() if metric == 'iqm' else metric} | "
                + " | ".join("—" if m is None else cell(estimate(m, metric, reps, seed)) for m in mats)
                + " |"
            )
    return "\n".join(lines) + "\n"


def figures(rows, zeroshot, out, reps, seed, budget_rows=(), recipe_rows=(), points=(), diagnostics=None):
    """Figures 2a, 2b, 3a, 3b (the reference policies as black lines), the held-out BC curves and the
    downstream budget curves (`budget_rows`), the pre-training budget curve (`points`, `diagnostics`: `curve_points`, `embedding_diagnostics`),
    the per-sensor heatmap and the aggregate over domains as PNG files; methods without runs are left out of a figure."""
    diagnostics = diagnostics or {}
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import library as rly

    written = []
    # 2a: IQM per objective, multi-domain pre-training, full fine-tuning, all domains and tasks
    est = {
        o: estimate(m, "iqm", reps, seed)
        for o in objective_order(r["objective"] for r in rows)
        if (m := score_matrix(select(rows, method="pretrained", objective=o, finetune="full", multi_domain=True))) is not None
    }
    if est:
        fig, ax = plt.subplots(figsize=(6, 3))
        names = list(est)
        ax.barh(
            names,
            [est[n][0] for n in names],
            xerr=np.array([[est[n][0] - est[n][1], est[n][2] - est[n][0]] for n in names]).T,
            color=[objective_colour(n) for n in names],
        )
        for ref, style in (("zero-action", "--"), ("dataset-mean-action", ":")):
            if (m := score_matrix(select(rows, method=ref))) is not None:
                ax.axvline(estimate(m, "iqm", reps, seed)[0], color="k", linestyle=style, lw=1, label=ref.replace("-", " "))
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
        ax.set_xlabel("IQM of expert-normalised score (95% CI)")
        ax.set_title("Figure 2a: pre-training objectives, full fine-tuning")
        fig.tight_layout(), fig.savefig(os.path.join(out, "fig2a_objectives.png"), dpi=100), plt.close(fig)
        written.append("fig2a_objectives.png")
    # 2b: zero-shot errors per objective, the references as lines
    errs = zeroshot_errors(zeroshot)
    if errs:
        fig, axes = plt.subplots(1, 3, figsize=(10, 3))
        for ax, task in zip(axes, ("AP", "FP", "IP")):
            names = [o for o in objective_order(set(errs) - set(REFERENCES)) if task in errs.get(o, {})]
            m, lo, hi = (np.array([errs[o][task][i] for o in names]) for i in range(3))
            ax.bar(names, m, yerr=np.array([m - lo, hi - m]), color=[objective_colour(n) for n in names])
            for ref, style in zip(REFERENCES, ("--", ":")):
                if task in errs.get(ref, {}):
                    ax.axhline(errs[ref][task][0], color="k", linestyle=style, label=ref)
            ax.set_title(f"{task} error"), ax.tick_params(axis="x", rotation=45)
        axes[0].set_ylabel("MSE, mu-law space (95% CI)")
        if axes[0].get_legend_handles_labels()[0]:
            axes[0].legend(fontsize=7)
        fig.suptitle("Figure 2b: zero-shot prediction"), fig.tight_layout()
        fig.savefig(os.path.join(out, "fig2b_zeroshot.png"), dpi=100), plt.close(fig)
        written.append("fig2b_zeroshot.png")
    # 3a / 3b: performance profiles of imitation learning (every BC task), C-BERT against the baselines
    taus = np.linspace(0.0, 1.5, 31)
    bert = dict(method="pretrained", objective="c-bert")
    for name, groups in (
        (
            "fig3a_finetuning.png",
            {
                "full": bert | dict(finetune="full", multi_domain=True),
                "last-layer": bert | dict(finetune="last-layer", multi_domain=True),
                "probe": bert | dict(finetune="probe", multi_domain=True),
                "raw MLP": dict(method="mlp"),
            },
        ),
        (
            "fig3b_pretraining.png",
            {
                "multi-domain": bert | dict(finetune="full", multi_domain=True),
                "single-domain": bert | dict(finetune="full", multi_domain=False),
                "no pre-training": dict(method="scratch"),
                "raw MLP": dict(method="mlp"),
            },
        ),
    ):
        mats = {k: m for k, want in groups.items() if (m := score_matrix(select(rows, algorithm="bc", **want))) is not None}
        if not mats:
            continue
        refs = {
            k: m
            for k in ("zero-action", "dataset-mean-action")
            if (m := score_matrix(select(rows, algorithm="bc", method=k))) is not None
        }
        np.random.seed(seed)
        profiles, cis = rly.create_performance_profile(mats | refs, taus, reps=reps)
        fig, ax = plt.subplots(figsize=(6, 4))
        for k in mats:
            ax.plot(taus, profiles[k], label=k)
            ax.fill_between(taus, cis[k][0], cis[k][1], alpha=0.15)
        for k, style in zip(refs, ("--", ":")):  # the reference policies, as lines
            ax.plot(taus, profiles[k], color="k", linestyle=style, lw=1, label=k.replace("-", " "))
        ax.set_xlabel("expert-normalised score τ"), ax.set_ylabel("fraction of runs with score > τ"), ax.legend()
        ax.set_title("Figure 3a: fine-tuning" if "3a" in name else "Figure 3b: pre-training data")
        fig.tight_layout(), fig.savefig(os.path.join(out, name), dpi=100), plt.close(fig)
        written.append(name)
    # the pre-training budget: validation CE and zero-shot FP / IP error against steps, the zero-shot references as lines
    if curves := budget_curves(zeroshot):
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
        for i, ((objective, _), curve) in enumerate(curves.items()):
            steps = [c[0] for c in curve]
            axes[0].plot(steps, [np.nan if c[1] is None else c[1] for c in curve], marker=".", color=f"C{i}", label=objective)
            for task, style in (("FP", "-"), ("IP", "--")):
                axes[1].plot(
                    steps,
                    [c[2].get(task, np.nan) for c in curve],
                    marker=".",
                    color=f"C{i}",
                    linestyle=style,
                    label=f"{objective} {task}",
                )
        errs = zeroshot_errors(zeroshot)
        for ref, color in zip(REFERENCES, ("0.3", "0.6")):
            for task, style in (("FP", "-"), ("IP", "--")):
                if task in errs.get(ref, {}):
                    axes[1].axhline(errs[ref][task][0], color=color, linestyle=style, lw=1, label=f"{ref} {task}")
        axes[0].set_xlabel("pre-training step"), axes[0].set_ylabel("validation CE"), axes[0].legend(fontsize=7)
        axes[1].set_xlabel("pre-training step"), axes[1].set_ylabel("zero-shot MSE, mu-law space"), axes[1].legend(fontsize=6)
        fig.suptitle("Pre-training budget"), fig.tight_layout()
        fig.savefig(os.path.join(out, "pretraining_budget.png"), dpi=100), plt.close(fig)
        written.append("pretraining_budget.png")
    # held-out (open-loop) action error of behaviour cloning against training steps, mean over seeds and domains
    curves = {
        label: mean_curve(group)
        for label, group in groups_of([r for r in select(rows, algorithm="bc", task="standard") if r["curve"]]).items()
    }
    if curves:
        fig, ax = plt.subplots(figsize=(6, 4))
        for i, (label, (steps, mse)) in enumerate(sorted(curves.items())):
            ax.plot(steps, mse, marker=".", label=label, color=plt.cm.tab20(i % 20))  # more lines than tab10 has colours
        (
            ax.set_xlabel("behaviour-cloning step"),
            ax.set_ylabel("held-out action MSE (open loop)"),
            ax.set_xscale("log"),
            ax.set_yscale("log"),
            ax.legend(fontsize=7),
        )
        ax.set_title("Behaviour cloning: held-out error")
        fig.tight_layout(), fig.savefig(os.path.join(out, "bc_held_out_curves.png"), dpi=100), plt.close(fig)
        written.append("bc_held_out_curves.png")
    # the downstream budget: held-out error of the longer BC runs against steps, the raw MLP's as a line
    if curves := bc_budget_curves(budget_rows):
        fig, ax = plt.subplots(figsize=(6, 4))
        for i, ((domain, label), (curve, *_)) in enumerate(curves.items()):
            ax.plot(
                [c[0] for c in curve],
                [c[2] for c in curve],
                marker=".",
                color=f"C{i}",
                label=f"{label} ({domain})" if len({d for d, _ in curves}) > 1 else label,
            )
        mlp = [
            r["held_out_mse"]
            for r in select(rows, algorithm="bc", task="standard", method="mlp")
            if r["held_out_mse"] is not None
        ]
        if mlp:
            ax.axhline(np.mean(mlp), color="k", linestyle="--", lw=1, label="raw MLP at the end of its BC")
        (
            ax.set_xlabel("behaviour-cloning step"),
            ax.set_ylabel("held-out action MSE (open loop)"),
            ax.set_xscale("log"),
            ax.set_yscale("log"),
            ax.legend(fontsize=7),
        )
        ax.set_title("Downstream budget: held-out error of longer BC runs")
        fig.tight_layout(), fig.savefig(os.path.join(out, "bc_budget.png"), dpi=100), plt.close(fig)
        written.append("bc_budget.png")
    # the pre-training budget curve: validation CE, zero-shot error and hopper BC against epochs
    if points:
        fig, axes = plt.subplots(1, 3, figsize=(12, 3.3))
        epochs = [p[0] for p in points]
        axes[0].plot(epochs, [p[3] for p in points], marker="o")
        axes[0].set_ylabel("validation CE")
        for task in ("AP", "FP", "IP"):
            axes[1].plot(epochs, [p[5].get(task, np.nan) for p in points], marker="o", label=task)
        axes[1].set_ylabel("zero-shot MSE, mu-law space"), axes[1].legend(fontsize=7)
        axes[2].plot(epochs, [p[6].get("held_out_mse", np.nan) for p in points], marker="o", color="C3", label="held-out MSE")
        axes[2].set_ylabel("BC held-out action MSE (seed 1)")
        twin = axes[2].twinx()
        for k, style in (("standard", "-"), ("sensor_failure", "--"), ("dynamics_change", ":")):
            twin.plot(
                epochs,
                [p[6].get(k, np.nan) for p in points],
                marker=".",
                color="C2",
                linestyle=style,
                label=k.replace("_", " "),
            )
        twin.set_ylabel("BC score (seed 1)"), twin.legend(fontsize=6, loc="upper right")
        for ax in axes:
            (
                ax.set_xscale("log", base=2),
                ax.set_xlabel("pre-training epochs"),
                ax.set_xticks(epochs, [f"{e:g}" for e in epochs]),
            )
            # set, not autoscaled: a panel whose points are all missing has no data to scale
            ax.set_xlim(min(epochs) / 1.25, max(epochs) * 1.25)
        fig.suptitle("Pre-training budget curve: C-BERT, all four domains"), fig.tight_layout()
        fig.savefig(os.path.join(out, "pretraining_curve.png"), dpi=100), plt.close(fig)
        written.append("pretraining_curve.png")
    # what the bin embeddings became at each budget: adjacent bins' cosine along the bins beside how often the data visits them, and
    # the cosine between every two bins; the bin of 0 (the paper's failed-sensor value) marked in both
    if diags := [(p[0], diagnostics[p[1]]) for p in points if diagnostics.get(p[1])]:
        fig, axes = plt.subplots(len(diags), 2, figsize=(11, 3.2 * len(diags)), squeeze=False)
        for (epochs, d), (left, right) in zip(diags, axes):
            left.plot(np.arange(1, len(d["adjacent"]) + 1), d["adjacent"], lw=0.6, color="C0", label="cos(bin, bin - 1)")
            left.axvline(d["zero_bin"], color="k", linestyle="--", lw=1, label=f"bin of 0 ({d['zero_bin']})")
            left.set_ylim(-0.4, 1.0), left.set_xlabel("bin index"), left.set_ylabel("cosine of adjacent bins", color="C0")
            if d["usage"] is not None:
                twin = left.twinx()
                twin.fill_between(np.arange(len(d["usage"])), d["usage"], color="C1", alpha=0.35, lw=0)
                twin.set_yscale("log"), twin.set_ylim(1e-7, 1), twin.set_ylabel("share of the data's tokens", color="C1")
            left.legend(fontsize=6, loc="lower left")
            left.set_title(
                f"{epochs:g} epochs: adjacent bins (mean norm {d['bin_norm']:.3f}, init {d['init_norm']:.3f})", fontsize=9
            )
            im = right.imshow(d["similarity"], vmin=-1, vmax=1, cmap="RdBu_r", origin="lower")
            right.axvline(d["zero_bin"], color="k", lw=0.6), right.axhline(d["zero_bin"], color="k", lw=0.6)
            right.set_title(f"{epochs:g} epochs: cosine between every two bins (lines: the bin of 0)", fontsize=9)
            fig.colorbar(im, ax=right, fraction=0.046)
        fig.tight_layout(), fig.savefig(os.path.join(out, "bin_embeddings.png"), dpi=90), plt.close(fig)
        written.append("bin_embeddings.png")
    # which failed sensor hurts which policy: the score per sensor, domain by domain
    sensor = select(rows, task="sensor_failure", algorithm="bc")
    if panels := [(d, g) for d in DOMAINS if (g := groups_of(select(sensor, domain=d)))]:
        from common import DOMAINS as SPECS  # the sensors' names

        # one row per policy in every panel (blank where a domain lacks it), one colour scale (0 to 1, higher values capped, each printed)
        labels = sorted({lab for _, groups in panels for lab in groups})
        fig, axes = plt.subplots(
            1, len(panels), figsize=(3.4 * len(panels) + 2.5, 0.4 * len(labels) + 2.2), squeeze=False, sharey=True
        )
        for ax, (domain, groups) in zip(axes[0], panels):
            names = SPECS[domain].obs_names
            sensors = sorted({int(r["variant"].split("_")[1]) for r in select(sensor, domain=domain)})
            grid = np.array(
                [
                    [
                        np.mean([r["score"] for r in groups.get(lab, []) if r["variant"] == f"sensor_{i}"] or [np.nan])
                        for i in sensors
                    ]
                    for lab in labels
                ]
            )
            im = ax.imshow(np.clip(grid, 0, 1), vmin=0, vmax=1, cmap="viridis", aspect="auto")
            ax.set_xticks(range(len(sensors)), [names[i] for i in sensors], rotation=90, fontsize=6)
            ax.set_yticks(range(len(labels)), labels, fontsize=7), ax.set_title(domain)
            for (i, j), v in np.ndenumerate(grid):
                if np.isfinite(v):
                    ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=5, color="w" if v < 0.5 else "k")
        fig.colorbar(im, ax=axes[0].tolist(), fraction=0.02, label="expert-normalised score, mean over seeds (capped at 1)")
        fig.suptitle("Sensor failure: the score with each sensor failed (reading 0)")
        fig.savefig(os.path.join(out, "sensor_heatmap.png"), dpi=100, bbox_inches="tight"), plt.close(fig)
        written.append("sensor_heatmap.png")
    # Figure 2a-style aggregate over the domains and tasks every policy shown has run: IQM per policy, and the performance profiles of every run
    kept, left_out = aggregate_rows(rows)
    mats = {k: m for k, rs in kept.items() if (m := score_matrix(rs)) is not None}
    shared = sorted({r["domain"] for rs in kept.values() for r in rs})
    if len(shared) > 1 and mats:
        fig, (left, right) = plt.subplots(1, 2, figsize=(11, 3.6))
        est = {k: estimate(m, "iqm", reps, seed) for k, m in mats.items()}
        names = list(est)
        left.barh(
            names,
            [est[n][0] for n in names],
            xerr=np.array([[est[n][0] - est[n][1], est[n][2] - est[n][0]] for n in names]).T,
            color=[f"C{i}" for i in range(len(names))],
        )
        (
            left.set_xlabel("IQM of expert-normalised score (95% stratified bootstrap CI)"),
            left.set_title("Every domain and task they share", fontsize=9),
        )
        np.random.seed(seed)
        profiles, cis = rly.create_performance_profile(mats, taus, reps=reps)
        for i, k in enumerate(mats):
            right.plot(taus, profiles[k], color=f"C{i}", label=k)
            right.fill_between(taus, cis[k][0], cis[k][1], color=f"C{i}", alpha=0.15)
        (
            right.set_xlabel("expert-normalised score τ"),
            right.set_ylabel("fraction of runs with score > τ"),
            right.legend(fontsize=7),
        )
        (
            fig.suptitle(
                f"Aggregate over {', '.join(shared)}"
                + (f" (left out, run on fewer settings: {', '.join(left_out)})" if left_out else ""),
                fontsize=10,
            ),
            fig.tight_layout(),
        )
        fig.savefig(os.path.join(out, "aggregate.png"), dpi=100), plt.close(fig)
        written.append("aggregate.png")
    # the fine-tuning recipes: held-out error against steps, mean over seeds
    if curves := recipe_curves(recipe_rows):
        fig, ax = plt.subplots(figsize=(7, 4))
        for i, ((domain, label, recipe), (steps, mse, _)) in enumerate(curves.items()):
            ax.plot(
                steps,
                mse,
                marker=".",
                color=f"C{i}",
                label=f"{label}: {recipe}" + (f" ({domain})" if len({k[0] for k in curves}) > 1 else ""),
            )
        (
            ax.set_xlabel("behaviour-cloning step"),
            ax.set_ylabel("held-out action MSE (open loop)"),
            ax.set_yscale("log"),
            ax.legend(fontsize=6),
        )
        ax.set_title("Fine-tuning recipes at equal steps (mean over seeds)")
        fig.tight_layout(), fig.savefig(os.path.join(out, "bc_recipes.png"), dpi=100), plt.close(fig)
        written.append("bc_recipes.png")
    return written


def animation(videos: list, path: str, seconds: float, fps: float, scale: float):
    """Tile labelled videos [(label, mp4)] side by side into a looping GIF at `path`, each sampled at `fps` for `seconds` from its
    start, its label above and the time below it ("ended" once an episode is over and its last frame held); one palette for all
    frames. Returns the number of frames."""
    import imageio
    from PIL import Image, ImageDraw, ImageFont

    n, clips = int(round(seconds * fps)), []
    for label, video in videos:
        reader = imageio.get_reader(video)
        rate, frames = float(reader.get_meta_data()["fps"]), []
        for k, frame in enumerate(reader):  # keep only the frames shown
            if len(frames) < n and k >= round(len(frames) * rate / fps):
                frames.append(
                    Image.fromarray(frame).resize((int(frame.shape[1] * scale), int(frame.shape[0] * scale)), Image.LANCZOS)
                )
        reader.close()
        if not frames:
            raise SystemExit(f"error: {video} has no frames")
        clips.append((label, frames))
    font = ImageFont.load_default(size=max(10, int(28 * scale)))
    tile_w, tile_h = max(f[0].width for _, f in clips), max(f[0].height for _, f in clips)
    band = int(font.size * 1.6)
    sheet = []
    for i in range(n):
        canvas = Image.new("RGB", (tile_w * len(clips), tile_h + 2 * band), "white")
        draw = ImageDraw.Draw(canvas)
        for j, (label, frames) in enumerate(clips):
            k = min(i, len(frames) - 1)  # an ended episode holds its last frame
            canvas.paste(frames[k], (j * tile_w, band))
            draw.text((j * tile_w + 4, band * 0.2), label, fill="black", font=font)
            when = f"t = {k / fps:.1f} s" + (" (ended)" if k < i else "")
            draw.text((j * tile_w + 4, band + tile_h + band * 0.2), when, fill="firebrick" if k < i else "black", font=font)
        sheet.append(canvas)
    picked = sheet[:: max(1, len(sheet) // 16)] + sheet[-1:]  # one palette, from frames spread over the whole animation
    montage = Image.new("RGB", (sheet[0].width, sheet[0].height * len(picked)))
    for k, frame in enumerate(picked):
        montage.paste(frame, (0, k * sheet[0].height))
    palette = montage.quantize(colors=128, method=Image.Quantize.MEDIANCUT)
    gif = [f.quantize(palette=palette, dither=Image.Dither.NONE) for f in sheet]
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    gif[0].save(path, save_all=True, append_images=gif[1:], duration=int(round(1000 / fps)), loop=0, optimize=True)
    return len(gif)


def dataset_report(folder: str, out: str):
    """Markdown table of each dataset's statistics beside its references, and a PNG of the SAC agents' learning curves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = [
        "| domain | transitions | episodes (ended by termination) | mean episode length | dataset mean return | expert return | "
        "zero-action return | random return | agents x steps | backend | wall time |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    paths = [(d, os.path.join(folder, f"{d}.npz")) for d in DOMAINS if os.path.exists(os.path.join(folder, f"{d}.npz"))]
    fig, axes = plt.subplots(1, len(paths), figsize=(4 * len(paths), 3.5), squeeze=False)
    for ax, (domain, path) in zip(axes[0], paths):
        with np.load(path) as f:
            m = json.loads(str(f["metadata"]))
            lengths, terminated = f["episode_lengths"], int(f["terminals"].sum())
        zero = m.get("zero_action_return")
        lines.append(
            f"| {domain} | {m['num_transitions']:,} | {m['num_episodes']} ({terminated}) | {lengths.mean():.0f} | {m['dataset_mean_return']:.0f} | "
            f"{m['expert_return']:.0f} | {'-' if zero is None else f'{zero:.0f}'} | {m['random_return']:.0f} | "
            f"{len(m['seeds'])} x {m['steps_per_agent']:,} | {m['backend']} | {m['wall_time_s'] / 60:.0f} min |"
        )
        A = len(m["seeds"])
        curve = m["learning_curve"]  # [env steps, returns of the A agents then zero action and random, their lengths]
        steps = np.array([c[0] for c in curve])
        returns = np.array([[np.nan if r is None else r for r in c[1][:A]] for c in curve], dtype=float)
        for a in range(A):
            ax.plot(steps, returns[:, a], color="C0", alpha=0.35, lw=1)
        ax.plot(
            steps, np.nanmean(returns, 1), color="C0", marker=".", label=f"SAC, mean of {A} (expert {m['expert_return']:.0f})"
        )
        for ref, color in (("zero_action_return", "C3"), ("random_return", "C7")):
            if m.get(ref) is not None:
                ax.axhline(
                    m[ref], color=color, ls="--", lw=1, label=f"{ref.replace('_return', '').replace('_', '-')} {m[ref]:.0f}"
                )
        ax.set_title(f"{domain} ({m['backend']})"), ax.set_xlabel("environment steps per agent"), ax.legend(fontsize=7)
    axes[0][0].set_ylabel("deterministic evaluation return")
    os.makedirs(out, exist_ok=True)
    fig.tight_layout(), fig.savefig(os.path.join(out, "learning_curves.png"), dpi=100), plt.close(fig)
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    args = tyro.cli(Args)
    if args.animate:
        pairs = [a.split("=", 1) for a in args.animate]
        if bad := [a for a, p in zip(args.animate, pairs) if len(p) != 2 or not os.path.isfile(p[1])]:
            raise SystemExit(f"error: --animate takes LABEL=VIDEO pairs of existing files; not one: {bad[0]!r}")
        path = os.path.join(args.out, args.animation_name)
        count = animation(pairs, path, args.animation_seconds, args.animation_fps, args.animation_scale)
        print(
            f"{len(pairs)} videos, {count} frames at {args.animation_fps:g} fps -> {path} ({os.path.getsize(path) / 1e6:.2f} MB)"
        )
        raise SystemExit(0)
    if args.datasets:
        if not glob.glob(os.path.join(args.datasets, "*.npz")):
            raise SystemExit(f"error: no datasets in {args.datasets}")
        md = dataset_report(args.datasets, args.out)
        with open(os.path.join(args.out, "datasets.md"), "w") as f:
            f.write(md)
        print(md + f"-> {os.path.join(args.out, 'datasets.md')}, {os.path.join(args.out, 'learning_curves.png')}")
        raise SystemExit(0)
    rows, zeroshot = load_runs(args.runs, args.exp_prefix, args.run_dirs)
    curve_rows, curve_zeroshot = load_runs(args.runs, args.exp_prefix, args.curve_dirs) if args.curve_dirs else ([], [])
    if not rows and not zeroshot:
        raise SystemExit(f"error: no scores.json or zeroshot.json under {args.runs}")
    prefixes = {
        **({args.bc_budget: "budget"} if args.bc_budget else {}),
        **({args.recipe: "recipe"} if args.recipe else {}),
        **KINDS,
    }
    kind = [next((k for p, k in prefixes.items() if r["exp_name"].startswith(p)), "study") for r in rows]
    parts = {
        want: [r for r, k in zip(rows, kind) if k == want]
        for want in ("budget", "recipe", "curve", "mlp-tuning", "control", "sensor", "study")
    }
    rows = parts["study"]
    pre = pretraining_runs(args.runs, [*args.run_dirs, *args.curve_dirs])
    points = curve_points(pre, rows + parts["curve"] + curve_rows, zeroshot + curve_zeroshot)
    diagnostics = {
        p[1]: embedding_diagnostics(os.path.join(p[1], "checkpoint.pt"))
        for p in points
        if os.path.exists(os.path.join(p[1], "checkpoint.pt"))
    }
    os.makedirs(args.out, exist_ok=True)
    md = (
        tables(rows, args.reps, args.seed, paper_results(args.paper))
        + aggregate_table(rows, args.reps, args.seed)
        + ("\n" + zeroshot_table(zeroshot) if zeroshot else "")
        + budget_table(zeroshot)
        + curve_table(points, diagnostics)
        + bc_budget_table(parts["budget"], rows)
        + recipe_table(parts["recipe"], args.reps, args.seed)
        + mlp_tuning_table(parts["mlp-tuning"], args.reps, args.seed)
        + control_table(rows, parts["control"], args.reps, args.seed)
        + sensor_protocol_table(rows, parts["control"], parts["sensor"], args.reps, args.seed)
    )
    with open(os.path.join(args.out, "tables.md"), "w") as f:
        f.write(md)
    written = figures(rows, zeroshot, args.out, args.reps, args.seed, parts["budget"], parts["recipe"], points, diagnostics)
    print(md)
    print(
        f"{len(rows)} scores from {len({r['run'] for r in rows})} downstream runs, {len({r['run'] for r in parts['budget']})} downstream budget runs, "
        f"{len({r['run'] for r in parts['recipe']})} recipe runs, {len(points)} points of the pre-training budget curve, "
        f"{len(zeroshot)} zero-shot runs -> "
        f"{os.path.join(args.out, 'tables.md')}, {', '.join(written) or 'no figures'}"
    )
