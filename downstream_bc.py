"""Downstream imitation learning (PASTA): behaviour cloning on a pre-trained representation, scored in Brax.

The policy is a head (512 GELU units) on T(s_t), the embedding of the last observed token of a window ending on s_t, with the
transformer frozen (`--finetune probe`), its last block trained (last-layer) or all of it (full); `--baseline mlp` is an MLP
on raw observations, `--baseline scratch` the transformer from random weights. Each seed is scored in one batched Brax rollout
on the standard task, Sensor Failure (11 observation coordinates, one failed at a time) and Dynamics Change (gravity x0.1,
x0.25, x4, x10), beside zero torques and the dataset's mean action. The defaults are the study's recipe for transformers.

    python downstream_bc.py --checkpoint runs/<run_name>/checkpoint.pt --domain hopper
    python downstream_bc.py --baseline mlp --lr-schedule constant --weight-decay 0 --adam-betas 0.9 0.999 --grad-clip 0
"""

import json
import math
import os
import sys
import time
import uuid
from dataclasses import asdict, dataclass

import imageio
import numpy as np
import torch
import torch.nn as nn
import tyro
from tqdm import tqdm

import common

# JAX must not take 75% of a GPU that torch shares, and its compilation cache saves the next run a minute: set before jax loads
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.expanduser("~"), ".cache", "pasta", "jax"))

NUM_SENSORS = 11  # Sensor Failure: observation coordinates 0..10 fail, one per setting (the paper's 11)
GRAVITIES = (0.1, 0.25, 4.0, 10.0)  # Dynamics Change: the gravity multipliers (the paper's)
HEAD_HIDDEN, MLP_HIDDEN = 512, 256  # the policy head's hidden units (paper: 1 x 512, GELU); each raw-MLP layer's (paper: 256)
MJX_CHUNK = 64  # MJX evaluation envs stepped at a time (all at once on the other backends, which gain nothing from chunks)
WARMUP_FRACTION = 0.05  # share of the steps the cosine schedule warms up over
CHOICES = {"baseline": ("none", "mlp", "scratch"), "finetune": ("probe", "last-layer", "full")}
CHOICES |= {"lr_schedule": ("constant", "cosine"), "past_actions": ("keep", "mask", "dropout")}
CHOICES |= {"sensor_value": ("zero", "mean", "mask"), "domain": tuple(common.DOMAINS)}


@dataclass
class Args:
    checkpoint: str | None = None
    """pre-trained checkpoint (any pasta_*.py); not needed with --baseline mlp"""
    baseline: str = "none"
    """none (the checkpoint's representation), mlp (raw normalised observations), scratch (its transformer, random weights)"""
    finetune: str = "full"
    """probe (transformer frozen), last-layer (its last block trains) or full (everything trains)"""
    domain: str = "hopper"
    """the domain (its dataset and Brax environment)"""
    data_dir: str = "data/demo"
    """folder of the `<domain>.npz` datasets"""
    seeds: int = 3
    """independent training runs, each evaluated (paper: 5)"""
    seed: int = 1
    """seed of the first run; run i uses seed + i"""
    num_steps: int = 6000
    """gradient steps (paper: 80,000)"""
    batch_size: int = 64
    """windows per step (paper: 1024)"""
    learning_rate: float = 3e-4
    """peak step size (paper: 3e-4, Adam, constant)"""
    lr_schedule: str = "cosine"
    """cosine (linear warm-up over 5% of the steps, then cosine decay to 10% of the peak) or constant (the paper's)"""
    weight_decay: float = 0.01
    """decoupled weight decay on weight matrices (AdamW; paper: 0, plain Adam)"""
    adam_betas: tuple[float, float] = (0.9, 0.95)
    """Adam's (beta1, beta2) (paper: PyTorch's defaults, 0.9 and 0.999)"""
    grad_clip: float = 1.0
    """clip of the gradient's global norm (paper: 0, none)"""
    mlp_layers: int = 3
    """hidden layers of the raw-observation MLP baseline (paper: at least 3 of 256, tuned per domain)"""
    past_actions: str = "keep"
    """keep (the paper's windows hold the past actions), mask (every past action MASK, in training and rollouts) or dropout (in
    training, a window's past actions all MASK with probability 0.5: ChauffeurNet's past-motion dropout); MASK: the mask token,
    or at the modality level the model's mask embedding"""
    window_actions: str = "own"
    """own, or also evaluate each policy with other actions written into its windows as the past actions while it drives: mean
    (the dataset's mean action) or a run folder of raw-MLP policies saved with --save-model (window_actions_scores)"""
    num_eval_envs: int = 16
    """rollouts per seed and evaluation setting (paper: 256)"""
    episode_length: int = 1000
    """evaluation horizon (paper: 1000)"""
    sensor_failure: bool = True
    """also evaluate with each of the observation coordinates 0..10 failed (reading --sensor-value)"""
    sensor_value: str = "zero"
    """what a failed sensor reads: zero (the paper's), mean (its dataset mean), mask (MASK in the windows; component level)"""
    dynamics_change: bool = True
    """also evaluate at gravity x0.1, x0.25, x4 and x10"""
    val_interval: int = 200
    """steps between held-out errors: the action MSE on held-out episodes (the checkpoint's validation split), open loop"""
    val_samples: int = 512
    """held-out steps the error is measured on (a fixed sample of them)"""
    capture_video: bool = False
    """render each seed's first standard-task episode to videos/<run_name>/standard_seed<k>.mp4 (about 2 minutes on the CPU)"""
    save_model: bool = False
    """save each seed's trained policy beside scores.json (policy_seed<k>.pt), to evaluate or render again with --load-model"""
    load_model: str | None = None
    """a run folder written with --save-model (same policy, domain, checkpoint): evaluate its saved policies, no training"""
    save_interval: int = 250
    """steps between checkpoints of the seed in training (each finished seed is kept as well)"""
    resume: str | None = None
    """run folder of an interrupted run of this command: its finished seeds are kept, the seed in training goes on"""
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
    for name, valid in CHOICES.items():
        if getattr(args, name) not in valid:
            raise SystemExit(f"error: unknown --{name.replace('_', '-')} {getattr(args, name)!r}; valid: {', '.join(valid)}")

    if args.baseline != "mlp" and not args.checkpoint:
        raise SystemExit("error: --checkpoint is needed (or --baseline mlp)")
    for name in ("seeds", "num_steps", "batch_size", "num_eval_envs", "episode_length", "val_interval", "save_interval"):
        if getattr(args, name) <= 0:
            raise SystemExit(f"error: --{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if args.resume and not os.path.exists(os.path.join(args.resume, "config.json")):
        raise SystemExit(f"error: --resume {args.resume}: no config.json there (not a run folder of this script)")
    for option, folder in (("--load-model", args.load_model), ("--window-actions", args.window_actions)):
        seeds = range(args.seed, args.seed + args.seeds) if folder not in (None, "own", "mean") else ()
        if missing := [k for k in seeds if not os.path.exists(os.path.join(folder, f"policy_seed{k}.pt"))]:
            raise SystemExit(f"error: {option} {folder}: no policy_seed{missing[0]}.pt there (run with --save-model?)")


def lr_factor(step: int, args: Args) -> float:
    """Multiplier of the peak step size at `step`: 1 (constant), or a linear warm-up, then cosine decay to 10%."""
    warmup = max(1, round(WARMUP_FRACTION * args.num_steps))
    cosine = 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warmup) / max(1, args.num_steps - warmup))))
    return 1.0 if args.lr_schedule == "constant" else (step + 1) / warmup if step < warmup else cosine


# ---------------------------------------------------------------------------------------------- evaluation protocol


def evaluation_settings(args: Args):
    """(task, variant, gravity multiplier, failed observation coordinate or -1) of every evaluation."""
    settings = [("standard", "standard", 1.0, -1)]
    if args.sensor_failure:
        settings += [("sensor_failure", f"sensor_{i}", 1.0, i) for i in range(NUM_SENSORS)]
    if args.dynamics_change:
        settings += [("dynamics_change", f"gravity_x{g:g}", g, -1) for g in GRAVITIES]
    return settings


def normalised_score(returns, random_return, expert_return):
    """Expert-normalised score: 0 for the random policy's return, 1 for the expert's."""
    return (returns - random_return) / (expert_return - random_return)


def sensor_mask(sensors, obs_dim):
    """(E, obs_dim) multipliers: 0 on each env's failed observation coordinate (-1: none), 1 elsewhere."""
    sensors = torch.as_tensor(sensors)
    return 1.0 - torch.nn.functional.one_hot(sensors.clamp(min=0), obs_dim).float() * (sensors >= 0)[:, None]


def make_eval_env(spec, backend: str, gravity_scales, episode_length: int):
    """Jitted reset and step of len(gravity_scales) Brax envs, env i with gravity x gravity_scales[i]; MJX steps MJX_CHUNK envs
    at a time inside the one compiled step (the same dynamics in about half the time on the CPU: benchmarks/RESULTS.md)."""
    import jax
    import jax.numpy as jnp
    from brax import envs
    from brax.envs.base import Wrapper
    from brax.envs.wrappers.training import EpisodeWrapper

    base = envs.get_environment(spec.brax_env, backend=backend)
    sys0, device, E = base.sys, jax.devices()[0], len(gravity_scales)
    C = MJX_CHUNK if backend == "mjx" and MJX_CHUNK < E else E
    n = -(-E // C)  # chunks, the last filled up with copies of the last env (their results dropped)
    gravity = sys0.gravity * jnp.asarray(gravity_scales, dtype=sys0.gravity.dtype)[:, None]  # (E, 3)

    def each(fn, *xs):  # fn(an env's gravity, its inputs) on every env: vmap within a chunk, lax.map over the chunks
        split = lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], n * C - E, 0)]).reshape(n, C, *x.shape[1:])  # noqa: E731
        out = jax.lax.map(lambda a: jax.vmap(fn)(*a), jax.tree.map(split, (gravity, *xs)))
        return jax.tree.map(lambda x: x.reshape(n * C, *x.shape[2:])[:E], out)

    def at(g):  # the env under gravity g, as Brax's DomainRandomizationVmapWrapper sets it (mjx reads sys.opt.gravity)
        base.unwrapped.sys = sys0.tree_replace({"opt.gravity": g}).replace(gravity=g)
        return base

    class Gravities(Wrapper):
        def reset(self, rng):
            return each(lambda g, r: at(g).reset(r), rng)

        def step(self, state, action):
            return each(lambda g, s, a: at(g).step(s, a), state, action)

    env = EpisodeWrapper(Gravities(base), episode_length, 1)  # Brax's order: the time limit runs outside the per-env dynamics
    # step's state is cast as reset types it (a few fields come back weakly typed: a second step would compile again), and the
    # inputs are committed to the device: JAX compiles once per placement, and fresh, DLPack's and stepped arrays differ in it
    reset = jax.jit(env.reset)
    step = jax.jit(lambda state, action: jax.tree.map(lambda x: x.astype(x.dtype), env.step(state, action)))
    return lambda rng: reset(jax.device_put(rng, device)), lambda state, action: step(state, jax.device_put(action, device))


@torch.no_grad()
def rollout(policy, env, keep, seed, tokenizer, windows=None, device="cpu", fill=0.0, mask=False, writer=None, camera=None):
    """((E,) return of one episode per env, [frames of env 0 filmed by `camera` while it lives]); `env`: (reset, step, horizon,
    spec). Each env keeps its own token history, windowed by `windows` as in training (None: raw obs). A failed sensor (`keep`
    0) reads `fill` (0, or (K,) dataset means), or MASK (`mask`). `writer(obs)`: past actions written instead of its own."""

    import jax

    env_reset, env_step, horizon, spec = env
    E = len(keep)
    state = env_reset(jax.random.split(jax.random.PRNGKey(seed), E))
    history = torch.full((E * horizon, spec.step_len), tokenizer.pad_token, dtype=torch.long, device=device)
    first = (torch.arange(E * horizon, device=device) // horizon) * horizon  # each env's history is one episode
    total, alive = torch.zeros(E, device=device), torch.ones(E, device=device)
    frames = []
    for t in tqdm(range(horizon), desc=f"rollout seed {seed}, {E} envs", leave=False):
        if camera is not None and alive[0]:
            frames.append(camera(np.asarray(state.pipeline_state.q[0]), np.asarray(state.pipeline_state.qd[0])))
        o = torch.from_dlpack(state.obs).to(device) * keep + (1 - keep) * torch.as_tensor(fill, device=device)  # (E, K)
        rows = torch.arange(E, device=device) * horizon + t
        observed = tokenizer.encode(o, "observations")
        history[rows, : spec.obs_dim] = torch.where(keep > 0, observed, tokenizer.mask_token) if mask else observed
        live = alive.bool()  # an ended env's action is never scored: the policy runs on the live ones only
        a = torch.zeros(E, spec.act_dim, device=device)
        a[live] = policy(obs=o[live]) if windows is None else policy(window=windows(history, first, rows[live]))
        history[rows, spec.obs_dim :] = tokenizer.encode(a if writer is None else writer(o), "actions")
        state = env_step(state, jax.dlpack.from_dlpack(a.float().contiguous()))
        total += alive * torch.from_dlpack(state.reward).to(device)
        alive *= 1.0 - torch.from_dlpack(state.done).to(device)
        if not alive.any():
            break
    return total, frames


def make_camera(spec, backend: str):
    """((q, qd) -> (240, 320, 3) uint8 frame from the domain's tracking camera, frames per second) with MuJoCo's renderer,
    headless (EGL unless MUJOCO_GL says otherwise); a clear error where none can start."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco
    from brax import envs

    env = envs.get_environment(spec.brax_env, backend=backend)
    model, data = env.sys.mj_model, mujoco.MjData(env.sys.mj_model)
    try:
        renderer = mujoco.Renderer(model, 240, 320)
    except Exception as e:  # noqa: BLE001 - whatever the GL back-end raised
        gl, hint = os.environ["MUJOCO_GL"], "on Debian: apt-get install libegl1 libgl1-mesa-dri, or MUJOCO_GL=osmesa"
        raise SystemExit(f"error: --capture-video: no MuJoCo renderer (MUJOCO_GL={gl}): {type(e).__name__}: {e}; {hint}")

    def frame(q, qd):
        data.qpos, data.qvel = q, qd
        mujoco.mj_forward(model, data)
        renderer.update_scene(data, camera=0 if model.ncam else -1)
        return renderer.render().copy()

    return frame, 1.0 / float(env.dt)


# ---------------------------------------------------------------------------------------------- policy


class Policy(nn.Module):
    """tanh(head(T(s_t))) on a (pre-trained) transformer, or an MLP of `mlp_layers` x 256 on normalised raw observations."""

    def __init__(self, encoder, spec, obs_mean, obs_std, causal: bool, mlp_layers: int = 3):
        super().__init__()
        self.encoder, self.causal = encoder, causal
        self.register_buffer("obs_mean", torch.as_tensor(obs_mean, dtype=torch.float32))
        self.register_buffer("obs_std", torch.as_tensor(obs_std, dtype=torch.float32))
        if encoder is None:
            widths = [spec.obs_dim] + [MLP_HIDDEN] * mlp_layers
            layers = [m for a, b in zip(widths, widths[1:]) for m in (nn.Linear(a, b), nn.ReLU())]
            self.head = nn.Sequential(*layers, nn.Linear(widths[-1], spec.act_dim))
        else:
            D = encoder.cfg.n_embd
            self.head = nn.Sequential(nn.Linear(D, HEAD_HIDDEN), nn.GELU(), nn.Linear(HEAD_HIDDEN, spec.act_dim))

    def representation(self, window=None, features=None):
        """(B, D) T(s_t), the last observed token's hidden state (the last block runs on it alone), or cached `features`."""
        if features is not None:
            return features
        if isinstance(self.encoder, common.ModalityTransformer):
            return self.encoder(window, masked=window.get("masked"), query=window["length"] - 1)
        w = window
        return self.encoder(w["tokens"], w["components"], w["valid"], causal=self.causal, query=w["length"] - 1)

    def forward(self, window=None, obs=None, features=None):
        if self.encoder is None:
            return torch.tanh(self.head((obs - self.obs_mean) / self.obs_std))
        return torch.tanh(self.head(self.representation(window, features)))


@torch.no_grad()
def dataset_representations(policy, windows, num_steps: int, device, batch_size: int = 1024):
    """(num_steps, D) T(s_t) of every dataset step t on the CPU, for a frozen transformer; `windows(ends)` cuts its windows."""
    parts = tqdm(torch.arange(num_steps).split(batch_size), desc="caching T(s) of the dataset", leave=False)
    return torch.cat([policy.representation({k: v.to(device) for k, v in windows(e).items()}).float().cpu() for e in parts])


if __name__ == "__main__":
    args = tyro.cli(Args)
    check_args(args)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    spec = common.DOMAINS[args.domain]
    tokenizer, ckpt = common.Tokenizer(), None
    if args.baseline != "mlp":  # the pre-trained model is rebuilt from its self-describing checkpoint and common.py alone
        if not os.path.exists(args.checkpoint):
            raise SystemExit(f"error: checkpoint {args.checkpoint} not found")
        try:
            common.model_from_checkpoint(ckpt := torch.load(args.checkpoint, map_location=device, weights_only=False))
        except Exception as e:
            raise SystemExit(f"error: {args.checkpoint} is not a usable PASTA checkpoint: {type(e).__name__}: {e}")
        tokenizer = common.Tokenizer(**ckpt["tokenizer"])
        if args.domain not in ckpt["domains"]:
            raise SystemExit(f"error: {args.domain} is not in the checkpoint, trained on {', '.join(ckpt['domains'])}")
    modality = ckpt is not None and ckpt["tokenization"] == "modality"
    if args.sensor_value == "mask" and (modality or ckpt is None):
        raise SystemExit("error: --sensor-value mask needs a component-level checkpoint (MASK is one component's token)")
    if args.past_actions != "keep" and ckpt is None:
        raise SystemExit(f"error: --past-actions {args.past_actions} needs a transformer (an MLP reads no past actions)")
    if args.window_actions != "own" and ckpt is None:
        raise SystemExit("error: --window-actions needs a transformer policy (the raw MLP reads no past actions)")
    path = os.path.join(args.data_dir, f"{args.domain}.npz")
    try:
        with np.load(path) as f:
            obs, act, starts, meta = f["observations"], f["actions"], f["episode_starts"], json.loads(str(f["metadata"]))
    except Exception as e:
        raise SystemExit(f"error: cannot read dataset {path}: {type(e).__name__}: {e}")
    if obs.shape[1:] != (spec.obs_dim,) or act.shape[1:] != (spec.act_dim,):
        raise SystemExit(f"error: {path} does not match {args.domain} ({spec.obs_dim} / {spec.act_dim})")
    expert, random_return, zero_return = meta["expert_return"], meta["random_return"], meta.get("zero_action_return")
    tokens = torch.from_numpy(common.step_tokens(tokenizer, obs, act))
    episode_start = torch.from_numpy(np.flatnonzero(starts)[np.cumsum(starts) - 1])
    # held-out episodes: the checkpoint's validation split (pre-training never saw them), else the same rule as pre-training's
    first = np.flatnonzero(starts)
    rule = np.sort(np.random.default_rng(0).permutation(len(first))[: max(1, round(0.1 * len(first)))])
    held_out = np.isin(episode_start.numpy(), first[ckpt["val_episodes"][args.domain] if ckpt else rule])
    train_steps = torch.from_numpy(np.flatnonzero(~held_out))
    n_samples = min(args.val_samples, int(held_out.sum()))
    val_steps = torch.from_numpy(np.sort(np.random.default_rng(1).choice(np.flatnonzero(held_out), n_samples, replace=False)))
    obs_mean, obs_std = obs.mean(0), obs.std(0) + 1e-3  # CORL's normalisation, for the MLP baseline
    fill = torch.as_tensor(obs_mean, dtype=torch.float32) if args.sensor_value == "mean" else 0.0  # what a failed sensor reads
    causal = ckpt is not None and ckpt["attention"] == "causal"  # as it was pre-trained
    context_len = ckpt["model_config"]["context_len"] if ckpt else 0
    context_steps = (ckpt["args"].get("context_steps", 0) or common.matching_steps(args.domain, context_len)) if ckpt else 0

    def windows(tok, first, ends, drop=None):  # the same in training, held-out errors and rollouts; drop: (B,) windows to mask
        if modality:
            w = common.cut_step_windows(tok, first, ends, args.domain, tokenizer, context_steps)
        else:
            w = common.cut_windows(tok, first, ends, args.domain, tokenizer, context_len)
        masked = (w["kinds"] == common.KIND_ACTION) & (args.past_actions == "mask" if drop is None else drop[:, None])
        if modality:  # each past action one MASK embedding (the model's own, as in MTM's and SMART's pre-training)
            w["masked"] = masked
        else:
            w["tokens"] = torch.where(masked, tokenizer.mask_token, w["tokens"])  # no past action is read there
        return w

    # a probe's T(s), computed once per dataset step when the run reads more windows than there are steps (not under dropout)
    many = len(obs) < args.num_steps * args.batch_size and args.past_actions != "dropout"
    cache, features = many and args.baseline == "none" and args.finetune == "probe", None

    def inputs(ends, drop=None):  # what the policy reads at the dataset steps `ends`
        if ckpt is None:
            return {"obs": torch.from_numpy(obs[ends.numpy()]).to(device)}
        if features is not None:
            return {"features": features[ends].to(device)}
        return {"window": {k: v.to(device) for k, v in windows(tokens, episode_start, ends, drop).items()}}

    dataset_actions = lambda ends: torch.from_numpy(act[ends.numpy()]).to(device)  # noqa: E731

    @torch.no_grad()
    def held_out_error(policy):  # open loop: the policy's actions against the dataset's on held-out steps
        policy.eval()
        err = torch.cat([((policy(**inputs(e)) - dataset_actions(e)) ** 2).mean(1).cpu() for e in val_steps.split(256)])
        policy.train()
        return float(err.mean())

    sampled = torch.zeros(len(obs), dtype=torch.bool)
    sampled[val_steps] = True
    val_firsts = torch.unique(episode_start[val_steps])  # (E,) first steps of the held-out episodes sampled
    val_horizon = torch.stack([val_steps[episode_start[val_steps] == e].max() - e + 1 for e in val_firsts])  # (E,) to the last

    @torch.no_grad()
    def own_action_error(policy):  # the same held-out steps, each window's past actions the policy's own, as in a rollout
        if ckpt is None:
            return held_out_error(policy)  # the MLP reads no past actions
        policy.eval()
        E, H = len(val_firsts), int(val_horizon.max())
        history = torch.full((E * H, spec.step_len), tokenizer.pad_token, dtype=torch.long, device=device)
        first_row = (torch.arange(E * H, device=device) // H) * H
        errors = []
        for t in tqdm(range(H), desc="held-out error, own past actions", leave=False):
            live = torch.nonzero(val_horizon > t).squeeze(1)
            rows, at = (live * H + t).to(device), val_firsts[live] + t  # history rows, dataset steps
            history[rows, : spec.obs_dim] = tokens[at, : spec.obs_dim].to(device)  # the dataset's states
            a = policy(window=windows(history, first_row, rows))
            history[rows, spec.obs_dim :] = tokenizer.encode(a, "actions")  # the policy's actions
            errors.append(((a - dataset_actions(at))[sampled[at].to(device)] ** 2).mean(1).cpu())  # at the sampled steps
        policy.train()
        return float(torch.cat(errors).mean())

    kind = args.baseline if args.baseline != "none" else f"{ckpt['objective']}-{args.finetune}"
    run_name = f"{args.domain}__{args.exp_name}__{kind}__{args.seed}__{int(time.time())}"
    run_dir, wandb_id = os.path.join(args.runs_dir, run_name), uuid.uuid4().hex[:12]
    if args.resume:  # the same run folder, its finished seeds and the checkpoint of the seed in training
        run_dir, run_name = os.path.normpath(args.resume), os.path.basename(os.path.normpath(args.resume))
        config = json.load(open(os.path.join(run_dir, "config.json")))
        now, default = json.loads(json.dumps(asdict(args))), json.loads(json.dumps(asdict(Args())))
        # an option the run's config lacks came after it: the run had its default (a new option defaults to the old behaviour)
        if differ := [k for k in now if k not in ("resume", "wandb_mode") and config["args"].get(k, default[k]) != now[k]]:
            raise SystemExit(f"error: --resume {run_dir}: its --{differ[0].replace('_', '-')} differs from this command's")
        wandb_id = config["wandb_id"]
    # --capture-video films the first standard-task episode of each seed; the renderer starts before anything is written
    camera, fps = make_camera(spec, meta.get("backend", "positional")) if args.capture_video else (None, 0.0)
    os.makedirs(run_dir, exist_ok=True)
    if not args.resume:
        config = {"args": asdict(args), "run_name": run_name, "wandb_id": wandb_id, "command": " ".join(sys.argv)}
        json.dump(config, open(os.path.join(run_dir, "config.json"), "w"), indent=2)
    import wandb

    project = {"project": args.wandb_project, "entity": args.wandb_entity, "mode": args.wandb_mode}
    wandb.init(**project, name=run_name, config=asdict(args), dir=run_dir, id=wandb_id, resume="allow")

    # one batched environment for every evaluation setting: per-env gravity, per-env failed sensor
    settings = evaluation_settings(args)
    N, S = args.num_eval_envs, len(settings)
    backend = meta.get("backend", "positional")  # the dynamics the data was collected with
    env_reset, env_step = make_eval_env(spec, backend, np.repeat([g for _, _, g, _ in settings], N), args.episode_length)
    env = (env_reset, env_step, args.episode_length, spec)
    keep = sensor_mask(np.repeat([i for _, _, _, i in settings], N), spec.obs_dim).to(device)

    def evaluate(policy, seed, reads_obs, writer=None, camera=None):  # a score row per setting: return, score over N envs
        reads, mask = None if reads_obs else windows, args.sensor_value == "mask"
        returns, frames = rollout(policy, env, keep, seed, tokenizer, reads, device, fill, mask, writer, camera)

        returns = returns.view(S, N).cpu().numpy()
        scores = normalised_score(returns, random_return, expert)
        rows = [{"task": t, "variant": v, "seed": seed} for t, v, _, _ in settings]
        rows = [row | {"return": float(r.mean()), "score": float(x.mean())} for row, r, x in zip(rows, returns, scores)]
        return rows, frames

    def window_writer(seed):  # the actions --window-actions writes into the windows of policy seed `seed`
        if args.window_actions == "mean":
            return lambda o: torch.as_tensor(act.mean(0), dtype=torch.float32, device=device).expand(len(o), -1)
        layers = json.load(open(os.path.join(args.window_actions, "config.json")))["args"]["mlp_layers"]
        mlp = Policy(None, spec, obs_mean, obs_std, False, layers).to(device).eval()
        mlp.load_state_dict(torch.load(os.path.join(args.window_actions, f"policy_seed{seed}.pt"), map_location=device))
        return lambda o: mlp(obs=o)

    # curves[seed]: [step, loss, held-out MSE] rows; own[seed]: the held-out MSE with the policy's own past actions
    scores, curves, own, window_scores = [], {}, {}, []
    for run in range(args.seeds):
        seed = args.seed + run
        seed_path, training_path = os.path.join(run_dir, f"seed{seed}.json"), os.path.join(run_dir, f"training_seed{seed}.pt")
        if os.path.exists(seed_path):  # finished before the run was interrupted
            kept = json.load(open(seed_path))
            scores, curves[seed], own[seed] = scores + kept["scores"], kept["curve"], kept["held_out_mse_own_actions"]
            window_scores += kept.get("window_actions_scores", [])
            print(f"seed {seed}: kept from {seed_path}")
            continue
        torch.manual_seed(seed)
        curves[seed], gen = [], torch.Generator().manual_seed(seed)

        encoder = None
        if ckpt is not None:
            encoder = common.model_from_checkpoint(ckpt).to(device)
            if args.baseline == "scratch":  # the same architecture from random weights
                with torch.random.fork_rng():
                    torch.manual_seed(seed)
                    encoder = type(encoder)(encoder.cfg, *([list(ckpt["domains"])] if modality else [])).to(device)
            core = encoder.core if modality else encoder
            encoder.requires_grad_(False)  # then what trains gets its gradients back
            {"probe": nn.Identity(), "last-layer": core.blocks[-1], "full": encoder}[args.finetune].requires_grad_(True)
        policy = Policy(encoder, spec, obs_mean, obs_std, causal, args.mlp_layers).to(device)
        if cache and features is None:  # the same frozen weights for every seed
            features = dataset_representations(policy, lambda ends: windows(tokens, episode_start, ends), len(obs), device)
        # ---------------------------------------------------------------------- behaviour cloning
        trained = [p for p in policy.parameters() if p.requires_grad]
        groups = [{"params": [p for p in trained if p.ndim >= 2], "weight_decay": args.weight_decay}]  # decay on matrices only
        groups += [{"params": [p for p in trained if p.ndim < 2], "weight_decay": 0.0}]
        optimizer = torch.optim.AdamW(groups, lr=args.learning_rate, betas=args.adam_betas)
        schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: lr_factor(step, args))
        state = {"policy": policy, "optimizer": optimizer, "schedule": schedule}  # what a training checkpoint holds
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
            drop = torch.rand(args.batch_size, generator=gen) < 0.5 if args.past_actions == "dropout" else None
            loss = ((policy(**inputs(ends, drop)) - dataset_actions(ends)) ** 2).mean()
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
                rng = {"generator": gen.get_state(), "torch_rng": torch.get_rng_state()}
                rng |= {"step": step + 1, "curve": curves[seed]}
                torch.save({k: v.state_dict() for k, v in state.items()} | rng, training_path + ".tmp")
                os.replace(training_path + ".tmp", training_path)  # atomic: an interruption leaves the previous checkpoint

        own[seed] = own_action_error(policy)
        wandb.log({f"seed{seed}/held_out_mse_own_actions": own[seed]}, step=run * args.num_steps + args.num_steps - 1)
        if args.save_model:
            torch.save(policy.state_dict(), os.path.join(run_dir, f"policy_seed{seed}.pt"))
        policy.eval()
        seed_scores, frames = evaluate(policy, seed, ckpt is None, camera=camera)
        for row in seed_scores:
            row |= {"held_out_mse": curves[seed][-1][2], "held_out_mse_own_actions": own[seed]}
            wandb.summary[f"{row['task']}/{row['variant']}/seed{seed}/score"] = row["score"]
        kept = {"scores": seed_scores, "curve": curves[seed], "held_out_mse_own_actions": own[seed]}
        if args.window_actions != "own":  # the same episodes with other actions in the windows
            rows = evaluate(policy, seed, False, window_writer(seed))[0]
            kept["window_actions_scores"] = [row | {"window_actions": args.window_actions} for row in rows]
            window_scores += kept["window_actions_scores"]
        if frames:  # --capture-video
            path = os.path.join("videos", run_name, f"standard_seed{seed}.mp4")
            os.makedirs(os.path.dirname(path), exist_ok=True)
            imageio.mimwrite(path, frames, fps=fps, macro_block_size=8)
            print(f"-> {path}: {len(frames)} frames")
            if args.wandb_mode != "disabled":
                wandb.log({f"videos/standard_seed{seed}": wandb.Video(path, format="mp4")})
        scores += seed_scores
        json.dump(kept, open(seed_path + ".tmp", "w"))
        os.replace(seed_path + ".tmp", seed_path)  # atomic: a finished seed is whole or absent
        if os.path.exists(training_path):
            os.remove(training_path)

    # references in the same batched rollout: zero torques, and the dataset's mean action, held constant
    references = {}
    for ref, action in (("zero_action", np.zeros(spec.act_dim)), ("dataset_mean_action", act.mean(0))):
        const = torch.as_tensor(action, dtype=torch.float32, device=device)
        rows = evaluate(lambda obs: const.expand(len(obs), -1), args.seed, True)[0]
        references[ref] = {f"{r['task']}/{r['variant']}": {"return": r["return"], "score": r["score"]} for r in rows}
        wandb.summary[f"references/{ref}/standard"] = references[ref]["standard/standard"]["score"]
    tasks = dict.fromkeys(task for task, _, _, _ in settings)
    summary = {t: float(np.mean([s["score"] for s in scores if s["task"] == t])) for t in tasks}  # over seeds and variants
    wandb.summary.update({f"{task}/mean": mean for task, mean in summary.items()})
    print(f"{args.domain}, {kind}, mean over seeds: " + ", ".join(f"{task} {mean:.3f}" for task, mean in summary.items()))
    print("references, standard task:", ", ".join(f"{r} {v['standard/standard']['score']:.3f}" for r, v in references.items()))
    mse, mse_own = np.mean([c[-1][2] for c in curves.values()]), np.mean(list(own.values()))
    print(f"held-out action MSE (open loop, mean over seeds): {mse:.4f}; with the policy's own past actions {mse_own:.4f}")

    out = {"args": asdict(args), "algorithm": "bc", "command": " ".join(sys.argv), "summary": summary}
    out |= {k: getattr(args, k) for k in ("domain", "baseline", "finetune")} | {"references": references}
    out |= {k: ckpt[k] if ckpt else None for k in ("objective", "tokenization", "attention")}
    out |= {"pretrain_domains": ckpt and list(ckpt["domains"]), "held_out_curves": curves, "held_out_mse_own_actions": own}
    out |= {"expert_return": expert, "random_return": random_return, "zero_action_return": zero_return}
    out |= {"dataset_mean_return": meta.get("dataset_mean_return"), "scores": scores, "window_actions_scores": window_scores}
    json.dump(out, open(os.path.join(run_dir, "scores.json.tmp"), "w"), indent=2)
    os.replace(os.path.join(run_dir, "scores.json.tmp"), os.path.join(run_dir, "scores.json"))
    wandb.finish()
    print(f"-> {os.path.join(run_dir, 'scores.json')}")
