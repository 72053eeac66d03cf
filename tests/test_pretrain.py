"""The four component-level pre-training scripts: masks, causality, tiny runs, resume, torchrun, bad input."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

import common
import pasta_cbert
import pasta_cgpt
import pasta_cmtm
import pasta_csmart
from conftest import ROOT, run_script, start_script, write_synthetic_dataset

SCRIPTS = ["pasta_cgpt.py", "pasta_cbert.py", "pasta_cmtm.py", "pasta_csmart.py"]
TINY = "--n-layer 1 --n-head 2 --n-embd 32 --batch-size 16 --eval-interval 5 --eval-batches 2".split()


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


def cmtm(batch, tok, args, seed):
    return pasta_cmtm.masks(batch, pasta_cmtm.Context(0.0, tok, args, torch.Generator().manual_seed(seed)))


def csmart(batch, progress, tok, seed):
    return pasta_csmart.masks(
        batch, pasta_csmart.Context(progress, tok, pasta_csmart.Args(), torch.Generator().manual_seed(seed))
    )


# ---------------------------------------------------------------------------------------------- C-BERT


def test_cbert_mask_statistics():
    batch, tok = mixed_windows(1024)
    args = pasta_cbert.Args()
    ((_, inputs, masked, chosen),) = pasta_cbert.masks(
        batch, pasta_cbert.Context(0.0, tok, args, torch.Generator().manual_seed(0))
    )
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
    assert torch.equal(masked, chosen & (inputs != batch["tokens"]) | masked & (inputs == batch["tokens"]))  # MASK or random


# ----------------------------------------------------------------------------------------------- C-MTM


def layout(batch, tok):
    """Per window: state and action sizes K, L of its domain and its number of steps (the first possibly cut)."""
    dom = batch["tokens"][:, 0] - tok.num_bins - 1
    K = torch.tensor([d.obs_dim for d in common.DOMAINS.values()])[dom]
    L = torch.tensor([d.act_dim for d in common.DOMAINS.values()])[dom]
    return K, L, (batch["length"] - 2) // (K + L) + 1


def test_cmtm_tail_follows_mtms_cut():
    """With no random masking, the mask is a suffix of at most the last state + action, cut where MTM's draw of a
    step and a modality falls: nothing masked (a cut at the absent a_t) with probability 0.8 / steps."""
    batch, tok = mixed_windows(1024)
    K, L, G = layout(batch, tok)
    length, pos = batch["length"], torch.arange(batch["tokens"].shape[1])
    n = []
    for seed in range(16):
        ((_, inputs, masked, _),) = cmtm(batch, tok, pasta_cmtm.Args(max_mask_ratio=0.0), seed)
        count = masked.sum(1)
        assert torch.equal(masked, (pos >= (length - count)[:, None]) & (pos < length[:, None]))  # a suffix of real tokens
        assert (count <= torch.minimum(K + L, length - 1)).all()
        assert (inputs[masked] == tok.mask_token).all() and (inputs[~masked] == batch["tokens"][~masked]).all()
        n.append(count)
    n = torch.stack(n).float()  # (draws, B)
    assert abs((n == 0).float().mean() - (0.8 / G).mean()) < 0.01  # the last state stays visible
    assert abs(((n >= 1) & (n <= K)).float().mean() - (0.2 / G).mean()) < 0.01  # cut inside s_t: its state was drawn
    assert (n == (K + L)).any() and ((n > K) & (n < K + L)).any()  # cuts inside a_{t-1} too
    # with the random masking on as well, the last state is visible in about 0.8 / steps x (1 - E[ratio]) of the windows
    last = torch.stack(
        [cmtm(batch, tok, pasta_cmtm.Args(), s)[0][2][torch.arange(len(length)), length - 1] for s in range(16)]
    )
    assert abs((~last).float().mean() - 0.7 * (0.8 / G).float().mean()) < 0.015 and (~last).any()


def test_cmtm_loss_covers_every_token_in_training_and_masked_tokens_in_validation():
    batch, tok = mixed_windows(64)
    model = common.Transformer(common.TransformerConfig(n_layer=1, n_head=2, n_embd=32))
    real = (batch["kinds"] == common.KIND_STATE) | (batch["kinds"] == common.KIND_ACTION)

    def ctx(**args):
        return pasta_cmtm.Context(0.0, tok, pasta_cmtm.Args(**args), torch.Generator().manual_seed(0))

    ((_, targets, _, _),) = pasta_cmtm.objective(model.train(), batch, ctx())
    assert len(targets) == real.sum()
    ((_, targets, _, _),) = pasta_cmtm.objective(model.eval(), batch, ctx())
    ((_, _, masked, _),) = cmtm(batch, tok, pasta_cmtm.Args(), 0)
    assert len(targets) == masked.sum() < real.sum()
    ((_, targets, _, _),) = pasta_cmtm.objective(model.train(), batch, ctx(loss="masked"))
    assert len(targets) == masked.sum()


def test_cmtm_random_ratio_in_range():
    batch, tok = mixed_windows(2048)
    args = pasta_cmtm.Args()
    ((_, _, masked, _),) = cmtm(batch, tok, args, 1)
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
        assert (
            (k >= 1).all() and (k <= groups).all() and (k_obs >= 1).all() and (k_obs <= torch.clamp(groups // 2, min=1)).all()
        )
        if previous is not None:
            assert (k >= previous[0]).all() and (k_obs >= previous[1]).all()
        previous = (k, k_obs)
    assert torch.equal(pasta_csmart.curriculum(0.0, groups)[0], torch.ones(4, dtype=torch.long))
    assert torch.equal(pasta_csmart.curriculum(1.0, groups)[0], groups)


def test_csmart_masks():
    batch, tok = mixed_windows(1024)
    kinds, length = batch["kinds"], batch["length"]
    K, L, G = layout(batch, tok)
    pos = torch.arange(kinds.shape[1])
    last_state = (pos >= (length - K)[:, None]) & (pos < length[:, None])
    last_action = (pos >= (length - K - L)[:, None]) & (pos < (length - K)[:, None]) & (kinds == common.KIND_ACTION)
    group = (length[:, None] - 1 - pos) // (K + L)[:, None]
    for progress in (0.0, 0.5, 0.999):
        (_, _, fm, fp), (_, _, im, ip), (_, _, hm, hp) = csmart(batch, progress, tok, 2)
        assert torch.equal(fm, fp) and not (fm & ~last_state).any() and (fm.sum(1) >= 1).all()
        assert not (im & ~last_action).any() and (im.sum(1) >= 1)[length > K + 1].all()
        assert not (hp & (kinds != common.KIND_ACTION)).any() and not (hm & ~((kinds == 2) | (kinds == 3))).any()
        frac = fm.sum(1).float() / K
        assert frac.min() < 0.3 and frac.max() == 1.0  # a random fraction of the state, not always all of it
        # SMART's counts, exactly: k action steps (all there are, if fewer) and k' states, neither the first nor the last
        k, k_obs = pasta_csmart.curriculum(progress, G)
        for b in range(256):
            steps_with_action = set(group[b][kinds[b] == common.KIND_ACTION].tolist())
            # every row with an action has a target
            assert len(set(group[b][hp[b]].tolist())) == min(int(k[b]), len(steps_with_action))
            states = set(group[b][hm[b] & (kinds[b] == common.KIND_STATE)].tolist())
            assert len(states) == min(int(k_obs[b]), max(0, int(G[b]) - 2)) and not states & {0, int(G[b]) - 1}
    # the component that has to be masked is a random one, not the first: every component of s_t is masked equally often
    (_, _, fm, _), (_, _, im, _), _ = csmart(batch, 0.0, tok, 4)
    hopper = (batch["tokens"][:, 0] == tok.env_token("hopper")) & (length == 128)
    freq = fm[hopper][:, 128 - 11 :].float().mean(0)  # (11,): s_t^0 .. s_t^10
    assert freq.max() - freq.min() < 0.15 and 0.45 < freq.mean() < 0.65
    freq = im[hopper][:, 128 - 14 : 128 - 11].float().mean(0)  # a_{t-1}^0 .. a_{t-1}^2
    assert freq.max() - freq.min() < 0.15


def test_csmart_every_term_serves_each_window_three_times():
    batch, tok = mixed_windows(48)
    model = common.Transformer(common.TransformerConfig(n_layer=1, n_head=2, n_embd=32)).eval()
    patterns = csmart(batch, 0.5, tok, 0)
    every = pasta_csmart.objective(
        model, batch, pasta_csmart.Context(0.5, tok, pasta_csmart.Args(), torch.Generator().manual_seed(0))
    )
    assert [len(t[1]) for t in every] == [int(p.sum()) for _, _, _, p in patterns]  # all windows in all three terms
    args = pasta_csmart.Args(every_term=False)
    one = pasta_csmart.objective(model, batch, pasta_csmart.Context(0.5, tok, args, torch.Generator().manual_seed(0)))
    term = torch.arange(48) % 3
    assert [len(t[1]) for t in one] == [int(p[term == i].sum()) for i, (_, _, _, p) in enumerate(patterns)]
    assert [name for name, *_ in patterns] == ["forward dynamics", "inverse dynamics", "hindsight control"]


# ----------------------------------------------------------------------------------------------- C-GPT


def test_cgpt_loss_at_t_ignores_later_tokens():
    torch.manual_seed(0)
    model = common.Transformer(common.TransformerConfig(n_layer=2, n_head=2, n_embd=32)).eval()
    batch, tok = windows("walker2d", 8, lengths=(200,))
    t = 50
    changed = dict(batch, tokens=batch["tokens"].clone())
    changed["tokens"][:, t + 1 :] = torch.where(
        batch["valid"][:, t + 1 :], torch.randint(0, 1024, (8, 128 - t - 1)), tok.pad_token
    )
    with torch.no_grad():
        ((a, ta, _, _),) = pasta_cgpt.objective(model, batch, pasta_cgpt.Context(0.0, tok, pasta_cgpt.Args(), None))
        ((b, tb, _, _),) = pasta_cgpt.objective(model, changed, pasta_cgpt.Context(0.0, tok, pasta_cgpt.Args(), None))
    # one prediction per output position j < T - 1 (row-major); the output at j sees tokens 0..j only
    is_target = (batch["kinds"][:, 1:] == common.KIND_STATE) | (batch["kinds"][:, 1:] == common.KIND_ACTION)
    early = torch.zeros_like(is_target)
    early[:, : t + 1] = True
    sel = early[is_target]
    torch.testing.assert_close(a[sel], b[sel])
    assert not torch.allclose(a[~sel], b[~sel]) and not torch.equal(ta, tb)


# ----------------------------------------------------------------------------------------- whole scripts


@pytest.mark.slow
@pytest.mark.parametrize("script", SCRIPTS)
def test_tiny_run_writes_a_loadable_checkpoint(script, synthetic_data, tmp_path):
    proc = run_script(script, "--data-dir", str(synthetic_data), *TINY, "--epochs", "1", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (run_dir,) = (tmp_path / "runs").iterdir()
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert ckpt["objective"] == script[len("pasta_") : -3].replace("c", "c-", 1) and ckpt["tokenization"] == "component"
    assert set(ckpt["domains"]) == set(common.DOMAINS) and ckpt["step"] > 0
    assert set(ckpt["val_episodes"]) == set(common.DOMAINS) and all(len(v) >= 1 for v in ckpt["val_episodes"].values())
    model = common.Transformer(common.TransformerConfig(**ckpt["model_config"]))
    model.load_state_dict(ckpt["model"])
    assert common.Tokenizer(**ckpt["tokenizer"]) == common.Tokenizer()
    records = [json.loads(line) for line in open(run_dir / "metrics.jsonl")]
    assert records[-1]["step"] == ckpt["step"]
    for key in ("train/loss", "val/loss", "val/accuracy", "val/marginal_ce", "lr", "tokens_per_second", "epoch"):
        assert np.isfinite(records[-1][key]), key


@pytest.mark.slow
def test_kept_checkpoints_and_a_budget_in_steps(synthetic_data, tmp_path):
    proc = run_script(
        "pasta_cgpt.py",
        "--domains",
        "hopper",
        "--data-dir",
        str(synthetic_data),
        *TINY,
        "--steps",
        "25",
        "--save-interval",
        "10",
        "--keep-checkpoints",
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert json.load(open(run_dir / "config.json"))["total_steps"] == 25  # --steps overrides --epochs (1 by default)
    kept = sorted(int(p.stem.split("_")[1]) for p in run_dir.glob("checkpoint_*.pt"))
    assert kept == [10, 20, 25]
    assert all(torch.load(run_dir / f"checkpoint_{s}.pt", weights_only=False)["step"] == s for s in kept)


@pytest.mark.slow
def test_resume_continues_from_the_saved_step(synthetic_data, tmp_path):
    proc = run_script(
        "pasta_cbert.py", "--domains", "hopper", "--data-dir", str(synthetic_data), *TINY, "--epochs", "2", cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    (run_dir,) = (tmp_path / "runs").iterdir()
    first = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    with open(
        run_dir / "metrics.jsonl", "a"
    ) as f:  # as a run killed after its checkpoint leaves it: a step trained again on resume
        f.write(json.dumps({"step": first["step"] + 1, "val/loss": 9.0}) + "\n")
    proc = run_script(
        "pasta_cbert.py",
        "--domains",
        "hopper",
        "--data-dir",
        str(synthetic_data),
        *TINY,
        "--epochs",
        "4",
        "--resume",
        str(run_dir / "checkpoint.pt"),
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    second = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    steps = [json.loads(line)["step"] for line in open(run_dir / "metrics.jsonl")]
    assert second["step"] == json.load(open(run_dir / "config.json"))["total_steps"] > first["step"]
    assert steps == sorted(set(steps)) and steps[-1] == second["step"] and any(s > first["step"] for s in steps)
    assert first["step"] + 1 not in steps  # the lines after the checkpoint it resumed from are dropped, not kept twice
    assert not torch.equal(first["model"]["head.weight"], second["model"]["head.weight"])


@pytest.mark.slow
def test_an_empty_loss_term_is_skipped(synthetic_data, tmp_path):
    # two windows, one term each: the hindsight-control term has no target in any batch (it was NaN)
    proc = run_script(
        "pasta_csmart.py",
        "--domains",
        "hopper",
        "--data-dir",
        str(synthetic_data),
        *TINY,
        "--batch-size",
        "2",
        "--no-every-term",
        "--epochs",
        "0.02",
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert all(np.isfinite(json.loads(line)["train/loss"]) for line in open(run_dir / "metrics.jsonl"))


@pytest.mark.slow
def test_interrupted_run_resumes_with_the_next_batches(synthetic_data, tmp_path):
    """Ctrl-C a run, resume it: it ends with the weights of the same run left alone (its batches continue, not restart)."""
    argv = ["--domains", "hopper", "--data-dir", str(synthetic_data), *TINY, "--eval-interval", "10", "--epochs", "60"]
    whole = tmp_path / "whole"
    whole.mkdir()
    assert run_script("pasta_cbert.py", *argv, cwd=whole).returncode == 0
    for attempt in range(
        3
    ):  # on a loaded machine the run (about 2 s after its first metrics) can end before the Ctrl-C lands: try again
        cut = tmp_path / f"cut{attempt}"
        cut.mkdir()
        # Ctrl-C raises KeyboardInterrupt there even if pytest runs with it ignored (nohup ... &)
        proc = start_script("pasta_cbert.py", *argv, cwd=cut)
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None and not list(cut.glob("runs/*/metrics.jsonl")):
            time.sleep(0.01)
        proc.send_signal(signal.SIGINT)
        stopped_run = proc.wait(timeout=300)
        if stopped_run.returncode != 0:
            break
    assert stopped_run.returncode == 130 and "interrupted at step" in stopped_run.stdout, stopped_run.stderr[-3000:]
    (run_dir,) = (cut / "runs").iterdir()
    stopped = torch.load(run_dir / "checkpoint.pt", weights_only=False)["step"]
    assert 0 < stopped < json.load(open(run_dir / "config.json"))["total_steps"]
    assert run_script("pasta_cbert.py", *argv, "--resume", str(run_dir / "checkpoint.pt"), cwd=cut).returncode == 0
    a = torch.load(next((whole / "runs").iterdir()) / "checkpoint.pt", weights_only=False)
    b = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert a["step"] == b["step"]
    for name in a["model"]:
        torch.testing.assert_close(a["model"][name], b["model"][name], rtol=0, atol=0)


@pytest.mark.slow
def test_torchrun_two_processes(synthetic_data, tmp_path):
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        os.path.join(ROOT, "pasta_cbert.py"),
        "--domains",
        "hopper,ant",
        "--data-dir",
        str(synthetic_data),
        *TINY,
        "--epochs",
        "1",
    ]
    proc = subprocess.run(
        cmd,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
        env=dict(os.environ, WANDB_MODE="disabled", OMP_NUM_THREADS="1"),
    )
    # rank 0's wandb summary would crowd out a rank's error
    errors = "\n".join(line for line in proc.stderr.splitlines() if not line.startswith("wandb:"))
    assert proc.returncode == 0, errors[-3000:]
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


@pytest.mark.slow
@pytest.mark.parametrize(
    "case, message",
    [
        ("unknown", "unknown domain"),
        ("missing", "not found; write it with"),
        ("corrupt", "cannot read dataset"),
        ("dims", "do not match hopper (11 / 3)"),
        ("nan", "observations: 1 of"),
        ("resume", "is incompatible with this run"),
    ],
)
def test_bad_input_is_one_clear_line(case, message, bad_data, synthetic_data, tmp_path):
    argv = ["--domains", "hopper", "--data-dir", str(bad_data / case)]
    if case == "unknown":
        argv = ["--domains", "humanoid", "--data-dir", str(synthetic_data)]
    if case == "missing":
        argv = ["--domains", "hopper", "--data-dir", str(tmp_path)]
    if case == "resume":  # a C-BERT checkpoint given to C-GPT
        proc = run_script(
            "pasta_cbert.py", "--domains", "hopper", "--data-dir", str(synthetic_data), *TINY, "--epochs", "0.2", cwd=tmp_path
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
        (run_dir,) = (tmp_path / "runs").iterdir()
        argv = ["--domains", "hopper", "--data-dir", str(synthetic_data), *TINY, "--resume", str(run_dir / "checkpoint.pt")]
    proc = run_script("pasta_cgpt.py", *argv, cwd=tmp_path)
    assert proc.returncode != 0 and message in proc.stderr, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    assert len([line for line in proc.stderr.splitlines() if line.startswith("error:")]) == 1
