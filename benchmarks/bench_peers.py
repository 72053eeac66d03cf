"""Our transformer's training step against two well-kept implementations of the same shape, in one process.

Peers: `torch.nn.TransformerEncoder` (pre-LN, GELU, the same widths) and Hugging Face's `BertForMaskedLM`
(SDPA attention; post-LN, learned absolute positions, its own MLM head: the peer as people use it). All three
get the same tokens, the same padding (one window in eight padded, as at episode starts) and AdamW.

    pip install -r benchmarks/requirements.txt          # transformers: this benchmark only
    python benchmarks/bench_peers.py                    # 1 and 2 threads, both steps
    python benchmarks/bench_peers.py --threads 1 --rounds 10

Steps (the default shape: 4 layers x 128, 8 heads, MLP 256, batch 64 x context 128):
  pretrain  forward + backward + AdamW, a 1024-bin head and cross-entropy on every real position (the bare pre-training step)
  bc        full fine-tuning of behaviour cloning: T(s) at the window's last observed token, a 2-layer head (512 GELU) to 3
            actions, MSE. Ours computes only that position in the last block (its `query`); the peers run their ordinary
            forward and take the head on that position.
The matmul limit is a 2048-cube float32 matmul's rate at the same threads. Timings are medians over rounds in
which the implementations take turns (interleaved), so a slow spell of the machine falls on all of them.
"""

import argparse
import math
import os
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import common  # noqa: E402

p = argparse.ArgumentParser()
p.add_argument("--threads", default="1,2", help="torch threads, comma-separated")
p.add_argument("--steps", default="pretrain,bc")
p.add_argument("--rounds", type=int, default=8, help="timed steps per implementation (interleaved), after one warm-up")
p.add_argument("--n-layer", type=int, default=4)
p.add_argument("--n-embd", type=int, default=128)
p.add_argument("--n-head", type=int, default=8)
p.add_argument("--batch-size", type=int, default=64)
p.add_argument("--context-len", type=int, default=128)
p.add_argument("--act-dim", type=int, default=3)
p.add_argument("--peers", default="ours,torch,hf-bert", help="which implementations to time")
p.add_argument(
    "--before",
    default=None,
    help="also time the common.py at this path as 'before' (e.g. `git show 0b9d96e:common.py > /tmp/before.py`), "
    "with F.cross_entropy as its scripts had it",
)
cli = p.parse_args()
if cli.before:
    import importlib.util

    spec = importlib.util.spec_from_file_location("common_before", cli.before)
    before = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(before)
    cli.peers = "before," + cli.peers
B, T, D, L, H, BINS = cli.batch_size, cli.context_len, cli.n_embd, cli.n_layer, cli.n_head, 1024
cfg = common.TransformerConfig(n_layer=L, n_head=H, n_embd=D, context_len=T)

g = torch.Generator().manual_seed(0)
tokens = torch.randint(BINS, (B, T), generator=g)
tokens[:, 0] = BINS + 1 + 1  # the environment token
components = torch.randint(1, common.MAX_STEP_LEN + 1, (B, T), generator=g)
valid = torch.ones(B, T, dtype=torch.bool)
valid[::8, T - T // 4 :] = False  # one window in eight ends in padding
tokens[~valid], components[~valid] = BINS + 5, 0
targets = torch.randint(BINS, (B, T), generator=g)
query = valid.sum(1) - 1  # the last real token of each window: T(s)'s position
actions = torch.rand(B, cli.act_dim, generator=g) * 2 - 1


class TorchPeer(nn.Module):
    """Embeddings + torch.nn.TransformerEncoder (pre-LN, GELU) + final LayerNorm + the bin head."""

    def __init__(self):
        super().__init__()
        self.tok_emb, self.comp_emb = nn.Embedding(cfg.vocab_size, D), nn.Embedding(cfg.num_components, D)
        self.pos_emb = nn.Embedding(T, D)
        layer = nn.TransformerEncoderLayer(
            D, H, cfg.mlp_ratio * D, dropout=0.0, activation="gelu", batch_first=True, norm_first=True
        )
        self.encoder = nn.TransformerEncoder(layer, L, enable_nested_tensor=False)
        self.ln_f, self.head = nn.LayerNorm(D), nn.Linear(D, BINS)

    def forward(self, tokens, components, valid):
        x = self.tok_emb(tokens) + self.comp_emb(components) + self.pos_emb.weight[: tokens.shape[1]]
        return self.ln_f(self.encoder(x, src_key_padding_mask=~valid))


class HFPeer(nn.Module):
    """Hugging Face BertForMaskedLM at the same widths (SDPA attention), our component embedding added to its inputs."""

    def __init__(self):
        super().__init__()
        from transformers import BertConfig, BertForMaskedLM

        bert_cfg = BertConfig(
            vocab_size=cfg.vocab_size,
            hidden_size=D,
            num_hidden_layers=L,
            num_attention_heads=H,
            intermediate_size=cfg.mlp_ratio * D,
            hidden_act="gelu",
            hidden_dropout_prob=0.0,
            attention_probs_dropout_prob=0.0,
            max_position_embeddings=T,
            type_vocab_size=1,
        )
        self.bert = BertForMaskedLM._from_config(bert_cfg, attn_implementation="sdpa")
        self.comp_emb = nn.Embedding(cfg.num_components, D)

    def hidden(self, tokens, components, valid):
        x = self.bert.bert.embeddings.word_embeddings(tokens) + self.comp_emb(components)
        return self.bert.bert(inputs_embeds=x, attention_mask=valid.long()).last_hidden_state

    def logits(self, hidden):
        return self.bert.cls(hidden)[..., :BINS]


def make(name):
    torch.manual_seed(0)
    model = {
        "ours": lambda: common.Transformer(cfg),
        "before": lambda: before.Transformer(before.TransformerConfig(**vars(cfg))),
        "torch": TorchPeer,
        "hf-bert": HFPeer,
    }[name]()
    head = nn.Sequential(nn.Linear(D, 512), nn.GELU(), nn.Linear(512, cli.act_dim))
    return model, head, torch.optim.AdamW([*model.parameters(), *head.parameters()], lr=3e-4)


def hidden_states(name, model, query_only):
    if name in ("ours", "before"):
        return model(tokens, components, valid, query=query if query_only else None)
    h = model.hidden(tokens, components, valid) if name == "hf-bert" else model(tokens, components, valid)
    return h[torch.arange(B), query] if query_only else h


def step(name, model, head, opt, kind):
    if kind == "pretrain":
        h = hidden_states(name, model, False)[valid]
        logits = model.logits(h) if name != "torch" else model.head(h)
        # ours: as the scripts score bins
        loss = (common.bin_cross_entropy if name == "ours" else F.cross_entropy)(logits.float(), targets[valid])
    else:
        loss = F.mse_loss(torch.tanh(head(hidden_states(name, model, True))), actions)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def model_flops(kind):
    """Model FLOPs of a step (PaLM / nanoGPT count on every position, 3x the forward): the blocks' matmuls, attention's
    two matmuls, the bin head on every position in pre-training. The same count for every implementation."""
    block = 2 * (4 * D * D + 2 * cfg.mlp_ratio * D * D) * B * T + 2 * 2 * B * T * T * D
    head = 2 * B * T * D * BINS if kind == "pretrain" else 0
    return 3 * (L * block + head)


def matmul_rate():
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    a @ b
    t = time.perf_counter()
    for _ in range(5):
        a @ b
    return 5 * 2 * 2048**3 / (time.perf_counter() - t) / 1e9


print(
    f"torch {torch.__version__}, shape {L} layers x {D}, {H} heads, MLP {cfg.mlp_ratio * D}, batch {B} x {T}, {cli.rounds} rounds"
)
rows = []
for threads in [int(t) for t in cli.threads.split(",")]:
    torch.set_num_threads(threads)
    limit = matmul_rate()
    for kind in cli.steps.split(","):
        impls = {name: make(name) for name in cli.peers.split(",")}
        times = {name: [] for name in impls}
        for name, parts in impls.items():
            step(name, *parts, kind)  # warm-up
        for _ in range(cli.rounds):
            for name, parts in impls.items():
                t = time.perf_counter()
                step(name, *parts, kind)
                times[name].append(time.perf_counter() - t)
        med = {name: sorted(v)[len(v) // 2] for name, v in times.items()}
        for name in impls:
            gflops = model_flops(kind) / med[name] / 1e9
            rows.append((threads, kind, name, med[name] * 1000, gflops, med[name] / med.get("ours", math.nan), limit))
            print(
                f"threads {threads}  {kind:<8}  {name:<8}  {med[name] * 1000:7.0f} ms/step  {gflops:5.1f} model GFLOP/s  "
                f"time / ours {rows[-1][5]:.2f}  (matmul limit {limit:.0f} GFLOP/s)",
                flush=True,
            )

print(
    "\n| threads | step | implementation | ms per step | model GFLOP/s | time against ours |\n| --- | --- | --- | --- | --- | --- |"
)
for threads, kind, name, ms, gflops, ratio, _ in rows:
    print(f"| {threads} | {kind} | {name} | {ms:.0f} | {gflops:.1f} | {ratio:.2f} |")
