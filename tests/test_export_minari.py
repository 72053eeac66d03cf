"""export_minari.py: the shipped hopper data round-trips through Minari episode for episode; bad input is one line."""

import json
import os

import numpy as np
import pytest

from conftest import ROOT, run_script, write_synthetic_dataset


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("minari") / "datasets"
    proc = run_script(
        "export_minari.py",
        "--data-dir",
        os.path.join(ROOT, "data", "demo"),
        "--domains",
        "hopper",
        "--root",
        str(root),
        cwd=tmp_path_factory.mktemp("cwd"),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return root


@pytest.mark.slow
def test_shipped_hopper_round_trips_through_minari(exported, monkeypatch):
    import minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(exported))
    ds = minari.load_dataset("pasta/hopper/demo-v0")
    with np.load(os.path.join(ROOT, "data", "demo", "hopper.npz")) as f:
        d = {k: f[k] for k in f.files}
    meta = json.loads(str(d["metadata"]))
    starts = np.flatnonzero(d["episode_starts"])
    stops = np.append(starts[1:], len(d["rewards"]))
    assert (
        ds.total_episodes == len(starts) == meta["num_episodes"]
        and ds.total_steps == len(d["rewards"]) == meta["num_transitions"]
    )
    for i, episode in enumerate(ds.iterate_episodes()):
        s, e = starts[i], stops[i]
        np.testing.assert_array_equal(
            episode.observations, np.concatenate([d["observations"][s:e], d["final_observations"][i : i + 1]])
        )
        np.testing.assert_array_equal(episode.actions, d["actions"][s:e])
        np.testing.assert_array_equal(episode.rewards, d["rewards"][s:e])
        np.testing.assert_array_equal(episode.terminations, d["terminals"][s:e])
        np.testing.assert_array_equal(episode.truncations, d["timeouts"][s:e])
        assert (
            episode.terminations[-1] != episode.truncations[-1]
            and not (episode.terminations[:-1] | episode.truncations[:-1]).any()
        )
    # Minari's reference scores are the dataset's; all of our metadata travels with it
    assert ds.storage.metadata["ref_min_score"] == pytest.approx(meta["random_return"])
    assert ds.storage.metadata["ref_max_score"] == pytest.approx(meta["expert_return"])
    assert minari.get_normalized_score(ds, np.array([meta["expert_return"]]))[0] == pytest.approx(1.0)
    ours = json.loads(ds.storage.metadata["pasta"])
    assert {k: ours[k] for k in meta} == meta
    assert not [p for p in os.listdir(exported.parent) if p.startswith(".minari-export-")]  # no scratch left behind


@pytest.mark.slow
def test_existing_dataset_is_refused_then_replaced(exported, tmp_path):
    data = ["--data-dir", os.path.join(ROOT, "data", "demo"), "--domains", "hopper", "--root", str(exported)]
    proc = run_script("export_minari.py", *data, cwd=tmp_path)
    assert proc.returncode != 0 and "exists" in proc.stderr and "--overwrite" in proc.stderr and "Traceback" not in proc.stderr
    before = os.path.getmtime(exported / "pasta" / "hopper" / "demo-v0" / "data" / "main_data.hdf5")
    proc = run_script("export_minari.py", *data, "--overwrite", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert os.path.getmtime(exported / "pasta" / "hopper" / "demo-v0" / "data" / "main_data.hdf5") > before


@pytest.mark.slow
@pytest.mark.parametrize(
    "case, message",
    [
        ("unknown", "unknown domain"),
        ("shape", "do not match hopper"),
        ("episodes", "episode starts and ends do not pair up"),
        ("root", "pass --root"),
    ],
)
def test_bad_input_is_one_clear_line(case, message, tmp_path):
    write_synthetic_dataset(str(tmp_path), "hopper")
    path = tmp_path / "hopper.npz"
    d = dict(np.load(path))
    if case == "shape":
        d["observations"] = d["observations"][:, :10]
    if case == "episodes":
        d["timeouts"][59] = False
    np.savez(path, **d)
    argv = ["--data-dir", str(tmp_path), "--domains", "humanoid" if case == "unknown" else "hopper"] + (
        [] if case == "root" else ["--root", str(tmp_path / "out")]
    )
    proc = run_script("export_minari.py", *argv, cwd=tmp_path, env={"MINARI_DATASETS_PATH": ""})
    assert proc.returncode != 0 and message in proc.stderr, proc.stderr[-2000:]
    assert (
        "Traceback" not in proc.stderr and len([line for line in proc.stderr.splitlines() if line.startswith("error:")]) == 1
    )
    assert not (tmp_path / "out" / "pasta" / "hopper" / "demo-v0").exists()
