"""Paper-scale token store: peak memory of a pre-training run on it, and the window sampler's rate.

Writes a synthetic store of `--tokens` tokens (default 680M, the paper's dataset size) split evenly over
the four domains into `--dir` (about 1.6 GB on disk, made here, never committed): for each domain a tiny
placeholder `<domain>.npz` and, beside it, the `<domain>.tokens.npy` / `.episodes.npy` / `.tokens.json`
that `common.token_store` would have written for a dataset of that size (episodes of 1000 steps, random
value tokens). The store's metadata names the placeholder's SHA-256, so the scripts take it as fresh.

Then, in this process, the C-BERT script's own `load_datasets` and `sample_batch` cut windows from the
memory-mapped store (tokens per second of real tokens), and a subprocess runs `pasta_cbert.py` on the
store for `--steps` steps: its peak resident memory (getrusage of the child) and its training token rate
(its metrics.jsonl). Targets (issue 9): peak memory under 3 GB, sampler at least 10x the trainer's rate.

    python benchmarks/bench_store.py --dir /tmp/pasta_store
"""

import argparse
import hashlib
import json
import os
import resource
import subprocess
import sys
import time
from dataclasses import asdict

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import common  # noqa: E402
import pasta_cbert  # noqa: E402

p = argparse.ArgumentParser()
p.add_argument("--dir", default="/tmp/pasta_store")
p.add_argument("--tokens", type=float, default=680e6, help="tokens in the whole store (paper: 680M)")
p.add_argument("--episode-length", type=int, default=1000)
p.add_argument("--batches", type=int, default=50, help="sampler batches timed per batch size")
p.add_argument("--steps", type=int, default=60, help="training steps of the pasta_cbert.py run on the store")
cli = p.parse_args()
os.makedirs(cli.dir, exist_ok=True)
tokenizer = common.Tokenizer()
rng = np.random.default_rng(0)

# ------------------------------------------------------------------------------ the synthetic store
t0, store_tokens = time.time(), 0
for name, spec in common.DOMAINS.items():
    n_steps = int(cli.tokens / len(common.DOMAINS) / spec.step_len)
    store_tokens += n_steps * spec.step_len
    stem = os.path.join(cli.dir, name)
    placeholder = stem + ".npz"
    if not os.path.exists(placeholder):  # a real, tiny dataset of the domain: it only anchors the hash
        np.savez(
            placeholder,
            observations=np.zeros((2, spec.obs_dim), np.float32),
            actions=np.zeros((2, spec.act_dim), np.float32),
            episode_starts=np.array([True, False]),
        )
    digest = hashlib.sha256(open(placeholder, "rb").read()).hexdigest()
    meta = {"dataset_sha256": digest, "tokenizer": asdict(tokenizer), "domain": name, "format": 1}  # what token_store checks
    try:
        if json.load(open(stem + ".tokens.json")) == meta and np.load(stem + ".tokens.npy", mmap_mode="r").shape == (
            n_steps,
            spec.step_len,
        ):
            continue  # made by an earlier run of this benchmark
    except OSError:
        pass
    tokens = np.lib.format.open_memmap(stem + ".tokens.npy", mode="w+", dtype=np.uint16, shape=(n_steps, spec.step_len))
    for i in range(0, n_steps, 1 << 21):
        rows = min(1 << 21, n_steps - i)
        tokens[i : i + rows] = rng.integers(0, tokenizer.num_bins, (rows, spec.step_len), dtype=np.uint16)
    tokens.flush()
    del tokens
    episodes = np.lib.format.open_memmap(stem + ".episodes.npy", mode="w+", dtype=np.int64, shape=(n_steps,))
    episodes[:] = np.arange(n_steps) // cli.episode_length * cli.episode_length
    episodes.flush()
    del episodes
    with open(stem + ".tokens.json", "w") as f:
        json.dump(meta, f)
print(f"store: {store_tokens / 1e6:.0f}M tokens in {cli.dir} ({time.time() - t0:.0f} s to make)")

# ------------------------------------------------------------------------------ the sampler
args = pasta_cbert.Args(data_dir=cli.dir)
t0 = time.time()
data = pasta_cbert.load_datasets(args, tokenizer)
print(f"load_datasets: {time.time() - t0:.1f} s, {sum(len(d['train_ends']) for d in data.values()):,} training steps")
train_tokens = sum(len(d["train_ends"]) * common.DOMAINS[n].step_len for n, d in data.items())  # as the script counts them
gen = torch.Generator().manual_seed(0)
sampler = {}
for batch_size in (64, 4096):
    pasta_cbert.sample_batch(data, "train", batch_size, tokenizer, args, gen)  # warm-up
    t, count = time.perf_counter(), 0
    for _ in range(cli.batches if batch_size == 64 else max(1, cli.batches // 10)):
        count += int(pasta_cbert.sample_batch(data, "train", batch_size, tokenizer, args, gen)["valid"].sum())
    sampler[batch_size] = count / (time.perf_counter() - t)
    print(f"sampler, batch {batch_size}: {sampler[batch_size]:,.0f} tokens/s")
del data

# ------------------------------------------------------------------------------ a pre-training run on it
epochs = cli.steps * args.batch_size * args.context_len / train_tokens
cmd = [
    sys.executable,
    os.path.join(ROOT, "pasta_cbert.py"),
    "--data-dir",
    cli.dir,
    "--epochs",
    f"{epochs:.3g}",
    "--eval-interval",
    "20",
    "--save-interval",
    "100000",
    "--wandb-mode",
    "disabled",
    "--exp-name",
    "bench_store",
]
t0 = time.time()
out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
if out.returncode:
    raise SystemExit(out.stdout[-2000:] + out.stderr[-2000:])
peak_gb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20  # KiB on Linux
ckpt = [line.split("done: ")[1] for line in out.stdout.splitlines() if line.startswith("done: ")][0]
records = [json.loads(line) for line in open(os.path.join(os.path.dirname(ckpt), "metrics.jsonl"))]
trainer = float(np.median([r["tokens_per_second"] for r in records[1:]] or [records[0]["tokens_per_second"]]))
print(
    f"pasta_cbert.py on the store: {records[-1]['step']} steps in {time.time() - t0:.0f} s, peak RSS {peak_gb:.2f} GB "
    f"(target < 3), training {trainer:,.0f} tokens/s"
)
print(f"sampler / trainer at batch {args.batch_size}: {sampler[64] / trainer:.1f}x (target >= 10)")
