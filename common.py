"""PASTA's shared core: the domains, the component-level tokenizer and the transformer.

Only what a checkpoint needs to be rebuilt lives here (README, "Layout"; docs/pretraining.md); data loading, Brax, objectives and
evaluation are written out in each script.

Vocabulary layout for a tokenizer with `num_bins` value bins (1024 by default):

    0 .. num_bins-1                value tokens (mu-law + uniform bins, Gato's scheme)
    num_bins                       MASK
    num_bins+1 .. num_bins+4       environment tokens: halfcheetah, hopper, walker2d, ant
    num_bins+5                     PAD (right padding of short windows; never attended to)

Sequence layout: a step is `s^0..s^{K-1}, a^0..a^{L-1}` and a window of `context_len` tokens is
`[ENV, ..., s_t^0 .. s_t^{K-1}, PAD ...]`: the environment token, then the last `context_len - 1` tokens
of the episode that end on the complete state s_t (truncated at the start), then padding if the episode
so far is shorter. The component index of a token is its position within a step plus one (state
components 1..K, action components K+1..K+L); the environment token and padding have index 0.
"""

import math
import sys
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

# ----------------------------------------------------------------------------------------------------
# Domains: observation / action layout of the Brax 0.14 environments (read from brax/envs/*.py).


@dataclass(frozen=True)
class DomainSpec:
    name: str
    index: int  # position among the environment tokens
    brax_env: str  # name for brax.envs.create
    obs_names: tuple
    act_names: tuple

    @property
    def obs_dim(self) -> int:
        return len(self.obs_names)

    @property
    def act_dim(self) -> int:
        return len(self.act_names)

    @property
    def step_len(self) -> int:
        return self.obs_dim + self.act_dim


_HOPPER_JOINTS = ("thigh", "leg", "foot")
_WALKER_JOINTS = ("thigh", "leg", "foot", "thigh_left", "leg_left", "foot_left")
_CHEETAH_JOINTS = ("bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot")
_ANT_JOINTS = tuple(f"{j}_{leg}" for leg in ("front_left", "front_right", "back_left", "back_right") for j in ("hip", "ankle"))


def _planar(joints):  # hopper, walker2d, halfcheetah: q[1:] then qd (x position excluded)
    pos = ("rootz_pos", "rooty_angle") + tuple(f"{j}_angle" for j in joints)
    vel = ("rootx_vel", "rootz_vel", "rooty_angvel") + tuple(f"{j}_angvel" for j in joints)
    return pos + vel


DOMAINS = {
    "halfcheetah": DomainSpec(
        "halfcheetah", 0, "halfcheetah", _planar(_CHEETAH_JOINTS), tuple(f"{j}_torque" for j in _CHEETAH_JOINTS)
    ),
    "hopper": DomainSpec("hopper", 1, "hopper", _planar(_HOPPER_JOINTS), tuple(f"{j}_torque" for j in _HOPPER_JOINTS)),
    "walker2d": DomainSpec("walker2d", 2, "walker2d", _planar(_WALKER_JOINTS), tuple(f"{j}_torque" for j in _WALKER_JOINTS)),
    "ant": DomainSpec(
        "ant",
        3,
        "ant",
        ("torso_z", "torso_qw", "torso_qx", "torso_qy", "torso_qz")
        + tuple(f"{j}_angle" for j in _ANT_JOINTS)
        + ("torso_vx", "torso_vy", "torso_vz", "torso_wx", "torso_wy", "torso_wz")
        + tuple(f"{j}_angvel" for j in _ANT_JOINTS),
        tuple(f"{j}_torque" for j in _ANT_JOINTS),
    ),
}
MAX_STEP_LEN = max(d.step_len for d in DOMAINS.values())  # 35 (ant: 27 + 8)


def resolve_domains(domains) -> list:
    """'all', 'hopper', 'hopper,ant' or a list of names -> list of domain names, in DOMAINS order."""
    names = domains.split(",") if isinstance(domains, str) else list(domains)
    names = [n.strip() for n in names if n.strip()]
    if names == ["all"]:
        return list(DOMAINS)
    unknown = [n for n in names if n not in DOMAINS]
    if unknown or not names:
        raise ValueError(f"unknown domain(s) {unknown or names}; valid: {', '.join(DOMAINS)} or 'all'")
    return [n for n in DOMAINS if n in names]


# ----------------------------------------------------------------------------------------------------
# Tokenizer: Gato's mu-law companding, clip to [-1, 1], uniform bins.


@dataclass
class Tokenizer:
    num_bins: int = 1024
    mu: float = 100.0
    M: float = 256.0

    # vocabulary layout (see the module docstring)
    @property
    def mask_token(self) -> int:
        return self.num_bins

    def env_token(self, domain: str) -> int:
        return self.num_bins + 1 + DOMAINS[domain].index

    @property
    def pad_token(self) -> int:
        return self.num_bins + 1 + len(DOMAINS)

    @property
    def vocab_size(self) -> int:
        return self.pad_token + 1

    def mu_law(self, x):
        """Real values -> [-1, 1] (numpy or torch)."""
        if isinstance(x, torch.Tensor):
            y = torch.sign(x) * torch.log1p(torch.abs(x) * self.mu) / math.log1p(self.M * self.mu)
            return y.clamp(-1.0, 1.0)
        with np.errstate(over="ignore"):  # |x| * mu may overflow to inf for huge x: it clips to 1
            y = np.sign(x) * np.log1p(np.abs(x) * self.mu) / math.log1p(self.M * self.mu)
        return np.clip(y, -1.0, 1.0)

    def inverse_mu_law(self, y):
        lib = torch if isinstance(y, torch.Tensor) else np
        return lib.sign(y) * lib.expm1(lib.abs(y) * math.log1p(self.M * self.mu)) / self.mu

    def encode(self, values, name: str = "values"):
        """Real values -> int64 bins in [0, num_bins). NaN or inf raises ValueError naming `name`."""
        if isinstance(values, torch.Tensor):  # float64, as numpy below: the same input gives the same bins on both paths
            x = values.double()
            bad = int((~torch.isfinite(x)).sum())
        else:
            x = np.asarray(values, dtype=np.float64)
            bad = int((~np.isfinite(x)).sum())
        if bad:
            raise ValueError(f"{name}: {bad} of {x.size if isinstance(x, np.ndarray) else x.numel()} values are NaN or inf")
        bins = (self.mu_law(x) + 1.0) * (self.num_bins / 2)
        if isinstance(bins, torch.Tensor):
            return bins.long().clamp_(0, self.num_bins - 1)  # 1.0 lands in the last bin
        return np.clip(bins.astype(np.int64), 0, self.num_bins - 1)

    def decode(self, bins):
        """Bins -> real values at the bin centres (float32 for numpy, float for torch)."""
        if isinstance(bins, torch.Tensor):
            centre = (bins.float() + 0.5) * (2.0 / self.num_bins) - 1.0
            return self.inverse_mu_law(centre)
        centre = (np.asarray(bins, dtype=np.float64) + 0.5) * (2.0 / self.num_bins) - 1.0
        return self.inverse_mu_law(centre).astype(np.float32)


# ----------------------------------------------------------------------------------------------------
# Sequences: steps -> tokens -> context windows.

KIND_PAD, KIND_ENV, KIND_STATE, KIND_ACTION = 0, 1, 2, 3


def step_tokens(tokenizer: Tokenizer, observations, actions):
    """(N, K) observations and (N, L) actions -> (N, K + L) int64 tokens, one row per step."""
    obs = tokenizer.encode(observations, "observations")
    act = tokenizer.encode(actions, "actions")
    return torch.cat([obs, act], -1) if isinstance(obs, torch.Tensor) else np.concatenate([obs, act], -1)


def token_store(dataset_path: str, tokenizer: Tokenizer, domain: str):
    """A dataset's step tokens, tokenised once and memory-mapped: ((N, K + L) uint16, (N,) int64).

    The second array holds each step's episode start (its episode index). Both are cached beside the
    dataset (`<name>.tokens.npy`, `<name>.episodes.npy`, described by `<name>.tokens.json`) and rebuilt
    when the dataset's content (SHA-256), the tokenizer settings or the domain differ from the recorded
    ones. Raises ValueError, naming the file, for an unreadable, mismatched or non-finite dataset.
    """
    import hashlib
    import json
    import os
    from dataclasses import asdict

    spec = DOMAINS[domain]
    stem = dataset_path[: -len(".npz")] if dataset_path.endswith(".npz") else dataset_path
    tok_path, ep_path, meta_path = stem + ".tokens.npy", stem + ".episodes.npy", stem + ".tokens.json"
    digest = hashlib.sha256()
    with open(dataset_path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 24), b""):
            digest.update(chunk)
    meta = {"dataset_sha256": digest.hexdigest(), "tokenizer": asdict(tokenizer), "domain": domain, "format": 1}
    try:
        with open(meta_path) as f:
            fresh = json.load(f) == meta and os.path.exists(tok_path) and os.path.exists(ep_path)
    except (OSError, ValueError):
        fresh = False
    if not fresh:
        try:
            with np.load(dataset_path) as f:
                obs, act, starts = f["observations"], f["actions"], f["episode_starts"]
        except Exception as e:
            raise ValueError(f"cannot read dataset {dataset_path}: {type(e).__name__}: {e}")
        if (
            obs.ndim != 2
            or obs.shape[1] != spec.obs_dim
            or act.shape != (len(obs), spec.act_dim)
            or starts.shape != (len(obs),)
        ):
            raise ValueError(
                f"{dataset_path}: observations {obs.shape} / actions {act.shape} do not match {domain} ({spec.obs_dim} / {spec.act_dim})"
            )
        if len(obs) == 0 or not starts[0]:
            raise ValueError(f"{dataset_path}: empty, or the first step does not start an episode")
        if tokenizer.vocab_size > 65536:
            raise ValueError("a uint16 token store needs a vocabulary of at most 65536 tokens")
        tmp = f".{os.getpid()}.tmp"  # one writer's own files: processes that build the same store at once never collide
        tokens = np.lib.format.open_memmap(tok_path + tmp, mode="w+", dtype=np.uint16, shape=(len(obs), spec.step_len))
        try:
            for i in range(0, len(obs), 1 << 20):  # in chunks: the store may be larger than memory
                tokens[i : i + (1 << 20)] = step_tokens(tokenizer, obs[i : i + (1 << 20)], act[i : i + (1 << 20)])
        except ValueError as e:
            del tokens
            os.remove(tok_path + tmp)
            raise ValueError(f"{dataset_path}: {e}")
        tokens.flush()
        del tokens
        with open(ep_path + tmp, "wb") as f:
            np.save(f, np.flatnonzero(starts)[np.cumsum(starts) - 1].astype(np.int64))
        os.replace(tok_path + tmp, tok_path)  # atomic; a concurrent writer's identical copy may replace it again
        os.replace(ep_path + tmp, ep_path)
        with open(meta_path + tmp, "w") as f:
            json.dump(meta, f)
        os.replace(meta_path + tmp, meta_path)  # written last: its presence marks a complete store
    # copy-on-write maps: writable views for torch, the files never change
    return np.load(tok_path, mmap_mode="c"), np.load(ep_path, mmap_mode="c")


def cut_windows(tokens, episode_start, ends, domain: str, tokenizer: Tokenizer, context_len: int = 128):
    """Cut context windows that end on the complete state of each step in `ends`.

    tokens: (N, K + L) step tokens of one domain (several episodes back to back), numpy or torch.
    episode_start: (N,) index of the first step of each step's episode (windows never go before it).
    ends: (B,) step indices t; window b ends on s_t and never includes a_t.
    Returns a dict of (B, context_len) torch tensors on `tokens`' device: `tokens`, `components`
    (index within the step, 1-based; 0 for ENV and PAD), `kinds` (KIND_*), `valid` (False on padding),
    and `length` (B,), the number of real tokens (the last observed token is at `length - 1`).
    """
    spec = DOMAINS[domain]
    tokens = torch.as_tensor(tokens)
    device = tokens.device
    step_len = spec.step_len
    ends = torch.as_tensor(ends, device=device).long()
    first = torch.as_tensor(episode_start, device=device).long()[ends] * step_len
    stop = ends * step_len + spec.obs_dim  # one past the last state component of s_t in the flat stream
    start = torch.maximum(first, stop - (context_len - 1))
    flat_idx = start[:, None] + torch.arange(context_len - 1, device=device)  # (B, C-1)
    valid = flat_idx < stop[:, None]
    flat_idx = torch.where(valid, flat_idx, stop[:, None] - 1)  # any in-range index; masked below
    body = tokens.reshape(-1)[flat_idx].long()  # a uint16 token store gives int64 tokens too
    pos = flat_idx % step_len
    body = torch.where(valid, body, tokenizer.pad_token)
    components = torch.where(valid, pos + 1, 0)
    kinds = torch.where(valid, torch.where(pos < spec.obs_dim, KIND_STATE, KIND_ACTION), KIND_PAD)
    B = len(ends)
    col = lambda v: torch.full((B, 1), v, dtype=torch.long, device=device)  # noqa: E731
    return {
        "tokens": torch.cat([col(tokenizer.env_token(domain)), body], 1),
        "components": torch.cat([col(0), components], 1),
        "kinds": torch.cat([col(KIND_ENV), kinds], 1),
        "valid": torch.cat([torch.ones(B, 1, dtype=torch.bool, device=device), valid], 1),
        "length": 1 + valid.sum(1),
    }


def matching_steps(domain: str, context_len: int = 128) -> int:
    """Steps before s_t that a component-level window of `context_len` tokens reaches into (the first
    possibly cut): hopper 9, halfcheetah 5, walker2d 5, ant 3 at 128. The modality-level default."""
    spec = DOMAINS[domain]
    return max(0, math.ceil((context_len - 1 - spec.obs_dim) / spec.step_len))


def cut_step_windows(tokens, episode_start, ends, domain: str, tokenizer: Tokenizer, num_steps: int, pad_steps: int = None):
    """Modality-level windows: the steps t - num_steps .. t of each end t, one token per state and action.

    The sequence is `[ENV, s_{t-n}, a_{t-n}, ..., a_{t-1}, s_t, PAD ...]` (state i at position 2i + 1,
    action i at 2i + 2), never crossing the episode start, right-padded. Returns the same keys as
    `cut_windows` over the sequence (`tokens` holds ENV then PAD; `components` is 1 for a state token,
    2 for an action token, 0 for ENV / PAD) plus `steps`: (B, P + 1, MAX_STEP_LEN) step tokens, oldest
    first, PAD beyond the domain's components, beyond the window, and on the action a_t, which is not
    part of the window. P = `pad_steps` (default `num_steps`) sets the shapes, so domains can be batched.
    """
    spec = DOMAINS[domain]
    P = num_steps if pad_steps is None else pad_steps
    tokens = torch.as_tensor(tokens)
    device = tokens.device
    ends = torch.as_tensor(ends, device=device).long()
    first = torch.as_tensor(episode_start, device=device).long()[ends]
    count = torch.minimum(ends - first, torch.tensor(num_steps, device=device)) + 1  # real steps per window
    col = torch.arange(P + 1, device=device)
    real = col[None] < count[:, None]  # (B, P + 1), right-padded
    rows = torch.where(real, ends[:, None] - count[:, None] + 1 + col, 0)
    steps = torch.where(real[..., None], tokens[rows].long(), tokenizer.pad_token)  # (B, P + 1, K + L)
    steps[torch.arange(len(ends), device=device), count - 1, spec.obs_dim :] = tokenizer.pad_token  # hide a_t
    steps = F.pad(steps, (0, MAX_STEP_LEN - spec.step_len), value=tokenizer.pad_token)
    T = 2 * (P + 1)
    pos = torch.arange(T, device=device)[None]
    length = 2 * count
    valid = pos < length[:, None]
    kinds = torch.where(pos == 0, KIND_ENV, torch.where(pos % 2 == 1, KIND_STATE, KIND_ACTION))
    kinds = torch.where(valid, kinds, KIND_PAD)
    seq = torch.full((len(ends), T), tokenizer.pad_token, dtype=torch.long, device=device)
    seq[:, 0] = tokenizer.env_token(domain)
    components = torch.where(kinds == KIND_STATE, 1, torch.where(kinds == KIND_ACTION, 2, 0))
    return {"tokens": seq, "components": components, "kinds": kinds, "valid": valid, "length": length, "steps": steps}


# ----------------------------------------------------------------------------------------------------
# Transformer (nanoGPT-like: pre-LN blocks, SDPA attention, GELU MLP), plus rotary positions.


@dataclass
class TransformerConfig:
    """The transformer's shape. The defaults are the scripts' (and the demo study's) 4 layers of width 128 with 8 heads; the
    paper's model (Table 7: 10 layers, 8 heads, width 256, context 128, 1024 bins, GELU) is `PAPER_MODEL` below. The paper
    reports models under 7M parameters: with GPT-2's 4x-wide MLP, 10 x 256 would be 8.4M, so the MLP here is 2x wide (512
    hidden units at width 256): 5.8M parameters in all (tested)."""

    n_layer: int = 4
    n_head: int = 8
    n_embd: int = 128
    mlp_ratio: int = 2
    context_len: int = 128
    vocab_size: int = 1024 + 1 + len(DOMAINS) + 1  # value bins, MASK, environment tokens, PAD
    num_bins: int = 1024  # the output head predicts value bins only
    num_components: int = MAX_STEP_LEN + 1  # component index 0 is ENV / PAD
    dropout: float = 0.0
    rope_base: float = 10000.0
    modality_head_dim: int = 32  # ModalityTransformer only: features per component before the bin layer


PAPER_MODEL = TransformerConfig(n_layer=10, n_embd=256)  # the paper's Table 7


def rotary_tables(T: int, n_head: int, head_dim: int, base: float, device):
    """cos and signed sin of the rotary angles of positions 0..T-1, (T, 2 n_embd) each, laid out like the queries' and keys' features side
    by side (in a head, features i and i + head_dim / 2 share an angle). Made once per forward, for every layer."""
    inv_freq = 1.0 / base ** (torch.arange(0, head_dim, 2, device=device, dtype=torch.float32) / head_dim)
    angles = torch.arange(T, device=device, dtype=torch.float32)[:, None] * inv_freq  # (T, head_dim / 2)
    cos, sin = angles.cos(), angles.sin()
    return torch.cat([cos, cos], -1).repeat(1, 2 * n_head), torch.cat([-sin, sin], -1).repeat(1, 2 * n_head)


class Rotary(torch.autograd.Function):
    """RoPE (half-split form) on queries and keys side by side, (B, T, 2 n_embd): (x1, x2) -> (x1 cos - x2 sin, x2 cos + x1 sin) in each
    head. One autograd node where slices, products and a cat made a chain of copies (a fifth of a CPU training
    step before, benchmarks/RESULTS.md); the gradient of a rotation is the rotation by the opposite angle."""

    @staticmethod
    def rotate(x, cos, sin, half: int):
        out = x * cos
        o, xs, s = out.unflatten(-1, (-1, 2, half)), x.unflatten(-1, (-1, 2, half)), sin.unflatten(-1, (-1, 2, half))
        o[..., 0, :].addcmul_(xs[..., 1, :], s[..., 0, :])  # x1 cos - x2 sin
        o[..., 1, :].addcmul_(xs[..., 0, :], s[..., 1, :])  # x2 cos + x1 sin
        return out

    @staticmethod
    def forward(ctx, x, cos, sin, half: int):
        ctx.save_for_backward(cos, sin)
        ctx.half = half
        return Rotary.rotate(x, cos, sin, half)

    @staticmethod
    def backward(ctx, grad):
        cos, sin = ctx.saved_tensors
        return Rotary.rotate(grad, cos, -sin, ctx.half), None, None, None


class SelfAttention(nn.Module):
    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        assert cfg.n_embd % cfg.n_head == 0
        self.n_head, self.dropout = cfg.n_head, cfg.dropout
        self.qkv = nn.Linear(cfg.n_embd, 3 * cfg.n_embd)
        self.proj = nn.Linear(cfg.n_embd, cfg.n_embd)

    def forward(self, x, attn_mask, causal, rope, query=None):
        B, T, D = x.shape
        H, hd = self.n_head, D // self.n_head
        qk, v = self.qkv(x).split([2 * D, D], -1)
        q, k = Rotary.apply(qk, *(t.to(x.dtype) for t in rope), hd // 2).view(B, T, 2, H, hd).unbind(2)
        q, k, v = q.transpose(1, 2), k.transpose(1, 2), v.view(B, T, H, hd).transpose(1, 2)  # (B, H, T, hd) views: no copies
        if query is not None:  # one query per sequence, at position query[b]
            q = q[torch.arange(B, device=x.device), :, query][:, :, None]  # (B, H, 1, hd)
            if causal:  # the keys up to the query
                before = (torch.arange(T, device=x.device) <= query[:, None])[:, None, None, :]
                attn_mask = before if attn_mask is None else attn_mask & before
            causal, T = False, 1
        drop = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(
            q, k, v, attn_mask=attn_mask, dropout_p=drop, is_causal=causal and attn_mask is None
        )
        return self.proj(y.transpose(1, 2).reshape(B, T, D))


class Block(nn.Module):
    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(cfg.n_embd), nn.LayerNorm(cfg.n_embd)
        self.attn = SelfAttention(cfg)
        hidden = cfg.mlp_ratio * cfg.n_embd
        self.mlp = nn.Sequential(
            nn.Linear(cfg.n_embd, hidden), nn.GELU(), nn.Linear(hidden, cfg.n_embd), nn.Dropout(cfg.dropout)
        )

    def forward(self, x, attn_mask, causal, rope, query=None):
        """(B, T, D) -> (B, T, D); with `query` (B,), only position query[b] of each sequence: (B, D)."""
        if query is None:
            x = x + self.attn(self.ln1(x), attn_mask, causal, rope)
            return x + self.mlp(self.ln2(x))
        # (B, 1, D)
        x_q = x[torch.arange(len(x), device=x.device), query][:, None] + self.attn(self.ln1(x), attn_mask, causal, rope, query)
        return (x_q + self.mlp(self.ln2(x_q)))[:, 0]


class Transformer(nn.Module):
    """Token + component-position embeddings, rotary sequence positions, pre-LN blocks, bin head.

    forward(tokens, components, valid, causal) -> final hidden states (B, T, n_embd), after the last
    LayerNorm; `logits(hidden)` -> (B, T, num_bins). Pass `embeddings` (B, T, n_embd) instead of
    `tokens` to feed already-embedded inputs (the modality-level baselines). `valid` (B, T) marks real
    tokens: padded keys are never attended to, so padding cannot change real positions. With `query`
    (B,), the result is the hidden state at position query[b] only, (B, n_embd): the last block then
    computes one position instead of T (a representation T(s) reads one). forward = top(trunk(...)):
    `trunk` is everything before the last block (what last-layer fine-tuning can cache), `top` the rest.
    """

    def __init__(self, cfg: TransformerConfig, with_head: bool = True):
        super().__init__()
        self.cfg = cfg
        self.tok_emb = nn.Embedding(cfg.vocab_size, cfg.n_embd)
        self.comp_emb = nn.Embedding(cfg.num_components, cfg.n_embd)
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layer))
        self.ln_f = nn.LayerNorm(cfg.n_embd)
        self.head = nn.Linear(cfg.n_embd, cfg.num_bins) if with_head else None  # the modality level has its own heads
        self.apply(self._init_weights)
        for name, p in self.named_parameters():  # GPT-2: scale the residual projections by depth
            if name.endswith("attn.proj.weight") or name.endswith("mlp.2.weight"):
                nn.init.normal_(p, mean=0.0, std=0.02 / math.sqrt(2 * cfg.n_layer))

    @staticmethod
    def _init_weights(m):
        if isinstance(m, (nn.Linear, nn.Embedding)):
            nn.init.normal_(m.weight, mean=0.0, std=0.02)
        if isinstance(m, nn.Linear) and m.bias is not None:
            nn.init.zeros_(m.bias)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def forward(self, tokens=None, components=None, valid=None, causal: bool = False, embeddings=None, query=None):
        return self.top(self.trunk(tokens, components, valid, causal, embeddings), valid, causal, query)

    @staticmethod
    def attention_mask(valid, causal: bool):
        """The keys a query may see beyond SDPA's causal flag: (B, 1, 1, T) real keys, or None where that adds nothing. Windows are
        right-padded with a real first token (the layout of `cut_windows` and `cut_step_windows`), so a real query's earlier keys are
        all real (causal: no mask) and no query is left without a key; padded positions' outputs are never read."""
        # on the GPU the mask is always built: asking whether every token is real would stall the host
        if causal or valid is None or (not valid.is_cuda and bool(valid.all())):
            return None
        return valid[:, None, None, :]

    def rotary(self, T: int, device):
        return rotary_tables(T, self.cfg.n_head, self.cfg.n_embd // self.cfg.n_head, self.cfg.rope_base, device)

    def trunk(self, tokens=None, components=None, valid=None, causal: bool = False, embeddings=None):
        """Hidden states (B, T, n_embd) entering the last block."""
        x = self.tok_emb(tokens) if embeddings is None else embeddings  # (B, T, D)
        if x.shape[1] > self.cfg.context_len:
            raise ValueError(f"sequence of {x.shape[1]} tokens is longer than the context of {self.cfg.context_len}")
        if components is not None:
            x = x + self.comp_emb(components)
        attn_mask = self.attention_mask(valid, causal)
        x = self.drop(x)
        rope = self.rotary(x.shape[1], x.device)
        for block in self.blocks[:-1]:
            x = block(x, attn_mask, causal, rope)
        return x

    def top(self, x, valid=None, causal: bool = False, query=None):
        """The last block and the final LayerNorm on `trunk`'s hidden states: (B, T, n_embd), or (B, n_embd) at `query`."""
        return self.ln_f(
            self.blocks[-1](x, self.attention_mask(valid, causal), causal, self.rotary(x.shape[1], x.device), query)
        )

    def logits(self, hidden):
        return self.head(hidden)  # (B, T, num_bins)


class BinCrossEntropy(torch.autograd.Function):
    """F.cross_entropy's mean over (N, num_bins) logits and (N,) target bins, with its gradient, (softmax - one-hot) / N, made in one
    pass over the saved log-probabilities, in their memory: PyTorch's builds a one-hot of zeros and runs log_softmax's backward into
    new memory, twice the time of this on a CPU (benchmarks/RESULTS.md, "Against peers"). Every pre-training objective scores its
    predicted bins with it."""

    @staticmethod
    def forward(ctx, logits, targets):
        log_probs = torch.log_softmax(logits, -1)
        ctx.save_for_backward(log_probs, targets)
        ctx.spent = False
        return -log_probs.gather(1, targets[:, None]).mean()

    @staticmethod
    def backward(ctx, grad):
        if ctx.spent:  # the log-probabilities became the gradient
            raise RuntimeError("bin_cross_entropy: a second backward through the same loss (retain_graph) is not supported")
        ctx.spent = True
        log_probs, targets = ctx.saved_tensors
        g = log_probs.exp_()
        g[torch.arange(len(targets), device=g.device), targets] -= 1
        return g.mul_(grad / len(targets)), None


def bin_cross_entropy(logits, targets):
    """Mean cross-entropy of (N, num_bins) logits against (N,) bins, equal to F.cross_entropy (tested), faster to train with."""
    return BinCrossEntropy.apply(logits, targets)


class ModalityTransformer(nn.Module):
    """Modality-level model (the MTM and SMART baselines): one token per state and one per action.

    Per-domain linear encoders lift a state's (an action's) components, as the mu-law values of their bin
    centres (exactly the information the component tokens carry), into the model width; a learned MASK
    embedding replaces masked modality tokens; the same `Transformer` core runs on these embeddings. Per-
    domain heads map a token's hidden state to `modality_head_dim` features per component, and one shared
    layer classifies them into value bins, so losses and errors compare with the component level.
    """

    def __init__(self, cfg: TransformerConfig, domains):
        super().__init__()
        self.cfg, self.domains = cfg, list(domains)
        D, H = cfg.n_embd, cfg.modality_head_dim
        self.core = Transformer(cfg, with_head=False)
        self.mask_emb = nn.Parameter(0.02 * torch.randn(D))
        dims = {
            f"{d}_{kind}": n
            for d in self.domains
            for kind, n in (("state", DOMAINS[d].obs_dim), ("action", DOMAINS[d].act_dim))
        }
        self.encoders = nn.ModuleDict({k: nn.Linear(n, D) for k, n in dims.items()})
        self.heads = nn.ModuleDict({k: nn.Linear(D, n * H) for k, n in dims.items()})
        self.bin_head = nn.Linear(H, cfg.num_bins)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def _domain_rows(self, batch):
        domain = batch["tokens"][:, 0] - self.cfg.num_bins - 1
        for name in self.domains:
            rows = domain == DOMAINS[name].index
            if bool(rows.any()):
                yield name, rows

    def forward(self, batch, masked=None, causal: bool = False, predict=None, query=None):
        """batch from `cut_step_windows`; masked (B, T): modality tokens replaced by MASK. -> (B, T, D), or (B, D) at `query` (B,).

        With `predict`, a list of (B, T) masks, also returns `component_logits` for each, computed inside
        forward so that DistributedDataParallel sees every parameter it uses.
        """
        steps = batch["steps"]
        values = (steps.float() + 0.5) * (2.0 / self.cfg.num_bins) - 1.0  # bin centres in mu-law space
        x = self.core.tok_emb(batch["tokens"]).clone()  # ENV at position 0; the rest is filled in below
        for name, rows in self._domain_rows(batch):
            K, L = DOMAINS[name].obs_dim, DOMAINS[name].act_dim
            sub = x[rows]
            sub[:, 1::2] = self.encoders[f"{name}_state"](values[rows, :, :K])  # (b, P + 1, D)
            sub[:, 2::2] = self.encoders[f"{name}_action"](values[rows, :-1, K : K + L])  # (b, P, D)
            x[rows] = sub
        if masked is not None:
            x = torch.where(masked[..., None], self.mask_emb.to(x.dtype), x)
        hidden = self.core(embeddings=x, components=batch["components"], valid=batch["valid"], causal=causal, query=query)
        return hidden if predict is None else (hidden, [self.component_logits(hidden, batch, p) for p in predict])

    def component_logits(self, hidden, batch, predicted):
        """Bin logits of every component of the modality tokens marked in `predicted` (B, T).

        Returns (logits (M, num_bins), targets (M,), components (M,), domains (M,)), with components
        numbered as at the component level (state 1..K, action K+1..K+L).
        """
        out = []
        for name, rows in self._domain_rows(batch):
            spec = DOMAINS[name]
            h, steps, pred = hidden[rows], batch["steps"][rows], predicted[rows]
            for kind, first, dim, slots in (
                ("state", 0, spec.obs_dim, slice(1, None, 2)),
                ("action", spec.obs_dim, spec.act_dim, slice(2, None, 2)),
            ):
                sel = pred[:, slots]  # (b, slots)
                feats = self.heads[f"{name}_{kind}"](h[:, slots][sel]).view(-1, dim, self.cfg.modality_head_dim)
                logits = self.bin_head(F.gelu(feats))  # (m, dim, bins)
                targets = steps[:, : sel.shape[1], first : first + dim][sel]  # (m, dim)
                comps = (first + 1 + torch.arange(dim, device=targets.device)).expand_as(targets)
                out.append(
                    (
                        logits.reshape(-1, logits.shape[-1]),
                        targets.reshape(-1),
                        comps.reshape(-1),
                        torch.full_like(targets.reshape(-1), spec.index),
                    )
                )
        return tuple(torch.cat(parts) for parts in zip(*out))


def model_from_checkpoint(ckpt: dict) -> nn.Module:
    """Rebuild the pre-trained model of a pasta_*.py checkpoint (either tokenization level), weights loaded. A checkpoint
    describes itself: objective, tokenization and attention ('causal' or 'bidirectional'), which the downstream scripts read."""
    if "attention" not in ckpt:  # written before checkpoints carried it: the attention its script used then
        ckpt["attention"] = "causal" if ckpt["objective"] == "c-gpt" else "bidirectional"
        print(
            f"notice: this {ckpt['objective']} checkpoint does not say its attention; taken as {ckpt['attention']}, as its script pre-trained it",
            file=sys.stderr,
        )
    cfg = TransformerConfig(**ckpt["model_config"])
    model = ModalityTransformer(cfg, list(ckpt["domains"])) if ckpt["tokenization"] == "modality" else Transformer(cfg)
    model.load_state_dict(ckpt["model"])
    return model
