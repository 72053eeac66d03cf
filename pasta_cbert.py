"""C-BERT pre-training (PASTA): component-level tokens, BERT masking, bidirectional attention.

15% of the state and action tokens are chosen; 80% of those become MASK, 10% a random value token and
10% stay; the model predicts the original bins of the chosen tokens (cross-entropy over 1024 bins).

    python pasta_cbert.py --domains all
    torchrun --standalone --nproc_per_node 2 pasta_cbert.py --domains all
"""

import json
import math
import os
import sys
import time
import uuid
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
import tyro

import common

# the objective, its tokens (component or modality) and its attention (causal or bidirectional): they choose the model and the
# attention below, and the checkpoint says them of itself for the downstream scripts
OBJECTIVE, TOKENIZATION, ATTENTION = "c-bert", "component", "bidirectional"


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    runs_dir: str = "runs"
    """folder the run folder <runs_dir>/<run_name>/ is written in"""
    seed: int = 1
    """seed of the model, the batches and the masks"""
    domains: str = "all"
    """one domain, a comma-separated list, or `all`: one model is trained on all of them"""
    data_dir: str = "data/demo"
    """folder of the `<domain>.npz` datasets written by collect_sac.py"""
    val_fraction: float = 0.1
    """share of each domain's episodes held out for validation (the split is fixed, independent of --seed)"""

    # model (paper: 10 layers, 8 heads, width 256, context 128)
    n_layer: int = 4
    """transformer blocks (paper: 10)"""
    n_head: int = 8
    """attention heads (paper: 8)"""
    n_embd: int = 128
    """embedding width (paper: 256)"""
    context_len: int = 128
    """tokens per window (paper: 128)"""

    # objective
    noise_ratio: float = 0.15
    """share of state/action tokens chosen for prediction (paper: 0.15)"""
    mask_prob: float = 0.8
    """of the chosen, share replaced by MASK (paper: 0.8)"""
    random_prob: float = 0.1
    """of the chosen, share replaced by a random value token (paper: 0.1)"""

    # optimisation
    learning_rate: float = 3e-4
    """peak AdamW learning rate (paper: 3e-4)"""
    weight_decay: float = 0.1
    """AdamW weight decay on matrices"""
    warmup_steps: int = 100
    """linear warm-up before the cosine decay to 10% of the peak"""
    grad_clip: float = 1.0
    """gradient norm clip"""
    batch_size: int = 64
    """windows per step, across all processes (paper: 4096)"""
    epochs: float = 1.0
    """passes over the training tokens (paper: 3)"""
    steps: int = 0
    """optimizer steps of the run, instead of --epochs (0: as many as --epochs make)"""

    # bookkeeping
    eval_interval: int = 100
    """steps between validation passes"""
    eval_batches: int = 8
    """validation batches (fixed windows and masks, the same for every pass)"""
    save_interval: int = 500
    """steps between checkpoints (one is always written at the end)"""
    keep_checkpoints: bool = False
    """also keep each of those checkpoints as checkpoint_<step>.pt (to measure zero-shot and downstream scores against pre-training steps)"""
    resume: str | None = None
    """checkpoint to continue from"""
    compile: bool = False
    """torch.compile the model"""
    wandb_mode: str = "offline"
    """wandb mode: online, offline or disabled"""
    wandb_project: str = "pasta"
    """wandb project"""
    wandb_entity: str | None = None
    """wandb entity (team)"""


def load_datasets(args: Args, tokenizer: common.Tokenizer):
    """Each domain's dataset as step tokens, episode starts and train/validation window ends."""
    try:
        domains = common.resolve_domains(args.domains)
    except ValueError as e:
        raise SystemExit(f"error: {e}")
    data = {}
    for name in domains:
        path = os.path.join(args.data_dir, f"{name}.npz")
        if not os.path.exists(path):
            raise SystemExit(
                f"error: dataset {path} not found; write it with `python collect_sac.py --domains {name} --output-dir {args.data_dir}`"
            )
        try:
            tokens, episode_start = common.token_store(path, tokenizer, name)  # memory-mapped, tokenised once
        except ValueError as e:
            raise SystemExit(f"error: {e}")
        first = np.flatnonzero(episode_start == np.arange(len(episode_start)))  # first step of each episode
        if len(first) < 2:
            raise SystemExit(f"error: {path}: needs at least 2 episodes for a train/validation split")
        n_val = max(1, int(round(args.val_fraction * len(first))))
        val_episodes = np.sort(np.random.default_rng(0).permutation(len(first))[:n_val])
        is_val = np.isin(episode_start, first[val_episodes])
        data[name] = dict(
            tokens=torch.from_numpy(tokens),
            episode_start=torch.from_numpy(episode_start),
            train_ends=torch.from_numpy(np.flatnonzero(~is_val)),
            val_ends=torch.from_numpy(np.flatnonzero(is_val)),
            val_episodes=val_episodes.tolist(),
        )
    return data


def sample_batch(data, split: str, batch_size: int, tokenizer, args: Args, gen: torch.Generator):
    """Windows ending at uniformly drawn steps of `split`, all domains pooled (batches mix domains)."""
    sizes = torch.tensor([len(d[f"{split}_ends"]) for d in data.values()])
    idx = torch.randint(int(sizes.sum()), (batch_size,), generator=gen)
    offsets = torch.cumsum(sizes, 0) - sizes
    parts = []
    for i, (name, d) in enumerate(data.items()):
        local = idx[(idx >= offsets[i]) & (idx < offsets[i] + sizes[i])] - offsets[i]
        if len(local):
            parts.append(
                common.cut_windows(
                    d["tokens"], d["episode_start"], d[f"{split}_ends"][local], name, tokenizer, args.context_len
                )
            )
    batch = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
    return {k: v.pin_memory() for k, v in batch.items()} if torch.cuda.is_available() else batch  # async copies to the GPU


def marginal_log_probs(data, tokenizer):
    """(domains, components, bins) log-frequencies of each component's bins in the training split."""
    table = torch.full((len(common.DOMAINS), common.MAX_STEP_LEN + 1, tokenizer.num_bins), 1.0)  # add-one smoothing
    for name, d in data.items():
        ends = d["train_ends"][:: max(1, len(d["train_ends"]) // 1_000_000)]  # at most ~1M steps suffice for counts
        rows = d["tokens"][ends].long()  # (N, K + L)
        for c in range(rows.shape[1]):
            table[common.DOMAINS[name].index, c + 1] += torch.bincount(rows[:, c], minlength=tokenizer.num_bins).float()
    return table.log() - table.sum(-1, keepdim=True).log()


# ---------------------------------------------------------------------------------------------- objective


def masks(batch, ctx):
    """[(term, inputs, masked, predicted)]: one term; 15% of the state and action tokens are chosen and predicted, of which 80%
    read MASK, 10% a random value and 10% themselves (`masked`: the first two, whose input is not their own value)."""
    tokens, kinds, args = batch["tokens"], batch["kinds"], ctx.args
    candidates = (kinds == common.KIND_STATE) | (kinds == common.KIND_ACTION)  # never ENV or PAD
    chosen = candidates & (torch.rand(tokens.shape, generator=ctx.gen) < args.noise_ratio)
    r = torch.rand(tokens.shape, generator=ctx.gen)
    random_tokens = torch.randint(ctx.tokenizer.num_bins, tokens.shape, generator=ctx.gen)
    inputs = torch.where(chosen & (r < args.mask_prob), ctx.tokenizer.mask_token, tokens)
    inputs = torch.where(chosen & (r >= args.mask_prob) & (r < args.mask_prob + args.random_prob), random_tokens, inputs)
    return [("masked tokens", inputs, chosen & (r < args.mask_prob + args.random_prob), chosen)]


def objective(model, batch, ctx):
    """Loss terms (logits, targets, target components, target domains) of `masks(batch, ctx)`'s term; the loss is the mean over the terms of each term's mean cross-entropy
    (docs/method.md, "The objective contract")."""
    ((_, inputs, _, chosen),) = masks(batch, ctx)
    device = next(model.parameters()).device
    to = dict(device=device, non_blocking=True)
    hidden = model(
        inputs.to(**to), batch["components"].to(**to), batch["valid"].to(**to), causal=ATTENTION == "causal"
    )  # (B, T, D)
    domain = (batch["tokens"][:, :1] - ctx.tokenizer.num_bins - 1).expand_as(chosen)
    head = getattr(model, "module", model).logits  # through DistributedDataParallel
    return [(head(hidden[chosen.to(**to)]), batch["tokens"][chosen].to(**to), batch["components"][chosen], domain[chosen])]


# ---------------------------------------------------------------------------------------------- training


@dataclass
class Context:
    """What `masks(batch, ctx)` and `objective(model, batch, ctx)` read besides the batch: the share of training done (1.0 in
    validation, whose windows and masks are drawn once and reused), the tokenizer, the script's Args and the generator every
    random mask draws from (docs/method.md, "The objective contract")."""

    progress: float
    tokenizer: common.Tokenizer
    args: Args
    gen: torch.Generator


def save_checkpoint(path, model, optimizer, cfg, tokenizer, data, args, step, wandb_id):
    ckpt = {
        "model": model.state_dict(),
        "model_config": asdict(cfg),
        "tokenizer": asdict(tokenizer),
        "domains": {name: asdict(common.DOMAINS[name]) for name in data},
        "val_episodes": {name: d["val_episodes"] for name, d in data.items()},
        "objective": OBJECTIVE,
        "tokenization": TOKENIZATION,
        "attention": ATTENTION,
        "args": asdict(args),
        "step": step,
        "optimizer": optimizer.state_dict(),
        "wandb_id": wandb_id,
    }
    torch.save(ckpt, path + ".tmp")
    os.replace(path + ".tmp", path)  # atomic: an interrupted save leaves the previous checkpoint


if __name__ == "__main__":
    args = tyro.cli(Args)
    if TOKENIZATION not in ("component", "modality") or ATTENTION not in ("causal", "bidirectional"):
        raise SystemExit(
            f"error: TOKENIZATION {TOKENIZATION!r} / ATTENTION {ATTENTION!r}: valid are component or modality / causal or bidirectional"
        )
    ddp = int(os.environ.get("RANK", -1)) != -1
    if ddp:
        torch.distributed.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
        rank, world = torch.distributed.get_rank(), torch.distributed.get_world_size()
        device = f"cuda:{int(os.environ['LOCAL_RANK'])}" if torch.cuda.is_available() else "cpu"
    else:
        rank, world, device = 0, 1, "cuda" if torch.cuda.is_available() else "cpu"
    master = rank == 0
    if device.startswith("cuda"):
        torch.cuda.set_device(device)
    if args.batch_size % world:
        raise SystemExit(f"error: --batch-size {args.batch_size} is not divisible by {world} processes")
    torch.manual_seed(args.seed)
    # batches and masks: reseeded from (seed, rank, step) at every step, so a resumed run goes on where it stopped
    gen = torch.Generator()

    tokenizer = common.Tokenizer()
    data = load_datasets(args, tokenizer)
    cfg = common.TransformerConfig(n_layer=args.n_layer, n_head=args.n_head, n_embd=args.n_embd, context_len=args.context_len)
    model = common.Transformer(cfg) if TOKENIZATION == "component" else common.ModalityTransformer(cfg, list(data))
    model = model.to(device)
    decay = [p for p in model.parameters() if p.dim() >= 2]
    no_decay = [p for p in model.parameters() if p.dim() < 2]
    optimizer = torch.optim.AdamW(
        [{"params": decay, "weight_decay": args.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=args.learning_rate,
        betas=(0.9, 0.95),
        fused=device.startswith("cuda"),
    )
    step, wandb_id = 0, None
    if args.resume:
        try:
            ckpt = torch.load(args.resume, map_location=device, weights_only=False)
        except Exception as e:
            raise SystemExit(f"error: cannot read checkpoint {args.resume}: {type(e).__name__}: {e}")
        mismatch = [
            k
            for k, mine in (
                ("objective", OBJECTIVE),
                ("tokenization", TOKENIZATION),
                ("model_config", asdict(cfg)),
                ("domains", {n: asdict(common.DOMAINS[n]) for n in data}),
            )
            if ckpt.get(k) != mine
        ]
        if mismatch:
            raise SystemExit(f"error: checkpoint {args.resume} is incompatible with this run ({', '.join(mismatch)} differ)")
        model.load_state_dict(ckpt["model"])
        if "optimizer" not in ckpt:  # a finished run's checkpoint as the repository keeps it (docs/outputs.md)
            raise SystemExit(
                f"error: {args.resume} holds no optimizer state: it is a finished run's, to fine-tune, not to resume"
            )
        optimizer.load_state_dict(ckpt["optimizer"])
        step, wandb_id = ckpt["step"], ckpt["wandb_id"]
        run_dir = os.path.dirname(os.path.abspath(args.resume))
        run_name = os.path.basename(run_dir)
        if rank == 0 and os.path.exists(metrics := os.path.join(run_dir, "metrics.jsonl")):  # steps after it are trained again
            kept = [line for line in open(metrics) if json.loads(line)["step"] <= step]
            open(metrics, "w").writelines(kept)
    else:
        run_name = f"{args.domains.replace(',', '+')}__{args.exp_name}__{args.seed}__{int(time.time())}"
        run_dir = os.path.join(args.runs_dir, run_name)
    raw_model = model
    if args.compile:
        model = torch.compile(model)
    if ddp:
        model = torch.nn.parallel.DistributedDataParallel(
            model,
            device_ids=[device] if device.startswith("cuda") else None,
            find_unused_parameters=TOKENIZATION == "modality",
        )  # absent domains

    train_tokens = sum(len(d["train_ends"]) * common.DOMAINS[n].step_len for n, d in data.items())
    total_steps = args.steps or max(1, math.ceil(args.epochs * train_tokens / (args.batch_size * args.context_len)))
    local_batch = args.batch_size // world
    val_gen = torch.Generator().manual_seed(12345)  # the same validation windows and masks at every pass
    val_batches = [sample_batch(data, "val", local_batch, tokenizer, args, val_gen) for _ in range(args.eval_batches)]
    val_masks_seed = 54321
    marginal = marginal_log_probs(data, tokenizer)

    def evaluate():
        raw_model.eval()
        g = torch.Generator().manual_seed(val_masks_seed)
        loss = correct = count = base = 0.0
        with torch.no_grad(), torch.autocast("cuda", torch.bfloat16, enabled=device.startswith("cuda")):
            for batch in val_batches:
                for logits, targets, comps, doms in objective(raw_model, batch, Context(1.0, tokenizer, args, g)):
                    loss += F.cross_entropy(logits.float(), targets, reduction="sum").item()
                    correct += (logits.argmax(-1) == targets).sum().item()
                    base -= marginal[doms.cpu(), comps.cpu(), targets.cpu()].sum().item()
                    count += len(targets)
        raw_model.train()
        return loss / max(count, 1), correct / max(count, 1), base / max(count, 1)

    if master:
        os.makedirs(run_dir, exist_ok=True)
        import wandb

        wandb_id = wandb_id or uuid.uuid4().hex[:12]
        wandb.init(
            project=args.wandb_project,
            entity=args.wandb_entity,
            mode=args.wandb_mode,
            name=run_name,
            id=wandb_id,
            resume="allow",
            config=asdict(args),
            dir=run_dir,
        )
        with open(os.path.join(run_dir, "config.json"), "w") as f:
            json.dump(
                {
                    "args": asdict(args),
                    "command": " ".join(sys.argv),
                    "objective": OBJECTIVE,
                    "tokenization": TOKENIZATION,
                    "attention": ATTENTION,
                    "parameters": raw_model.num_parameters(),
                    "total_steps": total_steps,
                    "world_size": world,
                },
                f,
                indent=2,
            )
        val_loss, val_acc, marginal_ce = evaluate()
        wandb.summary["val/marginal_ce"] = marginal_ce
        print(
            f"{run_name}: {raw_model.num_parameters():,} parameters, {train_tokens:,} training tokens, {total_steps} steps; "
            f"marginal baseline validation CE {marginal_ce:.4f}"
        )
    from tqdm import tqdm

    ckpt_path = os.path.join(run_dir, "checkpoint.pt")
    pbar = tqdm(total=total_steps, initial=step, desc=OBJECTIVE, disable=not master)
    t_last, tokens_since = time.time(), 0
    try:
        while step < total_steps:
            lr = args.learning_rate * min(1.0, (step + 1) / args.warmup_steps)
            lr *= 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, step / total_steps)))
            for group in optimizer.param_groups:
                group["lr"] = lr
            gen.manual_seed(int(np.random.SeedSequence([args.seed, rank, step]).generate_state(1)[0]))
            batch = sample_batch(data, "train", local_batch, tokenizer, args, gen)
            with torch.autocast("cuda", torch.bfloat16, enabled=device.startswith("cuda")):
                terms = [
                    t for t in objective(model, batch, Context(step / total_steps, tokenizer, args, gen)) if len(t[1])
                ]  # an empty term is NaN
                loss = sum(common.bin_cross_entropy(logits.float(), targets) for logits, targets, _, _ in terms) / len(terms)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), args.grad_clip)
            optimizer.step()
            step += 1
            tokens_since += int(batch["valid"].sum()) * world
            if master:
                pbar.update(1)  # no loss.item() here: a host sync per step would stall the GPU
            if master and (step % args.eval_interval == 0 or step == total_steps):
                tps = tokens_since / (time.time() - t_last)  # training alone: measured before the validation pass
                val_loss, val_acc, marginal_ce = evaluate()
                record = {
                    "step": step,
                    "epoch": step * args.batch_size * args.context_len / train_tokens,
                    "train/loss": loss.item(),
                    "val/loss": val_loss,
                    "val/accuracy": val_acc,
                    "val/marginal_ce": marginal_ce,
                    "lr": lr,
                    "tokens_per_second": tps,
                }
                wandb.log(record, step=step)
                with open(os.path.join(run_dir, "metrics.jsonl"), "a") as f:
                    f.write(json.dumps(record) + "\n")
                pbar.set_postfix(loss=f"{record['train/loss']:.3f}", val=f"{val_loss:.3f}")
                pbar.write(
                    f"step {step}: train {record['train/loss']:.4f}  val {val_loss:.4f} (marginal {marginal_ce:.4f})  acc {val_acc:.3f}  {tps:.0f} tok/s"
                )
                t_last, tokens_since = time.time(), 0
            if master and (step % args.save_interval == 0 or step == total_steps):
                save_checkpoint(ckpt_path, raw_model, optimizer, cfg, tokenizer, data, args, step, wandb_id)
                if args.keep_checkpoints:
                    save_checkpoint(
                        os.path.join(run_dir, f"checkpoint_{step}.pt"),
                        raw_model,
                        optimizer,
                        cfg,
                        tokenizer,
                        data,
                        args,
                        step,
                        wandb_id,
                    )
    except KeyboardInterrupt:
        if master:
            save_checkpoint(ckpt_path, raw_model, optimizer, cfg, tokenizer, data, args, step, wandb_id)
            print(f"\ninterrupted at step {step}; continue with --resume {ckpt_path}")
        sys.exit(130)
    if master:
        wandb.summary.update({"val/loss": val_loss, "val/accuracy": val_acc, "step": step})
        wandb.finish()
        print(f"done: {ckpt_path}")
    if ddp:
        torch.distributed.barrier()  # every rank leaves together, after rank 0 has written its last checkpoint
        torch.distributed.destroy_process_group()
