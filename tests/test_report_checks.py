"""report_checks.py, the study's own checks: each kind of run in its own table and figure, given its folders by the study's plan."""

import json

import numpy as np
import pytest

import report
import report_checks as checks
from conftest import run_script, section, sensor_scores, write_run


def run_both_reports(runs, tmp_path, kinds, paper_flags):
    """report.py on the first `paper_flags` of `kinds` (the paper's runs), report_checks.py on all: as study.py runs them."""
    for script in ("report.py", "report_checks.py"):
        argv = ["--runs", str(runs), "--out", str(tmp_path / "out"), "--reps", "200"]
        proc = run_script(script, *argv, *kinds[: paper_flags if script == "report.py" else None], cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr[-2000:]


def test_dataset_report(synthetic_data, tmp_path):
    md = checks.dataset_report(str(synthetic_data), str(tmp_path))
    lines = md.splitlines()
    assert (
        len(lines) == 2 + 4 and lines[2] == "| halfcheetah | 360 | 6 (0) | 60 | 60 | 100 | 20 | 0 | 1 x 360 | spring | 1 min |"
    )
    assert (tmp_path / "learning_curves.png").read_bytes()[:4] == b"\x89PNG"


def test_pretraining_budget_curve_from_kept_checkpoints(tmp_path):
    run = tmp_path / "all__study-budget-c-gpt__1__1"
    run.mkdir()
    val = {100: 5.0, 200: 4.5, 300: 4.2}
    (run / "metrics.jsonl").write_text(
        "".join(json.dumps({"step": k, "train/loss": 9.0} | {"val/loss": v}) + "\n" for k, v in val.items())
    )

    def zs(checkpoint, fp, objective="c-gpt"):
        def r(m):
            return {"model": {"mse_mu_law": {"mean": m, "ci_low": m, "ci_high": m}}}

        return {
            "objective": objective,
            "checkpoint": str(checkpoint),
            "pretrain_domains": list(report.DOMAINS),
            "results": {"hopper/FP/modality": r(fp), "ant/FP/modality": r(fp + 0.2), "hopper/FP/component": r(9.0)},
        }

    zeroshot = [zs(run / f"checkpoint_{k}.pt", 1.0 / k) for k in (300, 100, 200)] + [
        zs(tmp_path / "final" / "checkpoint.pt", 0.5, "c-bert")
    ]
    curves = checks.budget_curves(zeroshot)
    assert list(curves) == [("c-gpt", str(run))]  # the final model is not on a budget curve
    assert [(s, v) for s, v, _ in curves[("c-gpt", str(run))]] == [
        (100, 5.0),
        (200, 4.5),
        (300, 4.2),
    ]  # sorted, val CE at the same step
    assert curves[("c-gpt", str(run))][0][2] == {
        "FP": float(np.mean([1.0 / 100, 1.0 / 100 + 0.2]))
    }  # modality form, mean over domains
    assert "| c-gpt | 200 | 4.500 | — | 0.1050 | — |" in checks.budget_table(zeroshot)
    assert set(report.zeroshot_errors(zeroshot)) == {"c-bert"}  # kept checkpoints stay out of Figure 2b
    assert "pretraining_budget.png" in checks.figures([], zeroshot, str(tmp_path), 50, 0)


@pytest.mark.slow
def test_downstream_budget_runs_get_their_own_table_and_figure_and_no_other(tmp_path):
    rng = np.random.default_rng(6)
    runs = tmp_path / "runs"
    regular = sensor_scores(rng)
    curve = [[k, 0.5, 0.4 / (1 + k / 100)] for k in range(50, 1001, 50)]  # still falling
    flat = [[k, 0.5, 0.2 + 0.01 / k] for k in range(50, 1001, 50)]  # flat over its second half
    half = [[k, 0.5, 0.4 / (1 + k / 100)] for k in range(50, 501, 50)]  # the study's run of the same policy, half the steps
    write_run(
        runs, "a", "bc", "hopper", scores=regular, exp_name="study-bc-c-bert-all-full", extra={"held_out_curves": {"1": half}}
    )
    write_run(runs, "b", "bc", "hopper", baseline="mlp", scores=sensor_scores(rng), exp_name="study-bc-mlp")
    mlp = json.load(open(runs / "b" / "scores.json"))
    json.dump(
        mlp
        | {
            "scores": [r | {"held_out_mse": 0.08} for r in mlp["scores"]],
            "held_out_curves": {str(k): [[10, 0.1, 0.08], [20, 0.1, 0.08]] for k in (1, 2, 3)},
        },
        open(runs / "b" / "scores.json", "w"),
    )
    write_run(
        runs,
        "long",
        "bc",
        "hopper",
        scores={("standard", "standard", 1): 5.0},
        exp_name="study-bc-budget-c-bert-full",
        extra={"held_out_curves": {"1": curve}},
    )
    write_run(
        runs,
        "probe",
        "bc",
        "hopper",
        finetune="probe",
        scores={("standard", "standard", 1): 0.25},
        exp_name="study-bc-budget-c-bert-probe",
        extra={"held_out_curves": {"1": flat}},
    )
    kinds = ["--run-dirs", str(runs / "a"), str(runs / "b"), "--budget-dirs", str(runs / "long"), str(runs / "probe")]
    run_both_reports(runs, tmp_path, kinds, 3)
    paper, md = ((tmp_path / "out" / name).read_text() for name in ("tables.md", "checks.md"))
    il = next(line for line in section(paper, "Table 1") if line.startswith("| hopper | IL"))
    rows, _ = report.load_runs(str(runs), [runs / "a"])
    alone = report.estimate(report.score_matrix(report.select(rows, method="pretrained", task="standard")), "mean", 200, 0)
    # the budget run's 5.0 is in no other table
    assert report.cell(alone, ("c-bert", "full")) in il and "5.000" not in paper + md.split("## Downstream budget")[0]
    budget = {
        c[1]: c
        for c in (
            [x.strip() for x in line.split("|")[1:-1]]
            for line in section(md, "Downstream budget")
            if line.startswith("| hopper")
        )
    }
    mid, end = np.mean([0.4 / (1 + k / 100) for k in (450, 500)]), np.mean([0.4 / (1 + k / 100) for k in (950, 1000)])
    h, e = 0.4 / 6, 0.4 / 11  # the study's final error at 500 steps, this run's at 1000
    assert budget["c-bert full"][2:] == [
        "1000",
        f"{mid:.4f}",
        f"{end:.4f}",
        f"{100 * (mid - end) / mid:.1f}%",
        "no",  # within the run
        f"{h:.4f}",
        f"{100 * (h - e) / h:.1f}%",
        "no",
        "5.000",
    ]  # against the study's budget
    assert budget["c-bert probe"][6:] == ["yes", "—", "—", "—", "0.250"]  # no study run of the probe at half the steps
    assert budget["mlp (the study's BC runs, mean of 3 seeds)"][3:7] == ["0.0800", "0.0800", "0.0%", "yes"]
    assert (tmp_path / "out" / "bc_budget.png").read_bytes()[:4] == b"\x89PNG"
    # with each run's final held-out MSE (the one study.bc_doubled reads) the verdict is read from those, not from the curves' last points
    for name, final in (("a", 0.0700), ("long", 0.0679)):
        record = json.load(open(runs / name / "scores.json"))
        json.dump(
            record | {"scores": [r | {"held_out_mse": final} if r["seed"] == 1 else r for r in record["scores"]]},
            open(runs / name / "scores.json", "w"),
        )
    budget_rows = report.load_runs(str(runs), [runs / "long", runs / "probe"], protocol=False)[0]
    md = checks.bc_budget_table(budget_rows, report.load_runs(str(runs), [runs / "a", runs / "b"])[0])
    line = next(line for line in md.splitlines() if line.startswith("| hopper | c-bert full"))
    assert [x.strip() for x in line.split("|")[1:-1]][7:10] == ["0.0700", "3.0%", "yes"]  # 0.0679 is 3% below 0.0700: flat


@pytest.mark.slow
def test_recipe_runs_get_their_own_table_and_figure_and_no_other(tmp_path):
    runs = tmp_path / "runs"
    write_run(runs, "a", "bc", "hopper", scores=sensor_scores(np.random.default_rng(7)), exp_name="study-bc-c-bert-all-full")
    curve = [[k, 0.5, 0.3 - k / 10000] for k in range(100, 1001, 100)]
    for name, args, score in (
        ("constant", {}, 7.0),
        (
            "cosine",
            {
                "lr_schedule": "cosine",
                "warmup_fraction": 0.05,
                "weight_decay": 0.01,
                "adam_betas": [0.9, 0.95],
                "grad_clip": 1.0,
                "head_lr": 1e-3,
                "past_actions": "mask",
            },
            9.0,
        ),
    ):
        scores = {("standard", "standard", s): score + s for s in (1, 2, 3)}
        write_run(
            runs,
            name,
            "bc",
            "hopper",
            scores=scores,
            exp_name=f"study-recipe-{name}",
            extra={"held_out_curves": {str(s): curve for s in (1, 2, 3)}},
        )
        out = json.load(open(runs / name / "scores.json"))
        out["args"] |= args
        out["scores"] = [
            r | {"held_out_mse": 0.2, "held_out_mse_own_actions": 0.25 if name == "constant" else 0.21} for r in out["scores"]
        ]
        json.dump(out, open(runs / name / "scores.json", "w"))
    kinds = ["--run-dirs", str(runs / "a"), "--recipe-dirs", str(runs / "constant"), str(runs / "cosine")]
    run_both_reports(runs, tmp_path, kinds, 2)
    paper, md = ((tmp_path / "out" / name).read_text() for name in ("tables.md", "checks.md"))
    before = paper + md.split("## Fine-tuning recipes")[0]
    assert "9.000" not in before and "11.000" not in before  # the recipe runs' scores are in no other table
    table = {
        c[2]: c
        for c in (
            [x.strip() for x in line.split("|")[1:-1]]
            for line in section(md, "Fine-tuning recipes")
            if line.startswith("| hopper")
        )
    }
    assert set(table) == {
        "constant, lr 0.0003",
        "cosine (warm-up 5%), lr 0.0003, AdamW wd 0.01, betas 0.9/0.95, clip 1, head lr 0.001, past actions masked",
    }
    const = table["constant, lr 0.0003"]
    assert (
        const[1] == "c-bert full"
        and const[3:7] == ["1000", "3", f"{0.3 - 0.1:.4f}", "0.2500"]
        and const[7].startswith("9.000 [8.000, 10.000]")
    )
    assert (tmp_path / "out" / "bc_recipes.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
def test_animation_tiles_labelled_videos_and_holds_an_ended_episode(tmp_path):
    import imageio
    from PIL import Image

    long = [np.full((40, 60, 3), (10 * k, 200, 40), np.uint8) for k in range(25)]  # 1 s at 25 fps, a new shade every frame
    short = [np.full((40, 60, 3), (200, 10 * k, 40), np.uint8) for k in range(15)]  # ends at 0.6 s: 3 frames at 5 fps
    imageio.mimwrite(tmp_path / "long.mp4", long, fps=25, macro_block_size=4)
    imageio.mimwrite(tmp_path / "short.mp4", short, fps=25, macro_block_size=4)
    n = checks.animation(
        [("hops", str(tmp_path / "long.mp4")), ("falls", str(tmp_path / "short.mp4"))],
        str(tmp_path / "a.gif"),
        seconds=1.0,
        fps=5.0,
        scale=1.0,
    )
    gif = Image.open(tmp_path / "a.gif")
    assert n == gif.n_frames == 5 and gif.info["loop"] == 0 and gif.info["duration"] == 200
    frames = []
    for i in range(n):
        gif.seek(i)
        frames.append(np.asarray(gif.convert("RGB"), np.int16))
    band = (gif.height - 40) // 2
    assert gif.width == 120 and band > 0
    left, right = [f[band + 5 : band + 35, 5:55] for f in frames], [f[band + 5 : band + 35, 65:115] for f in frames]
    assert all(np.abs(left[i + 1] - left[i]).mean() > 5 for i in range(n - 1))  # the long episode moves on every frame
    # the short one ends: held
    assert np.abs(right[2] - right[1]).mean() > 5 and all(np.abs(right[i] - right[2]).max() <= 2 for i in (3, 4))
    bottom = [f[band + 40 :, 60:] for f in frames]
    assert np.abs(bottom[3] - bottom[2]).max() > 0  # "ended" is written under it
    bad = run_script(
        "report_checks.py", "--animate", f"x={tmp_path / 'missing.mp4'}", "--out", str(tmp_path), cwd=str(tmp_path)
    )
    assert bad.returncode != 0 and "LABEL=VIDEO pairs of existing files" in bad.stderr and "Traceback" not in bad.stderr


def test_embedding_diagnostics_and_the_budget_curve_on_a_tiny_checkpoint(tmp_path):
    import torch

    import common

    cfg = common.TransformerConfig(n_layer=1, n_head=2, n_embd=16, context_len=32)
    torch.manual_seed(0)
    model = common.Transformer(cfg)
    with torch.no_grad():  # bins 100..199 made alike: their adjacent cosines are near 1, the rest near 0 (random)
        model.tok_emb.weight[100:200] = model.tok_emb.weight[100] + 1e-3 * torch.randn(100, 16)
    from dataclasses import asdict

    run = tmp_path / "runs" / "all__study-c-bert-multi-e8__1__1"
    run.mkdir(parents=True)
    torch.save(
        {
            "model": model.state_dict(),
            "model_config": asdict(cfg),
            "tokenizer": asdict(common.Tokenizer()),
            "domains": {},
            "tokenization": "component",
            "objective": "c-bert",
            "args": {},
        },
        run / "checkpoint.pt",
    )
    d = checks.embedding_diagnostics(str(run / "checkpoint.pt"))
    assert d["adjacent"].shape == (1023,) and d["similarity"].shape == (1024, 1024) and d["zero_bin"] == 512
    assert d["adjacent"][100:199].min() > 0.99 and abs(float(np.median(d["adjacent"][300:]))) < 0.3 and d["usage"] is None
    assert abs(d["init_norm"] - 0.02 * 4) < 1e-9
    for epochs, ce in (
        (4, 4.0),
        (8, 3.95),
    ):  # two budgets of the curve: 8 epochs lowers CE by 1.25%, BC's held-out error by 1%: flat
        r = tmp_path / "runs" / f"all__study-c-bert-multi-e{epochs}__1__2"
        r.mkdir(exist_ok=True)
        json.dump(
            {"objective": "c-bert", "args": {"domains": "all", "epochs": epochs, "steps": 0}, "total_steps": 10 * epochs},
            open(r / "config.json", "w"),
        )
        (r / "metrics.jsonl").write_text(json.dumps({"step": 10 * epochs, "val/loss": ce, "val/marginal_ce": 5.2}) + "\n")
        write_run(
            tmp_path / "bc",
            f"bc{epochs}",
            "bc",
            "hopper",
            scores={("standard", "standard", 1): 1.0},
            extra={"args": {"exp_name": "study-pretrain-budget-bc", "checkpoint": str(r / "checkpoint.pt")}},
        )
        scores = json.load(open(tmp_path / "bc" / f"bc{epochs}" / "scores.json"))
        scores["scores"][0]["held_out_mse"] = 0.1 if epochs == 4 else 0.099
        json.dump(scores, open(tmp_path / "bc" / f"bc{epochs}" / "scores.json", "w"))
    # another domain's BC on the 8-epoch model: not on the curve
    other = tmp_path / "runs" / "all__study-c-bert-multi-e8__1__2" / "checkpoint.pt"
    write_run(
        tmp_path / "bc",
        "a-halfcheetah",
        "bc",
        "halfcheetah",
        scores={("standard", "standard", 1): 0.5},
        extra={"args": {"exp_name": "study-bc-c-bert", "checkpoint": str(other)}},
    )
    scores = json.load(open(tmp_path / "bc" / "a-halfcheetah" / "scores.json"))
    scores["scores"][0]["held_out_mse"] = 0.03
    json.dump(scores, open(tmp_path / "bc" / "a-halfcheetah" / "scores.json", "w"))
    rows, _ = report.load_runs(str(tmp_path / "bc"))
    points = checks.curve_points(checks.pretraining_runs(str(tmp_path / "runs")), rows, [])
    assert [p[0] for p in points] == [4.0, 8.0] and points[1][6] == {"standard": 1.0, "held_out_mse": 0.099}
    md = checks.curve_table(points, {})
    assert "| 8 | 80 | 3.950 (5.200) | -1.2% |" in md and md.rstrip().endswith("| yes |")


def test_sensor_protocols_keep_each_policy_and_budget_apart(tmp_path):
    """The MLP at its own budget and at the transformers' are two rows, each with its own zero / mean scores; MASK only where it was run."""
    rng = np.random.default_rng(5)
    runs = {}
    for exp, steps, batch, value in (
        ("study-bc-mlp", 20000, 256, "zero"),
        ("study-bc-mlp-equal-budget", 6000, 64, "zero"),
        ("study-sensor-mean-bc-mlp", 20000, 256, "mean"),
        ("study-sensor-mean-bc-mlp-equal-budget", 6000, 64, "mean"),
    ):
        runs[exp] = sensor_scores(rng)
        write_run(
            tmp_path,
            exp,
            "bc",
            "hopper",
            baseline="mlp",
            scores=runs[exp],
            exp_name=exp,
            extra={"args": {"exp_name": exp, "num_steps": steps, "batch_size": batch, "sensor_value": value}},
        )
    bert = sensor_scores(rng)
    write_run(
        tmp_path,
        "bert",
        "bc",
        "hopper",
        scores=bert,
        extra={"args": {"exp_name": "study-bc-c-bert", "num_steps": 6000, "batch_size": 64}},
    )
    write_run(
        tmp_path,
        "bert-mask",
        "bc",
        "hopper",
        scores=sensor_scores(rng),
        extra={
            "args": {"exp_name": "study-sensor-mask-bc-c-bert", "num_steps": 6000, "batch_size": 64, "sensor_value": "mask"}
        },
    )

    def part(*names):  # the runs of one kind, as study.py's plan gives them
        return report.load_runs(str(tmp_path), [tmp_path / n for n in names], protocol=False)[0]

    sensor = part("study-sensor-mean-bc-mlp", "study-sensor-mean-bc-mlp-equal-budget", "bert-mask")
    md = checks.sensor_protocol_table(part("study-bc-mlp", "bert"), part("study-bc-mlp-equal-budget"), sensor, 200, 0)
    lines = {
        line.split("|")[2].strip(): [c.strip() for c in line.split("|")[3:6]]
        for line in md.splitlines()
        if line.startswith("| hopper |")
    }

    def mean_of(
        scores,
    ):  # the cell of a run's 11 sensor failures x 3 seeds, in the report's column order (by name: the bootstrap draws by column)
        variants = sorted(f"sensor_{i}" for i in range(11))
        return report.cell(
            report.estimate(
                np.array([[scores[("sensor_failure", v, s)] for v in variants] for s in (1, 2, 3)]), "mean", 200, 0
            )
        )

    assert lines["mlp, 20000 x 256"] == [mean_of(runs["study-bc-mlp"]), mean_of(runs["study-sensor-mean-bc-mlp"]), "—"]
    assert lines["mlp, 6000 x 64"] == [
        mean_of(runs["study-bc-mlp-equal-budget"]),
        mean_of(runs["study-sensor-mean-bc-mlp-equal-budget"]),
        "—",
    ]
    assert (
        lines["c-bert full, 6000 x 64"][0] == mean_of(bert)
        and lines["c-bert full, 6000 x 64"][1] == "—"
        and lines["c-bert full, 6000 x 64"][2] != "—"
    )


def test_copycat_tables_set_each_policy_beside_its_past_actions_diagnostic_and_remedies(tmp_path):
    """The diagnostic's scores (own past actions, the MLP's, the dataset mean) per domain; then past actions kept (Table 1's run), masked
    or dropped out, per domain and pooled, the --load-model runs left out of the second table."""
    rng = np.random.default_rng(7)
    for domain in ("hopper", "walker2d"):
        references = {r: {"standard/standard": {"score": 0.05}} for r in ("zero_action", "dataset_mean_action")}
        extra = {"args": {"past_actions": "keep"}, "references": references}
        write_run(tmp_path, f"{domain}-bert", "bc", domain, scores=sensor_scores(rng), extra=extra)
        write_run(tmp_path, f"{domain}-mlp", "bc", domain, baseline="mlp", scores=sensor_scores(rng, seeds=range(1, 21)))
        write_run(
            tmp_path, f"{domain}-bert-mask", "bc", domain, scores=sensor_scores(rng), extra={"args": {"past_actions": "mask"}}
        )
        record = json.load(open(tmp_path / f"{domain}-bert-mask" / "scores.json"))
        record["scores"] = [r | {"held_out_mse": 0.05, "held_out_mse_own_actions": 0.05} for r in record["scores"]]
        json.dump(record, open(tmp_path / f"{domain}-bert-mask" / "scores.json", "w"))
    mask = {"args": {"past_actions": "mask"}}
    write_run(tmp_path, "walker2d-mtm-mask", "bc", "walker2d", objective="mtm", scores=sensor_scores(rng), extra=mask)
    # the saved C-BERT again, other past actions; its own scores differ between the two runs (as on two hosts)
    owns, written = (
        ([0.2, 0.3, 0.4], [0.25, 0.3, 0.35]),
        {str(tmp_path / "walker2d-mlp"): [0.8, 0.9, 0.7], "mean": [0.1, 0.1, 0.2]},
    )
    for name, own, (writer, scores) in zip(("diag-mlp", "diag-mean"), owns, written.items()):
        rows = [
            {"task": "standard", "variant": "standard", "seed": k, "score": x, "window_actions": writer}
            for k, x in enumerate(scores, 1)
        ]
        extra = {"args": {"load_model": str(tmp_path / "walker2d-bert")}, "window_actions_scores": rows}
        write_run(
            tmp_path,
            name,
            "bc",
            "walker2d",
            scores={("standard", "standard", k): x for k, x in enumerate(own, 1)},
            extra=extra,
        )
    copycat = [tmp_path / n for n in ("diag-mlp", "diag-mean", "hopper-bert-mask", "walker2d-bert-mask", "walker2d-mtm-mask")]
    paper = report.load_runs(str(tmp_path), [tmp_path / f"{d}-{p}" for d in ("hopper", "walker2d") for p in ("bert", "mlp")])[
        0
    ]
    trained = report.load_runs(str(tmp_path), copycat, protocol=False)[0]
    md = checks.copycat_tables(paper, [str(c) for c in copycat], trained, 200, 0)

    def cell(xs):
        return report.cell(report.estimate(np.array(xs)[:, None], "mean", 200, 0)) + f" ({' / '.join(f'{x:.3f}' for x in xs)})"

    diagnostic = [line for line in section(md, "Copying their own past actions") if line.startswith("| walker2d")]
    assert diagnostic == [  # each writer beside the policy's own scores from the same run
        f"| walker2d | the MLP's | {cell(owns[0])} | {cell([0.8, 0.9, 0.7])} | +0.600 / +0.600 / +0.300 |",
        f"| walker2d | the dataset's mean action | {cell(owns[1])} | {cell([0.1, 0.1, 0.2])} | -0.150 / -0.200 / -0.150 |",
    ]
    table = {
        tuple(c.strip() for c in line.split("|")[1:3]): line.split("|")
        for line in section(md, "Past actions kept")
        if line[:2] == "| "
    }
    for where in ("hopper", "walker2d", "pooled (hopper, walker2d)"):
        assert {(where, p) for p in ("c-bert full, kept", "c-bert full, masked", "raw MLP", "zero-action")} <= set(table)
    assert ("walker2d", "mtm full, masked") in table and ("hopper", "mtm full, masked") not in table
    assert ("walker2d", "c-bert full, dropped out") not in table  # not run
    # seeds: Table 1's run alone (the diagnostic's runs are not rows here), the MLP's 20
    assert table[("walker2d", "c-bert full, kept")][3].strip() == "3" and table[("walker2d", "raw MLP")][3].strip() == "20"
    masked = table[("walker2d", "c-bert full, masked")]
    assert masked[7].strip() == masked[8].strip() == "0.0500"  # held-out error, the dataset's and its own past actions
    pooled = [
        r
        for r in trained
        if r["task"] == "standard" and r["args"].get("past_actions") == "mask" and r["objective"] == "c-bert"
    ]
    assert table[("pooled (hopper, walker2d)", "c-bert full, masked")][4].strip() == report.mean_cell(pooled, 200, 0)
