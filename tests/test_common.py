"""Unit tests of common.py: domains, tokenizer, windows and transformer."""

import math

import numpy as np
import pytest
import torch

import common
from common import DOMAINS, KIND_ACTION, KIND_ENV, KIND_PAD, KIND_STATE, Tokenizer, Transformer, TransformerConfig

# ---------------------------------------------------------------------------------------------- domains


def test_domain_sizes_match_brax_014():
    sizes = {name: (spec.obs_dim, spec.act_dim) for name, spec in DOMAINS.items()}
    assert sizes == {"halfcheetah": (17, 6), "hopper": (11, 3), "walker2d": (17, 6), "ant": (27, 8)}
    for spec in DOMAINS.values():
        names = spec.obs_names + spec.act_names
        assert len(set(names)) == len(names), f"{spec.name} has repeated component names"


def test_resolve_domains():
    assert common.resolve_domains("all") == list(DOMAINS)
    assert common.resolve_domains("ant,hopper") == ["hopper", "ant"]
    assert common.resolve_domains(["walker2d"]) == ["walker2d"]
    with pytest.raises(ValueError, match="valid: halfcheetah, hopper, walker2d, ant"):
        common.resolve_domains("humanoid")
    with pytest.raises(ValueError):
        common.resolve_domains("")


# -------------------------------------------------------------------------------------------- tokenizer


def gato_bins(x, mu=100.0, M=256.0, bins=1024):
    """The formula of Gato's appendix B, written out independently of common.py."""
    out = []
    for v in np.asarray(x, dtype=np.float64).ravel():
        v = math.copysign(min(abs(v), 1e300), v)  # |v| * mu must not overflow; 1e300 clips to 1 anyway
        c = math.copysign(1.0, v) * math.log(abs(v) * mu + 1.0) / math.log(M * mu + 1.0)
        c = min(max(c, -1.0), 1.0)
        out.append(min(int(math.floor((c + 1.0) / 2.0 * bins)), bins - 1))
    return np.array(out).reshape(np.shape(x))


def random_magnitudes(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.choice([-1, 1], n) * 10.0 ** rng.uniform(-6, 4, n)


def test_encode_matches_gato_formula():
    tok = Tokenizer()
    x = random_magnitudes(20000)
    np.testing.assert_array_equal(tok.encode(x), gato_bins(x))


def test_encode_edges():
    tok = Tokenizer()
    edge = 256.0  # mu-law(M) = 1.0 exactly
    x = np.array([0.0, -0.0, edge, -edge, 1e30, -1e30, np.finfo(np.float64).max])
    bins = tok.encode(x)
    np.testing.assert_array_equal(bins, gato_bins(x))
    assert bins.tolist() == [512, 512, 1023, 0, 1023, 0, 1023]
    assert bins.min() >= 0 and bins.max() < tok.num_bins


def test_torch_and_numpy_agree():
    tok = Tokenizer()
    x = random_magnitudes(5000, seed=1)
    np.testing.assert_array_equal(tok.encode(torch.tensor(x)).numpy(), tok.encode(x))
    b = np.arange(tok.num_bins)
    np.testing.assert_allclose(tok.decode(torch.tensor(b)).numpy(), tok.decode(b), rtol=1e-5, atol=1e-9)
    assert tok.encode(torch.zeros(3, dtype=torch.float32)).dtype == torch.int64


def test_float32_input_gives_the_same_bins_on_both_paths():
    # the dataset is tokenised through numpy, rollouts through torch: float32 values must land in the same bins
    tok = Tokenizer()
    x = np.random.default_rng(0).normal(0, 3, 2_000_000).astype(np.float32)
    np.testing.assert_array_equal(tok.encode(torch.from_numpy(x)).numpy(), tok.encode(x))
    # values at the bin edges, rounded to float32
    edges = tok.inverse_mu_law(np.linspace(-1, 1, tok.num_bins + 1)).astype(np.float32)
    near = np.concatenate([np.nextafter(edges, -np.inf), edges, np.nextafter(edges, np.inf)]).astype(np.float32)
    np.testing.assert_array_equal(tok.encode(torch.from_numpy(near)).numpy(), tok.encode(near))


def test_decode_error_within_half_a_bin_in_mu_law_space():
    tok = Tokenizer()
    x = np.concatenate([random_magnitudes(20000, seed=2), [0.0, 255.9, -255.9]])
    err = np.abs(tok.mu_law(tok.decode(tok.encode(x)).astype(np.float64)) - tok.mu_law(x))
    half_bin = 1.0 / tok.num_bins
    assert err.max() <= half_bin * (1 + 1e-4)


def test_decode_is_monotone_and_round_trips_bins():
    tok = Tokenizer()
    centres = tok.decode(np.arange(tok.num_bins))
    assert np.all(np.diff(centres) > 0)
    np.testing.assert_array_equal(tok.encode(centres), np.arange(tok.num_bins))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_rejected(bad):
    tok = Tokenizer()
    x = np.array([0.0, 1.0, bad, bad])
    with pytest.raises(ValueError, match=r"observations: 2 of 4 values are NaN or inf"):
        tok.encode(x, "observations")
    with pytest.raises(ValueError, match=r"actions: 2 of 4"):
        tok.encode(torch.tensor(x), "actions")


def test_vocabulary_layout():
    tok = Tokenizer()
    specials = [tok.mask_token, tok.pad_token] + [tok.env_token(d) for d in DOMAINS]
    assert min(specials) == tok.num_bins and len(set(specials)) == len(specials)
    assert tok.vocab_size == max(specials) + 1 == TransformerConfig().vocab_size


# ---------------------------------------------------------------------------------------------- windows


def synthetic_dataset(domain, lengths, seed=0):
    spec = DOMAINS[domain]
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    obs = rng.normal(size=(n, spec.obs_dim))
    act = rng.uniform(-1, 1, size=(n, spec.act_dim))
    episode_start = np.repeat(np.cumsum([0] + lengths[:-1]), lengths)
    return obs, act, episode_start


@pytest.mark.parametrize("domain", list(DOMAINS))
def test_windows_layout(domain):
    spec, tok = DOMAINS[domain], Tokenizer()
    obs, act, start = synthetic_dataset(domain, [40, 3, 25])
    steps = common.step_tokens(tok, obs, act)
    ends = np.arange(len(obs))
    w = common.cut_windows(steps, start, ends, domain, tok, context_len=128)
    assert w["tokens"].shape == (len(ends), 128)
    assert (w["tokens"][:, 0] == tok.env_token(domain)).all() and (w["kinds"][:, 0] == KIND_ENV).all()
    for b, t in enumerate(ends):
        n = int(w["length"][b])
        toks, comps, kinds = w["tokens"][b], w["components"][b], w["kinds"][b]
        # the window ends on the last component of the complete state s_t
        assert comps[n - 1] == spec.obs_dim and kinds[n - 1] == KIND_STATE
        assert toks[n - spec.obs_dim : n].tolist() == steps[t, : spec.obs_dim].tolist()
        # the body is the flat episode stream just before, truncated at the start, never crossing episodes
        stream = steps[start[t] : t + 1].reshape(-1)[: (t - start[t]) * spec.step_len + spec.obs_dim]
        assert toks[1:n].tolist() == stream[-(n - 1) :].tolist()
        assert n == min(128, 1 + len(stream))
        # component indices and kinds follow the position within a step
        pos = (np.arange(len(stream)) % spec.step_len)[-(n - 1) :]
        assert comps[1:n].tolist() == (pos + 1).tolist()
        expected_kinds = np.where(pos < spec.obs_dim, KIND_STATE, KIND_ACTION)
        assert kinds[1:n].tolist() == expected_kinds.tolist()
        # padding after the end: PAD token, index 0, invalid
        assert (toks[n:] == tok.pad_token).all() and (comps[n:] == 0).all() and (kinds[n:] == KIND_PAD).all()
        assert w["valid"][b, :n].all() and not w["valid"][b, n:].any()


def test_windows_of_a_new_episode_hold_only_its_first_state():
    tok = Tokenizer()
    obs, act, start = synthetic_dataset("hopper", [40, 30], seed=3)
    steps = common.step_tokens(tok, obs, act)
    w = common.cut_windows(steps, start, np.array([40]), "hopper", tok)
    assert int(w["length"][0]) == 1 + 11
    assert w["tokens"][0, 1:12].tolist() == steps[40, :11].tolist()


def test_full_windows_are_truncated_at_the_start():
    tok = Tokenizer()
    obs, act, start = synthetic_dataset("ant", [50])
    steps = common.step_tokens(tok, obs, act)
    w = common.cut_windows(torch.as_tensor(steps), torch.as_tensor(start), torch.tensor([49]), "ant", tok)
    assert int(w["length"][0]) == 128 and w["valid"].all()
    # 127 = 27 + 2 * 35 + 30: s_49, steps 47 and 48, and the last 30 tokens of step 46, which is cut
    # inside its state: the first body token is s_46^5, component index 6
    assert int(w["components"][0, 1]) == 6 and int(w["kinds"][0, 1]) == KIND_STATE


# ------------------------------------------------------------------------------------------ transformer


def test_paper_configuration_under_7m_parameters():
    cfg = common.PAPER_MODEL
    assert (cfg.n_layer, cfg.n_head, cfg.n_embd, cfg.context_len, cfg.num_bins) == (10, 8, 256, 128, 1024)
    n = Transformer(cfg).num_parameters()
    assert 5e6 < n < 7e6, n


def small_model(seed=0):
    torch.manual_seed(seed)
    return Transformer(TransformerConfig(n_layer=2, n_head=2, n_embd=32, context_len=32)).eval()


def random_batch(B=3, T=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    tokens = torch.randint(0, 1024, (B, T), generator=g)
    components = torch.randint(0, common.MAX_STEP_LEN + 1, (B, T), generator=g)
    return tokens, components


def test_causal_output_ignores_the_future():
    model, (tokens, comps) = small_model(), random_batch()
    t = 12
    changed = tokens.clone()
    changed[:, t + 1 :] = torch.randint(0, 1024, changed[:, t + 1 :].shape)
    with torch.no_grad():
        a, b = model(tokens, comps, causal=True), model(changed, comps, causal=True)
    torch.testing.assert_close(a[:, : t + 1], b[:, : t + 1])
    assert not torch.allclose(a[:, t + 1 :], b[:, t + 1 :])


def test_bidirectional_output_sees_the_future():
    model, (tokens, comps) = small_model(), random_batch()
    changed = tokens.clone()
    changed[:, -1] = (changed[:, -1] + 7) % 1024
    with torch.no_grad():
        a, b = model(tokens, comps), model(changed, comps)
    assert not torch.allclose(a[:, 0], b[:, 0])


@pytest.mark.parametrize("causal", [False, True])
def test_padding_does_not_change_real_positions(causal):
    model, (tokens, comps) = small_model(), random_batch()
    valid = torch.ones_like(tokens, dtype=torch.bool)
    valid[:, 20:] = False
    changed = tokens.clone()
    changed[:, 20:] = torch.randint(0, 1024, changed[:, 20:].shape)
    with torch.no_grad():
        a = model(tokens, comps, valid, causal=causal)
        b = model(changed, comps, valid, causal=causal)
        c = model(tokens[:, :20], comps[:, :20], causal=causal)  # no padding at all
    assert torch.isfinite(a).all()
    torch.testing.assert_close(a[:, :20], b[:, :20])
    torch.testing.assert_close(a[:, :20], c, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("causal", [False, True])
@pytest.mark.parametrize("padded", [False, True])
def test_one_query_in_the_last_block_gives_that_position_of_the_full_output(causal, padded):
    """query=(B,) positions: the last block computes those alone, and they equal the full forward's rows; trunk + top is forward."""
    model, (tokens, comps) = small_model(), random_batch()
    B, T = tokens.shape
    valid = torch.ones_like(tokens, dtype=torch.bool)
    query = torch.tensor([T - 1, 5, 19, 0][:B] + [T - 1] * max(0, B - 4))
    if padded:
        for b, q in enumerate(query):
            valid[b, q + 1 :] = False
    model.train()  # dropout is 0: train and eval agree, and the query path has gradients
    full = model(tokens, comps, valid, causal=causal)
    one = model(tokens, comps, valid, causal=causal, query=query)
    assert one.shape == (B, model.cfg.n_embd)
    torch.testing.assert_close(one, full[torch.arange(B), query], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(model.top(model.trunk(tokens, comps, valid, causal), valid, causal), full)
    # not one.sum(): the final LayerNorm's rows sum to a constant (zero at init), so that gradient is zero up to rounding
    (one * torch.randn_like(one)).sum().backward()
    assert model.blocks[0].attn.qkv.weight.grad.abs().sum() > 0


def reference_forward(model, tokens, components, valid, causal):
    """The transformer as it was written before its CPU speed-ups: rotary tables made per layer for queries and keys apart, the
    half-split rotation by slices and a cat, a (B, 1, T, T) mask with the diagonal, and the plain head; the same weights."""

    def rotary(x):
        T, hd = x.shape[-2], x.shape[-1]
        inv_freq = 1.0 / model.cfg.rope_base ** (torch.arange(0, hd, 2, dtype=torch.float32) / hd)
        angles = torch.arange(T, dtype=torch.float32)[:, None] * inv_freq
        x1, x2 = x[..., : hd // 2], x[..., hd // 2 :]
        return torch.cat([x1 * angles.cos() - x2 * angles.sin(), x1 * angles.sin() + x2 * angles.cos()], -1)

    B, T = tokens.shape
    allowed = valid[:, None, None, :].expand(B, 1, T, T)
    if causal:
        allowed = allowed & torch.ones(T, T, dtype=torch.bool).tril()
    allowed = allowed | torch.eye(T, dtype=torch.bool)
    x = model.tok_emb(tokens) + model.comp_emb(components)
    for block in model.blocks:
        attn, h = block.attn, block.ln1(x)
        q, k, v = attn.qkv(h).view(B, T, 3, attn.n_head, -1).permute(2, 0, 3, 1, 4)
        y = torch.nn.functional.scaled_dot_product_attention(rotary(q), rotary(k), v, attn_mask=allowed)
        x = x + attn.proj(y.transpose(1, 2).reshape(B, T, -1))
        x = x + block.mlp(block.ln2(x))
    return model.ln_f(x)


@pytest.mark.parametrize("causal", [False, True])
def test_speed_ups_keep_the_maths(causal):
    """Same weights, same real positions: outputs, one-query outputs and every gradient equal the implementation before the speed-ups."""
    model, (tokens, comps) = small_model(), random_batch(B=4)
    model.train()
    valid = torch.ones_like(tokens, dtype=torch.bool)
    valid[1, 9:], valid[3, 1:] = False, False  # right-padded windows, one with its first token alone
    targets = torch.randint(0, 1024, tokens.shape)
    weights = torch.randn(*tokens.shape, model.cfg.n_embd)
    grads = []
    for forward in (
        lambda: model(tokens, comps, valid, causal),
        lambda: reference_forward(model, tokens, comps, valid, causal),
    ):
        model.zero_grad()
        hidden = forward()
        loss = torch.nn.functional.cross_entropy(model.logits(hidden[valid]), targets[valid]) + (hidden * weights)[valid].sum()
        loss.backward()
        grads.append((hidden[valid].detach(), {n: p.grad.clone() for n, p in model.named_parameters()}))
    (new, new_grads), (old, old_grads) = grads
    torch.testing.assert_close(new, old, rtol=1e-5, atol=1e-5)
    for name in old_grads:
        torch.testing.assert_close(new_grads[name], old_grads[name], rtol=1e-4, atol=1e-5, msg=name)
    query = valid.sum(1) - 1
    with torch.no_grad():
        torch.testing.assert_close(
            model(tokens, comps, valid, causal, query=query), old[torch.cumsum(valid.sum(1), 0) - 1], rtol=1e-5, atol=1e-5
        )


def test_bin_cross_entropy_equals_pytorchs():
    logits = torch.randn(50, 1024, dtype=torch.float64, requires_grad=True)
    targets = torch.randint(0, 1024, (50,))
    ours = common.bin_cross_entropy(logits, targets)
    (ours * 3).backward()
    grad = logits.grad.clone()
    logits.grad = None
    theirs = torch.nn.functional.cross_entropy(logits, targets)
    (theirs * 3).backward()
    torch.testing.assert_close(ours, theirs)
    torch.testing.assert_close(grad, logits.grad)
    loss = common.bin_cross_entropy(logits, targets)
    loss.backward(retain_graph=True)
    with pytest.raises(RuntimeError, match="second backward"):
        loss.backward()


def test_component_embedding_and_embeddings_input():
    model, (tokens, comps) = small_model(), random_batch()
    with torch.no_grad():
        a = model(tokens, comps)
        b = model(tokens, (comps + 1) % (common.MAX_STEP_LEN + 1))
        c = model(embeddings=model.tok_emb(tokens), components=comps)
        logits = model.logits(a)
    assert not torch.allclose(a, b)
    torch.testing.assert_close(a, c)
    assert logits.shape == (3, 32, 1024)


def test_too_long_sequence_is_an_error():
    model = small_model()
    with pytest.raises(ValueError, match="longer than the context"):
        model(torch.zeros(1, 33, dtype=torch.long))


def test_gradients_flow_through_padded_batch():
    model, (tokens, comps) = small_model(), random_batch()
    model.train()
    valid = torch.ones_like(tokens, dtype=torch.bool)
    valid[0, 5:] = False
    loss = model.logits(model(tokens, comps, valid, causal=True)).logsumexp(-1)[valid].mean()
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


# ------------------------------------------------------------------------------------------ token store


def test_token_store_round_trip_and_staleness(tmp_path):
    from conftest import write_synthetic_dataset

    write_synthetic_dataset(str(tmp_path), "hopper")
    path = str(tmp_path / "hopper.npz")
    tok = Tokenizer()
    d = np.load(path)
    direct = common.step_tokens(tok, d["observations"], d["actions"])
    tokens, episode_start = common.token_store(path, tok, "hopper")
    assert tokens.dtype == np.uint16 and isinstance(tokens, np.memmap)
    np.testing.assert_array_equal(tokens, direct)
    np.testing.assert_array_equal(episode_start, np.flatnonzero(d["episode_starts"])[np.cumsum(d["episode_starts"]) - 1])
    # windows cut from the store equal windows cut from the arrays
    ends = np.arange(len(direct))
    a = common.cut_windows(tokens, episode_start, ends, "hopper", tok)
    b = common.cut_windows(direct, episode_start.copy(), ends, "hopper", tok)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    sa = common.cut_step_windows(tokens, episode_start, ends, "hopper", tok, 4)
    sb = common.cut_step_windows(direct, episode_start.copy(), ends, "hopper", tok, 4)
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    # a second call reuses the store; a changed dataset or tokenizer rebuilds it
    stamp = (tmp_path / "hopper.tokens.npy").stat().st_mtime_ns
    common.token_store(path, tok, "hopper")
    assert (tmp_path / "hopper.tokens.npy").stat().st_mtime_ns == stamp
    changed = dict(d)
    changed["observations"] = changed["observations"] * 2
    np.savez(path, **changed)
    tokens2, _ = common.token_store(path, tok, "hopper")
    np.testing.assert_array_equal(tokens2, common.step_tokens(tok, changed["observations"], changed["actions"]))
    tokens3, _ = common.token_store(path, Tokenizer(mu=50.0), "hopper")
    np.testing.assert_array_equal(tokens3, common.step_tokens(Tokenizer(mu=50.0), changed["observations"], changed["actions"]))
    assert not list(tmp_path.glob("*.tmp*"))


def test_token_store_rejects_bad_datasets(tmp_path):
    from conftest import write_synthetic_dataset

    write_synthetic_dataset(str(tmp_path), "hopper")
    with pytest.raises(ValueError, match="do not match ant"):
        common.token_store(str(tmp_path / "hopper.npz"), Tokenizer(), "ant")
    (tmp_path / "bad.npz").write_bytes(b"nonsense")
    with pytest.raises(ValueError, match="cannot read dataset"):
        common.token_store(str(tmp_path / "bad.npz"), Tokenizer(), "hopper")
    assert not (tmp_path / "bad.tokens.json").exists()


@pytest.mark.slow
def test_token_store_built_by_several_processes_at_once(tmp_path):
    """Jobs that start together (study.py's submitit launcher) build one dataset's store side by side."""
    import os
    import subprocess
    import sys
    import time

    from conftest import write_synthetic_dataset

    write_synthetic_dataset(str(tmp_path), "hopper", episodes=100, length=1000)
    path = str(tmp_path / "hopper.npz")
    start = time.time() + 6  # every process past its imports before any begins
    code = (
        "import sys, time, common; time.sleep(max(0, float(sys.argv[2]) - time.time()));"
        "common.token_store(sys.argv[1], common.Tokenizer(), 'hopper')"
    )
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code, path, str(start)],
            stderr=subprocess.PIPE,
            text=True,
            cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
        )
        for _ in range(3)
    ]
    errors = [p.communicate()[1] for p in procs]
    assert all(p.returncode == 0 for p in procs), errors
    d = np.load(path)
    tokens, _ = common.token_store(path, Tokenizer(), "hopper")
    np.testing.assert_array_equal(tokens, common.step_tokens(Tokenizer(), d["observations"], d["actions"]))
    assert not list(tmp_path.glob("*.tmp*"))
