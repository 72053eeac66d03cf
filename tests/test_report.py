"""report.py, the paper's report: rliable's exact numbers on synthetic score files, missing cells stay missing, each figure pooled
over the cells its methods share, Table 1's maxima named, runs outside the protocol left out by their records."""

import json

import numpy as np
import pytest
from rliable import library as rly
from rliable import metrics

import report
from conftest import run_script, section, sensor_scores, write_run


def cells_of(line):
    return [c.strip() for c in line.split("|")[1:-1]]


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
    md = report.table1(rows, 500, 7, {})
    line = next(line for line in md.splitlines() if line.startswith("| hopper | Sensor failure"))
    assert (
        report.cell(report.estimate(direct, "mean", 500, 7), ("c-bert", "full")) in line
    )  # component level: the C-BERT run, named
    cells = cells_of(line)
    assert cells[3] == "—" and cells[2] != "—"  # no modality-level run: missing, not filled in; the MLP baseline is there
    assert all(
        c.count("—") == 6 for c in section(md, "Table 1") if c.startswith("| ant | IL")
    )  # nothing for ant, no paper file
    # the paper's numbers beside ours, from the repository's copy of its Table 1 and Table 2
    paper = report.paper_results(report.Args().paper)
    line = next(line for line in report.table1(rows, 500, 7, paper).splitlines() if line.startswith("| hopper | IL"))
    assert line.endswith("| 0.898 ± 0.022 / 0.847 ± 0.019 / 1.078 ± 0.021 |")  # hopper IL: raw obs / modality / component
    assert "Sensor failure: 0.690 ± 0.010 / 0.660 ± 0.010 / 0.410 ± 0.020 / 0.550 ± 0.010" in report.table2(
        rows, 500, 7, paper
    )


def test_table1_takes_each_levels_best_objective_and_mode_and_names_it(tmp_path):
    """Several objectives at each level: the component-level cell is the best of C-GPT, C-BERT, C-MTM and C-SMART over the modes run,
    the modality-level cell the best of MTM and SMART, each named; a single-domain model is in no Table 1 cell; the modes each
    domain chose among are listed beside the table."""
    rng = np.random.default_rng(1)

    def shifted(by):
        return {k: v * 0.5 + by for k, v in sensor_scores(rng).items()}

    for name, objective, tokenization, finetune, by in (
        ("gpt", "c-gpt", "component", "full", 0.1),
        ("bert", "c-bert", "component", "full", 0.0),
        ("bert-probe", "c-bert", "component", "probe", 0.2),
        ("smart-c", "c-smart", "component", "full", 0.4),
        ("mtm", "mtm", "modality", "full", 0.5),
        ("smart", "smart", "modality", "full", 0.0),
    ):
        write_run(
            tmp_path,
            name,
            "bc",
            "walker2d",
            objective=objective,
            tokenization=tokenization,
            finetune=finetune,
            scores=shifted(by),
        )
    write_run(tmp_path, "single", "bc", "walker2d", objective="c-mtm", pretrain=("walker2d",), scores=shifted(0.9))
    rows, _ = report.load_runs(str(tmp_path))
    md = report.table1(rows, 300, 0, {})
    line = cells_of(next(line for line in md.splitlines() if line.startswith("| walker2d | Sensor failure [11]")))

    def best_of(**want):
        return report.cell(
            report.estimate(report.score_matrix(report.select(rows, task="sensor_failure", **want)), "mean", 300, 0)
        )

    assert line[3] == best_of(objective="mtm") + " (mtm, full)"  # modality level: MTM's 0.5 shift beats SMART's
    assert (
        line[4] == best_of(objective="c-smart") + " (c-smart, full)"
    )  # component level: C-SMART, not the single-domain C-MTM
    modes = md.split("What each domain")[1]
    assert "bc full" in modes and "bc probe" in modes  # the modes walker2d's cells chose among


def test_the_pairs_compare_each_objective_at_both_levels_per_domain_and_pooled(tmp_path):
    rng = np.random.default_rng(2)
    for domain in ("hopper", "ant"):
        write_run(tmp_path, f"cmtm-{domain}", "bc", domain, objective="c-mtm", scores=sensor_scores(rng))
        write_run(tmp_path, f"mtm-{domain}", "bc", domain, objective="mtm", tokenization="modality", scores=sensor_scores(rng))
    write_run(tmp_path, "csmart", "bc", "hopper", objective="c-smart", scores=sensor_scores(rng))  # no SMART: no pair
    rows, _ = report.load_runs(str(tmp_path))
    md = report.pairs_table(rows, 300, 0)
    lines = {tuple(cells_of(line)[:2]): cells_of(line)[2:] for line in md.splitlines() if line.startswith("| c-")}
    assert set(lines) == {("c-mtm / mtm", "hopper"), ("c-mtm / mtm", "ant"), ("c-mtm / mtm", "pooled (hopper, ant)")}
    pooled = report.select(rows, objective="c-mtm", task="sensor_failure")
    assert lines[("c-mtm / mtm", "pooled (hopper, ant)")][2] == report.cell(
        report.estimate(report.score_matrix(pooled), "mean", 300, 0)
    )


def test_table2_fills_its_four_columns_per_domain_and_its_average(tmp_path):
    """Multi- and single-domain C-BERT in the same fine-tuning modes (a better multi-domain probe without a single-domain probe does
    not count), the raw MLP and no pre-training on two domains: every cell, and the average over the domains all four columns have."""
    rng = np.random.default_rng(4)
    for domain in ("hopper", "ant"):
        write_run(tmp_path, f"full-{domain}", "bc", domain, scores={k: v * 0.3 for k, v in sensor_scores(rng).items()})
        write_run(tmp_path, f"single-{domain}", "bc", domain, pretrain=(domain,), scores=sensor_scores(rng))
        write_run(tmp_path, f"mlp-{domain}", "bc", domain, baseline="mlp", scores=sensor_scores(rng))
        write_run(tmp_path, f"scratch-{domain}", "bc", domain, baseline="scratch", scores=sensor_scores(rng))
    write_run(
        tmp_path, "probe", "bc", "ant", finetune="probe", scores={k: v * 0.3 + 0.7 for k, v in sensor_scores(rng).items()}
    )
    rows, _ = report.load_runs(str(tmp_path))
    md = report.table2(rows, 300, 0, {})
    lines = {tuple(cells_of(line)[:2]): cells_of(line)[2:] for line in md.splitlines() if line.startswith("| ")}
    sf = report.select(rows, task="sensor_failure")
    multi = report.select(sf, domain="ant", finetune="full", multi_domain=True)
    assert lines[("ant", "Sensor failure")][0] == report.cell(
        report.estimate(report.score_matrix(multi), "mean", 300, 0), ("full",)
    )
    assert all(c != "—" for c in lines[("hopper", "Sensor failure")]) and ("walker2d", "Sensor failure") in lines
    average = lines[("average (hopper, ant)", "Sensor failure")]
    mlp = report.select(sf, method="mlp")
    assert len(average) == 4 and average[2] == report.cell(report.estimate(report.score_matrix(mlp), "mean", 300, 0))


def test_a_figure_pools_every_method_over_the_cells_they_share(tmp_path):
    """C-BERT on hopper and ant, C-GPT on hopper alone: Figure 2a's table sets both on hopper's cells, and says so. Pooled each over
    its own domains (the report before this one), C-BERT's 0.2 on ant would pull it below C-GPT's 0.5; on hopper it is 0.8."""
    settings = [("standard", "standard")] + [("sensor_failure", f"sensor_{i}") for i in range(11)]
    for name, objective, domain, score in (
        ("bert-h", "c-bert", "hopper", 0.8),
        ("bert-a", "c-bert", "ant", 0.2),
        ("gpt", "c-gpt", "hopper", 0.5),
    ):
        scores = {(t, v, s): score + 0.01 * s for t, v in settings for s in (1, 2, 3)}
        write_run(tmp_path, name, "bc", domain, objective=objective, scores=scores)
    rows, _ = report.load_runs(str(tmp_path))
    name, (title, groups) = next(iter(report.figure_groups(rows).items()))
    md = report.figure_table(name, title, groups, rows, 200, 0)
    lines = {cells_of(line)[0]: cells_of(line)[1:] for line in md.splitlines() if line.startswith("| c-")}
    assert lines["c-bert"][1].startswith("0.820") and lines["c-gpt"][1].startswith(
        "0.520"
    )  # mean over hopper's cells, seeds 1-3
    assert lines["c-bert"][2] == lines["c-gpt"][2] == "hopper" and "of hopper" in md
    mixed = report.score_matrix(report.select(rows, objective="c-bert"))  # over its own two domains: 0.52, level with C-GPT
    assert report.estimate(mixed, "mean", 200, 0)[0] == pytest.approx(0.52)


def test_runs_outside_the_protocol_stay_out_by_their_records_and_a_bc_and_td3bc_run_pool_by_seed(tmp_path):
    rng = np.random.default_rng(3)
    bc = sensor_scores(rng, seeds=(1, 2))
    td3 = {("standard", "standard", s): rng.uniform(0, 1) for s in (1, 2)}
    write_run(tmp_path, "bc", "bc", "hopper", scores=bc)
    write_run(tmp_path, "td3", "td3bc", "hopper", scores=td3)
    for name, args in (
        ("again", {"load_model": "runs/bc"}),
        ("mean", {"sensor_value": "mean"}),
        ("masked", {"past_actions": "mask"}),
    ):
        write_run(tmp_path, name, "bc", "hopper", scores=sensor_scores(rng, seeds=(1, 2)), extra={"args": args})
    rows, _ = report.load_runs(str(tmp_path))
    assert {r["run"].split("/")[-2] for r in rows} == {"bc", "td3"}  # whatever their names, the records say what they are
    matrix = report.score_matrix(report.select(rows, objective="c-bert"))
    columns = sorted({("hopper", "bc", t, v) for t, v, _ in bc} | {("hopper", "td3bc", "standard", "standard")})
    both = bc | {(t + "/td3", v, s): x for (t, v, s), x in td3.items()}
    direct = np.array([[both[(t if a == "bc" else t + "/td3", v, s)] for _, a, t, v in columns] for s in (1, 2)])
    np.testing.assert_array_equal(matrix, direct)  # a BC run and a TD3-BC run make one matrix, seed by seed
    assert len(report.load_runs(str(tmp_path), protocol=False)[0]) == 24 + 2 + 3 * 24  # report_checks.py reads them all


def test_a_truncated_score_file_is_named_and_skipped(tmp_path, capsys):
    write_run(tmp_path, "whole", "bc", "hopper", scores=sensor_scores(np.random.default_rng(0)))
    (tmp_path / "cut").mkdir()
    (tmp_path / "cut" / "scores.json").write_text('{"args": {"exp_name": "x"}, "scores": [{"task": "sta')
    rows, _ = report.load_runs(str(tmp_path))
    assert {r["run"].split("/")[-2] for r in rows} == {"whole"}
    assert f"skipped {tmp_path / 'cut' / 'scores.json'}: not a whole JSON file" in capsys.readouterr().err


@pytest.mark.slow
def test_report_script_writes_tables_and_figures(tmp_path):
    rng = np.random.default_rng(2)
    runs = tmp_path / "runs"
    refs = {"zero_action": {f"{t}/{v}": {"return": 0.0, "score": 0.05} for t, v, s in sensor_scores(rng) if s == 1}}
    for domain in ("hopper", "ant"):
        write_run(runs, f"a-{domain}", "bc", domain, scores=sensor_scores(rng), extra={"references": refs})
        write_run(runs, f"b-{domain}", "bc", domain, baseline="mlp", scores=sensor_scores(rng), extra={"references": refs})
        write_run(runs, f"m-{domain}", "bc", domain, objective="mtm", tokenization="modality", scores=sensor_scores(rng))
    write_run(runs, "c", "bc", "hopper", finetune="probe", scores=sensor_scores(rng))
    z = runs / "z"
    z.mkdir()
    est = {"mean": 0.1, "ci_low": 0.05, "ci_high": 0.2}
    results = {
        f"hopper/{t}/{f}": {"model": {"mse": est, "mse_mu_law": est, "accuracy": est}}
        for t in ("AP", "FP", "IP")
        for f in ("component", "modality")
    }
    json.dump({"objective": "c-bert", "results": results}, open(z / "zeroshot.json", "w"))
    out = tmp_path / "out"
    proc = run_script("report.py", "--runs", str(runs), "--out", str(out), "--reps", "200", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    md = (out / "tables.md").read_text()
    assert md.startswith("## Table 1")
    assert "| c-bert | modality | 0.100 [0.050, 0.200] | 0.100 [0.050, 0.200] | 0.100 [0.050, 0.200] |" in md
    assert "| c-bert | component | 0.100 [0.050, 0.200] |" in md  # both forms of the zero-shot errors
    # the reference policies' lines: their rows carry a seed per run of a domain, so they pool over domains too
    assert next(line for line in section(md, "Figure 2a") if line.startswith("| zero action")).startswith(
        "| zero action | 0.050"
    )
    for name in (
        "fig2a_objectives.png",
        "fig2b_zeroshot.png",
        "fig3a_finetuning.png",
        "fig3b_pretraining.png",
        "aggregate.png",
    ):
        assert (out / name).read_bytes()[:4] == b"\x89PNG", name
    proc = run_script("report.py", "--runs", str(tmp_path / "empty"), cwd=tmp_path)
    assert proc.returncode != 0 and "no scores.json" in proc.stderr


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
    assert "| c-gpt | modality | 0.300 [0.200, 0.400] | — | — |" in lines  # mean over the two domains
    assert "| c-gpt | component | 9.000 [8.900, 9.100] | — | — |" in lines  # the component form apart
    assert "| dataset mean | modality | 1.000 [0.900, 1.100] | — | — |" in lines
    assert not any(line.startswith("| mtm") for line in lines)  # a single-domain model is not in Figure 2b


def test_references_are_measured_in_every_run_and_missing_where_no_run_is(tmp_path):
    rng = np.random.default_rng(5)
    zero = []
    for name, baseline in (("bert", "none"), ("mlp", "mlp")):  # path order
        scores = sensor_scores(rng, seeds=(1, 2))
        refs = {
            ref: {f"{t}/{v}": {"return": 0.0, "score": float(rng.uniform(-0.2, 0.3))} for t, v, s in scores if s == 1}
            for ref in ("zero_action", "dataset_mean_action")
        }
        extra = {"references": refs, "dataset_mean_return": 700.0, "expert_return": 1000.0, "random_return": 100.0}
        write_run(tmp_path, name, "bc", "hopper", baseline=baseline, finetune="probe", scores=scores, extra=extra)
        zero.append([refs["zero_action"][f"sensor_failure/{v}"]["score"] for v in sorted(f"sensor_{i}" for i in range(11))])
    rows, _ = report.load_runs(str(tmp_path))
    md = report.references_table(rows, 300, 0)
    refs = {tuple(cells_of(line)[:2]): cells_of(line)[2:] for line in section(md, "References") if line.startswith("| ")}
    zero = np.array(zero)  # a run a row, the report's column order
    assert refs[("hopper", "Sensor failure")][0] == report.cell(report.estimate(zero, "mean", 300, 0))
    assert refs[("hopper", "Sensor failure")][2] == "—"  # the dataset's mean return is a standard-task reference
    assert refs[("hopper", "IL")][2] == "0.667 [0.667, 0.667]"  # (700 - 100) / (1000 - 100), in every run
    assert ("ant", "IL") not in refs  # no run there


def test_the_aggregate_compares_policies_on_the_settings_they_share():
    """C-BERT on hopper alone and MTM and the MLP on hopper and ant: the aggregate holds hopper's BC settings only (not ant's, nor the
    MLP's TD3-BC); no pre-training, run on hopper, stays in. Once C-BERT has ant too, ant counts, and no pre-training is left out."""

    def rows(method, domains, algorithms=("bc",), **kw):
        base = dict(objective=kw.get("objective"), finetune=kw.get("finetune"), multi_domain=kw.get("multi_domain"), run="r")
        settings = (("standard", "standard"), ("sensor_failure", "sensor_0"))
        return [
            base | dict(method=method, domain=d, algorithm=a, task=t, variant=v, seed=s, score=0.5)
            for d in domains
            for a in algorithms
            for t, v in settings
            for s in (1, 2, 3)
        ]

    bert = dict(objective="c-bert", finetune="full", multi_domain=True)
    base = rows("pretrained", ["hopper", "ant"], objective="mtm", finetune="full", multi_domain=True)
    base += rows("mlp", ["hopper", "ant"], ("bc", "td3bc")) + rows("scratch", ["hopper"])
    base += rows("pretrained", ["hopper", "ant"], finetune="probe", objective="c-bert", multi_domain=True)
    kept, shared, left_out = report.aggregate(base + rows("pretrained", ["hopper"], **bert))
    assert (
        sorted(kept) == ["component level (C-BERT full)", "modality level (MTM full)", "no pre-training", "raw MLP"]
        and left_out == []
    )
    assert all({(r["domain"], r["algorithm"]) for r in rs} == {("hopper", "bc")} and len(rs) == 6 for rs in kept.values())
    kept, shared, left_out = report.aggregate(base + rows("pretrained", ["hopper", "ant"], **bert))
    assert left_out == ["no pre-training"] and shared == ["hopper", "ant"]
    assert {r["algorithm"] for r in kept["raw MLP"]} == {"bc"} and report.aggregate([]) == ({}, [], [])


def test_the_aggregate_table_pools_each_task_over_the_shared_domains():
    """The aggregate's table: per policy and task, rliable's IQM and mean on the matrix of that task's settings over the domains every
    Table 1 policy has run (C-BERT on hopper and ant, MTM and the MLP on walker2d too: walker2d stays out); nothing with one shared domain."""
    rng = np.random.default_rng(3)
    settings = [("standard", "standard")] + [("sensor_failure", f"sensor_{i}") for i in range(11)]
    settings += [("dynamics_change", f"gravity_{i}") for i in range(4)]

    def rows(method, domains, seeds=(1, 2, 3), **kw):
        base = dict(objective=kw.get("objective"), finetune=kw.get("finetune"), multi_domain=kw.get("multi_domain"), run="r")
        return [
            base | dict(method=method, domain=d, algorithm="bc", task=t, variant=v, seed=s, score=float(rng.uniform(0, 1)))
            for d in domains
            for t, v in settings
            for s in seeds
        ]

    bert = rows("pretrained", ["hopper", "ant"], objective="c-bert", finetune="full", multi_domain=True)
    others = rows("pretrained", ["hopper", "ant", "walker2d"], objective="mtm", finetune="full", multi_domain=True)
    others += rows("mlp", ["hopper", "ant", "walker2d"], seeds=range(1, 21))
    assert (
        report.aggregate_table(others + [r for r in bert if r["domain"] == "hopper"], 200, 0) == ""
    )  # hopper alone is shared
    md = report.aggregate_table(others + bert, 200, 0)
    lines = {
        tuple(cells_of(line)[:2]): cells_of(line)[2:]
        for line in section(md, "Aggregate over domains")
        if line.startswith("| ")
    }
    mlp = [r for r in others if r["method"] == "mlp" and r["domain"] != "walker2d"]
    sf = report.score_matrix([r for r in mlp if r["task"] == "sensor_failure"])
    for metric, label in (("iqm", "IQM"), ("mean", "mean")):
        assert lines[("raw MLP", label)][1] == report.cell(report.estimate(sf, metric, 200, 0))
        assert lines[("component level (C-BERT full)", label)][3] == report.cell(
            report.estimate(report.score_matrix(bert), metric, 200, 0)
        )
    assert sf.shape == (20, 22)  # 20 seeds x 11 sensors x 2 domains


@pytest.mark.slow
def test_every_domain_fills_its_table1_cells(tmp_path):
    """Synthetic runs on all four domains: each domain's Table 1 cells hold its own runs, the MLP's TD3-BC its Off-RL cell."""
    rng = np.random.default_rng(5)
    runs, expected = tmp_path / "runs", {}
    for i, domain in enumerate(report.DOMAINS):
        for name, kw in (("bert", {}), ("mtm", dict(objective="mtm", tokenization="modality")), ("mlp", dict(baseline="mlp"))):
            scores = {k: v * 0.5 + 0.1 * i for k, v in sensor_scores(rng).items()}
            write_run(runs, f"{domain}-{name}", "bc", domain, scores=scores, **kw)
            expected[(domain, name)] = np.mean([v for (t, _, _), v in scores.items() if t == "sensor_failure"])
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
        cells = cells_of(next(x for x in section(md, "Table 1") if x.startswith(f"| {domain} | Sensor failure")))
        assert [float(c.split(" ")[0]) for c in cells[2:5]] == [
            round(expected[(domain, k)], 3) for k in ("mlp", "mtm", "bert")
        ], cells
        assert cells_of(next(x for x in section(md, "Table 1") if x.startswith(f"| {domain} | Off-RL")))[2].startswith("0.400")
    assert (tmp_path / "out" / "aggregate.png").read_bytes()[:4] == b"\x89PNG"
