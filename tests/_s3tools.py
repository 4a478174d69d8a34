"""Local services for the object-storage tests: an S3-compatible server (moto's server mode) and a dask
scheduler with workers, all bound to 127.0.0.1, each started as a process of its own and always stopped
(terminate, a bounded wait, then kill)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: Test credentials: they must never show up in a store, a recording or a log line.
KEY, SECRET = "lidpm-test-key-id", "lidpm-test-secret-0f9e8d"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop(proc: subprocess.Popen, wait: float = 10.0) -> None:
    """Terminate ``proc``, wait at most ``wait`` seconds, then kill it."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(wait)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(wait)


def _wait_for(check, what: str, timeout: float, proc: subprocess.Popen | None = None) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"{what}: the process exited with {proc.returncode}")
        try:
            if check():
                return
        except Exception:  # noqa: BLE001  (not up yet)
            pass
        time.sleep(0.1)
    raise TimeoutError(f"{what}: not ready after {timeout:.0f} s")


def s3_env(endpoint: str | None = None) -> dict[str, str]:
    """Environment of a process that talks to the local S3 server (credentials; the endpoint when given)."""
    env = {"AWS_ACCESS_KEY_ID": KEY, "AWS_SECRET_ACCESS_KEY": SECRET, "AWS_DEFAULT_REGION": "us-east-1"}
    if endpoint is not None:
        env["AWS_ENDPOINT_URL"] = endpoint
    return env


@contextlib.contextmanager
def moto_server(tmp: Path):
    """An S3 server on 127.0.0.1 (moto's server mode); yields its endpoint URL."""
    with moto_process(tmp) as (endpoint, _):
        yield endpoint


@contextlib.contextmanager
def moto_process(tmp: Path):
    """:func:`moto_server` yielding (endpoint URL, the server's process), for tests that stop and resume it."""
    port = free_port()
    log = open(tmp / "moto.log", "wb")  # noqa: SIM115
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=log, stderr=subprocess.STDOUT, cwd=tmp)
    endpoint = f"http://127.0.0.1:{port}"
    try:
        import urllib.request

        _wait_for(lambda: urllib.request.urlopen(endpoint, timeout=1).status == 200, "moto server", 60, proc)
        yield endpoint, proc
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGCONT)  # a stopped server cannot terminate
        stop(proc)
        log.close()


@contextlib.contextmanager
def dask_cluster(tmp: Path, n_workers: int, env: dict[str, str]):
    """``dask scheduler`` + ``n_workers`` ``dask worker`` processes (one thread each, no nanny, each in its
    own empty working directory, so no worker can reach another's files); yields (scheduler address,
    worker processes)."""
    sched_file = tmp / "scheduler.json"
    base = {**os.environ, **env, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}
    procs: list[subprocess.Popen] = []
    logs = []
    try:
        sdir = tmp / "scheduler"
        sdir.mkdir(parents=True)
        logs.append(open(sdir / "log.txt", "wb"))  # noqa: SIM115
        sched = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                                  "--port", "0", "--no-dashboard", "--scheduler-file", str(sched_file)],
                                 cwd=sdir, env=base, stdout=logs[-1], stderr=subprocess.STDOUT)
        procs.append(sched)
        _wait_for(lambda: "address" in json.loads(sched_file.read_text()), "dask scheduler", 60, sched)
        address = json.loads(sched_file.read_text())["address"]
        workers = []
        for k in range(n_workers):
            wdir = tmp / f"worker{k}"
            wdir.mkdir()
            logs.append(open(wdir / "log.txt", "wb"))  # noqa: SIM115
            w = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                                  "--no-nanny", "--no-dashboard", "--host", "127.0.0.1", "--name", f"w{k}",
                                  "--local-directory", str(wdir)], cwd=wdir, env=base, stdout=logs[-1],
                                 stderr=subprocess.STDOUT)
            procs.append(w)
            workers.append(w)
        from distributed import Client

        with Client(address, timeout="30s") as client:
            client.wait_for_workers(n_workers, timeout=90)
        yield address, workers
    finally:
        for p in reversed(procs):
            stop(p)
        for f in logs:
            f.close()


@contextlib.contextmanager
def s3_proxy(upstream: str, strip: tuple[str, ...] = (), drop_every: int = 0):
    """An HTTP proxy on 127.0.0.1 in front of ``upstream``. ``strip``: request headers it drops (with
    ``if-match`` / ``if-none-match``: an S3 endpoint that ignores conditional writes, as some S3-compatible
    servers do). ``drop_every``: every n-th request loses its connection without an answer — one time before
    it reaches the server, the next time after the server applied it (a response lost on the way back).
    Yields (endpoint URL, counters {"requests", "dropped"})."""
    import http.client
    import threading
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
    from urllib.parse import urlsplit

    target = urlsplit(upstream)
    hop = {"connection", "keep-alive", "proxy-connection", "transfer-encoding", "te", "trailer", "upgrade"}
    dropped = {h.lower() for h in strip} | hop | {"expect"}
    counts = {"requests": 0, "dropped": 0}
    lock = threading.Lock()

    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def _forward(self) -> None:
            n = int(self.headers.get("Content-Length") or 0)
            body = self.rfile.read(n) if n else None
            with lock:
                counts["requests"] += 1
                drop = drop_every > 0 and counts["requests"] % drop_every == 0
                counts["dropped"] += drop
                after = drop and counts["dropped"] % 2 == 0
            if drop and not after:
                self.close_connection = True  # dropped on the way in: the server never sees it
                return
            headers = {k: v for k, v in self.headers.items() if k.lower() not in dropped}
            conn = http.client.HTTPConnection(target.hostname, target.port, timeout=60)
            try:
                conn.request(self.command, self.path, body=body, headers=headers)
                resp = conn.getresponse()
                data = resp.read()
            finally:
                conn.close()
            if after:
                self.close_connection = True  # applied, but the answer is lost
                return
            self.send_response(resp.status, resp.reason)
            for k, v in resp.getheaders():
                if k.lower() not in hop | {"content-length"}:
                    self.send_header(k, v)
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            if self.command != "HEAD":
                self.wfile.write(data)

        do_GET = do_PUT = do_POST = do_DELETE = do_HEAD = _forward

        def log_message(self, *args) -> None:  # quiet
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}", counts
    finally:
        server.shutdown()
        server.server_close()


_RACER = """
import sys, time
from lidpm_data.store.lock import StoreLocked, writer_lock
from lidpm_data.storage import Location
loc = Location(sys.argv[1], {"endpoint_url": sys.argv[2]})
loc.exists("warm-up")  # the S3 client is set up before the start
print("ready", flush=True)
time.sleep(max(0.0, float(sys.stdin.readline()) - time.time()))
began = time.time()
try:
    with writer_lock(loc, "racer") as lock:
        print("got", lock.kind, began, flush=True)
        time.sleep(3)
except StoreLocked as exc:
    print("refused", began, exc.problem, flush=True)
"""


def race_writers(endpoint: str, urls: list[str]) -> list[list[str]]:
    """Two writer processes per URL; once all are ready (imports done, S3 client set up) they all call
    ``writer_lock`` at the same moment. Per URL: the output lines of both after "ready"."""
    procs = [[subprocess.Popen([sys.executable, "-c", _RACER, url, endpoint], cwd=ROOT, stdin=subprocess.PIPE,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for _ in range(2)]
             for url in urls]
    flat = [p for pair in procs for p in pair]
    for p in flat:
        assert p.stdout.readline().strip() == "ready"
    start = time.time() + 0.5
    for p in flat:
        p.stdin.write(f"{start}\n")
        p.stdin.flush()
    return [[p.communicate(timeout=120)[0].strip() for p in pair] for pair in procs]
