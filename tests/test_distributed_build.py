"""Distributed builds (Dask): the same database as the serial build, resumable, optional.

One LocalCluster of 2 single-threaded worker processes is shared by the module (and one
real `dask scheduler` + `dask worker` pair is started for the --scheduler test); the
sweep is 20 views at 320x240 (as tests/test_database.py), top_k 4.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

pytest.importorskip("distributed", reason='Dask is not installed (pip install "relaynav[dask]")')

from relaynav.cli.main import main  # noqa: E402
from relaynav.database import BuildConfig, FolderSource, SweepSource, build_database  # noqa: E402
from relaynav.database.distributed import (  # noqa: E402
    MissingDependencyError, build_database_distributed, import_distributed, start_local_cluster,
)

from dbtools import dump_database  # noqa: E402

COUNT, TOP_K = 20, 4
CONFIG = BuildConfig(top_k=TOP_K)


@pytest.fixture(scope="module")
def client():
    cluster, client = start_local_cluster(2)
    yield client
    client.close()
    cluster.close()


def _source(sim):
    return SweepSource("poster-wall", count=COUNT, seed=3, width=320, height=240, simulator=sim)


@pytest.fixture(scope="module")
def serial_db(tmp_path_factory, sim):
    out = tmp_path_factory.mktemp("serial") / "db"
    build_database(_source(sim), out, CONFIG, progress=False)
    return out


@pytest.fixture(scope="module")
def folder_db(tmp_path_factory, serial_db):
    """The serial build of the serial database's own images as a folder: (folder, database)."""
    folder = serial_db / "images"
    out = tmp_path_factory.mktemp("folder") / "db"
    build_database(FolderSource(folder), out, CONFIG, progress=False)
    return folder, out


def _assert_same_database(a_dir, b_dir):
    a, b = dump_database(a_dir), dump_database(b_dir)
    for table in a:
        assert len(a[table]) == len(b[table]), f"table {table}: {len(a[table])} rows vs {len(b[table])}"
        for ra, rb in zip(a[table], b[table]):
            assert ra == rb, f"table {table} differs at key {ra[0]!r}"  # blobs compared as bytes
    names = sorted(p.name for p in (a_dir / "images").iterdir())
    assert names == sorted(p.name for p in (b_dir / "images").iterdir())
    for name in names:
        assert (a_dir / "images" / name).read_bytes() == (b_dir / "images" / name).read_bytes(), name


def test_two_workers_build_the_serial_database(tmp_path, serial_db, sim, client):
    rep = build_database_distributed(_source(sim), tmp_path / "db", CONFIG, progress=False, client=client)
    assert rep.n_workers == 2 and rep.n_images == COUNT and rep.n_edges > COUNT
    assert rep.image_tasks == COUNT and rep.pair_tasks >= 2 and rep.pair_task_s > 0
    _assert_same_database(serial_db, tmp_path / "db")


def test_interrupted_build_resumes_with_workers(tmp_path, serial_db, sim, client):
    out = tmp_path / "db"

    def kill_at(stage, k_at):
        def cb(s, k):
            if s == stage and k == k_at:
                raise KeyboardInterrupt
        return cb

    with pytest.raises(KeyboardInterrupt):  # a serial build, killed among the images
        build_database(_source(sim), out, CONFIG, progress=False, callback=kill_at("image", 7))
    with pytest.raises(KeyboardInterrupt):  # resumed on workers, killed among the pairs
        build_database_distributed(_source(sim), out, CONFIG, resume=True, progress=False, client=client,
                                   callback=kill_at("pair", 9))
    rep = build_database_distributed(_source(sim), out, CONFIG, resume=True, progress=False, client=client)
    assert rep.n_images_added == 0 and rep.n_pairs_added == rep.n_pairs_tried - 9
    _assert_same_database(serial_db, out)


def test_cli_workers_on_a_folder_by_paths(tmp_path, folder_db, capsys):
    """``--workers 2`` on ``--images``: a LocalCluster started here, images sent as paths."""
    folder, serial = folder_db
    assert main(["build-db", "--images", str(folder), "--out", str(tmp_path / "dask"), "--top-k", str(TOP_K),
                 "--workers", "2", "--quiet"]) == 0
    assert "dask: 2 workers" in capsys.readouterr().out
    _assert_same_database(serial, tmp_path / "dask")


def test_missing_dask_names_the_install(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(MissingDependencyError, match=r'pip install "relaynav\[dask\]"'):
        import_distributed()
    assert main(["build-db", "--scene", "poster-wall", "--count", "4", "--out", str(tmp_path / "db"),
                 "--workers", "2", "--quiet"]) == 2
    assert 'pip install "relaynav[dask]"' in capsys.readouterr().err
    assert not (tmp_path / "db").exists()


def test_relaynav_imports_without_dask():
    code = ("import sys; sys.modules['dask'] = sys.modules['distributed'] = None; "
            "import relaynav.database, relaynav.database.distributed, relaynav.cli.build_db")
    subprocess.run([sys.executable, "-c", code], check=True)


def _start(args, log_path):
    log = open(log_path, "wb")
    return subprocess.Popen([sys.executable, "-m", *args], stdout=log, stderr=subprocess.STDOUT), log


def test_cli_on_a_real_scheduler_and_worker_started_here(tmp_path, folder_db, capsys):
    """``--scheduler ADDRESS`` against a ``dask scheduler`` and a ``dask worker`` started as
    their own processes (the deployment on a cluster): the same database as the serial build."""
    import json
    import time

    folder, serial = folder_db
    info = tmp_path / "scheduler.json"
    procs = []
    try:
        procs.append(_start(["distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0",
                             "--no-dashboard", "--scheduler-file", str(info)], tmp_path / "scheduler.log"))
        deadline = time.monotonic() + 60
        while not info.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert info.exists(), (tmp_path / "scheduler.log").read_text()
        procs.append(_start(["distributed.cli.dask_worker", "--scheduler-file", str(info), "--nthreads", "1",
                             "--nworkers", "1", "--no-dashboard"], tmp_path / "worker.log"))
        address = json.loads(info.read_text())["address"]
        with import_distributed().Client(address) as probe:  # the worker has joined before the build
            probe.wait_for_workers(1, timeout=60)
        assert main(["build-db", "--images", str(folder), "--out", str(tmp_path / "dask"), "--top-k", str(TOP_K),
                     "--scheduler", address, "--quiet"]) == 0, capsys.readouterr().err
        assert "dask: 1 workers" in capsys.readouterr().out
    finally:
        for proc, log in reversed(procs):
            proc.terminate()
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
            log.close()
    _assert_same_database(serial, tmp_path / "dask")


def test_workers_that_render_the_sweep_build_the_serial_database(tmp_path, serial_db, client):
    """Each worker renders its views with its own simulator (one thread each): the same
    pixels, features, K and poses as the serial build's single simulator."""
    src = SweepSource("poster-wall", count=COUNT, seed=3, width=320, height=240)
    rep = build_database_distributed(src, tmp_path / "db", CONFIG, progress=False, client=client,
                                     image_transport="render")
    assert rep.image_tasks == -(-COUNT // 4) and rep.image_task_cpu_s > 0  # 4 views per task
    assert src._sim is None  # the client rendered nothing
    _assert_same_database(serial_db, tmp_path / "db")
