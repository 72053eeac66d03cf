"""Data-parallel pre-training on CPU: one process against `torchrun` with N processes (gloo), same global batch.

Runs `pasta_cbert.py` (or `--script`) on the demo data for the same number of steps and global batch,
once as a single process with all the machine's threads and once under
`torchrun --standalone --nproc_per_node N` with the threads split between the processes, and reports
each run's wall time, its training tokens per second (median of its metrics.jsonl, global tokens) and
its final validation loss (the same validation windows in both).

    python benchmarks/bench_ddp.py --nproc 2 --steps 100
"""

import argparse
import importlib
import json
import os
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import common  # noqa: E402

p = argparse.ArgumentParser()
p.add_argument("--script", default="pasta_cbert")
p.add_argument("--data-dir", default="data/demo")
p.add_argument("--nproc", type=int, default=2)
p.add_argument("--steps", type=int, default=100)
p.add_argument("--threads", type=int, default=os.cpu_count(), help="threads in all, split between the processes")
cli = p.parse_args()

module = importlib.import_module(cli.script)
args = module.Args(data_dir=cli.data_dir)
tokenizer = common.Tokenizer()
data = module.load_datasets(args, tokenizer)
train_tokens = sum(len(d["train_ends"]) * common.DOMAINS[n].step_len for n, d in data.items())
epochs = cli.steps * args.batch_size * args.context_len / train_tokens  # the scripts size a run in epochs
common_args = [
    "--data-dir",
    cli.data_dir,
    "--epochs",
    f"{epochs:.6g}",
    "--eval-interval",
    "20",
    "--save-interval",
    "100000",
    "--wandb-mode",
    "disabled",
]
results = {}
for procs in (1, cli.nproc):
    env = dict(os.environ, OMP_NUM_THREADS=str(max(1, cli.threads // procs)))
    launcher = (
        [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={procs}"]
        if procs > 1
        else [sys.executable]
    )
    cmd = launcher + [os.path.join(ROOT, f"{cli.script}.py")] + common_args + ["--exp-name", f"bench_ddp_{procs}"]
    t0 = time.time()
    out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.time() - t0
    if out.returncode:
        raise SystemExit(out.stdout[-2000:] + out.stderr[-2000:])
    ckpt = [line.split("done: ")[1] for line in out.stdout.splitlines() if line.startswith("done: ")][0]
    records = [json.loads(line) for line in open(os.path.join(os.path.dirname(ckpt), "metrics.jsonl"))]
    results[procs] = dict(
        wall=wall,
        tps=float(np.median([r["tokens_per_second"] for r in records])),
        val=records[-1]["val/loss"],
        steps=records[-1]["step"],
    )
    print(
        f"{procs} process(es) x {env['OMP_NUM_THREADS']} threads: {results[procs]['steps']} steps in {wall:.0f} s, "
        f"{results[procs]['tps']:,.0f} tokens/s, final val loss {results[procs]['val']:.4f}"
    )
print(
    f"speed-up of {cli.nproc} processes: {results[cli.nproc]['tps'] / results[1]['tps']:.2f}x in tokens/s, "
    f"{results[1]['wall'] / results[cli.nproc]['wall']:.2f}x in wall time"
)
