"""The tests' fork server (tests/cli.py, tests/train_zygote.py) runs a script or module as a subprocess would:
same output, exit code, working directory, environment, argv and sys.path[0]; a timeout kills the run."""

from __future__ import annotations

import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import pytest

import cli

SCRIPT = """\
import json, os, sys
print(json.dumps({"cwd": os.getcwd(), "argv": sys.argv[1:], "path0": sys.path[0], "name": __name__,
                  "var": os.environ.get("FORK_TEST_VAR"), "has_torch": "torch" in sys.modules}))
print("to stderr", file=sys.stderr)
sys.exit(int(sys.argv[1]))
"""


def _both(*args, cwd, env):
    forked = cli.python(*args, cwd=cwd, env=env)
    plain = subprocess.run([sys.executable, *map(str, args)], cwd=cwd, env=env, capture_output=True, text=True,
                           timeout=60)
    return forked, plain


def test_a_forked_script_sees_what_a_subprocess_sees(tmp_path):
    script = tmp_path / "probe_me.py"
    script.write_text(SCRIPT)
    env = dict(cli.cli_env(), FORK_TEST_VAR="x y")
    with cli._fork_server(env) as server:
        assert server is not None  # this machine forks: the comparison below is fork vs subprocess
    forked, plain = _both(script, "3", "--flag", cwd=tmp_path, env=env)
    assert forked.returncode == plain.returncode == 3
    assert forked.stderr == plain.stderr == "to stderr\n"
    out, ref = (json.loads(p.stdout) for p in (forked, plain))
    assert out.pop("has_torch") and not ref.pop("has_torch")  # the only difference: imports already done
    assert out == ref == {"cwd": str(tmp_path), "argv": ["3", "--flag"], "path0": str(tmp_path),
                          "name": "__main__", "var": "x y"}


def test_a_forked_module_runs_as_main_with_python_m_argv(tmp_path):
    (tmp_path / "fork_mod.py").write_text(SCRIPT)
    forked, plain = _both("-m", "fork_mod", "0", cwd=tmp_path, env=cli.cli_env())
    assert forked.returncode == plain.returncode == 0
    assert forked.stdout.replace("true", "false") == plain.stdout  # has_torch differs, nothing else


def test_an_environment_the_interpreter_reads_at_start_takes_a_plain_subprocess():
    for change in ({"PYTHONHASHSEED": "7"}, {"OMP_NUM_THREADS": "4"}):
        with cli._fork_server(dict(cli.cli_env(), **change)) as server:
            assert server is None


def test_runs_from_two_threads_at_once_each_get_their_own_output(tmp_path):
    script = tmp_path / "echo.py"
    script.write_text("import sys, time\ntime.sleep(1)\nprint(sys.argv[1])\nsys.exit(int(sys.argv[1]))\n")
    with ThreadPoolExecutor(max_workers=3) as pool:
        procs = list(pool.map(lambda n: cli.python(script, str(n), cwd=tmp_path), range(3)))
    assert [(p.returncode, p.stdout) for p in procs] == [(n, f"{n}\n") for n in range(3)]


def test_a_run_past_its_timeout_is_killed_and_the_server_serves_the_next(tmp_path):
    script = tmp_path / "sleeper.py"
    script.write_text("import time\nprint('started', flush=True)\ntime.sleep(60)\n")
    with pytest.raises(subprocess.TimeoutExpired) as stopped:
        cli.python(script, cwd=tmp_path, timeout=2)
    assert "started" in stopped.value.output
    (tmp_path / "quick.py").write_text("print('next')\n")
    assert cli.python(tmp_path / "quick.py", cwd=tmp_path).stdout == "next\n"


def test_the_run_ends_as_an_interpreter_does_thread_hooks_then_threads_joined_then_atexit(tmp_path):
    """threading's exit hooks run (concurrent.futures and joblib's loky shut their executors down there) and the
    non-daemon threads are joined before the atexit functions, as at a real interpreter's exit."""
    script = tmp_path / "ending.py"
    script.write_text(
        "import atexit, threading, time\n"
        "atexit.register(lambda: print('atexit', flush=True))\n"
        "threading._register_atexit(lambda: print('threading hook', flush=True))\n"
        "threading.Thread(target=lambda: (time.sleep(0.5), print('thread done', flush=True))).start()\n")
    forked, plain = _both(script, cwd=tmp_path, env=cli.cli_env())
    assert forked.stdout == plain.stdout == "threading hook\nthread done\natexit\n"
