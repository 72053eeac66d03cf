"""Downstream imitation learning (PASTA): behaviour cloning on a pre-trained representation, scored in Brax.

The policy is a small head (one hidden layer of 512, GELU) on T(s_t), the embedding of the last observed
token of a window that ends on s_t, tokenised exactly as in pre-training. `--finetune` keeps the
transformer frozen (probe), trains its last block only (last-layer) or everything (full); `--baseline
mlp` trains an MLP on raw normalised observations, `--baseline scratch` the same transformer from
random weights and `--baseline random` a probe on it with random weights (does pre-training beat any
random features?). One run evaluates the standard task, Sensor Failure (each of 11 observation
coordinates zeroed) and Dynamics Change (gravity x0.1, x0.25, x4, x10), all in one batched Brax rollout
per seed, and the same settings for two reference policies: zero torques and the dataset's mean action.

    python downstream_bc.py --checkpoint runs/<run_name>/checkpoint.pt --domain hopper
    python downstream_bc.py --baseline mlp --domain hopper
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
import torch.nn as nn
import tyro
from tqdm import tqdm

import common

# torch and JAX share the device here (the policy and the Brax rollouts): JAX must not preallocate 75% of a GPU at its first operation
# (JAX's "GPU memory allocation"); set before anything imports jax, unless the user set it
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# JAX's persistent compilation cache: the next run finds Brax's evaluation compiled (about a minute of XLA on one core per run; the same
# executable, so the same numbers); unless the user set it
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.expanduser("~"), ".cache", "pasta", "jax"))


@dataclass
class Args:
    checkpoint: str | None = None
    """pre-trained checkpoint (any pasta_*.py); not needed with --baseline mlp"""
    baseline: str = "none"
    """none (the checkpoint's representation), mlp (raw normalised observations), scratch (its transformer, random weights, trained fully) or random (its transformer, random weights, frozen: the representation control)"""
    finetune: str = "probe"
    """probe (transformer frozen), last-layer (its last block trains) or full (everything trains)"""
    domain: str = "hopper"
    """the domain to imitate (its dataset and Brax environment)"""
    data_dir: str = "data/demo"
    """folder of the `<domain>.npz` datasets"""
    seeds: int = 2
    """independent training runs, each evaluated (paper: 5)"""
    seed: int = 1
    """seed of the first run; run i uses seed + i"""
    num_steps: int = 1000
    """gradient steps (paper: 80,000)"""
    batch_size: int = 256
    """windows per step (paper: 1024)"""
    learning_rate: float = 3e-4
    """peak step size of the transformer and the head (paper: 3e-4, Adam, constant)"""
    head_lr: float | None = None
    """peak step size of the policy head alone (None: --learning-rate)"""
    lr_schedule: str = "constant"
    """constant (the paper's) or cosine: linear warm-up over --warmup-fraction of the steps, then cosine decay to 10% of the peak"""
    warmup_fraction: float = 0.05
    """share of the steps spent warming up (cosine schedule only)"""
    weight_decay: float = 0.0
    """decoupled weight decay on weight matrices (AdamW); 0 is plain Adam, the paper's"""
    adam_betas: tuple[float, float] = (0.9, 0.999)
    """Adam's (beta1, beta2) (paper: PyTorch's defaults, 0.9 and 0.999)"""
    grad_clip: float = 0.0
    """clip of the gradient's global norm (0: none, the paper's)"""
    past_actions: str = "keep"
    """keep (the paper's windows: the past actions are in them) or mask (every past action token replaced by MASK, in training and
    rollouts alike: a remedy for the gap between the dataset's past actions and the policy's own; component level only)"""
    dropout: float = 0.0
    """dropout in the part of the transformer that trains (embeddings, attention, MLP; pre-training used none)"""
    head_hidden: int = 512
    """hidden units of the policy head (paper: 512, GELU)"""
    mlp_hidden: int = 256
    """hidden units of each layer of the raw-observation MLP baseline (paper: at least 3 x 256)"""
    mlp_layers: int = 3
    """hidden layers of the raw-observation MLP baseline"""
    mlp_input: str = "raw"
    """raw (the paper's MLP: the observations as they are) or bins (the observations the transformer sees: mu-law bins decoded to their
    centres, in training, held-out errors and rollouts: does the tokenizer's resolution limit imitation?)"""
    num_eval_envs: int = 4
    """rollouts per seed and evaluation setting (paper: 256)"""
    episode_length: int = 1000
    """evaluation horizon (paper: 1000)"""
    env_chunk: int = 64
    """MJX evaluation envs stepped at a time inside the one compiled step (0: all at once): the same dynamics, about half the time on the
    CPU at 256 envs; the positional backend always steps all at once (no faster in chunks)"""
    sensor_failure: bool = True
    """also evaluate with each of the observation coordinates 0..num_sensors-1 failed (reading --sensor-value)"""
    sensor_value: str = "zero"
    """what a failed sensor reads at every step of the episode: zero (the paper's), mean (that coordinate's dataset mean), or mask (the
    MASK token, in the whole window: component-level transformers only)"""
    num_sensors: int = 11
    """sensor-failure variants (paper: 11)"""
    dynamics_change: bool = True
    """also evaluate at other gravities"""
    gravities: tuple[float, ...] = (0.1, 0.25, 4.0, 10.0)
    """gravity multipliers of the dynamics-change variants (paper: 0.1, 0.25, 4, 10)"""
    val_interval: int = 100
    """steps between held-out errors: the policy's action MSE on held-out episodes (the checkpoint's validation split), open loop"""
    val_samples: int = 2048
    """held-out steps the error is measured on (a fixed sample of them)"""
    cache_gb: float = 8.0
    """largest cache of a frozen trunk's hidden states kept in memory, GB: last-layer fine-tuning caches them (dataset steps x
    context x width x 4 bytes) when they fit and the run reads more windows than the dataset has"""
    capture_video: bool = False
    """render one evaluation episode per seed of each --video-settings to videos/<run_name>/<setting>_seed<k>.mp4 (and wandb); on the CPU
    about 0.1 s per 240 x 320 frame, so up to 2 minutes per 1000-step episode (the rollouts themselves are unchanged)"""
    video_settings: tuple[str, ...] = ("standard",)
    """the evaluation variants rendered with --capture-video: standard, and any of sensor_<i> and gravity_x<g> evaluated (e.g. sensor_0 gravity_x4)"""
    save_model: bool = False
    """save each seed's trained policy beside scores.json (policy_seed<k>.pt), to evaluate or render it again with --load-model"""
    load_model: str | None = None
    """a run folder written with --save-model (same policy, domain and checkpoint): evaluate its seeds' saved policies instead of training"""
    bootstrap_reps: int = 2000
    """bootstrap resamples of the printed IQM intervals"""
    save_interval: int = 250
    """steps between checkpoints of the seed in training (each finished seed is kept as well)"""
    resume: str | None = None
    """run folder of an interrupted run of this command: its finished seeds are kept and the seed in training goes on from its checkpoint"""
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


def check_args(args: Args):
    if args.baseline not in ("none", "mlp", "scratch", "random"):
        raise SystemExit(f"error: unknown --baseline {args.baseline!r}; valid: none, mlp, scratch, random")
    if args.finetune not in ("probe", "last-layer", "full"):
        raise SystemExit(f"error: unknown --finetune {args.finetune!r}; valid: probe, last-layer, full")
    if args.baseline != "mlp" and not args.checkpoint:
        raise SystemExit("error: --checkpoint is needed (or --baseline mlp)")
    if args.mlp_input not in ("raw", "bins"):
        raise SystemExit(f"error: unknown --mlp-input {args.mlp_input!r}; valid: raw, bins")
    if args.mlp_input != "raw" and args.baseline != "mlp":
        raise SystemExit("error: --mlp-input is the raw MLP's (--baseline mlp)")
    if args.past_actions not in ("keep", "mask"):
        raise SystemExit(f"error: unknown --past-actions {args.past_actions!r}; valid: keep, mask")
    if args.lr_schedule not in ("constant", "cosine"):
        raise SystemExit(f"error: unknown --lr-schedule {args.lr_schedule!r}; valid: constant, cosine")
    if not 0.0 <= args.dropout < 1.0 or not 0.0 <= args.warmup_fraction < 1.0:
        raise SystemExit("error: --dropout and --warmup-fraction must be in [0, 1)")
    if args.resume and not os.path.exists(os.path.join(args.resume, "config.json")):
        raise SystemExit(f"error: --resume {args.resume}: no config.json there (not a run folder of this script)")
    variants = [v for _, v, _, _ in evaluation_settings(args)]
    if args.capture_video and (unknown := [v for v in args.video_settings if v not in variants]):
        raise SystemExit(f"error: --video-settings {unknown[0]!r} is not evaluated in this run; valid: {', '.join(variants)}")
    if args.load_model and (
        missing := [
            s
            for s in range(args.seed, args.seed + args.seeds)
            if not os.path.exists(os.path.join(args.load_model, f"policy_seed{s}.pt"))
        ]
    ):
        raise SystemExit(
            f"error: --load-model {args.load_model}: no policy_seed{missing[0]}.pt there (was it run with --save-model and these seeds?)"
        )
    if args.domain not in common.DOMAINS:
        raise SystemExit(f"error: unknown domain {args.domain!r}; valid: {', '.join(common.DOMAINS)}")
    if not 0 <= args.num_sensors <= common.DOMAINS[args.domain].obs_dim:
        raise SystemExit(
            f"error: --num-sensors {args.num_sensors} is out of range for {args.domain} (0..{common.DOMAINS[args.domain].obs_dim})"
        )
    if any(g <= 0 for g in args.gravities):
        raise SystemExit(f"error: gravity multipliers must be positive, got {args.gravities}")
    for name in ("seeds", "num_steps", "batch_size", "num_eval_envs", "episode_length", "save_interval"):
        if getattr(args, name) <= 0:
            raise SystemExit(f"error: --{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if args.env_chunk < 0:
        raise SystemExit(f"error: --env-chunk must be 0 (all envs at once) or positive, got {args.env_chunk}")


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


def lr_factor(step: int, args: Args) -> float:
    """Multiplier of the peak step sizes at `step`: 1 (constant), or a linear warm-up, then cosine decay to 10%."""
    if args.lr_schedule == "constant":
        return 1.0
    warmup = max(1, round(args.warmup_fraction * args.num_steps))
    if step < warmup:
        return (step + 1) / warmup
    return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warmup) / max(1, args.num_steps - warmup))))


def param_groups(policy, args: Args):
    """AdamW's groups: the head at --head-lr, the transformer at --learning-rate, weight decay on matrices only."""
    groups = []
    for part, lr in ((policy.head, args.head_lr or args.learning_rate), (policy.encoder, args.learning_rate)):
        trainable = [p for p in part.parameters() if p.requires_grad] if part is not None else []
        for matrices in (True, False):
            if chosen := [p for p in trainable if (p.ndim >= 2) == matrices]:
                groups.append({"params": chosen, "lr": lr, "weight_decay": args.weight_decay if matrices else 0.0})
    return groups


def evaluation_settings(args: Args):
    """(task, variant, gravity multiplier, zeroed observation coordinate or -1) of every evaluation."""
    settings = [("standard", "standard", 1.0, -1)]
    if args.sensor_failure:
        settings += [("sensor_failure", f"sensor_{i}", 1.0, i) for i in range(args.num_sensors)]
    if args.dynamics_change:
        settings += [("dynamics_change", f"gravity_x{g:g}", g, -1) for g in args.gravities]
    return settings


def normalised_score(returns, random_return, expert_return):
    """Expert-normalised score: 0 for the random policy's return, 1 for the expert's."""
    return (returns - random_return) / (expert_return - random_return)


def sensor_mask(sensors, obs_dim):
    """(E, obs_dim) multipliers: 0 on each env's failed observation coordinate (-1: none), 1 elsewhere."""
    sensors = torch.as_tensor(sensors)
    keep = torch.ones(len(sensors), obs_dim)
    failed = sensors >= 0
    keep[failed, sensors[failed]] = 0.0
    return keep


def make_eval_env(spec, backend: str, gravity_scales, episode_length: int, chunk: int = 0):
    """Jitted reset and step of len(gravity_scales) Brax envs, env i with gravity x gravity_scales[i], stepped `chunk` envs at a time
    inside the one compiled step (0: all at once). Each env's dynamics are the same either way; MJX on the CPU costs less per env in
    small batches (benchmarks/RESULTS.md, "Evaluation rollouts")."""
    import jax
    import jax.numpy as jnp
    from brax import envs
    from brax.envs.base import Wrapper
    from brax.envs.wrappers.training import EpisodeWrapper

    base = envs.get_environment(spec.brax_env, backend=backend)
    sys0, E = base.sys, len(gravity_scales)
    C = chunk if 0 < chunk < E else E
    n = -(-E // C)  # chunks; the last one filled up with copies of the last env, whose results are dropped
    gravity = sys0.gravity * jnp.asarray(gravity_scales, dtype=sys0.gravity.dtype)[:, None]  # (E, 3)
    split = lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], n * C - E, 0)]).reshape(n, C, *x.shape[1:])  # noqa: E731

    def each(fn, *xs):  # fn(an env's gravity, its inputs) on every env: vmap within a chunk, lax.map over the chunks
        out = jax.lax.map(lambda a: jax.vmap(fn)(*a), jax.tree.map(split, (gravity, *xs)))
        return jax.tree.map(lambda x: x.reshape(n * C, *x.shape[2:])[:E], out)

    def at(
        g,
    ):  # the env under gravity g, as Brax's DomainRandomizationVmapWrapper sets it (sys.opt.gravity: mjx; sys.gravity: the rest)
        base.unwrapped.sys = sys0.tree_replace({"opt.gravity": g}).replace(gravity=g)
        return base

    class Gravities(Wrapper):
        def reset(self, rng):
            return each(lambda g, r: at(g).reset(r), rng)

        def step(self, state, action):
            return each(lambda g, s, a: at(g).step(s, a), state, action)

    env = EpisodeWrapper(Gravities(base), episode_length, 1)  # Brax's order: the time limit runs outside the per-env dynamics
    # step returns a few fields weakly typed where reset's are not, so the second step would trace and compile the step again
    strong = lambda state: jax.tree.map(lambda x: x.astype(x.dtype), state)  # noqa: E731 - the same values, typed as reset types them
    reset, step = jax.jit(env.reset), jax.jit(lambda state, action: strong(env.step(state, action)))
    # the inputs committed to the device: JAX compiles a step once per placement, and a fresh jnp array (uncommitted), DLPack's
    # (committed) and a state that either made would otherwise compile the step up to three times
    put = lambda x: jax.device_put(x, jax.devices()[0])  # noqa: E731
    return lambda rng: reset(put(rng)), lambda state, action: step(state, put(action))


@torch.no_grad()
def rollout(
    policy,
    env_reset,
    env_step,
    keep,
    seed: int,
    horizon: int,
    spec,
    tokenizer,
    windows,
    device,
    record=(),
    fill=0.0,
    mask_failed=False,
):
    """Returns (E,) of one episode per env, early termination respected. Each env keeps its own token
    history, windowed by `windows` exactly as in training (`windows` None: the policy reads raw obs).
    A failed sensor (`keep` 0) reads `fill` (0, or (K,) dataset means), or its token is MASK (`mask_failed`) at every step.
    With `record` (env indices), returns ((E,), {env: [(q, qd) of every step until it ends]}) for rendering."""
    import jax

    E = len(keep)
    state = env_reset(jax.random.split(jax.random.PRNGKey(seed), E))
    history = torch.full((E * horizon, spec.step_len), tokenizer.pad_token, dtype=torch.long, device=device)
    first = (torch.arange(E * horizon, device=device) // horizon) * horizon  # each env's history is one episode
    total, alive = torch.zeros(E, device=device), torch.ones(E, device=device)
    trajectories = {e: [] for e in record}
    for t in tqdm(range(horizon), desc=f"rollout seed {seed}, {E} envs", leave=False):
        for e in [e for e in record if alive[e]]:
            trajectories[e].append((np.asarray(state.pipeline_state.q[e]), np.asarray(state.pipeline_state.qd[e])))
        # (E, K), failed sensors read `fill`
        o = torch.from_dlpack(state.obs).to(device) * keep + (1 - keep) * torch.as_tensor(fill, device=device)
        rows = torch.arange(E, device=device) * horizon + t
        observed = tokenizer.encode(o, "observations")
        history[rows, : spec.obs_dim] = torch.where(keep > 0, observed, tokenizer.mask_token) if mask_failed else observed
        live = alive.bool()  # an ended env's action is never scored: the policy runs on the live ones only
        a = torch.zeros(E, spec.act_dim, device=device)
        a[live] = policy(obs=o[live]) if windows is None else policy(window=windows(history, first, rows[live]))
        history[rows, spec.obs_dim :] = tokenizer.encode(a, "actions")
        state = env_step(state, jax.dlpack.from_dlpack(a.float().contiguous()))
        total += alive * torch.from_dlpack(state.reward).to(device)
        alive *= 1.0 - torch.from_dlpack(state.done).to(device)
        if not alive.any():
            break
    return (total, trajectories) if record else total


def renderer_check():
    """Start MuJoCo's renderer once (headless: EGL unless MUJOCO_GL says otherwise); a clear error where none can start."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import mujoco

        mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 240, 320).close()
    except Exception as e:  # noqa: BLE001 - whatever the GL back-end raised
        raise SystemExit(
            f"error: --capture-video cannot start MuJoCo's renderer (MUJOCO_GL={os.environ['MUJOCO_GL']}): {type(e).__name__}: {e}; "
            "on Debian/Ubuntu install EGL with `apt-get install libegl1 libgl1-mesa-dri`, or set MUJOCO_GL=osmesa (libosmesa6)"
        )


def render_video(mj_model, trajectory, path: str, fps: float, height: int = 240, width: int = 320):
    """(T, H, W, 3) uint8 frames of a recorded trajectory [(q, qd)] from the model's tracking camera, written to `path` (mp4)."""
    import imageio
    import mujoco

    renderer, data = mujoco.Renderer(mj_model, height, width), mujoco.MjData(mj_model)
    frames = []
    for q, qd in tqdm(trajectory, desc=f"rendering {os.path.basename(path)}", leave=False):
        data.qpos, data.qvel = q, qd
        mujoco.mj_forward(mj_model, data)
        renderer.update_scene(data, camera=0 if mj_model.ncam else -1)
        frames.append(renderer.render().copy())
    renderer.close()
    os.makedirs(os.path.dirname(path), exist_ok=True)
    imageio.mimwrite(path, frames, fps=float(fps), macro_block_size=8)
    return np.stack(frames)


class Policy(nn.Module):
    """tanh(head(T(s_t))) on a (pre-trained) transformer, or an MLP on normalised raw observations."""

    def __init__(self, encoder, args: Args, spec, obs_mean, obs_std, causal: bool, tokenizer=None):
        super().__init__()
        self.encoder, self.causal = encoder, causal
        # the MLP on the tokenizer's resolution
        self.bins = tokenizer if encoder is None and args.mlp_input == "bins" else None
        self.register_buffer("obs_mean", torch.as_tensor(obs_mean, dtype=torch.float32))
        self.register_buffer("obs_std", torch.as_tensor(obs_std, dtype=torch.float32))
        if encoder is None:
            layers, width = [], spec.obs_dim
            for _ in range(args.mlp_layers):
                layers += [nn.Linear(width, args.mlp_hidden), nn.ReLU()]
                width = args.mlp_hidden
            self.head = nn.Sequential(*layers, nn.Linear(width, spec.act_dim))
        else:
            D = encoder.cfg.n_embd
            self.head = nn.Sequential(nn.Linear(D, args.head_hidden), nn.GELU(), nn.Linear(args.head_hidden, spec.act_dim))

    def representation(self, window=None, features=None, trunk=None):
        """(B, D) T(s_t), the hidden state of the last observed token (the last block computes only that one); `features`: cached
        T(s) of a frozen transformer; `trunk`: cached hidden states entering its last block (with the window's valid and length)."""
        if features is not None:
            return features
        if trunk is not None:
            return self.encoder.top(trunk, window["valid"], self.causal, window["length"] - 1)
        if isinstance(self.encoder, common.ModalityTransformer):
            return self.encoder(window, query=window["length"] - 1)
        return self.encoder(
            window["tokens"], window["components"], window["valid"], causal=self.causal, query=window["length"] - 1
        )

    def forward(self, window=None, obs=None, features=None, trunk=None):
        if self.encoder is None:
            obs = obs if self.bins is None else self.bins.decode(self.bins.encode(obs, "observations"))
            return torch.tanh(self.head((obs - self.obs_mean) / self.obs_std))
        return torch.tanh(self.head(self.representation(window, features, trunk)))


@torch.no_grad()
def dataset_representations(policy, windows, num_steps: int, device, batch_size: int = 1024):
    """(num_steps, D) T(s_t) of every dataset step t on the CPU, for a frozen transformer; `windows(ends)`
    cuts the training windows that end at the steps `ends`."""
    ends = torch.arange(num_steps).split(batch_size)
    return torch.cat(
        [
            policy.representation({k: v.to(device) for k, v in windows(e).items()}).float().cpu()
            for e in tqdm(ends, desc="caching T(s) of the dataset", leave=False)
        ]
    )


@torch.no_grad()
def dataset_trunk(policy, windows, num_steps: int, device, batch_size: int = 256):
    """(num_steps, T, D) hidden states entering the last block of every dataset step's window, on the CPU, for a
    component-level transformer whose other blocks are frozen (last-layer fine-tuning)."""
    out = None
    for e in tqdm(torch.arange(num_steps).split(batch_size), desc="caching the frozen blocks' output", leave=False):
        w = {k: v.to(device) for k, v in windows(e).items()}
        h = policy.encoder.trunk(w["tokens"], w["components"], w["valid"], causal=policy.causal).float().cpu()
        out = torch.empty(num_steps, *h.shape[1:]) if out is None else out
        out[e] = h
    return out


if __name__ == "__main__":
    args = tyro.cli(Args)
    check_args(args)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    spec = common.DOMAINS[args.domain]
    tokenizer = common.Tokenizer()
    pretrained, ckpt = (None, None) if args.baseline == "mlp" else load_checkpoint(args.checkpoint, device)
    if ckpt is not None:
        tokenizer = common.Tokenizer(**ckpt["tokenizer"])
        if args.domain not in ckpt["domains"]:
            raise SystemExit(
                f"error: {args.domain} is not in the checkpoint, which was trained on {', '.join(ckpt['domains'])}"
            )
    path = os.path.join(args.data_dir, f"{args.domain}.npz")
    try:
        with np.load(path) as f:
            obs, act, starts, meta = f["observations"], f["actions"], f["episode_starts"], json.loads(str(f["metadata"]))
    except Exception as e:
        raise SystemExit(f"error: cannot read dataset {path}: {type(e).__name__}: {e}")
    if obs.shape[1:] != (spec.obs_dim,) or act.shape[1:] != (spec.act_dim,):
        raise SystemExit(f"error: {path} does not match {args.domain} ({spec.obs_dim} / {spec.act_dim})")
    expert, random_return, zero_return = meta["expert_return"], meta["random_return"], meta.get("zero_action_return")
    best = max(r for r in (random_return, zero_return) if r is not None)
    if expert < best + max(100.0, 0.5 * abs(best)):  # collect_sac.py's clearly_above
        print(
            f"warning: {path}: the expert return {expert:.0f} is not clearly above the random ({random_return:.0f}) and zero-action "
            f"({'unknown' if zero_return is None else f'{zero_return:.0f}'}) returns; normalised scores of this dataset say little",
            file=sys.stderr,
        )
    tokens = torch.from_numpy(common.step_tokens(tokenizer, obs, act))
    episode_start = torch.from_numpy(np.flatnonzero(starts)[np.cumsum(starts) - 1])
    # held-out episodes: the checkpoint's validation split (pre-training never saw them), else the same rule as pre-training's
    first = np.flatnonzero(starts)
    val_episodes = (
        ckpt["val_episodes"][args.domain]
        if ckpt
        else np.sort(np.random.default_rng(0).permutation(len(first))[: max(1, round(0.1 * len(first)))])
    )
    held_out = np.isin(episode_start.numpy(), first[val_episodes])
    train_steps = torch.from_numpy(np.flatnonzero(~held_out))
    val_steps = torch.from_numpy(
        np.sort(
            np.random.default_rng(1).choice(
                np.flatnonzero(held_out), min(args.val_samples, int(held_out.sum())), replace=False
            )
        )
    )
    obs_mean, obs_std = obs.mean(0), obs.std(0) + 1e-3  # CORL's normalisation, for the MLP baseline
    modality = ckpt is not None and ckpt["tokenization"] == "modality"
    if args.sensor_value not in ("zero", "mean", "mask"):
        raise SystemExit(f"error: unknown --sensor-value {args.sensor_value!r}; valid: zero, mean, mask")
    if args.sensor_value == "mask" and (modality or args.baseline == "mlp"):
        raise SystemExit(
            f"error: --sensor-value mask needs a component-level checkpoint (the {'modality level has no MASK token per sensor' if modality else 'raw MLP reads no tokens'}); use zero or mean"
        )
    fill = torch.as_tensor(obs_mean, dtype=torch.float32) if args.sensor_value == "mean" else 0.0  # what a failed sensor reads
    if args.past_actions == "mask" and (modality or args.baseline == "mlp"):
        raise SystemExit("error: --past-actions mask needs a component-level checkpoint (the raw MLP reads no past actions)")
    causal = ckpt is not None and ckpt["attention"] == "causal"  # as it was pre-trained
    context_len = ckpt["model_config"]["context_len"] if ckpt else 0
    context_steps = (ckpt["args"].get("context_steps", 0) or common.matching_steps(args.domain, context_len)) if ckpt else 0

    def windows(tok, first, ends):  # the same in training, held-out errors and rollouts
        if modality:
            return common.cut_step_windows(tok, first, ends, args.domain, tokenizer, context_steps)
        w = common.cut_windows(tok, first, ends, args.domain, tokenizer, context_len)
        if args.past_actions == "mask":  # the policy never reads past actions: the dataset's and its own look the same
            w["tokens"] = torch.where(w["kinds"] == common.KIND_ACTION, tokenizer.mask_token, w["tokens"])
        return w

    def inputs(ends):  # what the policy reads at the dataset steps `ends`
        if args.baseline == "mlp":
            return {"obs": torch.from_numpy(obs[ends.numpy()]).to(device)}
        if features is not None:
            return {"features": features[ends].to(device)}
        if trunk_cache is not None:
            w = windows(tokens, episode_start, ends)
            return {
                "window": {"valid": w["valid"].to(device), "length": w["length"].to(device)},
                "trunk": trunk_cache[ends].to(device),
            }
        return {"window": {k: v.to(device) for k, v in windows(tokens, episode_start, ends).items()}}

    @torch.no_grad()
    def held_out_error(policy):  # open loop: the policy's actions against the dataset's on held-out steps
        policy.eval()
        err = torch.cat(
            [
                ((policy(**inputs(e)) - torch.from_numpy(act[e.numpy()]).to(device)) ** 2).mean(1).float().cpu()
                for e in val_steps.split(256)
            ]
        )
        policy.train()
        return float(err.mean())

    sampled = torch.zeros(len(obs), dtype=torch.bool)
    sampled[val_steps] = True
    val_episodes_first = torch.unique(episode_start[val_steps])  # (E,) first steps of the held-out episodes sampled
    # (E,) up to the last sampled step
    val_horizon = torch.stack([val_steps[episode_start[val_steps] == e].max() - e + 1 for e in val_episodes_first])

    @torch.no_grad()
    def own_action_error(policy):  # the same held-out steps, each window's past actions the policy's own, as in a rollout
        if args.baseline == "mlp":
            return held_out_error(policy)  # the MLP reads no past actions
        policy.eval()
        E, H = len(val_episodes_first), int(val_horizon.max())
        history = torch.full((E * H, spec.step_len), tokenizer.pad_token, dtype=torch.long, device=device)
        first_row = (torch.arange(E * H, device=device) // H) * H
        errors = []
        for t in tqdm(range(H), desc="held-out error, own past actions", leave=False):
            live = torch.nonzero(val_horizon > t).squeeze(1)
            rows, at = (live * H + t).to(device), val_episodes_first[live] + t  # history rows, dataset steps
            history[rows, : spec.obs_dim] = tokens[at, : spec.obs_dim].to(device)  # the dataset's states
            a = policy(window=windows(history, first_row, rows))
            history[rows, spec.obs_dim :] = tokenizer.encode(a, "actions")  # the policy's actions
            chosen = sampled[at]
            errors.append(
                ((a[chosen.to(device)] - torch.from_numpy(act[at[chosen].numpy()]).to(device)) ** 2).mean(1).float().cpu()
            )
        policy.train()
        return float(torch.cat(errors).mean())

    # probing freezes the transformer: compute T(s) once per dataset step when that is cheaper than per batch
    cache = (args.baseline == "random" or args.baseline == "none" and args.finetune == "probe") and len(
        obs
    ) < args.num_steps * args.batch_size
    features = None
    # last-layer fine-tuning freezes every block but the last: cache the hidden states entering it, where they fit in memory
    cache_trunk = (
        args.baseline == "none"
        and args.finetune == "last-layer"
        and not modality
        and len(obs) < args.num_steps * args.batch_size
        and len(obs) * ckpt["model_config"]["context_len"] * ckpt["model_config"]["n_embd"] * 4 <= args.cache_gb * 2**30
    )
    trunk_cache = None

    run_name = f"{args.domain}__{args.exp_name}__{args.baseline if args.baseline != 'none' else ckpt['objective'] + '-' + args.finetune}__{args.seed}__{int(time.time())}"
    run_dir, wandb_id = os.path.join(args.runs_dir, run_name), uuid.uuid4().hex[:12]
    if args.resume:  # the same run folder, its finished seeds and the checkpoint of the seed in training
        run_dir = os.path.normpath(args.resume)
        run_name = os.path.basename(run_dir)
        with open(os.path.join(run_dir, "config.json")) as f:
            config = json.load(f)
        now, default = json.loads(json.dumps(asdict(args))), json.loads(json.dumps(asdict(Args())))
        # an option the run's config lacks came after it: the run had its default (a new option defaults to the old behaviour)
        if differ := [
            k for k in now if k not in ("resume", "wandb_mode", "env_chunk") and config["args"].get(k, default[k]) != now[k]
        ]:
            raise SystemExit(
                f"error: --resume {run_dir}: this command differs from that run's in {', '.join('--' + k.replace('_', '-') for k in differ)}"
            )
        wandb_id = config["wandb_id"]
    video_env = None
    if args.capture_video:  # before anything is written: a clear error where no renderer can start
        renderer_check()
        from brax import envs

        video_env = envs.get_environment(spec.brax_env, backend=meta.get("backend", "positional"))
    os.makedirs(run_dir, exist_ok=True)
    if not args.resume:
        with open(os.path.join(run_dir, "config.json"), "w") as f:
            json.dump(
                {"args": asdict(args), "run_name": run_name, "wandb_id": wandb_id, "command": " ".join(sys.argv)}, f, indent=2
            )
    import wandb

    wandb.init(
        project=args.wandb_project,
        entity=args.wandb_entity,
        mode=args.wandb_mode,
        name=run_name,
        config=asdict(args),
        dir=run_dir,
        id=wandb_id,
        resume="allow",
    )

    # one batched environment for every evaluation setting: per-env gravity, per-env zeroed sensor
    settings = evaluation_settings(args)
    N, S = args.num_eval_envs, len(settings)
    backend = meta.get("backend", "positional")  # the dynamics the data was collected with
    env_reset, env_step = make_eval_env(
        spec,
        backend,
        np.repeat([g for _, _, g, _ in settings], N),
        args.episode_length,
        args.env_chunk if backend == "mjx" else 0,
    )
    keep = sensor_mask(np.repeat([i for _, _, _, i in settings], N), spec.obs_dim).to(device)

    scores, curves, own = (
        [],
        {},
        {},
    )  # curves[seed]: [step, training loss, held-out action MSE]; own[seed]: that MSE with the policy's own past actions
    for run in range(args.seeds):
        seed = args.seed + run
        seed_path, training_path = os.path.join(run_dir, f"seed{seed}.json"), os.path.join(run_dir, f"training_seed{seed}.pt")
        if os.path.exists(seed_path):  # finished before the run was interrupted
            with open(seed_path) as f:
                kept = json.load(f)
            scores, curves[seed], own[seed] = scores + kept["scores"], kept["curve"], kept["held_out_mse_own_actions"]
            print(f"seed {seed}: kept from {seed_path}")
            continue
        curves[seed] = []
        torch.manual_seed(seed)
        gen = torch.Generator().manual_seed(seed)
        encoder = None
        if args.baseline != "mlp":
            encoder, _ = load_checkpoint(args.checkpoint, device)
            if args.baseline in ("scratch", "random"):  # same architecture, random weights (random: one draw for every seed)
                with torch.random.fork_rng():
                    torch.manual_seed(args.seed if args.baseline == "random" else seed)
                    encoder = type(encoder)(encoder.cfg, *([list(ckpt["domains"])] if modality else [])).to(device)
        policy = Policy(encoder, args, spec, obs_mean, obs_std, causal, tokenizer).to(device)
        if cache and features is None:  # the same frozen weights for every seed
            features = dataset_representations(policy, lambda ends: windows(tokens, episode_start, ends), len(obs), device)
        if cache_trunk and trunk_cache is None:
            trunk_cache = dataset_trunk(policy.eval(), lambda ends: windows(tokens, episode_start, ends), len(obs), device)
        if encoder is not None:
            core = encoder.core if modality else encoder
            trains = {"probe": [], "last-layer": [core.blocks[-1]], "full": [encoder]}[
                {"scratch": "full", "random": "probe"}.get(args.baseline, args.finetune)
            ]
            for p in encoder.parameters():
                p.requires_grad_(False)
            for m in (
                m for part in trains for m in part.modules()
            ):  # what trains gets its gradients, and the dropout asked for
                for p in m.parameters(recurse=False):
                    p.requires_grad_(True)
                if isinstance(m, nn.Dropout):
                    m.p = args.dropout
                elif isinstance(m, common.SelfAttention):
                    m.dropout = args.dropout
        # ---------------------------------------------------------------------- behaviour cloning
        trained = [p for p in policy.parameters() if p.requires_grad]  # clipped together, listed once
        optimizer = torch.optim.AdamW(param_groups(policy, args), betas=args.adam_betas)
        schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: lr_factor(step, args))
        state = {
            "policy": policy,
            "optimizer": optimizer,
            "schedule": schedule,
        }  # what a checkpoint of the seed in training holds
        start = 0
        if os.path.exists(training_path):  # interrupted in training: go on from its last checkpoint
            saved = torch.load(training_path, map_location=device, weights_only=False)
            for k, v in state.items():
                v.load_state_dict(saved[k])
            gen.set_state(saved["generator"])
            torch.set_rng_state(saved["torch_rng"])
            start, curves[seed] = saved["step"], saved["curve"]
            print(f"seed {seed}: resumed at step {start} from {training_path}")
        if args.load_model:  # a saved policy, evaluated as it is: no training; its held-out error measured once
            policy.load_state_dict(torch.load(os.path.join(args.load_model, f"policy_seed{seed}.pt"), map_location=device))
            start, curves[seed] = args.num_steps, [[args.num_steps, None, held_out_error(policy)]]
        policy.train()
        pbar = tqdm(range(start, args.num_steps), desc=f"BC seed {seed}", initial=start, total=args.num_steps)
        for step in pbar:
            ends = train_steps[torch.randint(len(train_steps), (args.batch_size,), generator=gen)]
            loss = ((policy(**inputs(ends)) - torch.from_numpy(act[ends.numpy()]).to(device)) ** 2).mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if args.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(trained, args.grad_clip)
            optimizer.step()
            schedule.step()
            if step % 50 == 0 or step == args.num_steps - 1:
                pbar.set_postfix(loss=f"{loss.item():.4f}")
                wandb.log({f"seed{seed}/bc_loss": loss.item()}, step=run * args.num_steps + step)
            if (step + 1) % args.val_interval == 0 or step == args.num_steps - 1:
                curves[seed].append([step + 1, loss.item(), held_out_error(policy)])
                wandb.log({f"seed{seed}/held_out_mse": curves[seed][-1][2]}, step=run * args.num_steps + step)
            if (step + 1) % args.save_interval == 0 and step + 1 < args.num_steps:
                torch.save(
                    {k: v.state_dict() for k, v in state.items()}
                    | {
                        "step": step + 1,
                        "curve": curves[seed],
                        "generator": gen.get_state(),
                        "torch_rng": torch.get_rng_state(),
                    },
                    training_path + ".tmp",
                )
                os.replace(training_path + ".tmp", training_path)  # atomic: an interruption leaves the previous checkpoint

        own[seed] = own_action_error(policy)
        wandb.log({f"seed{seed}/held_out_mse_own_actions": own[seed]}, step=run * args.num_steps + args.num_steps - 1)
        if args.save_model:
            torch.save(policy.state_dict(), os.path.join(run_dir, f"policy_seed{seed}.pt"))
        policy.eval()
        record = (
            [i * N for i, (_, variant, _, _) in enumerate(settings) if variant in args.video_settings]
            if args.capture_video
            else []
        )
        returns = rollout(
            policy,
            env_reset,
            env_step,
            keep,
            seed,
            args.episode_length,
            spec,
            tokenizer,
            None if args.baseline == "mlp" else windows,
            device,
            record=record,
            fill=fill,
            mask_failed=args.sensor_value == "mask",
        )
        returns, trajectories = returns if record else (returns, {})
        returns = returns.view(S, N).cpu().numpy()
        for e, trajectory in trajectories.items():  # the first env of each rendered setting
            path, t0 = os.path.join("videos", run_name, f"{settings[e // N][1]}_seed{seed}.mp4"), time.time()
            frames = render_video(video_env.sys.mj_model, trajectory, path, fps=1.0 / float(video_env.dt))
            print(f"-> {path}: {len(frames)} frames in {time.time() - t0:.0f} s")
            if args.wandb_mode != "disabled":
                wandb.log({f"videos/{settings[e // N][1]}_seed{seed}": wandb.Video(path, format="mp4")})
        seed_scores = []
        for (task, variant, _, _), r in zip(settings, returns):
            score = normalised_score(r, random_return, expert)
            seed_scores.append(
                {
                    "task": task,
                    "variant": variant,
                    "seed": seed,
                    "return": float(r.mean()),
                    "score": float(score.mean()),
                    "held_out_mse": curves[seed][-1][2],
                    "held_out_mse_own_actions": own[seed],
                }
            )
            wandb.summary[f"{task}/{variant}/seed{seed}/score"] = float(score.mean())
        scores += seed_scores
        with open(seed_path + ".tmp", "w") as f:
            json.dump({"scores": seed_scores, "curve": curves[seed], "held_out_mse_own_actions": own[seed]}, f)
        os.replace(seed_path + ".tmp", seed_path)
        if os.path.exists(training_path):
            os.remove(training_path)

    # references in the same batched rollout: zero torques, and the dataset's mean action, held constant
    references = {}
    for ref, action in (("zero_action", np.zeros(spec.act_dim)), ("dataset_mean_action", act.mean(0))):
        const = torch.as_tensor(action, dtype=torch.float32, device=device)
        r = (
            rollout(
                lambda obs: const.expand(len(obs), -1),
                env_reset,
                env_step,
                keep,
                args.seed,
                args.episode_length,
                spec,
                tokenizer,
                None,
                device,
            )
            .view(S, N)
            .cpu()
            .numpy()
        )
        references[ref] = {
            f"{task}/{variant}": {"return": float(x.mean()), "score": float(normalised_score(x, random_return, expert).mean())}
            for (task, variant, _, _), x in zip(settings, r)
        }
        wandb.summary[f"references/{ref}/standard"] = references[ref]["standard/standard"]["score"]

    # IQM with 95% stratified bootstrap intervals over seeds and variants (rliable)
    from rliable import library as rly
    from rliable import metrics

    table = {}
    for task in dict.fromkeys(s[0] for s in settings):
        variants = list(dict.fromkeys(s["variant"] for s in scores if s["task"] == task))
        matrix = np.array(
            [
                [
                    next(s["score"] for s in scores if s["task"] == task and s["variant"] == v and s["seed"] == args.seed + i)
                    for v in variants
                ]
                for i in range(args.seeds)
            ]
        )  # (seeds, variants)
        np.random.seed(args.seed)  # rliable's stratified bootstrap draws from numpy's global generator
        point, interval = rly.get_interval_estimates(
            {task: matrix}, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=args.bootstrap_reps
        )
        table[task] = {
            "iqm": float(point[task][0]),
            "ci_low": float(interval[task][0, 0]),
            "ci_high": float(interval[task][1, 0]),
            "variants": len(variants),
        }
        wandb.summary[f"{task}/iqm"] = table[task]["iqm"]
    print(
        f"\n{args.domain}, {'BC on ' + ckpt['objective'] + ' (' + args.finetune + ')' if args.baseline == 'none' else args.baseline + ' baseline'}:"
    )
    print(f"{'task':<18}{'IQM':>8}  95% CI            variants")
    for task, r in table.items():
        print(f"{task:<18}{r['iqm']:>8.3f}  [{r['ci_low']:.3f}, {r['ci_high']:.3f}]  {r['variants']}")
    print(
        "references, standard task: "
        + ", ".join(f"{ref} {v['standard/standard']['score']:.3f}" for ref, v in references.items())
    )
    print(
        f"held-out action MSE (open loop), mean over seeds: {np.mean([c[-1][2] for c in curves.values()]):.4f} with the dataset's past actions, "
        f"{np.mean(list(own.values())):.4f} with the policy's own"
    )
    out = {
        "args": asdict(args),
        "algorithm": "bc",
        "domain": args.domain,
        "baseline": args.baseline,
        "finetune": args.finetune,
        "objective": ckpt["objective"] if ckpt else None,
        "tokenization": ckpt["tokenization"] if ckpt else None,
        "attention": ckpt["attention"] if ckpt else None,
        "pretrain_domains": list(ckpt["domains"]) if ckpt else None,
        "expert_return": expert,
        "random_return": random_return,
        "zero_action_return": zero_return,
        "dataset_mean_return": meta.get("dataset_mean_return"),
        "references": references,
        "scores": scores,
        "held_out_curves": curves,
        "held_out_mse_own_actions": own,
        "iqm": table,
        "command": " ".join(sys.argv),
    }
    with open(os.path.join(run_dir, "scores.json.tmp"), "w") as f:
        json.dump(out, f, indent=2)
    os.replace(os.path.join(run_dir, "scores.json.tmp"), os.path.join(run_dir, "scores.json"))
    wandb.finish()
    print(f"-> {os.path.join(run_dir, 'scores.json')}")
