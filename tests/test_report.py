"""report.py: rliable's exact numbers on synthetic score files, missing cells stay missing, figures."""

import json

import numpy as np
import pytest
from rliable import library as rly
from rliable import metrics

import report
from conftest import run_script


def write_run(
    folder,
    name,
    algorithm,
    domain,
    baseline="none",
    finetune="full",
    objective="c-bert",
    tokenization="component",
    pretrain=("halfcheetah", "hopper", "walker2d", "ant"),
    scores=None,
    exp_name="study-x",
    extra=None,
):
    d = folder / name
    d.mkdir(parents=True)
    rows = [{"task": t, "variant": v, "seed": s, "score": float(x), "return": 0.0} for (t, v, s), x in scores.items()]
    json.dump(
        {
            "args": {"exp_name": exp_name},
            "algorithm": algorithm,
            "domain": domain,
            "baseline": baseline,
            "finetune": finetune,
            "objective": None if baseline == "mlp" else objective,
            "tokenization": None if baseline == "mlp" else tokenization,
            "pretrain_domains": None if baseline == "mlp" else list(pretrain),
            "scores": rows,
        }
        | (extra or {}),
        open(d / "scores.json", "w"),
    )


def section(md, title):
    """The lines of the markdown section whose heading starts with `title`."""
    lines = md.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("## " + title)) + 1
    end = next((i for i in range(start, len(lines)) if lines[i].startswith("## ")), len(lines))
    return lines[start:end]


def sensor_scores(rng, seeds=(1, 2, 3)):
    return {("sensor_failure", f"sensor_{i}", s): rng.uniform(0, 1) for i in range(11) for s in seeds} | {
        ("standard", "standard", s): rng.uniform(0, 1) for s in seeds
    }


def test_cells_equal_rliable_on_the_same_arrays(tmp_path):
    rng = np.random.default_rng(0)
    bert = sensor_scores(rng)
    mlp = sensor_scores(rng)
    write_run(tmp_path, "a", "bc", "hopper", scores=bert)
    write_run(tmp_path, "b", "bc", "hopper", baseline="mlp", finetune="probe", scores=mlp)
    rows, _ = report.load_runs(str(tmp_path))
    matrix = report.score_matrix(report.select(rows, method="pretrained", task="sensor_failure"))
    variants = sorted(f"sensor_{i}" for i in range(11))  # the report's column order
    direct = np.array([[bert[("sensor_failure", v, s)] for v in variants] for s in (1, 2, 3)])
    np.testing.assert_array_equal(matrix, direct)
    for metric, func in (("mean", metrics.aggregate_mean), ("iqm", metrics.aggregate_iqm)):
        np.random.seed(7)  # rliable draws from numpy's global generator
        point, interval = rly.get_interval_estimates({"x": direct}, lambda x: np.array([func(x)]), reps=500)
        assert report.estimate(matrix, metric, 500, 7) == (
            float(point["x"][0]),
            float(interval["x"][0, 0]),
            float(interval["x"][1, 0]),
        )
    md = report.tables(rows, 500, 7)
    mean = report.estimate(direct, "mean", 500, 7)
    line = next(line for line in md.splitlines() if line.startswith("| hopper | Sensor failure"))
    assert report.cell(mean) in line  # component level: the C-BERT run
    cells = [c.strip() for c in line.split("|")[1:-1]]
    assert cells[3] == "—"  # no modality-level run: missing, not filled in
    assert cells[2] != "—"  # the MLP baseline is there
    # nothing at all for ant, no paper file given
    assert all(c.count("—") == 6 for c in section(md, "Table 1") if c.startswith("| ant | IL"))
    # the paper's numbers beside ours, from the repository's copy of its Table 1 and Table 2
    with_paper = report.tables(rows, 500, 7, report.paper_results(report.Args().paper))
    line = next(line for line in with_paper.splitlines() if line.startswith("| hopper | IL"))
    assert line.endswith("| 0.898 ± 0.022 / 0.847 ± 0.019 / 1.078 ± 0.021 |")  # hopper IL: raw obs / modality / component
    assert (
        "Sensor failure: multi-domain 0.690 ± 0.010, single-domain 0.660 ± 0.010, raw obs 0.410 ± 0.020, no pre-training 0.550 ± 0.010"
        in with_paper
    )


def test_table1_says_each_domains_transformer_bc_budget(tmp_path):
    """A domain whose transformers trained twice the steps (study.py's bc-budget verdict) is named with its steps, each budget with its
    fine-tuning modes (the probe trains longer); the raw MLP's are not listed."""
    rng = np.random.default_rng(3)
    for name, domain, steps, baseline, finetune in (
        ("a", "hopper", 6000, "none", "full"),
        ("b", "halfcheetah", 12000, "none", "full"),
        ("c", "halfcheetah", 20000, "mlp", "probe"),
        ("d", "hopper", 20000, "none", "probe"),
    ):
        write_run(
            tmp_path,
            name,
            "bc",
            domain,
            baseline=baseline,
            finetune=finetune,
            scores=sensor_scores(rng),
            extra={"args": {"exp_name": "study-x", "num_steps": steps, "batch_size": 256 if steps == 20000 else 64}},
        )
    rows, _ = report.load_runs(str(tmp_path))
    line = next(
        line for line in section(report.tables(rows, 100, 0), "Table 1") if line.startswith("Behaviour cloning's steps")
    )
    assert line.endswith(": halfcheetah 12000 x 64 (full); hopper 6000 x 64 (full), 20000 x 256 (probe).")


def test_best_of_objectives_and_missing_table2(tmp_path):
    rng = np.random.default_rng(1)
    low = {k: v * 0.5 for k, v in sensor_scores(rng).items()}
    high = {k: v * 0.5 + 0.5 for k, v in sensor_scores(rng).items()}
    write_run(tmp_path, "low", "bc", "walker2d", objective="mtm", tokenization="modality", scores=low)
    write_run(tmp_path, "high", "bc", "walker2d", objective="smart", tokenization="modality", scores=high)
    write_run(tmp_path, "single", "bc", "walker2d", objective="c-bert", pretrain=("walker2d",), scores=low)
    rows, _ = report.load_runs(str(tmp_path))
    md = report.tables(rows, 300, 0)
    line = next(line for line in md.splitlines() if line.startswith("| walker2d | Sensor failure [11]"))
    high_matrix = report.score_matrix(report.select(rows, objective="smart", task="sensor_failure"))
    assert report.cell(report.estimate(high_matrix, "mean", 300, 0), ("smart", "full")) in line  # the best group, named
    # the single-domain C-BERT is not Table 1's component level (multi-domain models only)
    assert line.split("|")[-3].strip() == "—"
    t2 = next(line for line in md.splitlines() if line.startswith("| walker2d | Sensor failure |"))
    cells = [c.strip() for c in t2.split("|")[1:-1]]
    assert cells[2] == "—" and cells[3] != "—" and cells[4] == "—" and cells[5] == "—"  # only single-domain exists


@pytest.mark.slow
def test_report_script_writes_tables_and_figures(tmp_path):
    rng = np.random.default_rng(2)
    runs = tmp_path / "runs"
    write_run(runs, "a", "bc", "hopper", scores=sensor_scores(rng))
    write_run(runs, "b", "bc", "hopper", baseline="mlp", scores=sensor_scores(rng))
    write_run(runs, "c", "bc", "hopper", finetune="probe", scores=sensor_scores(rng))
    z = runs / "z"
    z.mkdir()
    est = {"mean": 0.1, "ci_low": 0.05, "ci_high": 0.2}
    json.dump(
        {
            "objective": "c-bert",
            "results": {
                f"hopper/{t}/{f}": {"model": {"mse": est, "mse_mu_law": est, "accuracy": est}}
                for t in ("AP", "FP", "IP")
                for f in ("component", "modality")
            },
        },
        open(z / "zeroshot.json", "w"),
    )
    proc = run_script("report.py", "--runs", str(runs), "--out", str(tmp_path / "out"), "--reps", "200", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = tmp_path / "out"
    assert (out / "tables.md").read_text().startswith("## Table 1")
    assert "| c-bert | 0.100 [0.050, 0.200] | 0.100 [0.050, 0.200] | 0.100 [0.050, 0.200] |" in (out / "tables.md").read_text()
    for name in ("fig2a_objectives.png", "fig2b_zeroshot.png", "fig3a_finetuning.png", "fig3b_pretraining.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG", name
    proc = run_script("report.py", "--runs", str(tmp_path / "empty"), cwd=tmp_path)
    assert proc.returncode != 0 and "no scores.json" in proc.stderr


def test_table2_compares_multi_and_single_domain_in_the_same_fine_tuning_mode(tmp_path):
    rng = np.random.default_rng(4)
    full, probe, single = (
        {k: v * 0.3 for k, v in sensor_scores(rng).items()},
        {k: v * 0.3 + 0.7 for k, v in sensor_scores(rng).items()},
        sensor_scores(rng),
    )
    write_run(tmp_path, "full", "bc", "ant", scores=full)
    write_run(tmp_path, "probe", "bc", "ant", finetune="probe", scores=probe)  # better, but single-domain has no probe run
    write_run(tmp_path, "single", "bc", "ant", pretrain=("ant",), scores=single)
    rows, _ = report.load_runs(str(tmp_path))
    t2 = next(line for line in report.tables(rows, 300, 0).splitlines() if line.startswith("| ant | Sensor failure |"))
    multi_full = report.estimate(
        report.score_matrix(report.select(rows, finetune="full", multi_domain=True, task="sensor_failure")), "mean", 300, 0
    )
    assert [c.strip() for c in t2.split("|")[1:-1]][2] == report.cell(multi_full, ("full",))


def test_runs_of_one_method_pool_by_seed_and_prefix_filters(tmp_path):
    rng = np.random.default_rng(3)
    bc = sensor_scores(rng, seeds=(1, 2))
    td3 = {("standard", "standard", s): rng.uniform(0, 1) for s in (1, 2)}
    write_run(tmp_path, "bc", "bc", "hopper", scores=bc)
    write_run(tmp_path, "td3", "td3bc", "hopper", scores=td3)
    write_run(tmp_path, "other", "bc", "hopper", scores=sensor_scores(rng, seeds=(1, 2)), exp_name="downstream_bc")
    rows, _ = report.load_runs(str(tmp_path), "study-")
    assert {r["run"].split("/")[-2] for r in rows} == {"bc", "td3"}  # the run with another --exp-name is left out
    matrix = report.score_matrix(report.select(rows, objective="c-bert"))
    columns = sorted({("hopper", "bc", t, v) for t, v, _ in bc} | {("hopper", "td3bc", "standard", "standard")})
    both = bc | {(t + "/td3", v, s): x for (t, v, s), x in td3.items()}
    direct = np.array([[both[(t if a == "bc" else t + "/td3", v, s)] for _, a, t, v in columns] for s in (1, 2)])
    np.testing.assert_array_equal(matrix, direct)  # a BC run and a TD3-BC run make one matrix, seed by seed
    assert len(report.load_runs(str(tmp_path))[0]) == 24 + 2 + 24  # no prefix: every run


def test_zeroshot_table_averages_domains_and_skips_single_domain_models():
    def result(m):
        return {
            "model": {"mse_mu_law": {"mean": m, "ci_low": m - 0.1, "ci_high": m + 0.1}},
            "dataset_mean": {"mse_mu_law": {"mean": 1.0, "ci_low": 0.9, "ci_high": 1.1}},
        }

    multi = {
        "objective": "c-gpt",
        "pretrain_domains": ["hopper", "ant"],
        "results": {"hopper/AP/modality": result(0.2), "ant/AP/modality": result(0.4), "ant/AP/component": result(9.0)},
    }
    single = {"objective": "mtm", "pretrain_domains": ["hopper"], "results": {"hopper/AP/modality": result(0.5)}}
    lines = report.zeroshot_table([multi, single]).splitlines()
    assert "| c-gpt | 0.300 [0.200, 0.400] | — | — |" in lines  # mean over the two domains, component form left out
    assert "| dataset mean | 1.000 [0.900, 1.100] | — | — |" in lines
    assert not any(line.startswith("| mtm") for line in lines)  # a single-domain model is not in Figure 2b


def test_dataset_report(synthetic_data, tmp_path):
    md = report.dataset_report(str(synthetic_data), str(tmp_path))
    lines = md.splitlines()
    assert (
        len(lines) == 2 + 4 and lines[2] == "| halfcheetah | 360 | 6 (0) | 60 | 60 | 100 | 20 | 0 | 1 x 360 | spring | 1 min |"
    )
    assert (tmp_path / "learning_curves.png").read_bytes()[:4] == b"\x89PNG"


def test_references_controls_and_held_out_error(tmp_path):
    rng = np.random.default_rng(5)
    runs = {}
    for name, baseline in (("bert", "none"), ("mlp", "mlp"), ("rand", "random")):  # path order
        scores = sensor_scores(rng, seeds=(1, 2))
        mse = {1: rng.uniform(0.1, 1), 2: rng.uniform(0.1, 1)}
        refs = {
            ref: {f"{t}/{v}": {"return": 0.0, "score": float(rng.uniform(-0.2, 0.3))} for t, v, s in scores if s == 1}
            for ref in ("zero_action", "dataset_mean_action")
        }
        write_run(
            tmp_path,
            name,
            "bc",
            "hopper",
            baseline=baseline,
            finetune="probe",
            scores=scores,
            extra={
                "references": refs,
                "held_out_curves": {str(s): [[10, 1.0, 2 * m], [20, 0.5, m]] for s, m in mse.items()},
                "dataset_mean_return": 700.0,
                "expert_return": 1000.0,
                "random_return": 100.0,
            },
        )
        data = json.load(open(tmp_path / name / "scores.json"))
        for row in data["scores"]:
            row["held_out_mse"] = mse[row["seed"]]
        json.dump(data, open(tmp_path / name / "scores.json", "w"))
        runs[name] = (mse, refs)
    rows, _ = report.load_runs(str(tmp_path))
    # a random-feature probe is a control, never a pre-trained model
    assert {r["run"].split("/")[-2] for r in report.select(rows, method="pretrained")} == {"bert"}
    md = report.tables(rows, 300, 0)
    refs = {
        tuple(c.strip() for c in line.split("|")[1:3]): [c.strip() for c in line.split("|")[3:-1]]
        for line in section(md, "References")
        if line.startswith(("| hopper", "| ant"))
    }
    rand = report.estimate(
        report.score_matrix(report.select(rows, method="random features", task="sensor_failure")), "mean", 300, 0
    )
    variants = sorted(f"sensor_{i}" for i in range(11))
    zero = np.array(
        [[runs[n][1]["zero_action"][f"sensor_failure/{v}"]["score"] for v in variants] for n in ("bert", "mlp", "rand")]
    )  # a run a row
    assert refs[("hopper", "Sensor failure")][:2] == [report.cell(rand), report.cell(report.estimate(zero, "mean", 300, 0))]
    assert refs[("hopper", "Sensor failure")][3] == "—"  # the dataset's mean return is a standard-task reference
    assert refs[("hopper", "IL")][3] == "0.667 [0.667, 0.667]"  # (700 - 100) / (1000 - 100), in every run
    assert refs[("ant", "IL")] == ["—"] * 4  # no run there: missing, not filled in
    open_loop = {
        c[1]: c
        for c in (
            [x.strip() for x in line.split("|")[1:-1]] for line in section(md, "Open loop") if line.startswith("| hopper")
        )
    }
    assert set(open_loop) == {"c-bert probe", "random features", "mlp"}
    assert open_loop["mlp"][3] == f"{np.mean(list(runs['mlp'][0].values())):.4f}"
    written = report.figures(rows, [], str(tmp_path), 100, 0)
    assert "bc_held_out_curves.png" in written and (tmp_path / "bc_held_out_curves.png").read_bytes()[:4] == b"\x89PNG"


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
    curves = report.budget_curves(zeroshot)
    assert list(curves) == [("c-gpt", str(run))]  # the final model is not on a budget curve
    assert [(s, v) for s, v, _ in curves[("c-gpt", str(run))]] == [
        (100, 5.0),
        (200, 4.5),
        (300, 4.2),
    ]  # sorted, val CE at the same step
    assert curves[("c-gpt", str(run))][0][2] == {
        "FP": float(np.mean([1.0 / 100, 1.0 / 100 + 0.2]))
    }  # modality form, mean over domains
    assert "| c-gpt | 200 | 4.500 | — | 0.1050 | — |" in report.budget_table(zeroshot)
    assert set(report.zeroshot_errors(zeroshot)) == {"c-bert"}  # kept checkpoints stay out of Figure 2b
    assert "pretraining_budget.png" in report.figures([], zeroshot, str(tmp_path), 50, 0)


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
    proc = run_script(
        "report.py",
        "--runs",
        str(runs),
        "--out",
        str(tmp_path / "out"),
        "--reps",
        "200",
        "--exp-prefix",
        "study-",
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    md = (tmp_path / "out" / "tables.md").read_text()
    il = next(line for line in section(md, "Table 1") if line.startswith("| hopper | IL"))
    rows, _ = report.load_runs(str(runs))
    alone = report.estimate(
        report.score_matrix(report.select(rows, method="pretrained", task="standard", exp_name="study-bc-c-bert-all-full")),
        "mean",
        200,
        0,
    )
    # the budget run's 5.0 is in no other table
    assert report.cell(alone, ("c-bert", "full")) in il and "5.000" not in md.split("## Downstream budget")[0]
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
    rows, _ = report.load_runs(str(runs), "study-")
    budget_rows = [r for r in rows if r["exp_name"].startswith("study-bc-budget-")]
    md = report.bc_budget_table(budget_rows, [r for r in rows if not r["exp_name"].startswith("study-bc-budget-")])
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
    proc = run_script(
        "report.py",
        "--runs",
        str(runs),
        "--out",
        str(tmp_path / "out"),
        "--reps",
        "200",
        "--exp-prefix",
        "study-",
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    md = (tmp_path / "out" / "tables.md").read_text()
    before = md.split("## Fine-tuning recipes")[0]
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
    n = report.animation(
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
    bad = run_script("report.py", "--animate", f"x={tmp_path / 'missing.mp4'}", "--out", str(tmp_path), cwd=str(tmp_path))
    assert bad.returncode != 0 and "LABEL=VIDEO pairs of existing files" in bad.stderr and "Traceback" not in bad.stderr


def test_the_aggregate_compares_policies_on_the_settings_they_share():
    """C-BERT on hopper alone and MTM and the MLP on hopper and ant: the aggregate holds hopper's BC settings only (not ant's, nor the
    MLP's TD3-BC); no pre-training, run on hopper, stays in. Once C-BERT has ant too, ant counts, and no pre-training is left out."""

    def rows(method, domains, algorithms=("bc",), **kw):
        return [
            dict(
                method=method,
                objective=kw.get("objective"),
                finetune=kw.get("finetune"),
                multi_domain=kw.get("multi_domain"),
                domain=d,
                algorithm=a,
                task=t,
                variant=v,
                seed=s,
                score=0.5,
            )
            for d in domains
            for a in algorithms
            for t, v in (("standard", "standard"), ("sensor_failure", "sensor_0"))
            for s in (1, 2, 3)
        ]

    bert = dict(objective="c-bert", finetune="full", multi_domain=True)
    base = rows("pretrained", ["hopper", "ant"], objective="mtm", finetune="full", multi_domain=True) + rows(
        "mlp", ["hopper", "ant"], ("bc", "td3bc")
    )
    base += rows("scratch", ["hopper"]) + rows(
        "pretrained", ["hopper", "ant"], finetune="probe", objective="c-bert", multi_domain=True
    )
    kept, left_out = report.aggregate_rows(base + rows("pretrained", ["hopper"], **bert))
    assert (
        sorted(kept) == ["component level (C-BERT full)", "modality level (MTM full)", "no pre-training", "raw MLP"]
        and left_out == []
    )
    assert all({(r["domain"], r["algorithm"]) for r in rs} == {("hopper", "bc")} and len(rs) == 6 for rs in kept.values())
    kept, left_out = report.aggregate_rows(base + rows("pretrained", ["hopper", "ant"], **bert))
    assert left_out == ["no pre-training"] and all({r["domain"] for r in rs} == {"hopper", "ant"} for rs in kept.values())
    assert {r["algorithm"] for r in kept["raw MLP"]} == {"bc"} and report.aggregate_rows([]) == ({}, [])


def test_the_aggregate_table_pools_each_task_over_the_shared_domains():
    """The aggregate's table: per policy and task, rliable's IQM and mean on the matrix of that task's settings over the domains every Table 1
    policy has run (C-BERT on hopper and ant, MTM and the MLP on walker2d too: walker2d stays out); nothing with one shared domain."""
    rng = np.random.default_rng(3)
    settings = (
        [("standard", "standard")]
        + [("sensor_failure", f"sensor_{i}") for i in range(11)]
        + [("dynamics_change", f"gravity_{i}") for i in range(4)]
    )

    def rows(method, domains, seeds=(1, 2, 3), **kw):
        return [
            dict(
                method=method,
                objective=kw.get("objective"),
                finetune=kw.get("finetune"),
                multi_domain=kw.get("multi_domain"),
                domain=d,
                algorithm="bc",
                task=t,
                variant=v,
                seed=s,
                score=float(rng.uniform(0, 1)),
            )
            for d in domains
            for t, v in settings
            for s in seeds
        ]

    bert = rows("pretrained", ["hopper", "ant"], objective="c-bert", finetune="full", multi_domain=True)
    others = rows("pretrained", ["hopper", "ant", "walker2d"], objective="mtm", finetune="full", multi_domain=True) + rows(
        "mlp", ["hopper", "ant", "walker2d"], seeds=range(1, 21)
    )
    # hopper alone is shared
    assert report.aggregate_table(others + [r for r in bert if r["domain"] == "hopper"], 200, 0) == ""
    md = report.aggregate_table(others + bert, 200, 0)
    lines = {
        (c[0], c[1]): c[2:]
        for c in (
            [x.strip() for x in line.split("|")[1:-1]]
            for line in section(md, "Aggregate over domains")
            if line.startswith("| ")
        )
    }
    mlp = [r for r in others if r["method"] == "mlp" and r["domain"] != "walker2d"]
    for metric, label in (("iqm", "IQM"), ("mean", "mean")):
        assert lines[("raw MLP", label)][1] == report.cell(
            report.estimate(report.score_matrix([r for r in mlp if r["task"] == "sensor_failure"]), metric, 200, 0)
        )
        assert lines[("component level (C-BERT full)", label)][3] == report.cell(
            report.estimate(report.score_matrix(bert), metric, 200, 0)
        )
    assert report.score_matrix([r for r in mlp if r["task"] == "sensor_failure"]).shape == (
        20,
        22,
    )  # 20 seeds x 11 sensors x 2 domains


@pytest.mark.slow
def test_every_domain_fills_its_table1_cells_and_the_heatmap_and_aggregate_are_drawn(tmp_path):
    """Synthetic runs on all four domains: each domain's Table 1 cells hold its own runs, the MLP's tuning and control runs stay out of them,
    and the per-sensor heatmap and the aggregate over domains are written."""
    rng = np.random.default_rng(5)
    runs, expected = tmp_path / "runs", {}
    for i, domain in enumerate(report.DOMAINS):
        for name, kw in (("bert", {}), ("mtm", dict(objective="mtm", tokenization="modality")), ("mlp", dict(baseline="mlp"))):
            scores = {k: v * 0.5 + 0.1 * i for k, v in sensor_scores(rng).items()}
            write_run(runs, f"{domain}-{name}", "bc", domain, scores=scores, **kw)
            expected[(domain, name)] = np.mean([v for (t, _, _), v in scores.items() if t == "sensor_failure"])
        write_run(
            runs,
            f"{domain}-tune",
            "bc",
            domain,
            baseline="mlp",
            scores={("standard", "standard", 1): 9.0},
            exp_name="study-bc-mlp-tuning-2x256",
            extra={
                "args": {
                    "exp_name": "study-bc-mlp-tuning-2x256",
                    "mlp_layers": 2,
                },  # with its references, which its table leaves out
                "references": {"zero_action": {"standard/standard": {"return": 0.0, "score": 0.05}}},
            },
        )
        write_run(
            runs,
            f"{domain}-td3",
            "td3bc",
            domain,
            baseline="mlp",
            scores={("standard", "standard", s): 0.4 for s in (1, 2, 3)},
        )
    proc = run_script("report.py", "--runs", str(runs), "--out", str(tmp_path / "out"), "--reps", "200", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    md = (tmp_path / "out" / "tables.md").read_text()
    for domain in report.DOMAINS:
        line = next(x for x in section(md, "Table 1") if x.startswith(f"| {domain} | Sensor failure"))
        cells = [c.strip() for c in line.split("|")[1:-1]]
        assert [float(c.split(" ")[0]) for c in cells[2:5]] == [
            round(expected[(domain, k)], 3) for k in ("mlp", "mtm", "bert")
        ], (domain, cells)
        il = [c.strip() for c in next(x for x in section(md, "Table 1") if x.startswith(f"| {domain} | IL")).split("|")[1:-1]]
        assert not il[2].startswith("9.000")  # the tuning run's score is in no Table 1 cell
        assert (
            next(x for x in section(md, "Table 1") if x.startswith(f"| {domain} | Off-RL"))
            .split("|")[3]
            .strip()
            .startswith("0.400")
        )
    assert "| hopper | 2 | 1 | 9.000" in md  # the tuning's own table: its one seed, not the zero-torque reference beside it
    for name in ("sensor_heatmap.png", "aggregate.png"):
        assert (tmp_path / "out" / name).read_bytes()[:4] == b"\x89PNG", name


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
    d = report.embedding_diagnostics(str(run / "checkpoint.pt"))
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
    points = report.curve_points(report.pretraining_runs(str(tmp_path / "runs")), rows, [])
    assert [p[0] for p in points] == [4.0, 8.0] and points[1][6] == {"standard": 1.0, "held_out_mse": 0.099}
    md = report.curve_table(points, {})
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
    rows, _ = report.load_runs(str(tmp_path))

    def part(kind):
        return [r for r in rows if next((k for p, k in report.KINDS.items() if r["exp_name"].startswith(p)), "study") == kind]

    md = report.sensor_protocol_table(part("study"), part("control"), part("sensor"), 200, 0)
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
