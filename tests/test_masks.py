"""docs/masks.py, the paper's Figure 1 made by the pre-training scripts' own masks: every objective has its panels, a copied
variant gets its own, and a script whose masks can no longer be drawn fails."""

import importlib.util
import os
import shutil

import pytest
import torch

import common
from conftest import ROOT

spec = importlib.util.spec_from_file_location("masks_figure", os.path.join(ROOT, "docs", "masks.py"))
masks_figure = importlib.util.module_from_spec(spec)
spec.loader.exec_module(masks_figure)


@pytest.mark.slow
def test_every_objective_draws_its_terms_on_one_real_window(tmp_path):
    found = masks_figure.draw(masks_figure.Args(out=str(tmp_path / "masks.png")))
    terms = [(objective, term) for objective, _, term, *_ in found]
    assert [o for o, _ in terms].count("c-smart") == 3 and [o for o, _ in terms].count("smart") == 3
    assert {o for o, _ in terms} >= {"c-gpt", "c-bert", "c-mtm", "c-smart", "mtm", "smart"}
    for objective, tokenization, term, window, inputs, masked, predicted in found:
        values = (window["kinds"] == common.KIND_STATE) | (window["kinds"] == common.KIND_ACTION)
        assert not (masked & ~values).any() and not (predicted & ~values).any()  # never ENV or PAD
        if objective == "c-gpt":  # nothing masked, every token predicted from those before it
            assert not masked.any() and torch.equal(predicted, values)
        if tokenization == "component":
            assert (inputs[masked & (inputs == common.Tokenizer().mask_token)] >= 0).all()
            assert torch.equal(inputs[~masked], window["tokens"][~masked])  # what is not masked is read as it is
    assert (tmp_path / "masks.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
def test_a_copied_variant_gets_its_panel_and_broken_masks_fail(tmp_path):
    for name in os.listdir(ROOT):
        if name.endswith(".py"):
            shutil.copy(os.path.join(ROOT, name), tmp_path / name)
    source = (tmp_path / "pasta_cbert.py").read_text()
    (tmp_path / "pasta_mybert.py").write_text(source.replace('= "c-bert", "component"', '= "my-bert", "component"'))
    found = masks_figure.panels(masks_figure.Args(root=str(tmp_path)))[0]
    assert "my-bert" in {objective for objective, *_ in found}
    broken = source.replace('= "c-bert", "component"', '= "broken", "component"')
    broken = broken.replace('return [("masked tokens", inputs,', 'return [("masked tokens", inputs, chosen[0],')
    (tmp_path / "pasta_mybert.py").write_text(
        broken.replace("chosen & (r < args.mask_prob + args.random_prob), chosen)]", "chosen)]")
    )
    with pytest.raises(SystemExit, match="pasta_mybert.py's masks gave masked of 'masked tokens'"):
        masks_figure.panels(masks_figure.Args(root=str(tmp_path)))
