"""Export collect_sac.py's datasets to Minari (Farama's offline-RL format), one Minari dataset per domain.

Each `<data-dir>/<domain>.npz` becomes `pasta/<domain>/<name>-v<version>` under a Minari datasets root,
episode for episode as in the file: observations with the episode's final observation appended (T + 1
rows, as Minari stores them), actions, rewards, terminations and truncations kept apart. Minari's
reference scores are the dataset's random and expert returns; the rest of the metadata (zero-action
return, SAC settings, Brax and JAX versions, the command) is in the dataset's metadata under `pasta`.

    python export_minari.py --data-dir data/demo --root minari_datasets
    MINARI_DATASETS_PATH=minari_datasets python -c "import minari; print(minari.load_dataset('pasta/hopper/demo-v0'))"
"""

import json
import os
import shutil
import sys
import tempfile
import warnings
from dataclasses import dataclass

import numpy as np
import tyro

import common


@dataclass
class Args:
    data_dir: str = "data/demo"
    """folder of the `<domain>.npz` datasets written by collect_sac.py"""
    domains: str = "all"
    """one domain, a comma-separated list, or `all` (the datasets of data-dir that exist)"""
    root: str | None = None
    """Minari datasets root to write into (default: $MINARI_DATASETS_PATH; never Minari's ~/.minari by surprise)"""
    name: str = "demo"
    """dataset name: ids are pasta/<domain>/<name>-v<version>"""
    version: int = 0
    """dataset version"""
    overwrite: bool = False
    """replace a Minari dataset of the same id"""


def episodes(path: str, domain: str):
    """The dataset's arrays and metadata, and its episodes as (start, stop) rows; one clear line on a bad file."""
    spec = common.DOMAINS[domain]
    try:
        with np.load(path) as f:
            data = {
                k: f[k]
                for k in (
                    "observations",
                    "actions",
                    "rewards",
                    "terminals",
                    "timeouts",
                    "episode_starts",
                    "final_observations",
                )
            }
            meta = json.loads(str(f["metadata"]))
    except Exception as e:
        raise SystemExit(f"error: cannot read dataset {path}: {type(e).__name__}: {e}")
    n = len(data["rewards"])
    if data["observations"].shape != (n, spec.obs_dim) or data["actions"].shape != (n, spec.act_dim):
        raise SystemExit(
            f"error: {path}: observations {data['observations'].shape} and actions {data['actions'].shape} do not match "
            f"{domain} ({n} x {spec.obs_dim}, {n} x {spec.act_dim})"
        )
    starts = np.flatnonzero(data["episode_starts"])
    ends = np.flatnonzero(data["terminals"] | data["timeouts"])
    if n == 0 or len(starts) != len(ends) or starts[0] != 0 or not np.array_equal(ends + 1, np.append(starts[1:], n)):
        raise SystemExit(
            f"error: {path}: episode starts and ends do not pair up (each episode must end by termination or time limit)"
        )
    if data["final_observations"].shape != (len(starts), spec.obs_dim):
        raise SystemExit(
            f"error: {path}: final_observations {data['final_observations'].shape} does not match {len(starts)} episodes"
        )
    return data, meta, list(zip(starts, ends + 1))


if __name__ == "__main__":
    args = tyro.cli(Args)
    try:
        domains = common.resolve_domains(args.domains)
    except ValueError as e:
        raise SystemExit(f"error: {e}")
    if args.domains == "all":
        domains = [d for d in domains if os.path.exists(os.path.join(args.data_dir, f"{d}.npz"))]
    root = args.root or os.environ.get("MINARI_DATASETS_PATH")
    if not root:
        raise SystemExit("error: pass --root (a Minari datasets root) or set MINARI_DATASETS_PATH")
    root = os.path.abspath(root)
    ids = {d: f"pasta/{d}/{args.name}-v{args.version}" for d in domains}
    for d in domains:
        if not os.path.exists(os.path.join(args.data_dir, f"{d}.npz")):
            raise SystemExit(f"error: dataset {os.path.join(args.data_dir, f'{d}.npz')} not found")
        if os.path.exists(os.path.join(root, ids[d])) and not args.overwrite:
            raise SystemExit(f"error: Minari dataset {ids[d]} exists in {root}; pass --overwrite to replace it")
    if not domains:
        raise SystemExit(f"error: no datasets in {args.data_dir}")

    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer
    from tqdm import tqdm

    os.makedirs(root, exist_ok=True)
    for d in domains:
        spec = common.DOMAINS[d]
        data, meta, spans = episodes(os.path.join(args.data_dir, f"{d}.npz"), d)
        buffers = [
            EpisodeBuffer(
                id=i,
                observations=np.concatenate([data["observations"][s:e], data["final_observations"][i : i + 1]]),
                actions=data["actions"][s:e],
                rewards=data["rewards"][s:e],
                terminations=data["terminals"][s:e],
                truncations=data["timeouts"][s:e],
            )
            for i, (s, e) in enumerate(tqdm(spans, desc=f"{d} episodes", leave=False))
        ]
        # build in a scratch root beside the real one, then move the finished dataset in: no half-written dataset is ever in root
        scratch = tempfile.mkdtemp(prefix=".minari-export-", dir=os.path.dirname(root))
        try:
            os.environ["MINARI_DATASETS_PATH"] = scratch
            # no Gymnasium env: Brax
            warnings.filterwarnings("ignore", message=".*(eval_env|env_spec).*", category=UserWarning)
            minari.create_dataset_from_buffers(
                dataset_id=ids[d],
                buffer=buffers,
                algorithm_name="SAC (collect_sac.py)",
                code_permalink="collect_sac.py",
                author={"PASTA reference implementation"},
                author_email={"-"},
                observation_space=gym.spaces.Box(-np.inf, np.inf, (spec.obs_dim,), np.float32),
                action_space=gym.spaces.Box(-1.0, 1.0, (spec.act_dim,), np.float32),
                description=f"PASTA's {d} dataset: {len(meta['seeds'])} SAC agents on Brax {meta['brax_version']} ({meta['backend']} backend), "
                f"the latest {meta['keep_fraction']:.0%} of each agent's {meta['steps_per_agent']:,} steps. Reference scores: "
                f"random {meta['random_return']:.1f}, expert {meta['expert_return']:.1f}, zero action "
                f"{meta.get('zero_action_return', float('nan')):.1f}.",
                requirements=[f"brax=={meta['brax_version']}", f"jax=={meta['jax_version']}"],
            )
            # Minari writes its reference scores only beside a Gymnasium env; set them here, and keep all of ours
            minari.load_dataset(ids[d]).storage.update_metadata(
                {
                    "ref_min_score": float(meta["random_return"]),
                    "ref_max_score": float(meta["expert_return"]),
                    "num_episodes_average_score": int(meta.get("num_eval_rollouts", 0)),
                    "pasta": json.dumps(meta | {"source": os.path.abspath(os.path.join(args.data_dir, f"{d}.npz"))}),
                }
            )
            target, namespace = os.path.join(root, ids[d]), os.path.join(root, "pasta", d)
            os.makedirs(namespace, exist_ok=True)
            for name in os.listdir(os.path.join(scratch, "pasta", d)):  # Minari's namespace metadata, kept where present
                if name.endswith(".json") and not os.path.exists(os.path.join(namespace, name)):
                    shutil.copy(os.path.join(scratch, "pasta", d, name), namespace)
            if os.path.exists(target):  # --overwrite: the old one leaves only once the new one is complete
                os.rename(target, os.path.join(scratch, "replaced"))
            os.rename(os.path.join(scratch, ids[d]), target)
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
        print(f"{d}: {len(spans)} episodes, {len(data['rewards']):,} transitions -> {ids[d]} in {root}")
    sys.exit(0)
