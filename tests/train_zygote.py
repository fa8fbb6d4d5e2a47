"""A process that imports torch, torch._dynamo and Hydra once, then forks one fresh `python -m <module>` or
`python <script>` per request (the fork-server pattern). Each child is a new process running the real entry
point as `__main__` with its own environment, working directory, argv and output files; only the imports are
shared. Those cost a subprocess ~7 s on a CPU core (torch ~4 s, torch._dynamo ~3 s, the latter pulled in by the
first Optimizer), and the end-to-end tests start dozens of runs. `tests/cli.py` talks to it; the package never
imports it.

Protocol, one JSON object a line. Request on stdin: {"args" (what follows `python`: ["-m", module, ...] or
[script, ...]), "cwd", "env", "stdout", "stderr"}. Replies: {"pid": n} when the child starts, {"returncode": n}
when it has ended (-signal when a signal ended it).
"""

from __future__ import annotations

import json
import os
import sys

# Only modules that read no environment variable at import: dm_control (MUJOCO_GL) and btrl itself are imported
# by each child, as a plain `python -m btrl.train` would.
import hydra  # noqa: F401
import omegaconf  # noqa: F401
import torch  # noqa: F401
import torch._dynamo  # noqa: F401
import torch.utils.tensorboard  # noqa: F401


def _child(request: dict) -> int:
    """Runs in the forked child: become `python <args>` in `cwd` with `env`, return its exit code."""
    import atexit
    import runpy
    import threading

    os.chdir(request["cwd"])
    os.environ.clear()
    os.environ.update(request["env"])
    for fd, path in ((1, request["stdout"]), (2, request["stderr"])):
        out = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(out, fd)
        os.close(out)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.close(null)
    sys.stdin = open(0, closefd=False)  # noqa: SIM115 - the child's stdin for its whole life
    args = request["args"]
    code = 0
    try:
        if args[0] == "-m":
            sys.argv = args[1:]  # run_module puts the module's file in argv[0]
            sys.path[0] = os.getcwd()  # as `python -m` puts the working directory first
            runpy.run_module(args[1], run_name="__main__", alter_sys=True)
        else:
            sys.argv = list(args)
            sys.path[0] = os.path.dirname(os.path.abspath(args[0]))  # as `python <script>` puts its folder
            runpy.run_path(args[0], run_name="__main__")
    except SystemExit as stop:
        code = stop.code if isinstance(stop.code, int) else (0 if stop.code is None else 1)
        if not isinstance(stop.code, (int, type(None))):
            print(stop.code, file=sys.stderr)
    except BaseException:  # what the interpreter does with an uncaught exception
        import traceback

        traceback.print_exc()
        code = 1
    # What the interpreter does on its way out, in its order: threading's exit hooks (concurrent.futures' and
    # loky's executors shut down there), the non-daemon threads joined, then the atexit functions, then flush.
    threading._shutdown()
    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    return code


def main() -> None:
    replies = sys.stdout
    for line in sys.stdin:
        request = json.loads(line)
        pid = os.fork()
        if pid == 0:
            code = 1
            try:
                code = _child(request)
            except BaseException:  # before its output files were open: on the server's stderr
                import traceback

                traceback.print_exc()
                sys.stderr.flush()
            finally:
                os._exit(code)
        replies.write(json.dumps({"pid": pid}) + "\n")
        replies.flush()
        _, status = os.waitpid(pid, 0)
        replies.write(json.dumps({"returncode": os.waitstatus_to_exitcode(status)}) + "\n")
        replies.flush()


if __name__ == "__main__":
    main()
