"""The Ray engine on a real cluster: a head and a second node started with ``ray start`` on
this machine (two raylets; addressed as 127.0.0.1, which Ray maps to the machine's own address
for a multi-node cluster; token-protected), ``verify --ray-address`` pointed at it; and a driver
killed mid-run whose rerun resumes from the shards it wrote.

The cluster is started by the fixture as two ``ray start --block`` process groups (its own
temporary folder and free ports) and stopped by killing those groups, never by ``ray stop``,
which would stop every Ray on the machine.
"""

import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")
pytest.importorskip("skimage")
pytest.importorskip("torch")

from flowverify.cli import main  # noqa: E402

from worlds import verify_scenes, verify_world  # noqa: E402

pytestmark = pytest.mark.slow  # a two-node Ray cluster

RAY = str(Path(sys.executable).with_name("ray"))
# Ray will not run a multi-node cluster on loopback: it replaces 127.0.0.1 with this machine's
# own address (traffic stays on the machine), so the test cluster requires a token of its own,
# given to its nodes and drivers (not ~/.ray/auth_token, which any earlier Ray may have left).
CLUSTER_ENV = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32)}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _node_args(temp: str, worker_ports: int) -> list:
    """One CPU, a small object store, every port chosen free (two raylets on one machine must
    not share one)."""
    args = ["--block", "--num-cpus", "1", "--object-store-memory", str(80 * 2**20)]
    args += ["--temp-dir", temp, "--disable-usage-stats"]
    args += ["--min-worker-port", str(worker_ports), "--max-worker-port", str(worker_ports + 40)]
    for flag in (
        "--node-manager-port",
        "--object-manager-port",
        "--dashboard-agent-listen-port",
        "--dashboard-agent-grpc-port",
        "--metrics-export-port",
        "--runtime-env-agent-port",
    ):
        args += [flag, str(_free_port())]
    return args


def _start(args: list, log: Path) -> subprocess.Popen:
    with open(log, "w") as fh:
        return subprocess.Popen(
            [RAY, "start", *args],
            stdout=fh,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env={**os.environ, **CLUSTER_ENV},
        )


def _stop(proc: subprocess.Popen) -> None:
    """End a ``ray start --block`` and every process of its group (raylet, workers)."""
    for sig, wait in ((signal.SIGTERM, 5), (signal.SIGKILL, 10)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(wait)
            os.killpg(proc.pid, 0)  # anything left in the group?
        except ProcessLookupError:
            return
        except subprocess.TimeoutExpired:
            continue


def _alive_nodes(address: str) -> int:
    """The cluster's live nodes, asked by a driver in a subprocess (drivers run with
    ``CLUSTER_ENV``, which Ray reads when it is imported)."""
    code = "import ray, sys; ray.init(address=sys.argv[1], logging_level='ERROR'); "
    code += "print(sum(n['Alive'] for n in ray.nodes()))"
    out = subprocess.run(
        [sys.executable, "-c", code, address],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, **CLUSTER_ENV},
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return int(out.stdout.split()[-1])


def _flowverify(args: list, **kwargs) -> subprocess.CompletedProcess:
    """``flowverify ARGS`` as a driver process of the test cluster."""
    return subprocess.run(
        [sys.executable, "-m", "flowverify", *args],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, **CLUSTER_ENV},
        **kwargs,
    )


@pytest.fixture(scope="module")
def cluster():
    """``HOST:PORT`` of a two-node cluster on 127.0.0.1, stopped after the module."""
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: unix socket paths
    port = _free_port()
    address = f"127.0.0.1:{port}"
    head = _start(
        ["--head", "--port", str(port), "--include-dashboard=false", *_node_args(temp, 21000)],
        Path(temp) / "head.log",
    )
    procs = [head]
    try:
        deadline = time.monotonic() + 60
        while True:  # the head's GCS answers
            assert head.poll() is None, (Path(temp) / "head.log").read_text()
            try:
                socket.create_connection(("127.0.0.1", port), 0.5).close()
                break
            except OSError:
                assert time.monotonic() < deadline, "the head did not start"
                time.sleep(0.3)
        procs.append(
            _start(
                ["--address", address, *_node_args(temp, 21100)],
                Path(temp) / "node.log",
            )
        )
        while _alive_nodes(address) < 2:
            assert procs[1].poll() is None, (Path(temp) / "node.log").read_text()
            assert time.monotonic() < deadline + 60, "the second node did not join"
            time.sleep(1)
        yield address
    finally:
        for proc in reversed(procs):
            _stop(proc)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """The scenes and the local engine's outputs on them (``--jobs 2``, SIFTVerify)."""
    root, dets = verify_world(tmp_path_factory.mktemp("world"))
    images, detections = verify_scenes(root, dets, 5)
    args = ["verify", "--coco", str(images), "--image-root", str(root), "--dets", str(detections)]
    args += ["--objects", str(root / "objects.json"), "--matcher", "sift"]
    out = root / "local"
    assert main([*args, "--out-dir", str(out), "--jobs", "2"]) == 1  # the broken image
    return args, {p.name: p.read_bytes() for p in out.iterdir()}


def test_verify_on_a_two_node_cluster_is_byte_identical(cluster, inputs, tmp_path):
    args, local = inputs
    out = tmp_path / "out"
    ray_args = ["--engine", "ray", "--ray-address", cluster, "--shard-images", "1"]
    run = _flowverify([*args, "--out-dir", str(out), *ray_args])
    assert run.returncode == 1, run.stderr[-3000:]  # the broken image
    err = run.stderr
    assert "skipped image 99" in err
    assert "on 2 actors, 2 nodes" in err  # an actor on each raylet
    assert "computed 6 shards, resumed 0" in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == local


def test_a_killed_driver_resumes_from_the_shards_it_wrote(cluster, inputs, tmp_path):
    args, local = inputs
    out, work = tmp_path / "out", tmp_path / "work"
    cmd = [*args, "--out-dir", str(out), "--engine", "ray", "--ray-address", cluster]
    cmd += ["--shard-images", "1", "--work-dir", str(work)]
    driver = subprocess.Popen(
        [sys.executable, "-m", "flowverify", *cmd],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env={**os.environ, **CLUSTER_ENV},
    )
    try:
        deadline = time.monotonic() + 120
        while not list(work.glob("shard-*.json")):
            assert driver.poll() is None, driver.stderr.read().decode()
            assert time.monotonic() < deadline, "no shard was written"
            time.sleep(0.02)
        driver.send_signal(signal.SIGKILL)  # the driver dies between shards
        driver.wait(30)
    finally:
        if driver.poll() is None:
            driver.kill()
        driver.stderr.close()
    written = sorted(p.name for p in work.glob("shard-*.json"))
    print(f"driver killed with {len(written)} of 6 shards written")
    assert 0 < len(written) < 6, written
    assert not out.exists()
    rerun = _flowverify(cmd)
    assert rerun.returncode == 1, rerun.stderr[-3000:]  # the broken image, reported again
    assert f"computed {6 - len(written)} shards, resumed {len(written)}" in rerun.stderr
    assert "skipped image 99" in rerun.stderr
    print(next(line for line in rerun.stderr.splitlines() if "computed" in line))
    assert {p.name: p.read_bytes() for p in out.iterdir()} == local
    assert not work.exists()  # merged: the work folder is gone
