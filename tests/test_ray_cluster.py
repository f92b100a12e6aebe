"""A real two-node Ray cluster on this machine: a head and a second node as separate `ray start`
processes on loopback (1 CPU + 1 `every9d` on the head, 2 CPUs + 2 `every9d` on the second), and the
pipeline run through the CLI with `--executor ray --address`. Tasks must land on both nodes; the
second node is SIGKILLed (its whole process group: raylet, workers, agents) while it runs a task, and
the run must still finish with every video done, the dead node's tasks retried elsewhere, and a
workspace equal to a serial run's.

Every Ray process gets its own ports and temp folder, and the fixture kills them all (by process
group and by the unique temp folder) whatever happens, so that parallel runs cannot collide.
"""

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from worlds import quick_world

pytest.importorskip("ray")
psutil = pytest.importorskip("psutil")

pytestmark = [pytest.mark.ray, pytest.mark.slow]

SRC = str(Path(__file__).resolve().parents[1] / "src")
RAY = shutil.which("ray", path=os.path.dirname(sys.executable)) or shutil.which("ray")
TINY_CONFIG = {
    "reconstruction": {"sample_frames": 6, "max_points": 1500},
    "surface": {"target_vertices": 100},
    "features": {"backend": "rgb", "embedding_frames": 3, "max_views": 3, "zbuffer_size": 48, "image_size": 32},
    "alignment": {"n_hypotheses": 16, "refine_steps": 2, "max_views": 2, "pca_dim": 8, "rescore_top": 4, "top_k": 1},
}


def free_ports(n: int, avoid=()) -> list[int]:
    """n distinct free ports, none of them one of `avoid` (ports handed out before and not bound yet: a
    port closed here is free again, so the OS may hand it out twice, and Ray refuses to start when two
    of its components are given the same port)."""
    avoid = set(avoid)
    socks, out = [], []
    try:
        while len(out) < n:
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)  # held open until the end, so no port comes back twice in this call
            if s.getsockname()[1] not in avoid:
                out.append(s.getsockname()[1])
        return out
    finally:
        for s in socks:
            s.close()


def node_ports(ports: list[int]) -> list[str]:
    """Every port a node opens, named explicitly (Ray's defaults would collide with another cluster)."""
    names = [
        "--node-manager-port",
        "--object-manager-port",
        "--dashboard-agent-listen-port",
        "--dashboard-agent-grpc-port",
        "--runtime-env-agent-port",
        "--metrics-export-port",
    ]
    args = [x for name, port in zip(names, ports) for x in (name, str(port))]
    lo = ports[len(names)]
    return args + ["--min-worker-port", str(lo), "--max-worker-port", str(lo + 40)]


def worker_port_block(avoid=()) -> int:
    """The start of 41 consecutive free ports (worker ports), none of them one of `avoid` (the ports this
    node's other components were given: a free port is free until someone binds it, so they could fall
    inside the block)."""
    avoid = set(avoid)
    for _ in range(50):
        base = free_ports(1)[0]
        if base + 41 > 65535 or any(base <= p <= base + 40 for p in avoid):
            continue
        try:
            taken = []
            for p in range(base, base + 41):
                s = socket.socket()
                s.bind(("127.0.0.1", p))
                taken.append(s)
            return base
        except OSError:
            continue
        finally:
            for s in taken:
                s.close()
    raise RuntimeError("no block of free ports")


class Cluster:
    def __init__(self):
        self.tmp = tempfile.mkdtemp(prefix="e9dray")  # short: Ray's unix socket paths must stay < 108 bytes
        self.env = {
            **os.environ,
            "PYTHONPATH": SRC + os.pathsep + os.environ.get("PYTHONPATH", ""),
            "RAY_health_check_initial_delay_ms": "500",
            "RAY_health_check_period_ms": "500",
            "RAY_health_check_timeout_ms": "1000",
            "RAY_health_check_failure_threshold": "3",
            "RAY_USAGE_STATS_ENABLED": "0",
            "OMP_NUM_THREADS": "1",
            "MKL_NUM_THREADS": "1",
            # Ray >= 2.52 authenticates with one token shared by every node and the driver (newer releases
            # require it for `ray start`); older releases ignore these
            "RAY_AUTH_MODE": "token",
            "RAY_AUTH_TOKEN": secrets.token_hex(32),
        }
        self.env.pop("RAY_ADDRESS", None)
        self.groups: list[int] = []
        self.second: subprocess.Popen | None = None
        self.port = free_ports(1)[0]
        self.head_ports: list[int] = []
        self.address = f"127.0.0.1:{self.port}"

    def start_head(self) -> None:
        ports = free_ports(9, avoid=[self.port])  # the head's GCS port, chosen earlier, is not bound yet
        self.head_ports = [self.port, *ports]  # some stay unbound (no dashboard): not for the second node
        cmd = [
            RAY,
            "start",
            "--head",
            "--node-ip-address",
            "127.0.0.1",
            "--port",
            str(self.port),
            "--num-cpus",
            "1",
            "--resources",
            json.dumps({"every9d": 1}),
            "--include-dashboard",
            "false",
            "--dashboard-port",
            str(ports[6]),
            "--ray-client-server-port",
            str(ports[7]),
            "--disable-usage-stats",
            "--temp-dir",
            self.tmp,
            *node_ports(ports[:6] + [worker_port_block([*ports, self.port])]),
        ]
        p = subprocess.Popen(
            cmd, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True
        )
        self.groups.append(p.pid)
        out, _ = p.communicate(timeout=120)
        assert p.returncode == 0, out

    def start_second(self) -> None:
        ports = free_ports(6, avoid=self.head_ports)
        cmd = [
            RAY,
            "start",
            "--address",
            self.address,
            "--node-ip-address",
            "127.0.0.1",
            "--num-cpus",
            "2",
            "--resources",
            json.dumps({"every9d": 2}),
            "--disable-usage-stats",
            "--block",
            *node_ports(ports + [worker_port_block([*ports, *self.head_ports])]),
        ]
        self.log2 = open(Path(self.tmp) / "second-node.log", "w")
        self.second = subprocess.Popen(
            cmd, env=self.env, stdout=self.log2, stderr=subprocess.STDOUT, start_new_session=True
        )
        self.groups.append(self.second.pid)
        deadline = time.time() + 90
        while time.time() < deadline:
            alive = [(node, head) for node, ok, head in self.nodes() if ok]
            if len(alive) == 2:
                self.head_node = next(node for node, head in alive if head)
                self.second_node = next(node for node, head in alive if not head)
                return
            assert self.second.poll() is None, (Path(self.tmp) / "second-node.log").read_text()
            time.sleep(0.5)
        raise AssertionError("the second node did not join")

    def nodes(self) -> list[tuple[str, bool, bool]]:
        """(node id prefix as the executor logs it, alive, is the head) of every node."""
        code = (
            f"import json, ray; ray.init(address={self.address!r}, log_to_driver=False); "
            "print(json.dumps([(n['NodeID'][:12], n['Alive'], 'node:__internal_head__' in n['Resources']) "
            "for n in ray.nodes()]))"
        )
        r = subprocess.run([sys.executable, "-c", code], env=self.env, capture_output=True, text=True, timeout=60)
        return [tuple(x) for x in json.loads(r.stdout.strip().splitlines()[-1])] if r.returncode == 0 else []

    def kill_second(self) -> None:
        """The node dies at once, like a lost machine: SIGKILL to its raylet, workers and agents.

        Workers leave the node's process group (a killed group alone let a running worker finish its task and
        start the next one), so every descendant is found first and killed with the group."""
        procs = psutil.Process(self.second.pid).children(recursive=True)
        os.killpg(self.second.pid, signal.SIGKILL)
        for proc in procs:
            try:
                proc.kill()
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                pass
        self.second.wait(timeout=30)

    def stop(self) -> None:
        for pgid in self.groups:
            for sig in (signal.SIGTERM, signal.SIGKILL):
                try:
                    os.killpg(pgid, sig)
                except (ProcessLookupError, PermissionError):
                    break
                time.sleep(0.5)
        # anything that left the process groups but belongs to this cluster's session folder
        for proc in psutil.process_iter(["pid", "cmdline"]):
            try:
                if any(self.tmp in part for part in (proc.info["cmdline"] or [])):
                    proc.kill()
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                pass
        if self.second is not None:
            self.log2.close()
        shutil.rmtree(self.tmp, ignore_errors=True)


@pytest.fixture
def cluster():
    if RAY is None:
        pytest.skip("the `ray` command is not installed")
    c = Cluster()
    try:
        c.start_head()
        c.start_second()
        yield c
    finally:
        c.stop()


def cli(args, env, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "every9d.cli.app", *map(str, args)],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def read_log(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def node_of(where: str) -> str:
    return where.split()[1]


def test_two_node_cluster_spreads_tasks_and_survives_a_dead_node(cluster, tmp_path):
    from every9d.data.synthetic import CATEGORIES
    from every9d.geometry import Similarity
    from every9d.pipeline.executors import SerialExecutor
    from every9d.pipeline.simulation import simulate_annotations
    from every9d.pipeline.stages import init_workspace, run_align, run_cluster, run_reconstruct
    from every9d.pipeline.workspace import Workspace

    world = tmp_path / "world"
    quick_world(world, CATEGORIES[:2], 8, 8, 80)
    serial, _, _ = init_workspace(tmp_path / "serial", world, "synth", TINY_CONFIG)
    assert run_reconstruct(serial, SerialExecutor()).done == 16
    run_cluster(serial, budget=3)
    simulate_annotations(serial)
    run_align(serial, SerialExecutor())

    ws_path = tmp_path / "ray"
    init_workspace(ws_path, world, "synth", TINY_CONFIG)
    log = tmp_path / "tasks.jsonl"
    env = {**cluster.env, "EVERY9D_RAY_TASK_LOG": str(log), "EVERY9D_RAY_RESOURCES": json.dumps({"every9d": 1})}
    ray_args = ["--executor", "ray", "--address", cluster.address]

    # 1) reconstruct: the tasks are spread over both nodes
    r = cli(["reconstruct", ws_path, *ray_args], env)
    assert r.returncode == 0 and "16 done, 0 failed" in r.stdout, r.stdout + r.stderr
    events = read_log(log)
    done = [e for e in events if e["event"] == "done"]
    assert sorted(e["task"] for e in done) == sorted(v.video_id for v in serial.videos())
    assert all(e["ok"] for e in done)
    assert {node_of(e["where"]) for e in done} == {cluster.head_node, cluster.second_node}, done

    # 2) align: the second node is killed as soon as it runs a task (started there, not finished)
    ws = Workspace.open(ws_path)
    run_cluster(ws, budget=3)
    simulate_annotations(ws)
    n_align = len(ws.assignments(1)) - len(ws.clusters(1))
    refs = set(
        ws.references(1)
    )  # after the alignments, each cluster's cycle checks run as a task named by its reference
    ws.close()
    # the reference choice's pairs (`PairCache`) would make most alignment tasks file reads too short
    # to be caught in flight: removed, every task aligns
    for pair in ws_path.rglob("pair-*.json"):
        pair.unlink()
    log.unlink()
    proc = subprocess.Popen(
        [sys.executable, "-m", "every9d.cli.app", "align", str(ws_path), *ray_args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    in_flight, kill_time = None, None
    deadline = time.time() + 150
    while time.time() < deadline and proc.poll() is None:
        events = read_log(log)
        finished = {e["task"] for e in events if e["event"] == "done"}
        busy = {e["task"] for e in events if e["event"] == "start" and node_of(e["where"]) == cluster.second_node}
        if busy - finished:
            cluster.kill_second()
            in_flight, kill_time = busy - finished, time.time()
            break
        time.sleep(0.05)
    out, err = proc.communicate(timeout=240)
    assert proc.returncode == 0, out + err
    assert in_flight is not None, f"the second node never ran an alignment: {read_log(log)}"
    assert f"{n_align} done, 0 failed" in out, out
    events = read_log(log)
    starts = [e for e in events if e["event"] == "start"]
    # every task the second node started and did not finish there (the one seen in flight, and any it had
    # begun while the kill landed) was retried on the head and finished there, once
    on_second = {e["task"] for e in starts if node_of(e["where"]) == cluster.second_node}
    done_second = {e["task"] for e in events if e["event"] == "done" and node_of(e["where"]) == cluster.second_node}
    retried = sorted(on_second - done_second)
    for task in retried:
        dones = [e for e in events if e["event"] == "done" and e["task"] == task]
        assert len(dones) == 1 and dones[0]["ok"], dones
        assert node_of(dones[0]["where"]) == cluster.head_node
        assert [e for e in starts if e["task"] == task and node_of(e["where"]) == cluster.head_node], task
    assert retried, f"no task of the dead node was retried: {events}"
    assert not [e for e in starts if node_of(e["where"]) == cluster.second_node and e["time"] > kill_time + 1.0]
    assert len({e["task"] for e in events if e["event"] == "done"} - refs) == n_align

    ws = Workspace.open(ws_path)
    a, b = ws.dump(), serial.dump()
    for table in ("stage_status", "assignments", "clusters", "reference_annotations", "decisions", "videos"):
        assert a[table] == b[table], table
    assert len(a["alignments"]) == len(b["alignments"]) > 0 and len(a["poses"]) == len(b["poses"]) > 0
    ra = {r[1]: (r[3], json.loads(r[5]) if r[5] else None) for r in a["alignments"]}
    sa = {r[1]: (r[3], json.loads(r[5]) if r[5] else None) for r in b["alignments"]}
    assert ra.keys() == sa.keys()
    for vid in ra:
        assert ra[vid][0] == sa[vid][0]
        if ra[vid][1] is not None:
            x, y = Similarity.from_dict(ra[vid][1]), Similarity.from_dict(sa[vid][1])
            assert x.name == y.name
            np.testing.assert_allclose(x.matrix, y.matrix, atol=1e-6)
    files = lambda w: sorted(
        p.relative_to(w.artifact_root).as_posix()
        for p in w.artifact_root.rglob("*")  # noqa: E731
        if p.is_file() and ".tmp" not in p.name
    )
    pairs = lambda fs: {f for f in fs if f.rsplit("/", 1)[-1].startswith("pair-")}  # noqa: E731
    assert set(files(ws)) - pairs(files(ws)) == set(files(serial)) - pairs(files(serial))
    # the pairs the align stage computed again after their removal above are the serial run's pairs
    assert pairs(files(ws)) and pairs(files(ws)) <= pairs(files(serial))
