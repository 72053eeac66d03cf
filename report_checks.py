"""The study's own checks from its runs, beside the paper's report (report.py): the pre-training budget curve, the downstream
budget check, the fine-tuning recipes, the raw MLP's depth per domain, the MLP at the transformers' budget, the sensor protocols,
open loop against closed loop, the per-sensor heatmap and the bin embeddings; also the policies' animation (docs/results.md) and the dataset report.

Each kind of run comes in its own folders, as study.py's plan names them (`--curve-dirs`, `--budget-dirs`, ...): the plan knows
which of its steps a run was recognised in, by what the run recorded; this file reads no run's name. `--run-dirs` are the paper's
runs (report.py's), the reference rows of several checks.

    python report_checks.py --runs study_runs --out report --run-dirs ... --sensor-dirs ...
    python report_checks.py --animate "SAC expert=videos/<collect run>/hopper_expert.mp4" "C-BERT=videos/<bc run>/standard_seed1.mp4" --out docs
    python report_checks.py --datasets data/demo --out data/demo
"""

import glob
import json
import os
from dataclasses import dataclass

import numpy as np
import tyro

from report import DOMAINS, cell, estimate, groups_of, load_runs, mean_cell, read_json, score_matrix, select, zeroshot_errors


@dataclass
class Args:
    runs: str = "runs"
    """folder searched (recursively) for the runs"""
    out: str = "report"
    """where the tables (checks.md) and figures (PNG) go"""
    reps: int = 2000
    """bootstrap resamples"""
    seed: int = 0
    """seed of the bootstrap"""
    run_dirs: tuple[str, ...] = ()
    """the paper's runs (report.py's): the study's policies the checks compare against"""
    curve_dirs: tuple[str, ...] = ()
    """the pre-training budget curve's runs (its pre-trainings, their zero-shot and BC runs)"""
    budget_dirs: tuple[str, ...] = ()
    """the downstream budget check's runs (BC at twice the study's steps)"""
    recipe_dirs: tuple[str, ...] = ()
    """the fine-tuning recipes' runs (BC at equal steps)"""
    tuning_dirs: tuple[str, ...] = ()
    """the raw MLP's depth runs (2 and 3 hidden layers, the standard task)"""
    control_dirs: tuple[str, ...] = ()
    """the raw MLP at the transformers' budget"""
    sensor_dirs: tuple[str, ...] = ()
    """the sensor protocols' runs (saved policies evaluated with the failed sensor reading its mean, or MASK)"""
    copycat_dirs: tuple[str, ...] = ()
    """the copycat runs: saved policies driven with other actions in their windows (--window-actions), and BC with the past actions
    masked or dropped out (--past-actions)"""
    datasets: str | None = None
    """instead: a folder of collect_sac.py datasets, summarised as a table and learning curves"""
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
            out.setdefault((r["domain"], label, recipe_label(r["args"])), []).append(r)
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


PAST_ACTIONS = (
    ("kept", "keep"),
    ("masked", "mask"),
    ("dropped out", "dropout"),
)  # --past-actions, as the copycat table names it


def copycat_tables(rows, copycat_dirs, copycat_rows, reps, seed):
    """Markdown of the copycat checks: each saved C-BERT policy driving with its own past actions in its windows against another
    policy's actions written there (--window-actions, standard task); then the policies fine-tuned with their past actions kept (the
    paper's windows), masked or dropped out, beside the raw MLP and the references, per domain and pooled over those domains."""
    diagnostic = {}  # (domain, writer) -> ({seed: own score}, {seed: score with the writer's actions}), both from the same run
    for d in copycat_dirs:
        if (out := read_json(os.path.join(d, "scores.json"))) is None or not out.get("window_actions_scores"):
            continue
        writer = "mean" if out["window_actions_scores"][0]["window_actions"] == "mean" else "mlp"
        own, written = diagnostic.setdefault((out["domain"], writer), ({}, {}))
        for seeds, scores in ((own, out["scores"]), (written, out["window_actions_scores"])):
            seeds.update({s["seed"]: s["score"] for s in scores if s["task"] == "standard"})
    lines = []
    if diagnostic:
        lines += ["", "## Copying their own past actions", ""]
        lines += [
            "Standard-task score [95% CI] of each saved, fully fine-tuned C-BERT policy driving the env with its own past actions in "
            "its windows, and in the same run with another policy's actions written there as its past actions (`--window-actions`): "
            "the raw MLP's (the saved MLP of the same seed) or the dataset's mean action; the seeds' scores in brackets. Each row's "
            "two scores come from one run: a rollout's float results can differ between runs on different hosts.",
            "",
            "| Domain | past actions written | own past actions | written | gain per seed (written - own) |",
            "| --- | --- | --- | --- | --- |",
        ]
    names = {"mlp": "the MLP's", "mean": "the dataset's mean action"}
    for domain, writer in [(d, w) for d in DOMAINS for w in names if (d, w) in diagnostic]:
        per_seed = [[seeds[k] for k in sorted(seeds)] for seeds in diagnostic[domain, writer]]  # own, then written
        cells = []
        for scores in per_seed:
            cells.append(cell(estimate(np.array(scores)[:, None], "mean", reps, seed)))
            cells[-1] += f" ({' / '.join(f'{x:.3f}' for x in scores)})"
        gains = " / ".join(f"{w - o:+.3f}" for o, w in zip(*per_seed))
        lines.append(f"| {domain} | {names[writer]} | " + " | ".join(cells) + f" | {gains} |")
    trained = [r for r in copycat_rows if not r["args"].get("load_model") and r["algorithm"] == "bc"]
    if not (domains := [d for d in DOMAINS if select(trained, domain=d)]):
        return "\n".join(lines) + ("\n" if lines else "")
    lines += ["", "## Past actions kept, masked or dropped out (behaviour cloning)", ""]
    lines += [
        "Mean score [95% CI] per task of the fully fine-tuned policies with their windows' past actions kept (the paper's windows, "
        "Table 1's runs), masked (every past action MASK, in training and rollouts) or dropped out (in training, a window's past actions "
        "all MASK with probability 0.5), beside the raw MLP and the references; the held-out action MSE with the dataset's and with the "
        "policy's own past actions. Pooled: over the domains listed.",
        "",
        "| Domain | Policy | Seeds | Standard | Sensor failure | Dynamics change | Held-out MSE | with its own past actions |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    bc = select(rows, algorithm="bc")

    def full(source, obj, past):  # multi-domain `obj` fully fine-tuned with --past-actions `past`
        want = (obj, "full", True, past)
        return [
            r
            for r in source
            if (*[r[k] for k in ("objective", "finetune", "multi_domain")], r["args"].get("past_actions", "keep")) == want
        ]

    policies = [
        (f"{o} full, {mode}", full(bc if past == "keep" else trained, o, past))
        for o in ("c-bert", "mtm")
        for mode, past in PAST_ACTIONS
    ]
    policies += [("raw MLP", select(bc, method="mlp"))] + [
        (m, select(bc, method=m)) for m in ("zero-action", "dataset-mean-action")
    ]
    for where in [[d] for d in domains] + ([domains] if len(domains) > 1 else []):
        for label, group in [(label, [r for r in group if r["domain"] in where]) for label, group in policies]:
            if not group:
                continue
            cells = [mean_cell(select(group, task=t), reps, seed) for t in ("standard", "sensor_failure", "dynamics_change")]
            errors = [
                [r[k] for r in group if r["task"] == "standard" and r[k] is not None]
                for k in ("held_out_mse", "held_out_mse_own")
            ]
            cells += [f"{np.mean(e):.4f}" if e else "—" for e in errors]
            name = where[0] if len(where) == 1 else f"pooled ({', '.join(where)})"
            lines.append(f"| {name} | {label} | {len({r['seed'] for r in group})} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def open_loop_table(rows, reps, seed):
    """Markdown of each BC policy's closed-loop score beside its held-out action error, open loop, with the dataset's and its own past
    actions (the paper's runs)."""
    lines = [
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


def held_out_axes(ax):
    """The axes of a held-out error curve against BC steps, both logarithmic, with its legend."""
    ax.set_xlabel("behaviour-cloning step"), ax.set_ylabel("held-out action MSE (open loop)")
    ax.set_xscale("log"), ax.set_yscale("log"), ax.legend(fontsize=7)


def figures(rows, zeroshot, out, reps, seed, budget_rows=(), recipe_rows=(), points=(), diagnostics=None):
    """The checks' figures as PNG files: the pre-training budget (kept checkpoints; the curve `points` and the bin-embedding
    `diagnostics`), the held-out BC curves, the downstream budget curves (`budget_rows`), the per-sensor heatmap and the recipes'
    curves (`recipe_rows`); a figure without runs is left out. Returns the files written."""
    diagnostics = diagnostics or {}
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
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
        for ref, color in zip(("dataset mean", "copy previous"), ("0.3", "0.6")):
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
        held_out_axes(ax)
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
        held_out_axes(ax)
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
    kinds = ("run", "curve", "budget", "recipe", "tuning", "control", "sensor", "copycat")
    parts = {
        k: load_runs(args.runs, dirs, protocol=False) if (dirs := getattr(args, f"{k}_dirs")) else ([], []) for k in kinds
    }
    (rows, zeroshot), (curve_rows, curve_zeroshot) = parts["run"], parts["curve"]
    if not any(r or z for r, z in parts.values()):
        raise SystemExit(f"error: no runs named by --run-dirs, --curve-dirs, ... under {args.runs}")
    pre = pretraining_runs(args.runs, [*args.run_dirs, *args.curve_dirs])
    points = curve_points(pre, rows + curve_rows, zeroshot + curve_zeroshot)
    diagnostics = {
        p[1]: embedding_diagnostics(ck) for p in points if os.path.exists(ck := os.path.join(p[1], "checkpoint.pt"))
    }
    os.makedirs(args.out, exist_ok=True)
    md = "# The study's checks\n" + budget_table(zeroshot + curve_zeroshot) + curve_table(points, diagnostics)
    md += bc_budget_table(parts["budget"][0], rows) + recipe_table(parts["recipe"][0], args.reps, args.seed)
    md += mlp_tuning_table(parts["tuning"][0], args.reps, args.seed) + control_table(
        rows, parts["control"][0], args.reps, args.seed
    )
    md += sensor_protocol_table(rows, parts["control"][0], parts["sensor"][0], args.reps, args.seed)
    md += copycat_tables(rows, args.copycat_dirs, parts["copycat"][0], args.reps, args.seed)
    md += open_loop_table(rows, args.reps, args.seed)
    with open(os.path.join(args.out, "checks.md"), "w") as f:
        f.write(md)
    written = figures(
        rows,
        zeroshot + curve_zeroshot,
        args.out,
        args.reps,
        args.seed,
        parts["budget"][0],
        parts["recipe"][0],
        points,
        diagnostics,
    )
    print(md)
    print(f"-> {os.path.join(args.out, 'checks.md')}, {', '.join(written) or 'no figures'}")
