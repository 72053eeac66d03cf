"""tests/forkserver.py: a script started by the fork server runs as `python script.py` would."""

import os
import signal
import subprocess

import pytest

from conftest import Started, run_python

PROBE = """import os, sys, threading
from jax._src import xla_bridge
import jax, torch
print("backends", sorted(xla_bridge._backends), "threads", threading.active_count(), "torch threads", torch.get_num_threads(), "log compiles", jax.config.jax_log_compiles)
print("path", sys.path[:2], "cwd", os.getcwd(), "argv", sys.argv[1:], "name", __name__, "X", os.environ.get("X"), "Y", os.environ.get("Y"))
if "exit" in sys.argv:
    sys.exit("probe: a clear error")
if "raise" in sys.argv:
    raise ValueError("boom")
if "sleep" in sys.argv:
    import time; time.sleep(60)
"""


@pytest.mark.slow
def test_a_forked_script_is_a_fresh_process(tmp_path, monkeypatch):
    (tmp_path / "probe.py").write_text(PROBE)
    (tmp_path / "cwd").mkdir()
    env = {k: v for k, v in os.environ.items() if k != "Y"} | {
        "X": "1",
        "PYTHONPATH": "/nowhere",
        "OMP_NUM_THREADS": "1",
        "JAX_LOG_COMPILES": "1",
    }
    ok = run_python([tmp_path / "probe.py", "a", "b"], cwd=tmp_path / "cwd", env=env)
    assert ok.returncode == 0, ok.stderr[-2000:]
    # no JAX backend and no thread made before the fork; the test's folder, environment, argv; the script's folder first on sys.path
    assert ok.stdout.splitlines() == [
        "backends [] threads 1 torch threads 1 log compiles True",
        f"path [{str(tmp_path)!r}, '/nowhere'] cwd {tmp_path / 'cwd'} argv ['a', 'b'] name __main__ X 1 Y None",
    ]
    monkeypatch.setenv("PASTA_TESTS_FORK", "0")  # the same in a fresh interpreter
    assert run_python([tmp_path / "probe.py", "a", "b"], cwd=tmp_path / "cwd", env=env).stdout == ok.stdout
    monkeypatch.delenv("PASTA_TESTS_FORK")
    bad = run_python([tmp_path / "probe.py", "exit"], cwd=tmp_path, env=env)
    assert bad.returncode == 1 and bad.stderr.endswith("probe: a clear error\n") and "Traceback" not in bad.stderr
    crash = run_python([tmp_path / "probe.py", "raise"], cwd=tmp_path, env=env)
    assert (
        crash.returncode == 1
        and crash.stderr.startswith("Traceback (most recent call last):\n")
        and crash.stderr.endswith("ValueError: boom\n")
    )
    assert "runpy" not in crash.stderr and "forkserver" not in crash.stderr  # the script's frames, as python prints them
    with pytest.raises(subprocess.TimeoutExpired):
        run_python([tmp_path / "probe.py", "sleep"], cwd=tmp_path, env=env, timeout=3)
    # the server still serves after a timeout
    assert run_python([tmp_path / "probe.py"], cwd=tmp_path, env=env).returncode == 0
    started = Started([tmp_path / "probe.py", "sleep"], cwd=tmp_path, env=env)  # started, not waited for: polled, then killed
    assert started.pid != os.getpid() and started.poll() is None
    started.send_signal(signal.SIGKILL)
    assert started.wait().returncode == -signal.SIGKILL and started.poll() == -signal.SIGKILL
    assert run_python([tmp_path / "probe.py", "exit"], cwd=tmp_path, env=env).returncode == 1  # and serves the next one
