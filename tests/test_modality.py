"""The modality-level baselines: step windows, encoders and heads, MTM / SMART masks, tiny runs, torchrun."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import common
import pasta_mtm
import pasta_smart
from conftest import FAST, ROOT, check_scores, run_script

TINY = "--n-layer 1 --n-head 2 --n-embd 32 --batch-size 16 --eval-interval 5 --eval-batches 2".split()


def step_data(domain, lengths=(30, 12, 40), seed=0):
    tok, spec = common.Tokenizer(), common.DOMAINS[domain]
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    steps = common.step_tokens(tok, rng.normal(size=(n, spec.obs_dim)), rng.uniform(-1, 1, (n, spec.act_dim)))
    start = np.repeat(np.cumsum((0,) + tuple(lengths[:-1])), lengths)
    return steps, start, tok


def mixed_batch(n_per_domain=64, pad=9):
    parts = []
    for i, d in enumerate(common.DOMAINS):
        steps, start, tok = step_data(d, seed=i)
        ends = np.random.default_rng(i).integers(0, len(steps), n_per_domain)
        parts.append(common.cut_step_windows(steps, start, ends, d, tok, common.matching_steps(d), pad))
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}, tok


def test_matching_steps():
    assert {d: common.matching_steps(d) for d in common.DOMAINS} == {"halfcheetah": 5, "hopper": 9, "walker2d": 5, "ant": 3}


@pytest.mark.parametrize("domain", list(common.DOMAINS))
def test_step_windows(domain):
    spec = common.DOMAINS[domain]
    steps, start, tok = step_data(domain)
    n = 4
    ends = np.arange(len(steps))
    w = common.cut_step_windows(steps, start, ends, domain, tok, n, pad_steps=6)
    assert w["steps"].shape == (len(ends), 7, common.MAX_STEP_LEN) and w["tokens"].shape == (len(ends), 14)
    for b, t in enumerate(ends):
        count = min(t - start[t], n) + 1
        assert int(w["length"][b]) == 2 * count
        rows = w["steps"][b, :count, : spec.step_len]
        expected = steps[t - count + 1 : t + 1].copy()
        expected[-1, spec.obs_dim :] = tok.pad_token  # a_t is not part of the window
        assert rows.tolist() == expected.tolist()
        assert (w["steps"][b, count:] == tok.pad_token).all() and (w["steps"][b, :, spec.step_len :] == tok.pad_token).all()
        kinds = w["kinds"][b].tolist()
        assert kinds[: 2 * count] == [common.KIND_ENV] + [common.KIND_STATE, common.KIND_ACTION] * (count - 1) + [
            common.KIND_STATE
        ]
        assert set(kinds[2 * count :]) <= {common.KIND_PAD} and w["tokens"][b, 0] == tok.env_token(domain)


def test_encoders_and_heads_round_trip_every_domain():
    torch.manual_seed(0)
    batch, tok = mixed_batch()
    model = common.ModalityTransformer(common.TransformerConfig(n_layer=1, n_head=2, n_embd=32), list(common.DOMAINS)).eval()
    hidden = model(batch, masked=batch["kinds"] == common.KIND_ACTION)
    assert hidden.shape == batch["tokens"].shape + (32,)
    predicted = batch["valid"] & (batch["kinds"] >= common.KIND_STATE)
    logits, targets, comps, doms = model.component_logits(hidden, batch, predicted)
    # one prediction per component of every predicted token, the targets are that token's bins
    domain = batch["tokens"][:, 0] - tok.num_bins - 1
    expected = sum(
        int(((batch["kinds"][domain == s.index] == common.KIND_STATE) & predicted[domain == s.index]).sum()) * s.obs_dim
        + int(((batch["kinds"][domain == s.index] == common.KIND_ACTION) & predicted[domain == s.index]).sum()) * s.act_dim
        for s in common.DOMAINS.values()
    )
    assert logits.shape == (expected, 1024) and targets.shape == comps.shape == doms.shape == (expected,)
    assert (targets < tok.num_bins).all()  # never PAD
    for s in common.DOMAINS.values():
        c = comps[doms == s.index]
        assert c.min() == 1 and c.max() == s.step_len
    # masking a token changes only what it can see: the state encoder input of a masked step is ignored
    changed = dict(batch, steps=batch["steps"].clone())
    changed["steps"][:, 0, :3] = (changed["steps"][:, 0, :3] + 100) % 1024
    first_state = torch.zeros_like(batch["valid"])
    first_state[:, 1] = True
    with torch.no_grad():
        torch.testing.assert_close(model(batch, masked=first_state), model(changed, masked=first_state))
        assert not torch.allclose(model(batch), model(changed))


def mtm(batch, tok, args, seed):
    ((_, inputs, masked, _),) = pasta_mtm.masks(batch, pasta_mtm.Context(0.0, tok, args, torch.Generator().manual_seed(seed)))
    assert inputs is None  # the modality level masks whole tokens in the model
    return masked


def test_mtm_masks():
    batch, tok = mixed_batch(256)
    length, pos = batch["length"], torch.arange(batch["kinds"].shape[1])
    candidates = (batch["kinds"] == common.KIND_STATE) | (batch["kinds"] == common.KIND_ACTION)
    steps = (length // 2).float()
    starts = []
    for seed in range(32):
        masked = mtm(batch, tok, pasta_mtm.Args(max_mask_ratio=0.0), seed)
        assert not (masked & ~candidates).any()
        # with no random masking, the mask is a suffix of the window: everything from MTM's cut on
        start = torch.where(masked.any(1), masked.float().argmax(1), length)
        assert torch.equal(masked, candidates & (pos >= start[:, None]))
        starts.append(start)
    start = torch.stack(starts)  # (draws, B)
    # MTM's draw: a step uniform among the window's, then its state (0.2) or its action (0.8, the last step's is absent)
    assert abs((start == length).float().mean() - (0.8 / steps).mean()) < 0.01  # nothing masked: s_t visible
    on_state = (start < length) & (start % 2 == 1)
    assert abs(on_state.float().mean() - 0.2) < 0.01
    assert abs((start == length - 1).float().mean() - (0.2 / steps).mean()) < 0.01  # s_t alone
    masked = mtm(batch, tok, pasta_mtm.Args(), 1)
    assert masked.float().sum() > 0


def test_mtm_loss_covers_every_token_in_training():
    batch, tok = mixed_batch(16)
    model = common.ModalityTransformer(common.TransformerConfig(n_layer=1, n_head=2, n_embd=32), list(common.DOMAINS))
    real = (batch["kinds"] == common.KIND_STATE) | (batch["kinds"] == common.KIND_ACTION)

    def ctx():
        return pasta_mtm.Context(0.0, tok, pasta_mtm.Args(), torch.Generator().manual_seed(0))

    ((_, train_targets, _, _),) = pasta_mtm.objective(model.train(), batch, ctx())
    ((_, val_targets, _, _),) = pasta_mtm.objective(model.eval(), batch, ctx())
    masked = mtm(batch, tok, pasta_mtm.Args(), 0)

    def components(m):
        return sum(
            int((m & (batch["kinds"] == kind) & (batch["tokens"][:, :1] == tok.env_token(d))).sum()) * n
            for d, s in common.DOMAINS.items()
            for kind, n in ((common.KIND_STATE, s.obs_dim), (common.KIND_ACTION, s.act_dim))
        )

    assert len(train_targets) == components(real) and len(val_targets) == components(masked) < len(train_targets)


def test_smart_masks_and_curriculum():
    batch, tok = mixed_batch(256)
    length, kinds = batch["length"], batch["kinds"]
    pos = torch.arange(kinds.shape[1])
    for progress in (0.0, 0.5, 0.999):
        ctx = pasta_smart.Context(progress, tok, pasta_smart.Args(), torch.Generator().manual_seed(0))
        (_, _, fm, fp), (_, _, im, ip), (_, _, hm, hp) = pasta_smart.masks(batch, ctx)
        assert torch.equal(fm, pos == (length - 1)[:, None])  # the last state, s_t
        assert torch.equal(im, (pos == (length - 2)[:, None]) & (length >= 4)[:, None])  # a_{t-1}
        assert not (hp & (kinds != common.KIND_ACTION)).any()
        # SMART's counts, exactly: k actions (all, if fewer) and k' states, neither the first (position 1) nor s_t
        k, k_obs = pasta_smart.curriculum(progress, length // 2)
        actions = (kinds == common.KIND_ACTION).sum(1)
        assert torch.equal(hp.sum(1), torch.minimum(k, actions))
        states = hm & (kinds == common.KIND_STATE)
        assert torch.equal(states.sum(1), torch.minimum(k_obs, torch.clamp(length // 2 - 2, min=0)))
        assert not states[:, 1].any() and not states[torch.arange(len(length)), length - 1].any()
    assert hp.sum(1).max() > 1
    groups = torch.tensor([1, 3, 10])
    ks = [pasta_smart.curriculum(p, groups) for p in np.linspace(0, 1, 21)]
    assert all((a[0] <= b[0]).all() and (a[1] <= b[1]).all() for a, b in zip(ks, ks[1:]))
    assert torch.equal(ks[-1][0], groups) and torch.equal(ks[-1][1], torch.tensor([1, 1, 5]))


def test_paper_configuration_is_under_7m_parameters_at_both_levels():
    cfg = common.PAPER_MODEL  # 10 layers, 8 heads, width 256, context 128
    assert common.Transformer(cfg).num_parameters() < 7_000_000
    modality = common.ModalityTransformer(cfg, list(common.DOMAINS))
    assert modality.num_parameters() < 7_000_000 and modality.core.head is None  # no unused 1024-way head


@pytest.mark.slow
@pytest.mark.parametrize("script", ["pasta_mtm.py", "pasta_smart.py"])
def test_tiny_run_checkpoint_rebuilds_a_modality_model(script, synthetic_data, tmp_path):
    proc = run_script(script, "--data-dir", str(synthetic_data), *TINY, "--epochs", "1", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (run_dir,) = (tmp_path / "runs").iterdir()
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert ckpt["tokenization"] == "modality" and ckpt["objective"] == script[len("pasta_") : -3]
    model = common.ModalityTransformer(common.TransformerConfig(**ckpt["model_config"]), list(ckpt["domains"]))
    model.load_state_dict(ckpt["model"])
    # the representation T(s_t) is the hidden state of the last state token, at length - 1
    steps, start, tok = step_data("hopper")
    w = common.cut_step_windows(
        steps, start, np.array([20]), "hopper", tok, ckpt["args"]["context_steps"] or common.matching_steps("hopper")
    )
    with torch.no_grad():
        rep = model(w)[0, int(w["length"][0]) - 1]
    assert rep.shape == (32,) and torch.isfinite(rep).all() and w["kinds"][0, int(w["length"][0]) - 1] == common.KIND_STATE
    records = [json.loads(line) for line in open(run_dir / "metrics.jsonl")]
    assert records[-1]["step"] == ckpt["step"] and np.isfinite(records[-1]["val/loss"])
    refused = run_script(
        "downstream_bc.py",
        "--checkpoint",
        str(run_dir / "checkpoint.pt"),
        "--domain",
        "hopper",
        "--data-dir",
        str(synthetic_data),
        "--sensor-value",
        "mask",
        "--wandb-mode",
        "disabled",
        cwd=tmp_path,
    )  # a modality-level model has no MASK token per sensor
    assert (
        refused.returncode != 0
        and "--sensor-value mask needs a component-level checkpoint" in refused.stderr
        and "Traceback" not in refused.stderr
    )
    if script == "pasta_mtm.py":  # BC on the modality-level model, past actions kept and masked (the model's mask embedding)
        errors = {}
        for past in ("keep", "mask"):
            folder = tmp_path / past
            folder.mkdir()
            argv = ["--checkpoint", str(run_dir / "checkpoint.pt"), "--domain", "hopper", "--data-dir", str(synthetic_data)]
            proc = run_script("downstream_bc.py", *argv, *FAST, "--past-actions", past, cwd=folder)
            assert proc.returncode == 0, proc.stderr[-3000:]
            (bc_dir,) = (folder / "runs").iterdir()
            out = json.load(open(bc_dir / "scores.json"))
            check_scores(out)
            errors[past] = [(out["held_out_mse_own_actions"][k], c[-1][2]) for k, c in out["held_out_curves"].items()]
        # masked, a window reads no past action: the policy's own and the dataset's give the same error; kept, they differ
        assert all(own == pytest.approx(data, rel=1e-5) for own, data in errors["mask"])
        assert all(own != pytest.approx(data, rel=1e-5) for own, data in errors["keep"])


@pytest.mark.slow
def test_torchrun_two_processes_modality(synthetic_data, tmp_path):
    # four domains and 2 windows per process: every step lacks a domain, whose encoders then get no gradient
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        os.path.join(ROOT, "pasta_mtm.py"),
        "--data-dir",
        str(synthetic_data),
        *TINY,
        "--batch-size",
        "4",
        "--epochs",
        "0.05",
    ]
    proc = subprocess.run(
        cmd,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
        env=dict(os.environ, WANDB_MODE="disabled", OMP_NUM_THREADS="1"),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert json.load(open(run_dir / "config.json"))["world_size"] == 2
