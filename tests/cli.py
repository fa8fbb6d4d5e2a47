"""Run the real entry points (`btrl-train`, `btrl-probe`, the benchmarks) in fresh processes, for the tests.

`python` (and `train`, its `-m btrl.train`) forks each run from a per-worker fork server
(tests/train_zygote.py) that has imported torch and Hydra once: the run is still a new process executing the
module's or script's code as `__main__`, with its own environment, working directory and output, but skips ~7 s
of imports. An environment that differs in what the interpreter reads at start-up (PYTHON* variables,
OMP_NUM_THREADS), BTRL_TEST_SUBPROCESS=1, or a platform without fork takes a plain subprocess instead. Tests
that signal a run start it with subprocess.Popen themselves.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import os
import select
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def cli_env() -> dict:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), BTRL_NO_PROGRESS="1",
               OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    env.pop("HYDRA_FULL_ERROR", None)
    return env


def _startup_keys(env: dict) -> dict:
    """What the interpreter (and OpenMP) read once at start-up, so a forked child cannot change."""
    return {k: v for k, v in env.items() if k.startswith("PYTHON") or k == "OMP_NUM_THREADS"}


class _ForkServer:
    """One tests/train_zygote.py process, started on first use, serving one run at a time; stopped at exit."""

    def __init__(self) -> None:
        self.env = cli_env()
        self.lock = threading.Lock()
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).with_name("train_zygote.py"))],
                                     cwd=ROOT, env=self.env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True, bufsize=1)
        atexit.register(self.close)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self) -> None:
        if self.alive():
            self.proc.stdin.close()
            self.proc.wait(timeout=30)

    def _reply(self, key: str, timeout: float | None) -> int | None:
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        if not ready:
            return None
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError("the test fork server died")
        return json.loads(line)[key]

    def run(self, args: list[str], cwd: Path, env: dict, timeout: float) -> subprocess.CompletedProcess:
        with tempfile.TemporaryDirectory() as tmp:
            out, err = Path(tmp, "stdout"), Path(tmp, "stderr")
            try:
                self.proc.stdin.write(json.dumps({"args": args, "cwd": str(cwd), "env": env, "stdout": str(out),
                                                  "stderr": str(err)}) + "\n")
                self.proc.stdin.flush()
                pid = self._reply("pid", 120)  # the first request waits for the server's imports
                code = self._reply("returncode", timeout)
                if code is None:
                    os.kill(pid, signal.SIGKILL)
                    self._reply("returncode", 30)
                    raise subprocess.TimeoutExpired([sys.executable, *args], timeout, out.read_text(),
                                                    err.read_text())
            except subprocess.TimeoutExpired:
                raise
            except BaseException:  # a server left mid-request would answer the next one with this one's replies
                self.proc.kill()
                raise
            return subprocess.CompletedProcess([sys.executable, *args], code, out.read_text(), err.read_text())


_servers: list[_ForkServer] = []
_servers_lock = threading.Lock()


@contextlib.contextmanager
def _fork_server(env: dict) -> Iterator[_ForkServer | None]:
    """A free fork server for a run with `env` (one more is started when all are busy: tests may start runs
    from several threads), or None where a plain subprocess must run it."""
    if os.environ.get("BTRL_TEST_SUBPROCESS") == "1" or not hasattr(os, "fork") or \
            _startup_keys(env) != _startup_keys(cli_env()):
        yield None
        return
    with _servers_lock:
        _servers[:] = [s for s in _servers if s.alive()]
        server = next((s for s in _servers if s.lock.acquire(blocking=False)), None)
        if server is None:
            server = _ForkServer()
            server.lock.acquire()
            _servers.append(server)
    try:
        yield server
    finally:
        server.lock.release()


def python(*args: str | Path, cwd: Path = ROOT, timeout: float = 300,
           env: dict | None = None) -> subprocess.CompletedProcess:
    """`python <args>` (e.g. "-m", "btrl.probe", ...) in a fresh process with the output captured as text."""
    args = [str(a) for a in args]
    env = env or cli_env()
    with _fork_server(env) as server:
        if server is not None:
            return server.run(args, Path(cwd), env, timeout)
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)


def train(*overrides: str, cwd: Path = ROOT, timeout: float = 300, check: bool = True,
          env: dict | None = None) -> subprocess.CompletedProcess:
    """`python -m btrl.train <overrides>` in a fresh process; raises with the output when it fails and `check`."""
    proc = python("-m", "btrl.train", *overrides, cwd=cwd, timeout=timeout, env=env)
    if check and proc.returncode != 0:
        raise AssertionError(f"btrl-train failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}")
    return proc


def read_metrics(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
