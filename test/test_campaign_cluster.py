"""Campaigns on worker processes: an embedded LocalCluster and a process pool give the serial
run's table; a real ``dask scheduler`` and two ``dask worker`` processes on localhost (started
here on free ports, ended by PID) give it too, also when one worker is killed mid-campaign (its
batch is run again on the other: no row lost or duplicated); an unreachable scheduler is a
clear error with exit status 4 that leaves no campaign behind. Nothing waits on wall time: the
tests wait for events (the scheduler answering, the workers registered, a batch written)."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from hyst_adaptive.campaign.results import column
from hyst_adaptive.campaign.runner import run_campaign
from hyst_adaptive.campaign.spec import CampaignSpec
from hyst_adaptive.cli.app import main
from test_campaign import same_tables

distributed = pytest.importorskip("distributed")

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config"
DASK = Path(sys.executable).parent / "dask"
DROP = ("batch_wall_s",)


def _spec(n=8, duration=4.0, batch_size=1) -> CampaignSpec:
    return CampaignSpec.from_dict({
        "name": "cluster", "scenario": str(CONFIG / "paper_stuck.yaml"), "batch_size": batch_size,
        "axes": [{"path": "faults[0].stuck", "name": "u", "grid": {"start": -6.0, "stop": 6.0,
                                                                    "num": n}}],
        "set": {"simulation.duration": duration}})


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def serial_table(tmp_path_factory):
    return run_campaign(_spec(), tmp_path_factory.mktemp("serial") / "c", workers=1,
                        progress=False)["table"]


@pytest.fixture
def dask_cluster(tmp_path):
    """A scheduler and two single-threaded workers without nannies (a killed worker stays
    dead), each its own process; ended by PID afterwards."""
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH",
                                                                                  "")]))
    logs = []
    procs = []

    def start(args, name):
        log = open(tmp_path / f"{name}.log", "w")
        logs.append(log)
        procs.append(subprocess.Popen([str(DASK), *args], env=env, stdout=log, stderr=log,
                                      stdin=subprocess.DEVNULL))
        return procs[-1]
    start(["scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
          "scheduler")
    workers = [start(["worker", addr, "--nthreads", "1", "--no-nanny", "--no-dashboard",
                      "--host", "127.0.0.1", "--name", f"w{i}"], f"worker{i}") for i in range(2)]
    client = None
    try:
        client = distributed.Client(addr, timeout="60s")
        client.wait_for_workers(2, timeout=120)
        yield addr, client, workers
    finally:
        if client is not None:
            client.close()
        # the workers first, while their scheduler still answers: a worker told to stop at
        # the moment its scheduler closes had its own close cancelled and hung for 30 s
        for p in procs[1:] + procs[:1]:
            if p.poll() is None:
                os.kill(p.pid, signal.SIGTERM)
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.kill(p.pid, signal.SIGKILL)
                p.wait()
        for log in logs:
            log.close()


@pytest.mark.parametrize("executor", ["dask", "pool"])
def test_local_workers_equal_serial(tmp_path, serial_table, executor):
    t = run_campaign(_spec(), tmp_path / "c", workers=2, executor=executor,
                     progress=False)["table"]
    assert same_tables(t, serial_table, DROP)


def test_scheduler_with_a_worker_killed_mid_campaign(tmp_path, serial_table, dask_cluster):
    addr, client, workers = dask_cluster
    pids = {p.pid for p in workers}
    killed = {}
    seen = []
    worker_pid = client.run(os.getpid)                  # worker address -> its process id

    def on_batch(batch_id):
        if killed:
            return
        # a worker that is running a batch right now: kill it (SIGKILL, by PID)
        busy = [w for w, tasks in client.processing().items() if tasks]
        seen.append((client.processing(), worker_pid, pids))
        for w in busy:
            pid = worker_pid.get(w)
            if pid in pids:
                os.kill(pid, signal.SIGKILL)
                killed.update(worker=w, pid=pid, tasks=list(client.processing()[w]))
                return
    doc = run_campaign(_spec(), tmp_path / "c", scheduler=addr, progress=False,
                       on_batch=on_batch)
    assert killed, f"no worker was running a batch when the first batch came back: {seen}"
    dead = next(p for p in workers if p.pid == killed["pid"])
    assert dead.wait(timeout=60) != 0
    t = doc["table"]
    rows = column(t, "row").tolist()
    assert rows == list(range(8))                       # none lost, none twice
    assert same_tables(t, serial_table, DROP)
    assert sorted(p.name for p in (tmp_path / "c" / "parts").iterdir()) == [
        f"batch-{i:06d}.parquet" for i in range(8)]


def test_scheduler_equals_serial(tmp_path, serial_table, dask_cluster):
    addr, _client, _workers = dask_cluster
    doc = run_campaign(_spec(), tmp_path / "c", scheduler=addr, progress=False)
    assert doc["executor"] == "scheduler" and doc["timing"]["worker_processes"] == 2
    assert same_tables(doc["table"], serial_table, DROP)


def test_unreachable_scheduler_exit_status(tmp_path, capsys):
    spec = tmp_path / "s.yaml"
    spec.write_text(f"scenario: {CONFIG / 'paper_stuck.yaml'}\n"
                    "axes: [{path: 'faults[0].stuck', values: [1.0]}]\n"
                    "set: {simulation.duration: 1.0}\n")
    port = _free_port()                                 # nothing listens there
    status = main(["campaign", str(spec), "--out", str(tmp_path / "o"), "--quiet",
                   "--scheduler", f"tcp://127.0.0.1:{port}", "--connect-timeout", "2"])
    assert status == 4
    err = capsys.readouterr().err
    assert f"--scheduler tcp://127.0.0.1:{port}: cannot connect to the dask scheduler" in err
    # nothing left behind: the same command without --resume runs (here in this process)
    assert not (tmp_path / "o").exists()
    assert main(["campaign", str(spec), "--out", str(tmp_path / "o"), "--quiet",
                 "--workers", "1"]) == 0
    assert json.loads((tmp_path / "o" / "campaign.json").read_text())["status"] == "complete"
