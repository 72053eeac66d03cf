"""The paper's report from many runs: Table 1, Table 2, Figures 2a, 2b, 3a and 3b, with the references beside them (zero torques,
the dataset's mean action, the dataset's mean return), the paper's numbers beside ours, and a table per figure of what it pools.

Reads every `scores.json` (downstream_bc.py, downstream_td3bc.py) and `zeroshot.json` (zeroshot_eval.py) under `--runs`, or in
the folders `--run-dirs` names (study.py: the runs of its plan's steps), and groups them by what their records say, never by
their names: a method is a baseline or an (objective, tokenization, fine-tuning, pre-training domains) of a checkpoint; a cell is
a (domain, algorithm, task, variant). A run outside the paper's protocol by its record (saved policies evaluated again, a failed
sensor reading anything but 0, masked past actions, the standard task alone) is in none of these tables: report_checks.py reads
such runs. Statistics come from rliable: means and IQMs with 95% stratified bootstrap intervals, performance profiles. A cell with
no runs is shown as missing, never filled in; a figure pools its methods over the cells they all have, and its table says which.

    python report.py --runs runs --out report
"""

import glob
import json
import os
import sys
from dataclasses import dataclass

import numpy as np
import tyro

DOMAINS = ("halfcheetah", "hopper", "walker2d", "ant")
PAPER_OBJECTIVES = ("c-gpt", "c-bert", "c-mtm", "c-smart", "mtm", "smart")
TASKS = {"IL": ("bc", "standard"), "Off-RL": ("td3bc", "standard"), "Sensor failure": ("bc", "sensor_failure")}
TASKS |= {"Dynamics change": ("bc", "dynamics_change")}  # the paper's four tasks: (algorithm, score task)
PAPER_TASKS = {"IL": "IL", "Off-RL": "offline_rl", "Sensor failure": "sensor_failure", "Dynamics change": "dynamics_change"}
REFERENCES = ("zero-action", "dataset-mean-action")  # the reference policies every run measures in its own rollouts
PAIRS = (("c-mtm", "mtm"), ("c-smart", "smart"))  # the same objective at the two tokenisation levels
BERT = dict(method="pretrained", objective="c-bert", multi_domain=True)
FIGURES = {  # figure -> (title, {label: the rows it selects}); the objectives of Figure 2a are found in the runs
    "fig3a_finetuning.png": ("Figure 3a: fine-tuning", {f: BERT | dict(finetune=f) for f in ("full", "last-layer", "probe")}),
    "fig3b_pretraining.png": (
        "Figure 3b: pre-training data",
        {"multi-domain": BERT | dict(finetune="full"), "single-domain": BERT | dict(finetune="full", multi_domain=False)},
    ),
}
for _, groups in FIGURES.values():
    groups |= {"no pre-training": dict(method="scratch"), "raw MLP": dict(method="mlp")}


@dataclass
class Args:
    runs: str = "runs"
    """folder searched (recursively) for scores.json and zeroshot.json"""
    run_dirs: tuple[str, ...] = ()
    """only the runs in these folders (study.py: the runs its plan's steps were recognised in); empty: every run under --runs"""
    out: str = "report"
    """where the tables (tables.md) and figures (PNG) go"""
    reps: int = 2000
    """bootstrap resamples"""
    seed: int = 0
    """seed of the bootstrap"""
    paper: str = os.path.join(os.path.dirname(os.path.abspath(__file__)), "docs", "paper_results.csv")
    """the paper's Table 1 and Table 2 as data (means and the paper's +- intervals), printed beside ours; empty: left out"""


def objective_colour(objective):
    """A bar's colour: the paper's six keep theirs, other objectives take the next ones (by name, stable across figures)."""
    import zlib

    known = objective in PAPER_OBJECTIVES
    return f"C{PAPER_OBJECTIVES.index(objective) if known else len(PAPER_OBJECTIVES) + zlib.crc32(objective.encode()) % 4}"


def objective_order(found):
    """The objectives of the runs found: the paper's six in the paper's order, then any other (a new variant's) by name."""
    found = {o for o in found if o}
    return [o for o in PAPER_OBJECTIVES if o in found] + sorted(found - set(PAPER_OBJECTIVES))


def read_json(path):
    """A run's JSON record; a truncated or unreadable one is named and skipped (its run is not done)."""
    try:
        return json.load(open(path))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        print(f"warning: skipped {path}: not a whole JSON file ({e})", file=sys.stderr)
        return None


def outside_protocol(args: dict):
    """Why a run's record puts it outside the paper's protocol (None: inside): Table 1's runs train and evaluate every setting."""
    checks = {
        "it evaluates saved policies again": args.get("load_model"),
        "its failed sensor reads another value": args.get("sensor_value", "zero") != "zero",
        "it masks past actions": args.get("past_actions", "keep") != "keep",
        "it skips settings": not args.get("sensor_failure", True) or not args.get("dynamics_change", True),
        "its MLP reads binned observations": args.get("mlp_input", "raw") != "raw",
    }
    return next((why for why, yes in checks.items() if yes), None)


def load_runs(root: str, run_dirs=(), protocol=True):
    """(score rows, zero-shot results): one row per (run, task, variant, seed), with its held-out (open-loop) action error and
    curve, and rows of the references each run measured beside its policies (methods 'zero-action', 'dataset-mean-action', and
    'dataset-return': the dataset's mean return, normalised like a score). `protocol`: the paper's protocol's runs only."""
    rows, zeroshot, counts = [], [], {}
    keep = {os.path.abspath(d) for d in run_dirs}
    paths = sorted(glob.glob(os.path.join(root, "**", "*.json"), recursive=True))
    for path in [p for p in paths if not keep or os.path.abspath(os.path.dirname(p)) in keep]:
        if os.path.basename(path) == "zeroshot.json" and (z := read_json(path)) is not None:
            zeroshot.append(z)
        if os.path.basename(path) != "scores.json" or (run := read_json(path)) is None:
            continue
        a, pre = run.get("args", {}), run.get("pretrain_domains") or []
        if protocol and outside_protocol(a):
            continue
        method = {"mlp": "mlp", "scratch": "scratch", "random": "random features"}.get(run["baseline"], "pretrained")
        base = dict(algorithm=run["algorithm"], domain=run["domain"], run=path, checkpoint=a.get("checkpoint"), args=a)
        base |= dict(
            sensor_value=a.get("sensor_value", "zero"), mlp_layers=a.get("mlp_layers", 3), num_steps=a.get("num_steps")
        )
        base |= dict(batch_size=a.get("batch_size"), objective=None, tokenization=None, finetune=None, multi_domain=None)
        base |= dict(held_out_mse=None, held_out_mse_own=None, curve=None)
        policy = dict(objective=run.get("objective"), tokenization=run.get("tokenization"), finetune=run.get("finetune"))
        policy = policy | dict(multi_domain=len(pre) > 1) if method == "pretrained" else {}
        for s in run["scores"]:
            own = dict(held_out_mse=s.get("held_out_mse"), held_out_mse_own=s.get("held_out_mse_own_actions"))
            own |= dict(curve=run.get("held_out_curves", {}).get(str(s["seed"])))
            rows.append(
                base
                | policy
                | own
                | dict(method=method, task=s["task"], variant=s["variant"], seed=s["seed"], score=s["score"])
            )
        # the references of the run's own rollouts: the k-th run of a domain and algorithm is their seed k, so that they pool over
        # domains as the policies' seeds do
        k = counts[(run["domain"], run["algorithm"])] = counts.get((run["domain"], run["algorithm"]), 0) + 1
        for ref, results in run.get("references", {}).items():
            for key, r in results.items():
                rows.append(
                    base
                    | dict(
                        method=ref.replace("_", "-"),
                        task=key.split("/")[0],
                        variant=key.split("/")[1],
                        seed=k,
                        score=r["score"],
                    )
                )
        if run.get("dataset_mean_return") is not None and run.get("expert_return") is not None:
            score = (run["dataset_mean_return"] - run["random_return"]) / (run["expert_return"] - run["random_return"])
            rows.append(base | dict(method="dataset-return", task="standard", variant="standard", seed=k, score=score))
    return rows, zeroshot


def score_matrix(rows):
    """(seeds, variants) matrix of the rows' scores, or None. A row of the matrix is one seed across every variant (of every run in
    `rows`: a BC and a TD3-BC run of one method share their seeds); seeds missing for a variant are dropped, keeping those every
    variant has, so the matrix is rectangular as rliable needs. Two runs of one configuration with the same seed: the later one (by
    path) counts."""
    if not rows:
        return None
    by = {}
    for r in sorted(rows, key=lambda r: r["run"]):
        by.setdefault((r["domain"], r["algorithm"], r["task"], r["variant"]), {})[r["seed"]] = r["score"]
    seeds = sorted(set.intersection(*(set(v) for v in by.values())))
    return np.array([[by[v][s] for v in sorted(by)] for s in seeds]) if seeds else None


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
    """(estimate, label) of the group (by `key`, e.g. objective and fine-tuning) with the highest point estimate, as in the paper's
    Table 1 ("the maximum performance obtained"); (None, None) without runs."""
    groups = {}
    for r in rows:
        groups.setdefault(tuple(r[k] for k in key), []).append(r)
    found = [(estimate(m, metric, reps, seed), label) for label, g in groups.items() if (m := score_matrix(g)) is not None]
    return max(found, key=lambda x: x[0][0]) if found else (None, None)


def cell(est, label=None):
    """'mean [low, high]', the winning group's label after it where one was chosen; '—' for no runs."""
    if est is None:
        return "—"
    return f"{est[0]:.3f} [{est[1]:.3f}, {est[2]:.3f}]" + (f" ({', '.join(map(str, label))})" if label else "")


def mean_cell(rows, reps, seed, metric="mean"):
    return cell(None if (m := score_matrix(rows)) is None else estimate(m, metric, reps, seed))


def groups_of(rows):
    """{label: rows} of the policies in `rows`: 'objective fine-tuning' (plus 'single-domain') for pre-trained ones, else the method."""
    out = {}
    for r in rows:
        single = "" if r["multi_domain"] else " single-domain"
        out.setdefault(r["method"] if r["method"] != "pretrained" else f"{r['objective']} {r['finetune']}{single}", []).append(
            r
        )
    return out


def same_cells(groups: dict):
    """({label: its rows in the cells every group has}, the domains of those cells): every method of a figure pooled over the same
    (domain, algorithm, task, variant) cells, so that none is set against another scored on more domains or settings."""
    cells = {k: {(r["domain"], r["algorithm"], r["task"], r["variant"]) for r in rs} for k, rs in groups.items() if rs}
    shared = set.intersection(*cells.values()) if cells else set()
    kept = {
        k: [r for r in rs if (r["domain"], r["algorithm"], r["task"], r["variant"]) in shared]
        for k, rs in groups.items()
        if rs
    }
    return {k: rs for k, rs in kept.items() if rs}, sorted({c[0] for c in shared}, key=DOMAINS.index)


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


# ---------------------------------------------------------------------------------------------- tables


def table1(rows, reps, seed, paper):
    """Markdown of Table 1: the raw MLP, the best modality-level and the best component-level policy (objective and fine-tuning mode)
    per domain and task, each named; the modes each domain's cells chose among; the paper's numbers beside."""
    lines = ["## Table 1: raw-observation MLP vs modality-level vs component-level tokenisation", ""]
    lines += [
        "Mean expert-normalised score [95% stratified bootstrap CI]. The component-level cell is the best of C-GPT, C-BERT, C-MTM and "
        "C-SMART over the fine-tuning modes run, the modality-level cell the best of MTM and SMART (multi-domain pre-training), each "
        "named after its score, as the paper takes its maximum. The paper's: its Table 1 (10 x 256 models, 5 seeds x 256 rollouts), "
        "mean ± its interval. With 3 seeds and one setting (IL, Off-RL), the 95% interval of the mean is the range of the seeds.",
        "",
        "| Domain | Task | RL policy from raw obs | Modality-level | Component-level | Paper: raw obs / modality / component |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for domain in DOMAINS:
        for task, (algorithm, kind) in TASKS.items():
            sel = select(rows, domain=domain, algorithm=algorithm, task=kind)
            n = len({r["variant"] for r in sel}) or {"sensor_failure": 11, "dynamics_change": 4}.get(kind, 1)
            multi = select(sel, method="pretrained", multi_domain=True)
            levels = [
                best(select(multi, tokenization=t), ("objective", "finetune"), "mean", reps, seed)
                for t in ("modality", "component")
            ]
            cols = ("mlp_raw_obs", "modality_level", "component_level")
            ref = " / ".join(paper.get(("table1", domain, PAPER_TASKS[task], c), "—") for c in cols)
            lines.append(
                f"| {domain} | {task} [{n}] | {mean_cell(select(sel, method='mlp'), reps, seed)} | {cell(*levels[0])} | {cell(*levels[1])} | {ref} |"
            )
    modes = {}  # {domain: {(steps, batch, mode)}}
    for r in select(rows, method="pretrained", multi_domain=True):
        modes.setdefault(r["domain"], set()).add((r["algorithm"], r["finetune"], r["num_steps"], r["batch_size"]))
    if modes:
        chosen = [
            f"{d}: " + ", ".join(f"{a} {f} {n} x {b}" for a, f, n, b in sorted(modes[d], key=str))
            for d in DOMAINS
            if d in modes
        ]
        lines += [
            "",
            "What each domain's transformer cells choose among (algorithm, fine-tuning mode, steps x batch): "
            + "; ".join(chosen)
            + ".",
        ]
        lines += ["Where a domain has more modes (hopper: probe, last-layer and full), its maximum is over more candidates."]
    return "\n".join(lines) + "\n"


def pairs_table(rows, reps, seed):
    """Markdown of the cleanest comparisons: each objective at the component level against itself at the modality level (C-MTM
    against MTM, C-SMART against SMART), fully fine-tuned, per domain and pooled over the domains both have, by task."""
    lines = ["", "## The tokenisation pairs: the same objective at the component and the modality level", ""]
    lines += [
        "Full fine-tuning, multi-domain pre-training, mean [95% CI]. Pooled: over the domains both of the pair have run. C-SMART and SMART "
        "differ in tokenisation alone; C-MTM and MTM also in their tail's reach (docs/pretraining.md).",
        "",
        "| Pair | Domain | Standard (component) | Standard (modality) | Sensor failure (component) | Sensor failure (modality) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    sel = select(rows, algorithm="bc", method="pretrained", finetune="full", multi_domain=True)
    found = False
    for comp, mod in PAIRS:
        both, shared = same_cells({o: select(sel, objective=o) for o in (comp, mod)})
        if len(both) < 2:
            continue
        found = True
        for domain in [*shared, "pooled"]:
            cells = [
                mean_cell([r for r in both[o] if r["task"] == t and (domain == "pooled" or r["domain"] == domain)], reps, seed)
                for t in ("standard", "sensor_failure")
                for o in (comp, mod)
            ]
            name = domain if domain != "pooled" else f"pooled ({', '.join(shared)})"
            lines.append(f"| {comp} / {mod} | {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n" if found else ""


def table2(rows, reps, seed, paper):
    """Markdown of Table 2: C-BERT pre-trained on all domains against one domain (the same fine-tuning modes), the raw MLP and no
    pre-training, per domain and averaged over the domains every column has, the paper's average beside."""
    lines = ["", "## Table 2: multi-domain vs single-domain pre-training (C-BERT), raw MLP, no pre-training", ""]
    columns = ("multi_domain_pretraining", "single_domain_pretraining", "mlp_raw_obs", "no_pretraining")
    lines += [
        "Mean [95% CI]; the multi- and single-domain cells take the best fine-tuning mode both have. Average: the domains every column "
        "has, pooled. The paper averages its four domains: "
        + "; ".join(
            f"{t}: " + " / ".join(paper.get(("table2", "all", PAPER_TASKS[t], c), "—") for c in columns)
            for t in ("Sensor failure", "Dynamics change")
        )
        + " (multi / single / raw obs / no pre-training).",
        "",
        "| Domain | Task | Multi-domain | Single-domain | RL policy from raw obs | No pre-training |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    groups = {}  # {task: {column: rows}}
    for task in ("Sensor failure", "Dynamics change"):
        sel = select(rows, algorithm=TASKS[task][0], task=TASKS[task][1])
        bert = select(sel, method="pretrained", objective="c-bert")
        modes = {r["finetune"] for r in bert if r["multi_domain"]} & {r["finetune"] for r in bert if not r["multi_domain"]}
        bert = [r for r in bert if not modes or r["finetune"] in modes]  # the two compared in the same fine-tuning modes
        groups[task] = {"multi": select(bert, multi_domain=True), "single": select(bert, multi_domain=False)}
        groups[task] |= {"mlp": select(sel, method="mlp"), "scratch": select(sel, method="scratch")}
    for domain in DOMAINS:
        for task, g in groups.items():
            mine = {k: select(rs, domain=domain) for k, rs in g.items()}
            multi, single = (cell(*best(mine[k], ("finetune",), "mean", reps, seed)) for k in ("multi", "single"))
            lines.append(
                f"| {domain} | {task} | {multi} | {single} | {mean_cell(mine['mlp'], reps, seed)} | {mean_cell(mine['scratch'], reps, seed)} |"
            )
    for task, g in groups.items():
        kept, shared = same_cells(g)
        if len(kept) == 4 and shared:
            lines.append(
                f"| average ({', '.join(shared)}) | {task} | " + " | ".join(mean_cell(kept[k], reps, seed) for k in g) + " |"
            )
    return "\n".join(lines) + "\n"


def references_table(rows, reps, seed):
    """Markdown of what a score means: the reference policies' scores, per domain and task, and the dataset's mean return."""
    lines = ["", "## References", ""]
    lines += [
        "The same normalised score for zero torques and for the dataset's mean action held constant (measured in every run's own "
        "rollouts, an interval over runs), and the dataset's mean return (standard task).",
        "",
        "| Domain | Task | Zero action | Dataset-mean action | Dataset mean return |",
        "| --- | --- | --- | --- | --- |",
    ]
    for domain in DOMAINS:
        for task, (algorithm, kind) in TASKS.items():
            sel = select(rows, domain=domain, algorithm=algorithm, task=kind)
            if sel:
                refs = [mean_cell(select(sel, method=m), reps, seed) for m in (*REFERENCES, "dataset-return")]
                lines.append(f"| {domain} | {task} | " + " | ".join(refs) + " |")
    return "\n".join(lines) + "\n"


def figure_groups(rows):
    """{figure file: (title, {label: rows})} of the paper's Figures 2a, 3a and 3b (behaviour cloning, every task): 2a the objectives,
    fully fine-tuned on multi-domain models; 3a and 3b as FIGURES says; the references beside each, on the same cells."""
    bc = select(rows, algorithm="bc")
    full = select(bc, method="pretrained", finetune="full", multi_domain=True)
    out = {
        "fig2a_objectives.png": (
            "Figure 2a: pre-training objectives, full fine-tuning",
            {o: select(full, objective=o) for o in objective_order(r["objective"] for r in full)},
        )
    }
    out |= {name: (title, {k: select(bc, **want) for k, want in groups.items()}) for name, (title, groups) in FIGURES.items()}
    return out


def figure_table(name, title, groups, rows, reps, seed):
    """Markdown of one figure's numbers: each method's IQM and mean [95% CI] over the cells every method of the figure has, the
    references on the same cells, and the domains pooled."""
    kept, shared = same_cells({k: g for k, g in groups.items() if g})
    if not kept:
        return ""
    cells = {(r["domain"], r["task"], r["variant"]) for g in kept.values() for r in g}
    refs = {
        m: [r for r in select(rows, algorithm="bc", method=m) if (r["domain"], r["task"], r["variant"]) in cells]
        for m in REFERENCES
    }
    lines = ["", f"## {title} ({name}): the numbers", ""]
    lines += [
        f"Behaviour cloning, every task setting, pooled over the cells every method shown has run: {len(cells)} (domain, task, setting) "
        f"cells of {', '.join(shared)}. A method run on more domains is cut to these, so that every row compares like with like.",
        "",
        "| Method | IQM | Mean | Domains pooled |",
        "| --- | --- | --- | --- |",
    ]
    for label, g in list(kept.items()) + [(m.replace("-", " "), refs[m]) for m in REFERENCES if refs[m]]:
        lines.append(f"| {label} | {mean_cell(g, reps, seed, 'iqm')} | {mean_cell(g, reps, seed)} | {', '.join(shared)} |")
    return "\n".join(lines) + "\n"


def zeroshot_errors(zeroshot, form="modality"):
    """{objective or reference: {task: (mean, ci_low, ci_high)}} of the multi-domain models' `form` prediction (MSE in mu-law space):
    the mean over domains of the per-domain means and CI bounds; the references (dataset mean, copy previous) on the same samples.
    Kept intermediate checkpoints (checkpoint_<step>.pt, a pre-training budget curve) are left out."""
    found = {}
    for z in zeroshot:
        if len(z.get("pretrain_domains") or DOMAINS) < 2 or os.path.basename(z.get("checkpoint", "")).startswith(
            "checkpoint_"
        ):
            continue
        for key, r in z["results"].items():
            if key.split("/")[2] == form:
                for field, name in (
                    ("model", z["objective"]),
                    ("dataset_mean", "dataset mean"),
                    ("copy_previous", "copy previous"),
                ):
                    if field in r:
                        found.setdefault(name, {}).setdefault(key.split("/")[1], []).append(r[field]["mse_mu_law"])
    return {
        n: {t: tuple(float(np.mean([v[k] for v in e])) for k in ("mean", "ci_low", "ci_high")) for t, e in ts.items()}
        for n, ts in found.items()
    }


def zeroshot_table(zeroshot):
    """Markdown of Figure 2b's numbers (`zeroshot_errors`), the modality form (the figure's) and the component form."""
    lines = ["## Figure 2b: zero-shot prediction, multi-domain models", ""]
    lines += [
        "MSE in mu-law space, mean over domains [mean of the per-domain 95% bootstrap bounds]. The form is what is predicted: every "
        "component of the target token at once (modality form, the figure's), or one component at a time with the others visible "
        '(component form); docs/method.md, "Zero-shot".',
        "",
        "| Model | Form | AP | FP | IP |",
        "| --- | --- | --- | --- | --- |",
    ]
    for form in ("modality", "component"):
        errs = zeroshot_errors(zeroshot, form)
        names = [o for o in objective_order(set(errs) - {"dataset mean", "copy previous"})] + ["dataset mean", "copy previous"]
        for name in [n for n in names if n in errs]:
            lines.append(f"| {name} | {form} | {' | '.join(cell(errs[name].get(t)) for t in ('AP', 'FP', 'IP'))} |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------- figures


def figures(rows, zeroshot, out, reps, seed):
    """Figures 2a, 2b, 3a, 3b and the aggregate over domains as PNG files (each on the cells its methods share, the reference policies
    as black lines); a figure without runs is left out. Returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import library as rly

    written, taus = [], np.linspace(0.0, 1.5, 31)
    for name, (title, groups) in figure_groups(rows).items():
        kept, shared = same_cells({k: g for k, g in groups.items() if g})
        mats = {k: m for k, g in kept.items() if (m := score_matrix(g)) is not None}
        if not mats:
            continue
        cells = {(r["domain"], r["task"], r["variant"]) for g in kept.values() for r in g}
        refs = {
            m: [r for r in select(rows, algorithm="bc", method=m) if (r["domain"], r["task"], r["variant"]) in cells]
            for m in REFERENCES
        }
        refs = {m: mat for m, g in refs.items() if (mat := score_matrix(g)) is not None}
        fig, ax = plt.subplots(figsize=(6, 3.2 if "2a" in name else 4))
        if "2a" in name:  # IQM per objective
            est = {k: estimate(m, "iqm", reps, seed) for k, m in mats.items()}
            err = np.array([[e[0] - e[1], e[2] - e[0]] for e in est.values()]).T
            ax.barh(list(est), [e[0] for e in est.values()], xerr=err, color=[objective_colour(k) for k in est])
            for (ref, m), style in zip(refs.items(), ("--", ":")):
                ax.axvline(estimate(m, "iqm", reps, seed)[0], color="k", linestyle=style, lw=1, label=ref.replace("-", " "))
            ax.set_xlabel("IQM of expert-normalised score (95% CI)")
        else:  # performance profiles
            np.random.seed(seed)
            profiles, cis = rly.create_performance_profile(mats | refs, taus, reps=reps)
            for k in mats:
                ax.plot(taus, profiles[k], label=k)
                ax.fill_between(taus, cis[k][0], cis[k][1], alpha=0.15)
            for k, style in zip(refs, ("--", ":")):
                ax.plot(taus, profiles[k], color="k", linestyle=style, lw=1, label=k.replace("-", " "))
            ax.set_xlabel("expert-normalised score τ"), ax.set_ylabel("fraction of runs with score > τ")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
        ax.set_title(f"{title}\n(pooled over {', '.join(shared)})", fontsize=9)
        fig.tight_layout(), fig.savefig(os.path.join(out, name), dpi=100), plt.close(fig)
        written.append(name)
    if errs := zeroshot_errors(zeroshot):  # 2b: zero-shot errors per objective, the references as lines
        fig, axes = plt.subplots(1, 3, figsize=(10, 3))
        for ax, task in zip(axes, ("AP", "FP", "IP")):
            names = [o for o in objective_order(set(errs) - {"dataset mean", "copy previous"}) if task in errs.get(o, {})]
            m, lo, hi = (np.array([errs[o][task][i] for o in names]) for i in range(3))
            ax.bar(names, m, yerr=np.array([m - lo, hi - m]), color=[objective_colour(n) for n in names])
            for ref, style in (("dataset mean", "--"), ("copy previous", ":")):
                if task in errs.get(ref, {}):
                    ax.axhline(errs[ref][task][0], color="k", linestyle=style, label=ref)
            ax.set_title(f"{task} error"), ax.tick_params(axis="x", rotation=45)
        axes[0].set_ylabel("MSE, mu-law space (95% CI)")
        if axes[0].get_legend_handles_labels()[0]:
            axes[0].legend(fontsize=7)
        fig.suptitle("Figure 2b: zero-shot prediction (modality form)"), fig.tight_layout()
        fig.savefig(os.path.join(out, "fig2b_zeroshot.png"), dpi=100), plt.close(fig)
        written.append("fig2b_zeroshot.png")
    kept, shared, _ = aggregate(rows)  # the aggregate over domains: IQM per policy and performance profiles
    mats = {k: m for k, g in kept.items() if (m := score_matrix(g)) is not None}
    if len(shared) > 1 and mats:
        fig, (left, right) = plt.subplots(1, 2, figsize=(11, 3.6))
        est = {k: estimate(m, "iqm", reps, seed) for k, m in mats.items()}
        err = np.array([[e[0] - e[1], e[2] - e[0]] for e in est.values()]).T
        left.barh(list(est), [e[0] for e in est.values()], xerr=err, color=[f"C{i}" for i in range(len(est))])
        (
            left.set_xlabel("IQM of expert-normalised score (95% stratified bootstrap CI)"),
            left.set_title("Every cell they share", fontsize=9),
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
        fig.suptitle(f"Aggregate over {', '.join(shared)}", fontsize=10), fig.tight_layout()
        fig.savefig(os.path.join(out, "aggregate.png"), dpi=100), plt.close(fig)
        written.append("aggregate.png")
    return written


def aggregate_groups(rows):
    """{policy: rows} of the aggregate over domains (behaviour cloning): the best component-level and modality-level objective
    fully fine-tuned, C-BERT and MTM (the study's two on every domain), no pre-training and the raw MLP."""
    bc = select(rows, algorithm="bc")
    full = select(bc, method="pretrained", finetune="full", multi_domain=True)
    out = {
        "component level (C-BERT full)": select(full, objective="c-bert"),
        "modality level (MTM full)": select(full, objective="mtm"),
    }
    return out | {"no pre-training": select(bc, method="scratch"), "raw MLP": select(bc, method="mlp")}


def aggregate(rows):
    """({policy: rows}, shared domains, [policies left out]) of the aggregate over domains: the cells C-BERT, MTM and the raw MLP
    share; a policy that lacks some of them (no pre-training runs on hopper alone) is left out and named, not set against the
    others on fewer cells."""
    groups = {k: g for k, g in aggregate_groups(rows).items() if g}
    core, shared = same_cells({k: g for k, g in groups.items() if k != "no pre-training"})
    cells = {(r["domain"], r["algorithm"], r["task"], r["variant"]) for g in core.values() for r in g}
    kept = {k: [r for r in g if (r["domain"], r["algorithm"], r["task"], r["variant"]) in cells] for k, g in groups.items()}
    kept = {k: g for k, g in kept.items() if {(r["domain"], r["algorithm"], r["task"], r["variant"]) for r in g} == cells}
    return kept, shared, [k for k in groups if k not in kept]


def aggregate_table(rows, reps, seed):
    """Markdown of the aggregate over domains (`aggregate`): IQM and mean [95% CI] of each task's settings pooled over the shared
    domains, and of every setting; empty with fewer than two shared domains."""
    kept, shared, left_out = aggregate(rows)
    if len(shared) < 2:
        return ""
    lines = ["", "## Aggregate over domains (aggregate.png)", ""]
    lines += [
        f"Over {', '.join(shared)}: the behaviour-cloning cells every policy has run, pooled per task (a column of rliable's matrix is one "
        "domain's setting: 1 per domain for the standard task, 11 for sensor failure, 4 for dynamics change; a row one seed), IQM and mean "
        "[95% stratified bootstrap CI]. Every setting weighs alike, so sensor failure holds 11 of its 16 columns per domain."
        + (f" Left out, run on fewer cells: {', '.join(left_out)}." if left_out else ""),
        "",
        "| Policy | Metric | Standard | Sensor failure | Dynamics change | Every setting |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, g in kept.items():
        for metric in ("iqm", "mean"):
            cells = [
                mean_cell(select(g, task=t), reps, seed, metric) for t in ("standard", "sensor_failure", "dynamics_change")
            ]
            lines.append(
                f"| {name} | {'IQM' if metric == 'iqm' else metric} | "
                + " | ".join(cells + [mean_cell(g, reps, seed, metric)])
                + " |"
            )
    return "\n".join(lines) + "\n"


def report(rows, zeroshot, reps, seed, paper):
    """The whole of tables.md."""
    md = table1(rows, reps, seed, paper) + pairs_table(rows, reps, seed) + table2(rows, reps, seed, paper)
    md += "".join(figure_table(name, title, groups, rows, reps, seed) for name, (title, groups) in figure_groups(rows).items())
    md += aggregate_table(rows, reps, seed) + references_table(rows, reps, seed)
    return md + ("\n" + zeroshot_table(zeroshot) if zeroshot else "")


if __name__ == "__main__":
    args = tyro.cli(Args)
    rows, zeroshot = load_runs(args.runs, args.run_dirs)
    if not rows and not zeroshot:
        raise SystemExit(f"error: no scores.json or zeroshot.json under {args.runs}")
    os.makedirs(args.out, exist_ok=True)
    md = report(rows, zeroshot, args.reps, args.seed, paper_results(args.paper))
    with open(os.path.join(args.out, "tables.md"), "w") as f:
        f.write(md)
    written = figures(rows, zeroshot, args.out, args.reps, args.seed)
    print(md)
    runs = len({r["run"] for r in rows})
    print(
        f"{len(rows)} scores from {runs} downstream runs, {len(zeroshot)} zero-shot runs -> {args.out}/tables.md, {', '.join(written) or 'no figures'}"
    )
