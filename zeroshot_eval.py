"""Zero-shot transfer (PASTA): action, forward and inverse prediction from a pre-trained checkpoint.

On the held-out episodes of each domain (the validation split recorded in the checkpoint), at sampled
steps t of an episode, the model predicts without any training:

    AP  (tau_{t-1}, s_t)           -> a_t
    FP  (tau_{t-1}, s_t, a_t)      -> s_{t+1}
    IP  (tau_{t-1}, s_t, s_{t+1})  -> a_t

each in two forms of prediction (not to be confused with the two tokenisation levels; every checkpoint, either level,
is scored in both): the component form (one target component hidden at a time, the rest of the target visible) and the
modality form (the whole target hidden at once, the paper's Figure 2b). Errors are MSE in the original units (decoded bin centres against
the true values), MSE in mu-law space and bin accuracy, with 95% bootstrap intervals over samples, next
to two references: predicting the training-split mean of the target, and copying the previous step.

    python zeroshot_eval.py --checkpoint runs/<run_name>/checkpoint.pt
"""

import json
import os
import sys
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch
import tyro

import common

TASKS = ("AP", "FP", "IP")
FORMS = ("component", "modality")  # forms of prediction (one target component hidden, or all of it), not tokenisation levels


@dataclass
class Args:
    checkpoint: str
    """pre-trained checkpoint (any of the six pasta_*.py scripts)"""
    data_dir: str | None = None
    """folder of the datasets (default: the one the checkpoint was trained on)"""
    domains: str | None = None
    """domains to evaluate, among the checkpoint's (default: all of them)"""
    num_samples: int = 256
    """(episode, t) samples per domain, drawn from the held-out episodes"""
    batch_size: int = 64
    """windows per forward pass"""
    bootstrap_reps: int = 2000
    """bootstrap resamples for the 95% intervals"""
    seed: int = 1
    """seed of the samples and the bootstrap"""
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    runs_dir: str = "runs"
    """folder the run folder <runs_dir>/<run_name>/ is written in"""
    wandb_mode: str = "offline"
    """wandb mode: online, offline or disabled"""
    wandb_project: str = "pasta"
    """wandb project"""
    wandb_entity: str | None = None
    """wandb entity (team)"""


def load_checkpoint(path: str, device: str = "cpu"):
    """Rebuild the pre-trained model of a checkpoint (either tokenization level) from common.py alone."""
    if not os.path.exists(path):
        raise SystemExit(f"error: checkpoint {path} not found")
    try:
        ckpt = torch.load(path, map_location=device, weights_only=False)
        model = common.model_from_checkpoint(ckpt)
    except Exception as e:
        raise SystemExit(f"error: {path} is not a usable PASTA checkpoint: {type(e).__name__}: {e}")
    return model.to(device).eval(), ckpt


def target_positions(length, spec, task):
    """Window positions (B, n) of the target components, and (B, m) of those hidden from the input."""
    K, L = spec.obs_dim, spec.act_dim
    next_state = length[:, None] - K + torch.arange(K)  # s_{t+1}: the window ends on it
    action = length[:, None] - K - L + torch.arange(L)  # a_t, just before
    if task == "FP":
        return next_state, next_state[:, :0]
    return action, (next_state if task == "AP" else next_state[:, :0])  # AP does not see s_{t+1}


@torch.no_grad()
def predict_component_level(model, w, spec, task, form, causal, tokenizer):
    """Predicted bins (B, n) of the target components of windows `w` that end on s_{t+1}."""
    targets, hidden = target_positions(w["length"], spec, task)
    rows = torch.arange(len(targets))[:, None]
    valid = w["valid"].clone()
    valid[rows, hidden] = False  # not part of the input at all
    tokens, comps = w["tokens"], w["components"]
    if causal:  # each target from what precedes it: the true tokens (component) or its own predictions (modality)
        tokens = tokens.clone()
        h, preds = model(tokens, comps, valid, causal=True), []
        for j in range(targets.shape[1]):
            preds.append(model.logits(h[rows[:, 0], targets[:, j] - 1]).argmax(-1))
            if form == "modality" and j + 1 < targets.shape[1]:
                tokens[rows[:, 0], targets[:, j]] = preds[-1]
                h = model(tokens, comps, valid, causal=True)
        return torch.stack(preds, 1)
    if form == "modality":
        inputs = tokens.clone()
        inputs[rows, targets] = tokenizer.mask_token
        h = model(inputs, comps, valid)
        return model.logits(h[rows, targets]).argmax(-1)
    preds = []
    for j in range(targets.shape[1]):  # one component hidden at a time
        inputs = tokens.clone()
        inputs[rows[:, 0], targets[:, j]] = tokenizer.mask_token
        h = model(inputs, comps, valid)
        preds.append(model.logits(h[rows[:, 0], targets[:, j]]).argmax(-1))
    return torch.stack(preds, 1)


@torch.no_grad()
def predict_modality_level(model, w, spec, task):
    """Predicted bins (B, n) for modality-level windows ending on s_{t+1}: the target token is hidden
    (component and modality prediction coincide, since a token is all of its components)."""
    pos = torch.arange(w["tokens"].shape[1])[None]
    target = pos == (w["length"] - (1 if task == "FP" else 2))[:, None]
    batch = dict(w, valid=w["valid"] & ~((pos == (w["length"] - 1)[:, None]) & (task == "AP")))
    _, (terms,) = model(batch, masked=target, predict=[target])
    logits = terms[0]
    return logits.argmax(-1).view(len(target), -1)


def bootstrap(values, reps, rng):
    """Mean and 95% percentile bootstrap interval of per-sample values."""
    values = np.asarray(values, np.float64)
    means = values[rng.integers(0, len(values), (reps, len(values)))].mean(1)
    return {
        "mean": float(values.mean()),
        "ci_low": float(np.percentile(means, 2.5)),
        "ci_high": float(np.percentile(means, 97.5)),
    }


def errors(pred, true, tokenizer, reps, rng):
    """MSE in original units, MSE in mu-law space and bin accuracy, each as mean and bootstrap CI."""
    return {
        "mse": bootstrap(((pred - true) ** 2).mean(1), reps, rng),
        "mse_mu_law": bootstrap(((tokenizer.mu_law(pred) - tokenizer.mu_law(true)) ** 2).mean(1), reps, rng),
        "accuracy": bootstrap((tokenizer.encode(pred) == tokenizer.encode(true)).mean(1), reps, rng),
    }


if __name__ == "__main__":
    args = tyro.cli(Args)
    if args.num_samples <= 0 or args.batch_size <= 0 or args.bootstrap_reps <= 0:
        raise SystemExit("error: --num-samples, --batch-size and --bootstrap-reps must be positive")
    model, ckpt = load_checkpoint(args.checkpoint)
    tokenizer = common.Tokenizer(**ckpt["tokenizer"])
    data_dir = args.data_dir or ckpt["args"]["data_dir"]
    try:
        domains = common.resolve_domains(args.domains or ",".join(ckpt["domains"]))
    except ValueError as e:
        raise SystemExit(f"error: {e}")
    absent = [d for d in domains if d not in ckpt["domains"]]
    if absent:
        raise SystemExit(
            f"error: domain(s) {absent} are not in the checkpoint, which was trained on {', '.join(ckpt['domains'])}"
        )
    modality = ckpt["tokenization"] == "modality"
    causal = ckpt["attention"] == "causal"  # as it was pre-trained
    context_steps = ckpt["args"].get("context_steps", 0)
    run_name = f"{ckpt['objective']}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = os.path.join(args.runs_dir, run_name)
    rng = np.random.default_rng(args.seed)
    from tqdm import tqdm

    results, rows_out = {}, []
    for domain in domains:
        spec, path = common.DOMAINS[domain], os.path.join(data_dir, f"{domain}.npz")
        try:
            with np.load(path) as f:
                obs, act, starts = f["observations"], f["actions"], f["episode_starts"]
        except Exception as e:
            raise SystemExit(f"error: cannot read dataset {path}: {type(e).__name__}: {e}")
        if obs.shape[1:] != (spec.obs_dim,) or act.shape[1:] != (spec.act_dim,):
            raise SystemExit(f"error: {path} does not match {domain} ({spec.obs_dim} / {spec.act_dim})")
        tokens = torch.from_numpy(common.step_tokens(tokenizer, obs, act))
        episode = np.cumsum(starts) - 1
        first = np.flatnonzero(starts)
        episode_start = first[episode]
        last = np.append(first[1:], len(obs)) - 1  # last step of each episode
        val = np.isin(episode, ckpt["val_episodes"][domain])
        # samples t with t - 1 and t + 1 in the same held-out episode
        candidates = np.flatnonzero(val & (np.arange(len(obs)) > episode_start) & (np.arange(len(obs)) < last[episode]))
        if len(candidates) == 0:
            raise SystemExit(
                f"error: {domain}: too few held-out episodes ({len(ckpt['val_episodes'][domain])}, no step with a past and a future)"
            )
        t = np.sort(rng.choice(candidates, min(args.num_samples, len(candidates)), replace=False))
        train_obs, train_act = obs[~val], act[~val]
        for task in TASKS:
            true = obs[t + 1] if task == "FP" else act[t]
            references = {
                "dataset_mean": np.broadcast_to((train_obs if task == "FP" else train_act).mean(0), true.shape),
                "copy_previous": obs[t] if task == "FP" else act[t - 1],
            }
            ref_errors = {name: errors(pred, true, tokenizer, args.bootstrap_reps, rng) for name, pred in references.items()}
            for form in FORMS:
                preds = []
                for i in tqdm(range(0, len(t), args.batch_size), desc=f"{domain} {task} {form}", leave=False):
                    ends = torch.from_numpy(t[i : i + args.batch_size] + 1)  # windows end on s_{t+1}
                    if modality:
                        w = common.cut_step_windows(
                            tokens,
                            episode_start,
                            ends,
                            domain,
                            tokenizer,
                            context_steps or common.matching_steps(domain, ckpt["model_config"]["context_len"]),
                        )
                        preds.append(predict_modality_level(model, w, spec, task))
                    else:
                        w = common.cut_windows(
                            tokens, episode_start, ends, domain, tokenizer, ckpt["model_config"]["context_len"]
                        )
                        preds.append(predict_component_level(model, w, spec, task, form, causal, tokenizer))
                pred = tokenizer.decode(torch.cat(preds).numpy())
                res = {"model": errors(pred, true, tokenizer, args.bootstrap_reps, rng), **ref_errors, "num_samples": len(t)}
                results[f"{domain}/{task}/{form}"] = res
                rows_out.append((domain, task, form, res))

    print(f"\nzero-shot errors of {ckpt['objective']} ({ckpt['tokenization']} level), {args.checkpoint}")
    print(
        f"{'domain':<12}{'task':<5}{'form':<10}{'MSE [95% CI]':<28}{'mu-law MSE':<12}{'accuracy':<10}{'mean ref':<10}{'copy ref':<10}"
    )
    for domain, task, form, r in rows_out:
        m = r["model"]
        print(
            f"{domain:<12}{task:<5}{form:<10}{m['mse']['mean']:<8.4f}[{m['mse']['ci_low']:.4f}, {m['mse']['ci_high']:.4f}]{'':<3}"
            f"{m['mse_mu_law']['mean']:<12.5f}{m['accuracy']['mean']:<10.3f}{r['dataset_mean']['mse']['mean']:<10.4f}{r['copy_previous']['mse']['mean']:<10.4f}"
        )
    os.makedirs(run_dir, exist_ok=True)
    out = {
        "args": asdict(args),
        "checkpoint": os.path.abspath(args.checkpoint),
        "step": ckpt["step"],
        "objective": ckpt["objective"],
        "tokenization": ckpt["tokenization"],
        "attention": ckpt["attention"],
        "pretrain_domains": list(ckpt["domains"]),
        "results": results,
        "command": " ".join(sys.argv),
    }
    with open(os.path.join(run_dir, "zeroshot.json.tmp"), "w") as f:
        json.dump(out, f, indent=2)
    os.replace(os.path.join(run_dir, "zeroshot.json.tmp"), os.path.join(run_dir, "zeroshot.json"))
    import wandb

    wandb.init(
        project=args.wandb_project,
        entity=args.wandb_entity,
        mode=args.wandb_mode,
        name=run_name,
        config=out["args"],
        dir=run_dir,
    )
    wandb.summary.update(
        {
            f"{k}/{ref}/mse": v[ref]["mse"]["mean"]
            for k, v in results.items()
            for ref in ("model", "dataset_mean", "copy_previous")
        }
    )
    wandb.finish()
    print(f"-> {os.path.join(run_dir, 'zeroshot.json')}")
