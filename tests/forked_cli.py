"""Many short ``socnav`` runs without paying for an interpreter and its imports each time.

A server process imports the CLI, every command's module and the libraries they load (numpy,
torch, zenoh, mcap, matplotlib) once, then forks one child per run. The child is a real process of its own: it changes to the
run's directory, takes the run's environment, has /dev/null on stdin and files on stdout and
stderr, and runs ``services.cli.main(args)`` as ``python -m services.cli`` would (``SystemExit``'s
code, an uncaught exception's traceback and exit status 1). Only its start differs: the modules are
already imported, and BLAS runs on one thread (``OPENBLAS_NUM_THREADS=1``: the server must be
single-threaded when it forks, which it checks, and OpenBLAS would otherwise start a pool).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from helpers import REPO

SERVER = r'''
import importlib, json, os, signal, sys, threading, time, traceback
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot, mcap.reader, numpy, torch, zenoh
import services.cli
for module, *_ in services.cli.COMMANDS.values():
    importlib.import_module(module)

def child(request):
    os.chdir(request["cwd"])
    os.environ.clear()
    os.environ.update(request["env"])
    for fd, path, flags in ((0, os.devnull, os.O_RDONLY), (1, request["stdout"], os.O_WRONLY),
                            (2, request["stderr"], os.O_WRONLY)):
        os.dup2(os.open(path, flags), fd)
    sys.argv = [sys.executable, *request["args"]]
    try:
        code = services.cli.main(request["args"])
    except SystemExit as exc:
        code = exc.code
    except BaseException:
        traceback.print_exc()
        code = 1
    if code is not None and not isinstance(code, int):
        print(code, file=sys.stderr)
        code = 1
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code or 0)

for line in sys.stdin:
    request = json.loads(line)
    if threading.active_count() != 1 or len(os.listdir("/proc/self/task")) != 1:
        print(json.dumps({"error": "the server is not single-threaded: it cannot fork safely"}), flush=True)
        continue
    sys.stdout.flush()
    pid = os.fork()
    if pid == 0:
        child(request)
    deadline = time.monotonic() + request["timeout"]
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            print(json.dumps({"returncode": os.waitstatus_to_exitcode(status)}), flush=True)
            break
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            print(json.dumps({"timeout": True}), flush=True)
            break
        time.sleep(0.002)
'''


class ForkedCli:
    """``run(*args)`` gives what ``helpers.socnav(*args)`` gives (a CompletedProcess, text), from a
    child of the server."""

    def __init__(self) -> None:
        self._dir = tempfile.TemporaryDirectory(prefix="socnav-forked-cli-")
        self._server = subprocess.Popen([sys.executable, "-c", SERVER], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, text=True, cwd=REPO,
                                        env=dict(os.environ, OPENBLAS_NUM_THREADS="1"))
        self._runs = 0

    def run(self, *args: str, timeout: float = 300, cwd: Path | str = REPO,
            env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
        self._runs += 1
        out, err = (Path(self._dir.name) / f"{self._runs}.{name}" for name in ("out", "err"))
        out.touch()
        err.touch()
        request = {"args": list(args), "cwd": str(cwd), "env": dict(os.environ, **(env or {})),
                   "stdout": str(out), "stderr": str(err), "timeout": timeout}
        self._server.stdin.write(json.dumps(request) + "\n")
        self._server.stdin.flush()
        reply = self._server.stdout.readline()
        if not reply:
            raise RuntimeError(f"the forked-CLI server exited ({self._server.poll()})")
        answer = json.loads(reply)
        if "error" in answer:
            raise RuntimeError(answer["error"])
        if answer.get("timeout"):
            raise subprocess.TimeoutExpired(["socnav", *args], timeout)
        return subprocess.CompletedProcess(["socnav", *args], answer["returncode"],
                                           out.read_text(errors="replace"), err.read_text(errors="replace"))

    def close(self) -> None:
        self._server.stdin.close()
        try:
            self._server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._server.kill()
            self._server.wait()
        self._dir.cleanup()
