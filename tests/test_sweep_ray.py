"""gaps sweep --executor ray: a simulated two-node cluster on this machine, records identical to
a local sweep's, and a worker killed mid-run. Every Ray process binds 127.0.0.1
(RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0); every cluster started here is shut down here."""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import pytest
from conftest import assert_identical

os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"  # before ray is imported: bind 127.0.0.1

from gaps.cpu_dispatch import BLAS_CORE, PINNED_ENVIRONMENT  # noqa: E402
from replay.run import open_run  # noqa: E402
from replay.sweep import RecordOptions, SweepError, _probe_directory, plan, sweep  # noqa: E402

ray = pytest.importorskip("ray")
from ray.cluster_utils import Cluster  # noqa: E402

SETTINGS = {"iterations": 25, "eval_episodes": 200, "batch": 40}
NO_RERUN = RecordOptions(rerun=False)


@pytest.fixture(scope="module")
def cluster():
    # Started without the pinned CPU paths in its environment, as a cluster started elsewhere would
    # be: the sweep's tasks must bring them (their runtime_env), or the records differ on AVX-512 CPUs.
    pinned = {k: os.environ.pop(k) for k in list(PINNED_ENVIRONMENT) if k in os.environ}
    try:
        c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
        c.add_node(num_cpus=1)
    finally:
        os.environ.update(pinned)
    ray.init(address=c.address, log_to_driver=False)
    try:
        assert {n["NodeManagerAddress"] for n in ray.nodes()} == {"127.0.0.1"}
        yield c
    finally:
        ray.shutdown()
        c.shutdown()


def test_two_node_cluster_sweep_equals_the_local_sweep(cluster, tmp_path):
    local, remote = tmp_path / "local", tmp_path / "ray"
    specs = plan(["lqr1d", "minigolf"], ["gaps", "gpomdp"], [0, 1], SETTINGS, local)
    sweep(specs, local, workers=2, options=NO_RERUN, quiet=True)
    specs_ray = plan(["lqr1d", "minigolf"], ["gaps", "gpomdp"], [0, 1], SETTINGS, remote)
    result = sweep(specs_ray, remote, workers=2, executor="ray", ray_address=cluster.address, options=NO_RERUN,
                   quiet=True)
    assert [r.status for r in result.runs] == ["done"] * 8
    hosts = json.loads((remote / "sweep.json").read_text())
    assert hosts["executor"] == "ray"
    for a, b in zip(specs, specs_ray):
        assert_identical(b.path, a.path)
        platform = open_run(b.path).platform  # what numpy said in the Ray worker
        assert platform["numpy.simd_in_use"] == "" and platform["blas.numpy.core"] == BLAS_CORE, platform


@pytest.mark.slow
def test_a_worker_killed_mid_run_is_retried_and_the_records_are_identical(cluster, tmp_path):
    settings = {"iterations": 1500, "eval_episodes": 200}
    local, remote = tmp_path / "local", tmp_path / "ray"
    specs = plan(["lqr1d"], ["gaps"], [0, 1], settings, local)
    sweep(specs, local, workers=2, options=NO_RERUN, quiet=True)
    specs_ray = plan(["lqr1d"], ["gaps"], [0, 1], settings, remote)
    results = {}
    thread = threading.Thread(target=lambda: results.update(r=sweep(
        specs_ray, remote, workers=2, executor="ray", ray_address=cluster.address, options=NO_RERUN, quiet=True)))
    thread.start()
    marker = specs_ray[0].path.with_name(specs_ray[0].path.name + ".running")
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (marker.exists() and specs_ray[0].path.exists()
                                               and specs_ray[0].path.stat().st_size > 2_000_000):
        time.sleep(0.05)
    pid = json.loads(marker.read_text())["pid"]
    os.kill(pid, signal.SIGKILL)  # the worker process running the first run
    thread.join(timeout=300)
    assert not thread.is_alive()
    assert [r.status for r in results["r"].runs] == ["done", "done"]
    assert results["r"].runs[0].summary.get("resumed"), "the retried task continued the cut record"
    for a, b in zip(specs, specs_ray):
        assert_identical(b.path, a.path)


def test_the_storage_probe_reports_what_failed(tmp_path):
    """What every node runs before the sweep (on one machine root can write every folder, so the
    cluster-level refusal is exercised through the probe itself)."""
    assert _probe_directory(str(tmp_path), "node-a") == ""
    assert list(tmp_path.iterdir()) == []  # it cleans up
    assert _probe_directory(str(tmp_path / "missing" / "deeper"), "node-a") != ""
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    with pytest.raises(SweepError, match="cannot write"):  # the sweep's own check, before Ray starts
        sweep(plan(["lqr1d"], ["gpomdp"], [0], SETTINGS, blocker / "x"), blocker / "x", workers=1, executor="ray",
              options=NO_RERUN, quiet=True)
