"""`dsdtool` children forked from one server that imported the CLI once (the kill -9 suite's).

The protocol and the child are tests/docs/forkserver.py's: a client script (:func:`client`)
sends its argv, working directory, environment and stdin/stdout/stderr, the server forks a child
that runs the command on them and answers with its exit code. Here the server also registers the
in-memory ``memtest`` dataset and times the reference speed briefly, as the memtest CLI
(tests/_helpers/datasets.py run as a script) does, and each child writes its pid to the file
``$DSD_CHILD_PIDFILE`` names before it runs: a test kills that process (its client then exits
137). The child is the process a fresh ``dsdtool`` would be, minus about two seconds of imports,
so a clean run's time is the command's own work and a kill at a part of it lands in that work.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PIDFILE_ENV = "DSD_CHILD_PIDFILE"


def serve(sock_path: Path) -> None:
    """Import the CLI once (memtest registered), then fork one child per request (until killed)."""
    import array
    import json
    import signal
    import socket
    import struct

    from tests._helpers import datasets
    from tests._helpers.reference import shorten_reference_speed
    from tests.docs import forkserver as fs

    datasets.register()
    shorten_reference_speed()
    import torch  # noqa: F401 - what every command needs; imported once, here

    from dsdtool import cli  # noqa: F401

    signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # children are reaped by the kernel
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(str(sock_path))
    server.listen(16)
    while True:
        conn, _ = server.accept()
        try:
            fds = array.array("i")
            msg, ancdata, _, _ = conn.recvmsg(fs.HEADER.size, socket.CMSG_LEN(3 * fds.itemsize))
            for level, kind, data in ancdata:
                if level == socket.SOL_SOCKET and kind == socket.SCM_RIGHTS:
                    fds.frombytes(data[: len(data) - (len(data) % fds.itemsize)])
            (size,) = fs.HEADER.unpack(msg if len(msg) == fs.HEADER.size else msg + fs._recv_exact(conn, fs.HEADER.size - len(msg)))
            request = json.loads(fs._recv_exact(conn, size))
        except (ConnectionError, ValueError, struct.error):
            conn.close()
            continue
        if os.fork() == 0:
            server.close()
            pidfile = request["env"].get(PIDFILE_ENV)
            if pidfile:
                Path(pidfile).write_text(str(os.getpid()))
            fs._run_child(conn, {**request, "splits_dir": str(sock_path.parent)}, list(fds))
        for fd in fds:
            os.close(fd)
        conn.close()


@contextlib.contextmanager
def forked_cli(env: dict):
    """A running server; yields the path of its client script (``[client, ARGS...]`` is ``dsdtool ARGS``)."""
    from tests.docs import forkserver as fs

    folder = Path(tempfile.mkdtemp(prefix="dsd-k9-"))  # a short path: unix sockets take about 100 bytes
    sock = folder / "cli.sock"
    client = folder / "dsdtool"
    client.write_text(fs.client_source(sock, folder))
    client.chmod(0o755)
    proc = subprocess.Popen([sys.executable, __file__, str(sock)], env=env)
    try:
        deadline = time.monotonic() + 120
        while not sock.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert sock.exists(), f"the CLI server did not start (exit {proc.poll()})"
        yield client
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":  # python forked_cli.py SOCK
    sys.path[0] = str(Path(__file__).resolve().parents[2])  # the checkout, not this folder (datasets.py, ...)
    serve(Path(sys.argv[1]))
