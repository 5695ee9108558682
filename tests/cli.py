"""The commands run in the test process, for tests where no process boundary is under test.

A CLI subprocess costs its interpreter and imports (one to several seconds each: pyarrow, OpenCV, torch,
MuJoCo); in-process, ``main(argv)`` runs with stdout and stderr captured and the warnings a fresh
interpreter would print written to that stderr, and its result looks like the subprocess one
(``returncode``, ``stdout``, ``stderr``). Tests of what only a process shows (exit under a signal,
environment read at start-up, a fault that ends the process, the console-script entry points) keep
``subprocess``.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import os
import subprocess
import sys
import warnings

MAINS = {"vtdata": "vtdata.cli", "vtmae": "vtmae.cli", "vtpolicy": "vtpolicy.cli"}


def run(prog: str, *args, env: dict | None = None, check: bool = False) -> subprocess.CompletedProcess:
    """``PROG ARGS...`` in this process: a CompletedProcess with the exit status and the text it wrote.
    ``env`` entries are set for the call and restored afterwards; ``check`` raises on a non-zero status."""
    argv = [str(a) for a in args]
    main = importlib.import_module(MAINS[prog]).main
    out, err = io.StringIO(), io.StringIO()
    saved = {k: os.environ.get(k) for k in env or {}}
    os.environ.update(env or {})
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), warnings.catch_warnings():
            warnings.resetwarnings()  # what an interpreter started without -W shows (not pytest's recording)
            for category in (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning):
                warnings.simplefilter("ignore", category)
            warnings.showwarning = _show
            try:
                code = main(argv)
            except SystemExit as exc:  # argparse's errors and --help
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
                if not isinstance(exc.code, (int, type(None))):
                    print(exc.code, file=sys.stderr)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    result = subprocess.CompletedProcess([prog, *argv], int(code or 0), out.getvalue(), err.getvalue())
    if check and result.returncode != 0:
        raise AssertionError(f"{prog} {' '.join(argv)} exited {result.returncode}:\n{result.stderr[-3000:]}")
    return result


def _show(message, category, filename, lineno, file=None, line=None) -> None:
    sys.stderr.write(warnings.formatwarning(message, category, filename, lineno, line))
