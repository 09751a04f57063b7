"""``flowverify serve`` against the Python API on the same images, in the same run: latency
p50/p95/p99 and throughput at 1, 4 and 16 concurrent clients over loopback, and the server's
resident memory after 10 and after 1,000 requests.

    python benchmarks/bench_serve.py --bench demo/bench/synthetic-small [--objects 10]
        [--images 6] [--requests 12] [--top-k 3] [--viewpoints 3] [--threads 2]
        [--memory-requests 1000]

The benchmark folder comes from ``flowverify bench generate --family synthetic --preset small``
(or ``flowverify demo``). The Python API is ``Detector.detect`` then ``Verifier.verify`` on the
RGB array; the service is ``flowverify.client.Client.detect`` on the same array (PNG encoding,
HTTP, decoding and JSON included), against one ``flowverify serve`` worker with the same
settings. At one client the two alternate image by image (both see the same load); the overhead
is (service p50 - API p50) / API p50, and, less sensitive to a busy machine, the client's wall
time minus the server's detect and verify time. The memory phase runs
a second server with SIFTVerify and sends ``/v1/verify`` with one box (cheap, so that 1,000
requests take a minute, through the same decode, queue, inference thread and response path).
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import torch

from flowverify.client import Client, ServiceError
from flowverify.detect.api import Detector
from flowverify.formats import load_templates
from flowverify.formats.atomic import read_json
from flowverify.io import read_image
from flowverify.verify.objects import load_objects
from flowverify.verify.verifier import Verifier


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve(objects: Path, matcher: str, threads: int, log: Path) -> tuple[subprocess.Popen, str]:
    port = _free_port()
    cmd = [sys.executable, "-m", "flowverify", "serve", "--objects", str(objects)]
    cmd += ["--port", str(port), "--matcher", matcher, "--threads", str(threads)]
    cmd += ["--log-level", "warning"]  # no access log line per request
    proc = subprocess.Popen(cmd, stdout=open(log, "w"), stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"server exited: {log.read_text()[-2000:]}")
        try:
            if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                return proc, url
        except httpx.TransportError:
            pass
        time.sleep(0.5)
    proc.kill()
    raise SystemExit("server not ready")


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _row(name: str, clients: int, latencies: list[float], wall: float, errors: int) -> dict:
    ms = np.array(latencies) * 1e3
    return {
        "path": name,
        "clients": clients,
        "requests": len(latencies) + errors,
        "p50_ms": float(np.percentile(ms, 50)),
        "p95_ms": float(np.percentile(ms, 95)),
        "p99_ms": float(np.percentile(ms, 99)),
        "throughput_per_s": len(latencies) / wall,
        "errors": errors,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", required=True, help="a generated benchmark folder")
    parser.add_argument("--split", default="test")
    parser.add_argument("--objects", type=int, default=10)
    parser.add_argument("--images", type=int, default=6)
    parser.add_argument("--requests", type=int, default=12, help="per concurrency level (x2 at 16)")
    parser.add_argument("--top-k", type=int, default=3, help="detections verified per image")
    parser.add_argument("--viewpoints", type=int, default=3)
    parser.add_argument("--matcher", default="flowmatchnet")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--memory-requests", type=int, default=1000)
    parser.add_argument("--json", help="write the table here too")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    bench = Path(args.bench)
    tmp = Path(tempfile.mkdtemp(prefix="bench_serve_"))
    entries = read_json(bench / f"objects_{args.split}.json")[: args.objects]
    for e in entries:  # absolute paths: the list is written elsewhere
        e["image_files"] = [str((bench / f).resolve()) for f in e["image_files"]]
        e["mask_files"] = [str((bench / f).resolve()) for f in e["mask_files"]]
    objects_file = tmp / "objects.json"
    objects_file.write_text(json.dumps(entries))
    files = read_json(bench / args.split / "gt.json")["images"][: args.images]
    images = [read_image(bench / f["file_name"]) for f in files]
    ask = {"top_k": args.top_k, "viewpoints": args.viewpoints}

    # the Python API, one client (it has no queue to share)
    objects = load_objects(load_templates(objects_file), tmp)
    detector = Detector.from_pretrained(top_k=100)
    detector.enroll(objects)
    subsets = Verifier(
        load_objects(load_templates(objects_file), tmp, args.viewpoints), args.matcher
    )
    subsets.prepare(objects)

    def api(rgb):
        dets = detector.detect(rgb)
        return subsets.verify(rgb, dets.select(np.arange(min(args.top_k, len(dets)))))

    api(images[0])  # warm-up
    proc, url = _serve(objects_file, args.matcher, args.threads, tmp / "serve.log")
    rows, overhead_ms = [], []
    try:
        with Client(url) as c:
            c.detect(images[0], **ask)  # warm-up (encodes the viewpoint subset once)
            # one client: the API and the service on the same image in turn, so that both
            # see the same load on the machine
            api_lat, served, t_api, t_served = [], [], 0.0, 0.0
            for k in range(args.requests):
                t = time.perf_counter()
                api(images[k % len(images)])
                api_lat.append(time.perf_counter() - t)
                t = time.perf_counter()
                timings = c.detect_result(images[k % len(images)], **ask).timings
                served.append(time.perf_counter() - t)
                t_api, t_served = t_api + api_lat[-1], t_served + served[-1]
                compute = timings["detect_ms"] + timings["verify_ms"]
                overhead_ms.append(served[-1] * 1e3 - compute)
        rows.append(_row("Python API", 1, api_lat, t_api, 0))
        rows.append(_row("service", 1, served, t_served, 0))
        for clients in (4, 16):
            n = args.requests * (2 if clients == 16 else 1)

            def call(k):
                with Client(url, timeout=600) as c:
                    t = time.perf_counter()
                    try:
                        c.detect(images[k % len(images)], **ask)
                    except ServiceError:
                        return None  # counted as an error (503 included)
                    return time.perf_counter() - t

            t0 = time.perf_counter()
            with ThreadPoolExecutor(clients) as pool:
                out = list(pool.map(call, range(n)))
            wall = time.perf_counter() - t0
            rows.append(
                _row("service", clients, [v for v in out if v is not None], wall, out.count(None))
            )
    finally:
        proc.terminate()
        proc.wait(30)

    # memory: a cheap request, 1,000 times
    proc, url = _serve(objects_file, "sift", args.threads, tmp / "serve_sift.log")
    memory = {}
    try:
        box = [{"bbox": [100.0, 100.0, 120.0, 120.0], "category_id": entries[0]["category_id"]}]
        box[0]["score"] = 0.5
        small = images[0][:400, :400].copy()

        def cheap(_):
            with Client(url) as c:
                c.verify(small, box, viewpoints=1)

        done = 0
        t0 = time.perf_counter()
        with ThreadPoolExecutor(4) as pool:
            for target in (10, args.memory_requests):
                list(pool.map(cheap, range(target - done)))
                done = target
                memory[target] = _rss_mb(proc.pid)
        memory["seconds"] = time.perf_counter() - t0
    finally:
        proc.terminate()
        proc.wait(30)

    api_p50 = rows[0]["p50_ms"]
    print(f"{args.matcher}, {len(entries)} objects, top {args.top_k}, {args.viewpoints} viewpoints, "
          f"{len(images)} images ({images[0].shape[1]} x {images[0].shape[0]}), torch threads {args.threads}")  # fmt: skip
    print("| path | clients | requests | p50 ms | p95 ms | p99 ms | images/s | errors |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['path']} | {r['clients']} | {r['requests']} | {r['p50_ms']:.0f} | "
            f"{r['p95_ms']:.0f} | {r['p99_ms']:.0f} | {r['throughput_per_s']:.2f} | {r['errors']} |"
        )
    overhead = (rows[1]["p50_ms"] - api_p50) / api_p50
    print(
        f"service overhead at 1 client: {overhead * 100:+.1f} % of the API's p50 ({api_p50:.0f} ms)"
    )
    wire = float(np.median(overhead_ms))
    print(
        f"time outside the models per request (client wall - server detect and verify): "
        f"median {wire:.0f} ms = {wire / api_p50 * 100:.1f} % of the API's p50"
    )
    print(
        f"server RSS after 10 requests {memory[10]:.0f} MB, after {args.memory_requests} "
        f"{memory[args.memory_requests]:.0f} MB ({memory['seconds']:.0f} s, /v1/verify, SIFTVerify)"
    )
    if args.json:
        out = {"rows": rows, "memory_mb": memory, "outside_models_ms": overhead_ms}
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
