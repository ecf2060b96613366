"""``--executor dask``: the same datasets on a LocalCluster, through a killed worker, and a clear refusal."""

from __future__ import annotations

import os
import signal
import threading
import time

import pyarrow.parquet as pq
import pytest

from occsim.errors import OccsimError
from occsim.occlusion.config import OccludeConfig
from occsim.occlusion.occlude import occlude
from occsim.womd.convert import convert
from tests.factories import small_scenario, write_scenarios
from tests.test_occlude import queue_scenario

distributed = pytest.importorskip("distributed")
pytestmark = pytest.mark.slow


def rows(folder):
    return [r for f in sorted(folder.glob("*.parquet")) for r in pq.read_table(f).to_pylist()]


@pytest.fixture(scope="module")
def cluster():
    """Two worker processes on loopback, shared by the tests of this module."""
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None, silence_logs=40
    ) as local:
        yield local


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("dask-in")
    for k in range(3):
        write_scenarios(folder / f"part-{k}.tfrecord", [queue_scenario(10 * k + i, seed=k) for i in range(6)])
    return folder


def test_a_dask_run_gives_exactly_the_local_rows(cluster, inputs, tmp_path):
    convert([str(inputs)], tmp_path / "local", shard_size=4, workers=1, progress=False)
    convert(
        [str(inputs)],
        tmp_path / "dask",
        shard_size=4,
        executor="dask",
        scheduler=cluster.scheduler_address,
        progress=False,
    )
    assert rows(tmp_path / "local") == rows(tmp_path / "dask")
    config = OccludeConfig(prob=0.5, seed=2)
    occlude(tmp_path / "local", tmp_path / "s-local", config, workers=1, progress=False)
    occlude(
        tmp_path / "dask",
        tmp_path / "s-dask",
        config,
        executor="dask",
        scheduler=cluster.scheduler_address,
        progress=False,
    )
    assert rows(tmp_path / "s-local") == rows(tmp_path / "s-dask")


def test_a_local_cluster_is_started_when_no_scheduler_is_given(inputs, tmp_path):
    summary = convert(
        [str(inputs / "part-0.tfrecord")], tmp_path / "out", shard_size=3, executor="dask", workers=2, progress=False
    )
    assert summary.tally.scenarios == 6 and summary.shards == 2


def test_a_killed_worker_does_not_change_the_dataset(cluster, tmp_path, real_tfrecord):
    # real-size scenes, so that the run lasts long enough to kill a worker in the middle of it
    record = real_tfrecord.read_bytes()
    for k in range(4):
        (tmp_path / f"big-{k}.tfrecord").write_bytes(record * 12)
    inputs = [str(tmp_path / f"big-{k}.tfrecord") for k in range(4)]
    convert(inputs, tmp_path / "clean", shard_size=3, workers=1, progress=False)

    client = distributed.Client(cluster.scheduler_address)
    pids = client.run(os.getpid)  # worker address -> process id
    killed = []

    def kill_one_worker_once_work_is_under_way():
        deadline = time.time() + 60
        while time.time() < deadline and not killed:
            busy = [address for address, keys in client.processing().items() if keys]
            if busy:
                pid = pids[busy[0]]
                time.sleep(0.3)  # well into its task
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
            time.sleep(0.05)

    killer = threading.Thread(target=kill_one_worker_once_work_is_under_way)
    killer.start()
    convert(
        inputs, tmp_path / "faulty", shard_size=3, executor="dask", scheduler=cluster.scheduler_address, progress=False
    )
    killer.join()
    client.close()
    assert killed, "no worker was busy long enough to be killed"
    assert rows(tmp_path / "faulty") == rows(tmp_path / "clean")
    assert sorted(p.name for p in (tmp_path / "faulty").iterdir()) == sorted(
        p.name for p in (tmp_path / "clean").iterdir()
    )


def test_an_unreachable_scheduler_is_refused_within_its_timeout(tmp_path):
    from occsim.running.cluster import SCHEDULER_TIMEOUT_S

    path = write_scenarios(tmp_path / "a.tfrecord", [small_scenario(0)])
    unreachable = f"cannot reach the Dask scheduler at tcp://127.0.0.1:9 within {SCHEDULER_TIMEOUT_S} s"
    with pytest.raises(OccsimError, match=unreachable):
        convert([str(path)], tmp_path / "out", executor="dask", scheduler="tcp://127.0.0.1:9", progress=False)
    with pytest.raises(OccsimError, match="--scheduler needs --executor dask"):
        convert([str(path)], tmp_path / "out2", scheduler="tcp://127.0.0.1:9", progress=False)


def test_synth_on_dask_writes_the_same_bytes(cluster, tmp_path):
    from occsim.synth import synthesize

    synthesize(tmp_path / "local", 6, shards=3, seed=5, workers=1, progress=False)
    synthesize(
        tmp_path / "dask", 6, shards=3, seed=5, executor="dask", scheduler=cluster.scheduler_address, progress=False
    )
    shards = sorted((tmp_path / "local").glob("*.tfrecord"))
    assert [p.name for p in shards] == [f"synth-0000{i}-of-00003.tfrecord" for i in range(3)]
    for path in shards:
        assert path.read_bytes() == (tmp_path / "dask" / path.name).read_bytes()
