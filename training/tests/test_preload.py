"""`anyd_train.preload.run_module`: a step forked from the preloaded forkserver behaves as
`python -m` would — argv, working directory, environment, output, exit status. (That its weights
are the same bits as a fresh process's is test_ssl's check against the command run by hand.)"""

from __future__ import annotations

import doctest
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "training"))

from anyd_train import preload  # noqa: E402
from anyd_train.preload import run_module  # noqa: E402

PROBE = """
import json, os, sys
print(json.dumps({"argv": sys.argv, "cwd": os.getcwd(), "path0": sys.path[0], "env": os.environ.get("ANYD_PROBE"),
                  "name": __name__, "torch": "torch" in sys.modules}), flush=True)
print("to stderr", file=sys.stderr, flush=True)
what = sys.argv[1]
if what == "exit3":
    sys.exit(3)
if what == "message":
    sys.exit("a message for stderr")
if what == "raise":
    raise ValueError("the probe failed")
if what == "kill":
    os.kill(os.getpid(), 9)
"""


def _probe(tmp_path: Path, what: str):
    (tmp_path / "probe_mod.py").write_text(textwrap.dedent(PROBE))
    log = tmp_path / f"{what}.log"
    log.write_text("$ the command line\n")
    env = dict(os.environ, ANYD_PROBE=what)
    code = run_module("probe_mod", [what, "--flag"], cwd=tmp_path, env=env, log_file=log)
    return code, log.read_text()


def _python_m(tmp_path: Path, what: str):
    env = dict(os.environ, ANYD_PROBE=what)
    proc = subprocess.run([sys.executable, "-m", "probe_mod", what, "--flag"], cwd=tmp_path, env=env,
                          capture_output=True, text=True)
    return proc.returncode, proc.stdout + proc.stderr


def test_a_forked_step_sees_what_python_m_would_and_exits_with_its_status(tmp_path):
    import json

    for what, status in (("ok", 0), ("exit3", 3), ("message", 1), ("raise", 1), ("kill", -signal.SIGKILL)):
        code, log = _probe(tmp_path, what)
        want_code, want_out = _python_m(tmp_path, what)
        assert code == status == want_code, (what, code, want_code, log)
        assert log.startswith("$ the command line\n"), log  # appended, not truncated
        seen = json.loads(log.splitlines()[1])
        want = json.loads(want_out.splitlines()[0])
        assert seen["torch"], "the forkserver did not preload torch"
        del seen["torch"], want["torch"]
        assert seen == want, (seen, want)
        assert seen["argv"] == [str(tmp_path / "probe_mod.py"), what, "--flag"]
        assert seen["env"] == what and seen["name"] == "__main__"
        assert "to stderr" in log
        if what == "message":
            assert "a message for stderr" in log
        if what == "raise":
            assert "Traceback" in log and "ValueError: the probe failed" in log


def test_doc_example():
    result = doctest.testmod(preload)
    assert result.attempted > 0 and result.failed == 0
