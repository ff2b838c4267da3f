"""A real Ray cluster on 127.0.0.1 for the Ray Tune sweep test: a head node started with
``ray start --head`` in its own process group, and stopped by ending that group.

The cluster has its own authentication token (Ray 2.60 enables token auth), passed to the
head node and to this process through RAY_AUTH_TOKEN: the default token file in ~/.ray is
shared by every Ray cluster of the user on this machine, and another one may rewrite it.

Everything stays on the loopback interface: Ray rewrites a 127.0.0.1 address to the machine's
outward-facing IP unless RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER is 0 (its single-machine mode, the one
Windows and macOS use; only a second node is refused there, and this cluster has one)."""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

START_TIMEOUT_S = 120  # a cold start of the head node takes about 10 s here; slow CI machines more


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(1)
        return s.connect_ex(("127.0.0.1", port)) == 0


@pytest.fixture(scope="module")
def ray_cluster():
    """The address (127.0.0.1:port) of a two-CPU Ray head node, for the tests of this module."""
    # (before ray is imported: it reads RAY_AUTH_MODE once, at import)
    ray_env = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32),
            "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
    saved = {k: os.environ.get(k) for k in ray_env}
    os.environ.update(ray_env)  # the driver (this process) authenticates with the cluster's token
    try:
        yield from _head_node()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _head_node():
    pytest.importorskip("ray.tune")
    ray_cli = shutil.which("ray", path=str(Path(sys.executable).parent)) or shutil.which("ray")
    if ray_cli is None:
        pytest.skip("the ray command is not installed")
    port = _free_port()
    # a short temp dir: Ray's unix sockets live there and their paths are limited to ~107 bytes
    temp = Path(f"/tmp/cds-ray-{os.getpid()}")
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "PYTHONPATH": os.pathsep.join(
        [str(Path(__file__).resolve().parents[2]), *filter(None, [os.environ.get("PYTHONPATH")])])}
    proc = subprocess.Popen(
        [ray_cli, "start", "--head", "--block", "--node-ip-address=127.0.0.1", f"--port={port}", "--num-cpus=2",
         "--include-dashboard=false", "--disable-usage-stats", f"--temp-dir={temp}"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.time() + START_TIMEOUT_S
        while not _listening(port):
            if proc.poll() is not None:
                pytest.fail(f"ray start exited with {proc.returncode}: {proc.stderr.read().decode()[-2000:]}")
            if time.time() > deadline:
                pytest.fail(f"the Ray head node did not listen on 127.0.0.1:{port} within {START_TIMEOUT_S} s")
            time.sleep(0.5)
        yield f"127.0.0.1:{port}"
    finally:
        try:
            os.killpg(proc.pid, signal.SIGTERM)  # the head node and every Ray process it started
            proc.wait(timeout=3)  # the Ray processes end on SIGTERM; `ray start --block` may not
        except ProcessLookupError:
            pass
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        shutil.rmtree(temp, ignore_errors=True)
