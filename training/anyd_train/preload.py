"""``python -m MODULE ARGS`` without the start-up: the module runs in a fork of a process that has
already imported PyTorch.

A fresh ``python -m anyd_train.finetune`` spends about 2.8 s importing torch and 2.6 s more at the
optimiser's first call, which imports ``torch._dynamo`` (``torch.optim`` does that lazily, even
when nothing is compiled). At ``--small`` size the fine-tune itself takes about 1 s, and the
semi-supervised loop runs some 35 such steps. So :func:`run_module` forks each one from a
multiprocessing forkserver that imported both once (a forkserver, not a fork of the caller: the
loop runs its steps from two threads, and forking a threaded process is unsafe).

The child is what ``python -m`` would have started: the same argv (``sys.argv[0]`` the module's
file), working directory (first on ``sys.path``), environment, and stdout and stderr on the log
file; its exit status is the module's (``sys.exit``'s code; 1 after an uncaught exception, whose
traceback goes to the log; minus the signal's number when a signal ends it). The weights it
trains are the same bits as a fresh process's (``tests/test_ssl.py`` checks the steps' outputs
against the command run by hand).

>>> import tempfile, pathlib, os
>>> log = pathlib.Path(tempfile.mkdtemp()) / "json.log"
>>> run_module("json.tool", ["--help"], cwd=os.getcwd(), env=dict(os.environ), log_file=log)
0
>>> "usage:" in log.read_text()
True
"""

from __future__ import annotations

import functools
import multiprocessing
import os
import runpy
import sys
import traceback
from pathlib import Path

PRELOAD = ("torch", "torch._dynamo")
"""What the forkserver imports before it forks a step: the start-up costs above."""


@functools.cache
def _forkserver():
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(list(PRELOAD))
    return ctx


def run_module(module: str, args: list[str], cwd: str | Path, env: dict[str, str], log_file: str | Path) -> int:
    """Run ``python -m module *args`` in ``cwd`` with ``env``, its output appended to ``log_file``;
    returns its exit status as :func:`subprocess.run`'s ``returncode`` would be."""
    proc = _forkserver().Process(target=_child, args=(module, list(args), str(cwd), dict(env), str(log_file)),
                                 name=f"python -m {module}")
    proc.start()
    proc.join()
    return proc.exitcode


def _child(module: str, args: list[str], cwd: str, env: dict[str, str], log_file: str) -> None:
    os.chdir(cwd)
    os.environ.clear()
    os.environ.update(env)
    fd = os.open(log_file, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    sys.path.insert(0, cwd)
    sys.argv = [module, *args]  # runpy puts the module's file in argv[0], as -m does
    code = 0
    try:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    except SystemExit as e:
        if e.code is None:
            code = 0
        elif isinstance(e.code, int):
            code = e.code
        else:  # sys.exit("message"): printed, status 1
            print(e.code, file=sys.stderr)
            code = 1
    except BaseException:  # noqa: BLE001 - reported as python itself would: the traceback, status 1
        traceback.print_exc()
        code = 1
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
    sys.exit(code)
