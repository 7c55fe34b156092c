"""``voloc bench load``: how many descriptor queries a map server answers per second on this machine.

A server (``voloc serve``, uvicorn in its own process, as deployed) is started on loopback with a map of
10,000 segments with random unit descriptors (the search costs the same as with real ones), and ``clients``
closed-loop clients each send the next int8 descriptor request (268 bytes, ``voloc.wire``) as soon as the
previous answer arrived, for ``duration`` seconds, over keep-alive connections. Every answer is parsed; a
non-200 status, a malformed answer or a broken connection counts as an error.

The load generator is deliberately light: raw sockets with pre-encoded requests (a pool of 512 different
descriptors) and a minimal HTTP/1.1 response reader, in threads spread over ``client_procs`` processes, so that
the figure measures the server rather than a Python HTTP client. Latency is from just before the request is
sent to the last byte of the answer. The machine load (``os.getloadavg``) before and after is recorded, since
other work on the machine shares its cores with both sides.

Output JSON: ``requests``, ``errors``, ``rps``, ``p50_ms``, ``p99_ms`` (and p90, mean, max, the settings, the
machine load, the targets and whether they are met); ``--png`` draws the latency histogram.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from .atomic import write_json
from .argtypes import positive_float, positive_int
from .server import free_port  # noqa: F401  (re-exported for the benchmark's callers)

log = logging.getLogger("voloc.loadbench")

TARGETS = {"rps_min": 1000, "p99_ms_max": 20.0, "errors_max": 0}


def write_random_map(path: str | os.PathLike, n_segments: int = 10_000, *, dim: int = 256, seed: int = 0,
                     map_id: str = "random", points_per_segment: int = 8, compression_level: int = 3):
    """A valid ``.vlmap`` with ``n_segments`` segments 20 m apart along a random walk, random unit descriptors
    and a few random compressed points each (xyz + 3 features). Returns ``(report, descriptors, centers)``."""
    from .mapfile import Segment, write_map

    rng = np.random.default_rng(seed)
    desc = rng.normal(size=(n_segments, dim)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    heading = np.cumsum(rng.normal(0, 0.2, n_segments))
    steps = 20.0 * np.stack([np.cos(heading), np.sin(heading), np.zeros(n_segments)], axis=1)
    centers = np.cumsum(steps, axis=0)
    segments = [Segment(id=i, sequence="random", frame=i, center=tuple(c)) for i, c in enumerate(centers)]
    half = np.array([19.0, 19.0, 7.0])
    points = [np.hstack([rng.uniform(-half, half, (points_per_segment, 3)),
                         rng.uniform(-1, 1, (points_per_segment, 3))]) for _ in range(n_segments)]
    report = write_map(path, segments, points, desc, map_id=map_id, created="2000-01-01T00:00:00+00:00",
                       compression_level=compression_level)
    return report, desc, centers


def start_server(map_paths, *, port: int, workers: int = 1, extra_args=(), timeout: float = 120.0):
    """``voloc serve`` in a child process on 127.0.0.1:port, returned once ``/healthz`` answers."""
    cmd = [sys.executable, "-m", "voloc.cli", "serve", *map(str, map_paths), "--host", "127.0.0.1", "--port",
           str(port), "--workers", str(workers), *extra_args]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"voloc serve exited with {proc.returncode}: "
                               f"{proc.stderr.read().decode(errors='replace')[-2000:]}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1) as s:
                s.sendall(b"GET /healthz HTTP/1.1\r\nHost: bench\r\nConnection: close\r\n\r\n")
                if s.recv(64).startswith(b"HTTP/1.1 200"):
                    return proc
        except OSError:
            pass
        time.sleep(0.1)
    stop_server(proc)
    raise RuntimeError(f"voloc serve did not answer on port {port} within {timeout:.0f} s")


def process_cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of a process and its waited-for children (Linux ``/proc``), None elsewhere."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    ticks = os.sysconf("SC_CLK_TCK")
    return sum(int(v) for v in fields[11:15]) / ticks  # utime, stime, cutime, cstime


def _tree_cpu_seconds(pid: int) -> float | None:
    """CPU seconds of a process plus its live children (uvicorn workers)."""
    total = process_cpu_seconds(pid)
    if total is None:
        return None
    try:
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        children = []
    for child in children:
        total += process_cpu_seconds(int(child)) or 0.0
    return total


def stop_server(proc) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def request_pool(n: int, dim: int, *, map_id: str, top_k: int, seed: int = 1,
                 api_key: str | None = None) -> list[bytes]:
    """``n`` complete HTTP/1.1 requests (headers + int8 descriptor body) for random unit descriptors."""
    from . import wire

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        d = rng.normal(size=dim)
        body = wire.encode_descriptor_request(d / np.linalg.norm(d), top_k)
        head = (f"POST /v1/localize?map_id={map_id} HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                f"Content-Type: {wire.DESCRIPTOR_MEDIA_TYPE}\r\nContent-Length: {len(body)}\r\n"
                + (f"X-API-Key: {api_key}\r\n" if api_key else "") + "\r\n")
        out.append(head.encode() + body)
    return out


class _Connection:
    """A keep-alive HTTP/1.1 connection that sends prepared requests and reads one answer each."""

    def __init__(self, port: int):
        self.port = port
        self.sock = None
        self.buf = b""

    def connect(self):
        self.sock = socket.create_connection(("127.0.0.1", self.port), timeout=10)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.buf = b""

    def close(self):
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def exchange(self, request: bytes) -> tuple[int, bytes]:
        if self.sock is None:
            self.connect()
        self.sock.sendall(request)
        while b"\r\n\r\n" not in self.buf:
            self._recv()
        head, self.buf = self.buf.split(b"\r\n\r\n", 1)
        lines = head.split(b"\r\n")
        status = int(lines[0].split()[1])
        length = 0
        for line in lines[1:]:
            name, _, value = line.partition(b":")
            if name.strip().lower() == b"content-length":
                length = int(value)
        while len(self.buf) < length:
            self._recv()
        body, self.buf = self.buf[:length], self.buf[length:]
        return status, body

    def _recv(self):
        data = self.sock.recv(65536)
        if not data:
            raise ConnectionError("server closed the connection")
        self.buf += data


def _client_thread(port, requests, go_at, measure_at, stop_at, latencies, errors, error_kinds):
    """One closed-loop client: from ``go_at`` send, read, repeat; count the requests started in
    [measure_at, stop_at)."""
    conn = _Connection(port)
    i = 0
    while time.perf_counter() < go_at:
        time.sleep(0.001)
    while True:
        t0 = time.perf_counter()
        if t0 >= stop_at:
            break
        kind = None
        try:
            status, body = conn.exchange(requests[i % len(requests)])
            if status != 200 or "top_k" not in json.loads(body):
                kind = f"HTTP {status}"
        except (OSError, ValueError) as exc:
            kind = type(exc).__name__
            conn.close()
        t1 = time.perf_counter()
        i += 1
        if t0 < measure_at:
            continue
        if kind is None:
            latencies.append(t1 - t0)
        else:
            errors.append(t1 - t0)
            error_kinds[kind] = error_kinds.get(kind, 0) + 1
    conn.close()


def _client_process(port, requests, threads, go_at, measure_at, stop_at, seed, queue):
    lat, err, kinds = [], [], {}
    workers = []
    for t in range(threads):
        shift = (seed * 37 + t * 11) % len(requests)
        workers.append(threading.Thread(target=_client_thread, args=(
            port, requests[shift:] + requests[:shift], go_at, measure_at, stop_at, lat, err, kinds)))
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    queue.put((lat, len(err), kinds))


def run_load(map_path: str | os.PathLike, *, clients: int = 16, duration: float = 10.0, workers: int = 2,
             client_procs: int = 2, top_k: int = 5, warmup: float = 1.0, port: int | None = None,
             api_key: str | None = None, batch_window_ms: float | None = None) -> dict:
    """Serve ``map_path`` in a child process and drive it with ``clients`` closed-loop clients for
    ``duration`` seconds, after ``warmup`` seconds whose requests are not counted. The result dict (with the
    raw latencies under ``_latencies_ms`` for the plot)."""
    import fastapi
    import uvicorn

    from .mapfile import MapFile

    with MapFile.open(map_path) as m:
        map_id, n_segments, dim = m.map_id, len(m), m.descriptors.shape[1]
    port = port or free_port()
    extra, key_file = [], None
    if batch_window_ms is not None:
        extra += ["--batch-window-ms", str(batch_window_ms)]
    if api_key:
        import tempfile

        with tempfile.NamedTemporaryFile("w", suffix=".keys", delete=False) as f:
            f.write(api_key + "\n")
        key_file = f.name
        extra += ["--api-key-file", key_file]
    load_before = os.getloadavg()
    proc = start_server([map_path], port=port, workers=workers, extra_args=extra)
    try:
        pool = request_pool(512, dim, map_id=map_id, top_k=top_k, api_key=api_key)
        client_procs = max(1, min(client_procs, clients))
        per_proc = [clients // client_procs + (1 if i < clients % client_procs else 0) for i in range(client_procs)]
        ctx = mp.get_context("spawn")
        queue = ctx.Queue()
        # perf_counter is CLOCK_MONOTONIC on Linux, the same clock in every process: pass absolute times, with
        # a few seconds for the spawned children to import numpy and start their threads.
        go_at = time.perf_counter() + 3.0
        measure_at = go_at + warmup
        stop_at = measure_at + duration
        procs = [ctx.Process(target=_client_process, args=(port, pool, n, go_at, measure_at, stop_at, i, queue))
                 for i, n in enumerate(per_proc)]
        for p in procs:
            p.start()
        while time.perf_counter() < measure_at:
            time.sleep(0.002)
        cpu0 = _tree_cpu_seconds(proc.pid)
        while time.perf_counter() < stop_at:
            time.sleep(0.002)
        cpu1 = _tree_cpu_seconds(proc.pid)
        results = [queue.get(timeout=duration + warmup + 120) for _ in procs]
        for p in procs:
            p.join()
    finally:
        stop_server(proc)
        if key_file is not None:
            os.unlink(key_file)
    load_after = os.getloadavg()
    ms = np.concatenate([np.asarray(r[0], dtype=np.float64) for r in results]) * 1e3
    errors = sum(r[1] for r in results)
    kinds: dict[str, int] = {}
    for r in results:
        for k, v in r[2].items():
            kinds[k] = kinds.get(k, 0) + v
    n = len(ms) + errors

    def q(p):
        return round(float(np.percentile(ms, p)), 3) if len(ms) else None

    out = {
        "requests": int(n),
        "errors": int(errors),
        "rps": round(n / duration, 1),
        "p50_ms": q(50),
        "p99_ms": q(99),
        "p90_ms": q(90),
        "mean_ms": round(float(ms.mean()), 3) if len(ms) else None,
        "max_ms": round(float(ms.max()), 3) if len(ms) else None,
        "server_cpu_ms_per_request": (round((cpu1 - cpu0) * 1e3 / max(n, 1), 4)
                                      if cpu0 is not None and cpu1 is not None else None),
        "server_cpu_cores_used": (round((cpu1 - cpu0) / duration, 2) if cpu0 is not None and cpu1 is not None
                                  else None),
        "error_kinds": kinds,
        "duration_s": duration,
        "warmup_s": warmup,
        "clients": clients,
        "client_procs": client_procs,
        "server_workers": workers,
        "batch_window_ms": batch_window_ms if batch_window_ms is not None else 1.0,
        "segments": n_segments,
        "descriptor_dim": dim,
        "top_k": top_k,
        "request_body_bytes": len(pool[0].split(b"\r\n\r\n", 1)[1]),
        "machine": {"cpu_count": os.cpu_count(), "loadavg_before": [round(v, 2) for v in load_before],
                    "loadavg_after": [round(v, 2) for v in load_after]},
        "software": {"python": sys.version.split()[0], "fastapi": fastapi.__version__,
                     "uvicorn": uvicorn.__version__, "loop": _have("uvloop"), "http": _have("httptools")},
        "targets": TARGETS,
    }
    out["meets_targets"] = bool(len(ms) and out["rps"] >= TARGETS["rps_min"]
                                and out["p99_ms"] <= TARGETS["p99_ms_max"] and errors <= TARGETS["errors_max"])
    out["_latencies_ms"] = ms
    return out


def _have(module: str) -> str:
    import importlib.util

    return module if importlib.util.find_spec(module) else "default"


def plot_latencies(result: dict, png: str | os.PathLike) -> None:
    """Histogram of the request latencies (log count), with p50 and p99 marked."""
    from .errors import require

    require("matplotlib", "bench")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ms = result["_latencies_ms"]
    fig, ax = plt.subplots(figsize=(7, 4))
    hi = max(float(np.percentile(ms, 99.9)) * 1.2, result["p99_ms"] * 1.5) if len(ms) else 1.0
    ax.hist(np.clip(ms, 0, hi), bins=120, range=(0, hi), color="#4477aa")
    ax.set_yscale("log")
    for q, style in (("p50_ms", "--"), ("p99_ms", ":")):
        ax.axvline(result[q], color="k", linestyle=style, label=f"{q[:3]} {result[q]:.2f} ms")
    ax.axvline(TARGETS["p99_ms_max"], color="#cc3311", label=f"p99 target {TARGETS['p99_ms_max']:g} ms")
    ax.set_xlabel("latency per request (ms; longer ones in the last bin)")
    ax.set_ylabel("requests")
    ax.set_title(f"{result['clients']} clients, {result['segments']} segments: {result['rps']:.0f} req/s, "
                 f"{result['errors']} errors")
    ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def register(bench) -> None:
    """Add ``load`` to the ``voloc bench`` sub-parsers."""
    parser = bench.add_parser("load", help="map-server throughput and latency on loopback (descriptor queries)",
                              description=__doc__.split("\n\n")[1])
    parser.add_argument("--json", required=True, metavar="OUT", help="JSON file to write")
    parser.add_argument("--png", "--plot", dest="png", metavar="PNG", help="latency histogram")
    parser.add_argument("--map", metavar="MAP.vlmap", help="map to serve (default: a random 10,000-segment map)")
    parser.add_argument("--segments", type=positive_int, default=10_000,
                        help="segments of the random map (default 10000)")
    parser.add_argument("--clients", type=positive_int, default=16, help="concurrent clients (default 16)")
    parser.add_argument("--duration", type=positive_float, default=10.0, metavar="S",
                        help="measured seconds (default 10)")
    parser.add_argument("--workers", type=positive_int, default=2,
                        help="server worker processes (default 2: one per core of a 2-core machine)")
    parser.add_argument("--client-procs", type=positive_int, default=2, help="processes the clients are spread over")
    parser.add_argument("--top-k", type=positive_int, default=5)
    parser.add_argument("--batch-window-ms", type=float, default=None, metavar="MS",
                        help="the server's batching window (default: voloc serve's, 1 ms)")
    parser.set_defaults(func=_cli)


def _cli(args) -> int:
    import tempfile

    from .errors import require

    require("fastapi", "server")
    require("uvicorn", "server")
    with tempfile.TemporaryDirectory(prefix="voloc-load-") as tmp:
        map_path = args.map
        if map_path is None:
            map_path = Path(tmp) / "random.vlmap"
            write_random_map(map_path, args.segments, map_id="load")
        result = run_load(map_path, clients=args.clients, duration=args.duration, workers=args.workers,
                          client_procs=args.client_procs, top_k=args.top_k, batch_window_ms=args.batch_window_ms)
    if args.png:
        plot_latencies(result, args.png)
    result.pop("_latencies_ms")
    result["command"] = (f"voloc bench load --json OUT --clients {args.clients} --duration {args.duration:g} "
                         f"--workers {args.workers} --client-procs {args.client_procs}"
                         + (f" --batch-window-ms {args.batch_window_ms:g}" if args.batch_window_ms is not None else "")
                         + (f" --map {args.map}" if args.map else f" --segments {args.segments}"))
    write_json(args.json, result)
    print(f"{result['requests']} requests in {result['duration_s']:g} s: {result['rps']:.0f} req/s, "
          f"p50 {result['p50_ms']} ms, p99 {result['p99_ms']} ms, {result['errors']} errors "
          f"(load {result['machine']['loadavg_before'][0]} -> {result['machine']['loadavg_after'][0]}); "
          f"targets {'met' if result['meets_targets'] else 'NOT met'}")
    return 0
