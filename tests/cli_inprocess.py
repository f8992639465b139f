"""Run the real CLI's `main` in the test process, answering like `subprocess.run`.

A `python -m gefu_sim.cli` child spends ~6 s importing torch, torchvision and the simulator on a
2-core fp32 CPU before it does anything, which a dozen CLI tests paid each time. The command
line, the parser, the error rule and the outputs are the same in-process; what only a real
process shows (exit status, stderr from outside, an installed copy) is tested once, in
test_user_errors.py and test_packaging.py.
"""

from __future__ import annotations

import contextlib
import io
import subprocess

from gefu_sim.cli import main


def run_main(*args: str) -> subprocess.CompletedProcess:
    """`gefu-sim *args` → CompletedProcess(returncode, stdout, stderr) as text."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(args))
        except SystemExit as exc:  # argparse's own errors, --help, --version
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    return subprocess.CompletedProcess(["gefu-sim", *args], code, out.getvalue(), err.getvalue())
