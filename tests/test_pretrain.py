"""The four component-level pre-training scripts: masks, causality, tiny runs, resume, torchrun, bad input."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import common
import pasta_cbert
import pasta_cgpt
import pasta_cmtm
import pasta_csmart
from conftest import ROOT, run_script, write_synthetic_dataset

SCRIPTS = ["pasta_cgpt.py", "pasta_cbert.py", "pasta_cmtm.py", "pasta_csmart.py"]
TINY = ["--n-layer", "1", "--n-head", "2", "--n-embd", "32", "--batch-size", "16", "--eval-interval", "5", "--eval-batches", "2"]


def windows(domain="hopper", n=512, seed=0, lengths=(60, 60, 60)):
    tok = common.Tokenizer()
    spec = common.DOMAINS[domain]
    rng = np.random.default_rng(seed)
    total = sum(lengths)
    steps = common.step_tokens(tok, rng.normal(size=(total, spec.obs_dim)), rng.uniform(-1, 1, (total, spec.act_dim)))
    start = np.repeat(np.cumsum((0,) + tuple(lengths[:-1])), lengths)
    return common.cut_windows(steps, start, rng.integers(0, total, n), domain, tok), tok


def mixed_windows(n=256):
    parts = [windows(d, n // 4, seed=i)[0] for i, d in enumerate(common.DOMAINS)]
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}, common.Tokenizer()


# ---------------------------------------------------------------------------------------------- C-BERT


def test_cbert_mask_statistics():
    batch, tok = mixed_windows(1024)
    args = pasta_cbert.Args()
    inputs, chosen = pasta_cbert.bert_masks(batch, tok, args, torch.Generator().manual_seed(0))
    candidates = (batch["kinds"] == common.KIND_STATE) | (batch["kinds"] == common.KIND_ACTION)
    assert not (chosen & ~candidates).any()  # ENV and PAD are never chosen
    assert (inputs[~chosen] == batch["tokens"][~chosen]).all()
    share = chosen.sum() / candidates.sum()
    assert abs(share - 0.15) < 0.005
    as_mask = (inputs[chosen] == tok.mask_token).float().mean()
    unchanged = (inputs[chosen] == batch["tokens"][chosen]).float().mean()
    random = 1 - as_mask - unchanged
    assert abs(as_mask - 0.8) < 0.01 and abs(random - 0.1) < 0.01 and abs(unchanged - 0.1) < 0.01
    assert (inputs[chosen & (inputs != tok.mask_token)] < tok.num_bins).all()  # random tokens are value tokens


# ----------------------------------------------------------------------------------------------- C-MTM


def test_cmtm_tail_is_at_most_one_state_and_action():
    batch, tok = mixed_windows(1024)
    args = pasta_cmtm.Args(max_mask_ratio=0.0)  # only the tail is masked
    inputs, masked = pasta_cmtm.mtm_masks(batch, tok, args, torch.Generator().manual_seed(0))
    step_len = torch.tensor([common.DOMAINS[d].step_len for d in common.DOMAINS])[batch["tokens"][:, 0] - tok.num_bins - 1]
    n = masked.sum(1)
    assert (n >= 1).all() and (n <= step_len).all()
    assert (n == step_len).any() and (n == 1).any()  # the whole range is drawn
    pos = torch.arange(masked.shape[1])
    # the masked tokens are exactly the last n real tokens
    expected = (pos >= (batch["length"] - n)[:, None]) & (pos < batch["length"][:, None])
    assert torch.equal(masked, expected)
    assert (inputs[masked] == tok.mask_token).all() and (inputs[~masked] == batch["tokens"][~masked]).all()


def test_cmtm_random_ratio_in_range():
    batch, tok = mixed_windows(2048)
    args = pasta_cmtm.Args()
    _, masked = pasta_cmtm.mtm_masks(batch, tok, args, torch.Generator().manual_seed(1))
    candidates = (batch["kinds"] == common.KIND_STATE) | (batch["kinds"] == common.KIND_ACTION)
    assert not (masked & ~candidates).any()
    # away from the tail (the last 36 tokens), the masked share per window is the drawn ratio in [0, 0.6]
    head = candidates.clone()
    head[:, 92:] = False
    full = batch["length"] == 128
    share = (masked & head).sum(1)[full] / head.sum(1)[full]
    assert share.max() < 0.75 and share.min() < 0.05
    assert abs(share.mean() - 0.3) < 0.02  # mean of U[0, 0.6]


# ---------------------------------------------------------------------------------------------- C-SMART


def test_csmart_curriculum_monotone_and_bounded():
    groups = torch.tensor([1, 2, 4, 10])
    previous = None
    for p in np.linspace(0, 1, 101):
        k, k_obs = pasta_csmart.curriculum(float(p), groups)
        assert (k >= 1).all() and (k <= groups).all() and (k_obs >= 1).all() and (k_obs <= torch.clamp(groups // 2, min=1)).all()
        if previous is not None:
            assert (k >= previous[0]).all() and (k_obs >= previous[1]).all()
        previous = (k, k_obs)
    assert torch.equal(pasta_csmart.curriculum(0.0, groups)[0], torch.ones(4, dtype=torch.long))
    assert torch.equal(pasta_csmart.curriculum(1.0, groups)[0], groups)


def test_csmart_masks():
    batch, tok = mixed_windows(1024)
    kinds, length = batch["kinds"], batch["length"]
    step_len = torch.tensor([common.DOMAINS[d].step_len for d in common.DOMAINS])[batch["tokens"][:, 0] - tok.num_bins - 1]
    obs_dim = torch.tensor([common.DOMAINS[d].obs_dim for d in common.DOMAINS])[batch["tokens"][:, 0] - tok.num_bins - 1]
    pos = torch.arange(kinds.shape[1])
    last_state = (pos >= (length - obs_dim)[:, None]) & (pos < length[:, None])
    last_action = (pos >= (length - step_len)[:, None]) & (pos < (length - obs_dim)[:, None]) & (kinds == common.KIND_ACTION)
    for progress in (0.0, 0.5, 1.0):
        (fm, fp), (im, ip), (hm, hp) = pasta_csmart.smart_masks(batch, progress, tok, torch.Generator().manual_seed(2))
        assert torch.equal(fm, fp) and not (fm & ~last_state).any() and (fm.sum(1) >= 1).all()
        assert not (im & ~last_action).any() and (im.sum(1) >= 1)[length > obs_dim + 1].all()
        assert not (hp & (kinds != common.KIND_ACTION)).any() and not (hm & ~((kinds == 2) | (kinds == 3))).any()
        frac = fm.sum(1).float() / obs_dim
        assert frac.min() < 0.3 and frac.max() == 1.0  # a random fraction of the state, not always all of it
    # early in training (k = 1) hindsight control masks actions of one step only
    (_, _), (_, _), (_, hp) = pasta_csmart.smart_masks(batch, 0.0, tok, torch.Generator().manual_seed(3))
    group = (length[:, None] - 1 - pos) // step_len[:, None]
    for b in range(64):
        assert len(set(group[b][hp[b]].tolist())) <= 1
    (_, _), (_, _), (_, hp_late) = pasta_csmart.smart_masks(batch, 1.0, tok, torch.Generator().manual_seed(3))
    assert hp_late.sum() > 2 * hp.sum()


# ----------------------------------------------------------------------------------------------- C-GPT


def test_cgpt_loss_at_t_ignores_later_tokens():
    torch.manual_seed(0)
    model = common.Transformer(common.TransformerConfig(n_layer=2, n_head=2, n_embd=32)).eval()
    batch, tok = windows("walker2d", 8, lengths=(200,))
    t = 50
    changed = dict(batch, tokens=batch["tokens"].clone())
    changed["tokens"][:, t + 1 :] = torch.where(batch["valid"][:, t + 1 :], torch.randint(0, 1024, (8, 128 - t - 1)), tok.pad_token)
    with torch.no_grad():
        (a, ta, _, _), = pasta_cgpt.objective(model, batch, 0.0, tok, pasta_cgpt.Args(), None)
        (b, tb, _, _), = pasta_cgpt.objective(model, changed, 0.0, tok, pasta_cgpt.Args(), None)
    # one prediction per output position j < T - 1 (row-major); the output at j sees tokens 0..j only
    is_target = (batch["kinds"][:, 1:] == common.KIND_STATE) | (batch["kinds"][:, 1:] == common.KIND_ACTION)
    early = torch.zeros_like(is_target)
    early[:, : t + 1] = True
    sel = early[is_target]
    torch.testing.assert_close(a[sel], b[sel])
    assert not torch.allclose(a[~sel], b[~sel]) and not torch.equal(ta, tb)


# ----------------------------------------------------------------------------------------- whole scripts


@pytest.mark.parametrize("script", SCRIPTS)
def test_tiny_run_writes_a_loadable_checkpoint(script, synthetic_data, tmp_path):
    proc = run_script(script, "--data-dir", str(synthetic_data), *TINY, "--epochs", "1", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (run_dir,) = (tmp_path / "runs").iterdir()
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert ckpt["objective"] == script[len("pasta_"):-3].replace("c", "c-", 1) and ckpt["tokenization"] == "component"
    assert set(ckpt["domains"]) == set(common.DOMAINS) and ckpt["step"] > 0
    assert set(ckpt["val_episodes"]) == set(common.DOMAINS) and all(len(v) >= 1 for v in ckpt["val_episodes"].values())
    model = common.Transformer(common.TransformerConfig(**ckpt["model_config"]))
    model.load_state_dict(ckpt["model"])
    assert common.Tokenizer(**ckpt["tokenizer"]) == common.Tokenizer()
    records = [json.loads(line) for line in open(run_dir / "metrics.jsonl")]
    assert records[-1]["step"] == ckpt["step"]
    for key in ("train/loss", "val/loss", "val/accuracy", "val/marginal_ce", "lr", "tokens_per_second", "epoch"):
        assert np.isfinite(records[-1][key]), key


def test_resume_continues_from_the_saved_step(synthetic_data, tmp_path):
    proc = run_script("pasta_cbert.py", "--domains", "hopper", "--data-dir", str(synthetic_data), *TINY, "--epochs", "2", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (run_dir,) = (tmp_path / "runs").iterdir()
    first = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    proc = run_script("pasta_cbert.py", "--domains", "hopper", "--data-dir", str(synthetic_data), *TINY, "--epochs", "4",
                      "--resume", str(run_dir / "checkpoint.pt"), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    second = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    steps = [json.loads(line)["step"] for line in open(run_dir / "metrics.jsonl")]
    assert second["step"] == json.load(open(run_dir / "config.json"))["total_steps"] > first["step"]
    assert steps == sorted(steps) and steps[-1] == second["step"] and any(s > first["step"] for s in steps)
    assert not torch.equal(first["model"]["head.weight"], second["model"]["head.weight"])


def test_torchrun_two_processes(synthetic_data, tmp_path):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", os.path.join(ROOT, "pasta_cbert.py"),
           "--domains", "hopper,ant", "--data-dir", str(synthetic_data), *TINY, "--epochs", "1"]
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600, env=dict(os.environ, WANDB_MODE="disabled", OMP_NUM_THREADS="1"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    (run_dir,) = (tmp_path / "runs").iterdir()  # rank 0 alone writes
    config = json.load(open(run_dir / "config.json"))
    assert config["world_size"] == 2
    assert torch.load(run_dir / "checkpoint.pt", weights_only=False)["step"] == config["total_steps"]


@pytest.fixture(scope="module")
def bad_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad")
    for name in ("corrupt", "dims", "nan"):
        (root / name).mkdir()
        write_synthetic_dataset(str(root / name), "hopper")
    (root / "corrupt" / "hopper.npz").write_bytes(b"not a zip file")
    d = dict(np.load(root / "dims" / "hopper.npz"))
    d["observations"] = d["observations"][:, :10]
    np.savez(root / "dims" / "hopper.npz", **d)
    d = dict(np.load(root / "nan" / "hopper.npz"))
    d["observations"][5, 3] = np.nan
    np.savez(root / "nan" / "hopper.npz", **d)
    return root


@pytest.mark.parametrize("case, message", [
    ("unknown", "unknown domain"),
    ("missing", "not found; write it with"),
    ("corrupt", "cannot read dataset"),
    ("dims", "do not match hopper (11 / 3)"),
    ("nan", "observations: 1 of"),
    ("resume", "is incompatible with this run"),
])
def test_bad_input_is_one_clear_line(case, message, bad_data, synthetic_data, tmp_path):
    argv = ["--domains", "hopper", "--data-dir", str(bad_data / case)]
    if case == "unknown":
        argv = ["--domains", "humanoid", "--data-dir", str(synthetic_data)]
    if case == "missing":
        argv = ["--domains", "hopper", "--data-dir", str(tmp_path)]
    if case == "resume":  # a C-BERT checkpoint given to C-GPT
        proc = run_script("pasta_cbert.py", "--domains", "hopper", "--data-dir", str(synthetic_data), *TINY, "--epochs", "0.2", cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr[-3000:]
        (run_dir,) = (tmp_path / "runs").iterdir()
        argv = ["--domains", "hopper", "--data-dir", str(synthetic_data), *TINY, "--resume", str(run_dir / "checkpoint.pt")]
    proc = run_script("pasta_cgpt.py", *argv, cwd=tmp_path)
    assert proc.returncode != 0 and message in proc.stderr, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    assert len([line for line in proc.stderr.splitlines() if line.startswith("error:")]) == 1
