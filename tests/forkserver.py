"""The scripts the tests start, started fast: a fork server.

A fresh interpreter spends 5-8 s of CPU importing torch, JAX, Brax, MuJoCo and wandb before a script's first line runs, and the suite
starts about a hundred scripts. This process imports those packages once (never the project's own modules), then reads one request
per line on stdin and forks a copy of itself for each. The copy is a new process: the request's working directory, environment, argv,
stdout and stderr; it runs the script as `python script.py` does (as __main__, the script's folder first on sys.path, then
PYTHONPATH), and exits with the status `python` would give (a `sys.exit("message")` prints the message and exits 1; an uncaught
exception prints its traceback and exits 1). After the fork this process answers {"pid": ...} on its stdout, and {"returncode": ...}
once the copy has ended (what the packages print as they load goes to its stderr). Nothing here initialises a JAX backend or starts
a thread, which is what makes the fork safe (tests/test_forkserver.py).

conftest.run_python is the other end; PASTA_TESTS_FORK=0 runs every script in a fresh interpreter instead.
"""

import atexit
import importlib
import json
import os
import runpy
import signal
import sys
import threading
import traceback

PRELOAD = (
    "numpy torch torch._dynamo torch.nn torch.optim tyro tqdm wandb jax jax.numpy flax.linen optax brax brax.envs "
    "brax.io.mjcf mujoco imageio matplotlib rliable.library rliable.metrics"
).split()
BASE_PATH = [
    p for p in sys.path[1:] if p not in os.environ.get("PYTHONPATH", "").split(os.pathsep)
]  # the interpreter's own entries
SERVER_ENV = dict(os.environ)  # the environment JAX read its JAX_* variables from


def run(request):
    """In the forked copy: become `python script.py ...` and never return."""
    os.chdir(request["cwd"])
    os.environ.clear()
    os.environ.update(request["env"])
    for fd, path, flags in (
        (0, os.devnull, os.O_RDONLY),
        (1, request["stdout"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC),
        (2, request["stderr"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC),
    ):
        os.dup2(os.open(path, flags, 0o644), fd)
    # Ctrl-C raises KeyboardInterrupt, as in a python started from a shell, even
    signal.signal(signal.SIGINT, signal.default_int_handler)
    # where the tests run with SIGINT ignored (nohup ... &), which the server inherited
    script = request["argv"][0]
    sys.argv = list(request["argv"])
    sys.path[:] = (
        [os.path.dirname(os.path.abspath(script))]
        + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
        + BASE_PATH
    )
    if (
        "OMP_NUM_THREADS" in os.environ
    ):  # a fresh interpreter's torch reads it when it loads; this one loaded before the variable was set
        import torch

        torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
    import jax  # the same for JAX's JAX_* variables (JAX_LOG_COMPILES=1 ...): read when it loaded, here applied when they differ

    for name, value in os.environ.items():
        if name.startswith("JAX_") and SERVER_ENV.get(name) != value and name.lower() in jax.config.values:
            jax.config.update(name.lower(), value)
    code = 0
    try:
        runpy.run_path(script, run_name="__main__")
    except SystemExit as e:
        if isinstance(e.code, int) or e.code is None:
            code = e.code or 0
        else:
            print(e.code, file=sys.stderr)
            code = 1
    except BaseException as e:
        tb = e.__traceback__  # from the script's frame on, as python prints it (not this file's and runpy's)
        while tb is not None and tb.tb_frame.f_code.co_filename != script:
            tb = tb.tb_next
        traceback.print_exception(type(e), e, tb or e.__traceback__)
        code = 1
    try:  # the interpreter's own shutdown: wait for the non-daemon threads, then the atexit functions
        threading._shutdown()
        atexit._run_exitfuncs()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


if __name__ == "__main__":
    replies = os.fdopen(os.dup(1), "w")  # the answers; what the packages print on stdout as they load goes to stderr
    os.dup2(2, 1)
    for name in PRELOAD:
        importlib.import_module(name)
    sys.stdout.flush()
    print(json.dumps({"ready": True}), file=replies, flush=True)
    for line in sys.stdin:
        request = json.loads(line)
        pid = os.fork()
        if pid == 0:
            replies.close()
            run(request)
        print(json.dumps({"pid": pid}), file=replies, flush=True)
        _, status = os.waitpid(pid, 0)
        print(json.dumps({"returncode": os.waitstatus_to_exitcode(status)}), file=replies, flush=True)
