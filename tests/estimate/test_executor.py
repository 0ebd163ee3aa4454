"""The estimate's per-chunk tasks on an executor: in-process, a local process pool and a
Dask LocalCluster on 127.0.0.1 give the same stored field, in chunk order."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from estimate import EstimateConfig, EstimateError, run_estimate
from estimate._cli import main as estimate_main
from estimate._executor import open_executor
from estimate._stages import _gather_chunk

# A tiny session: 160 x 120, 12 photos (10 used), 200 base faces (32 chunks of 7).
ESTIMATE = dict(
    method="pfa",
    geometry="ground-truth",
    base_faces=200,
    levels=3,
    spacing_px=2.0,
    training_size=1500,
    # Every run gathers on its own executor (a reused gather would compare nothing).
    gather_cache=False,
)


@pytest.fixture(scope="module")
def session(tmp_path_factory, sim_capture):
    return sim_capture(tmp_path_factory.mktemp("executor") / "session", shots=12)


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        host="127.0.0.1",
        processes=True,
        dashboard_address=None,
    ) as cluster:
        yield cluster


def _run(session, **kw):
    result = run_estimate(session, EstimateConfig(**ESTIMATE, **kw), force=True)
    folder = session.path(f"estimate/{result.summary['run']}")
    with np.load(folder / "slf.npz") as z:
        arrays = {k: z[k] for k in z.files}
    return arrays, json.loads((folder / "report.json").read_text())


@pytest.fixture(scope="module")
def in_process(session):
    return _run(session, workers=1)


def _assert_same(result, reference):
    arrays, report = result
    ref_arrays, ref_report = reference
    assert arrays.keys() == ref_arrays.keys()
    for name, ref in ref_arrays.items():
        if ref.dtype.kind in "fc":
            np.testing.assert_allclose(arrays[name], ref, atol=1e-6, rtol=0, err_msg=name)
        else:
            np.testing.assert_array_equal(arrays[name], ref, err_msg=name)
    for key in ("psnr_heldout_db", "psnr_truth_db", "samples", "points"):
        assert report[key] == ref_report[key], key
    drop = lambda v: {k: x for k, x in v.items() if k != "seconds"}  # noqa: E731
    assert drop(report["visibility"]) == drop(ref_report["visibility"])


def test_in_process_is_recorded_and_fits_points(in_process):
    arrays, report = in_process
    executor = report["executor"]
    assert executor["kind"] == "in-process" and executor["workers"] == 1
    assert executor["task_cpu_s"].keys() == {"data lumispheres", "projection"}
    # Enough fitted points in enough chunks that a dropped or moved chunk shows.
    assert report["points"]["fitted"] > 1000
    assert np.unique(arrays["color_coefficients"], axis=0).shape[0] > 100
    for phase in ("gather_s", "train_s", "project_s", "fit_s", "total_s"):
        assert phase in report["seconds"]


def test_a_process_pool_gives_the_in_process_field(session, in_process):
    result = _run(session, workers=2)
    executor = result[1]["executor"]
    assert executor["kind"] == "process-pool" and executor["workers"] == 2
    _assert_same(result, in_process)


def test_a_dask_cluster_gives_the_in_process_field(session, in_process, cluster):
    result = _run(session, scheduler=cluster.scheduler_address)
    executor = result[1]["executor"]
    assert executor["kind"] == "dask" and executor["workers"] == 2
    assert executor["scheduler"] == cluster.scheduler_address
    _assert_same(result, in_process)


def test_the_comparison_sees_a_moved_chunk(in_process):
    """The check above fails if two chunks' results trade places."""
    arrays, report = in_process
    medians = arrays["medians_srgb"].copy()
    half = len(medians) // 2
    swapped = {**arrays, "medians_srgb": np.concatenate([medians[half:], medians[:half]])}
    with pytest.raises(AssertionError):
        _assert_same((swapped, report), in_process)


def _slow(value: int, delay: float) -> int:
    time.sleep(delay)
    return value


@pytest.mark.parametrize("where", ["pool", "dask"])
def test_results_come_in_chunk_order_and_errors_name_the_chunk(where, request, tmp_path):
    if where == "dask":
        address = request.getfixturevalue("cluster").scheduler_address
        executor = open_executor(scheduler=address)
    else:
        executor = open_executor(2)
    with executor:
        # Earlier chunks finish last; more chunks than the window of in-flight tasks.
        tasks = [(c, (c, 0.05 * (6 - c))) for c in range(7)]
        assert list(executor.map(_slow, tasks, label="test")) == list(range(7))
        missing = str(tmp_path / "no-such-spill")
        bad = [(0, (missing, 0, 0, 1)), (5, (missing, 5, 0, 1))]
        with pytest.raises(EstimateError, match=r"data lumispheres chunk 0: .*no-such-spill"):
            list(executor.map(_gather_chunk, bad, label="data lumispheres"))


def test_an_unreachable_scheduler_fails_fast_and_names_it(session, capsys):
    started = time.perf_counter()
    code = estimate_main(
        [str(session.root), "--geometry", "ground-truth", "--base-faces", "200", "--levels",
         "3", "--spacing-px", "2", "--scheduler", "tcp://127.0.0.1:1", "--force"]
    )  # fmt: skip
    assert code == 1
    assert "tcp://127.0.0.1:1" in capsys.readouterr().err
    assert time.perf_counter() - started < 30


def test_bad_workers_are_usage_errors(session, capsys):
    assert estimate_main([str(session.root), "--workers", "0"]) == 2
    assert "--workers" in capsys.readouterr().err
    args = [str(session.root), "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"]
    assert estimate_main(args) == 2
    with pytest.raises(EstimateError, match="workers: expected an integer >= 1"):
        EstimateConfig(geometry="ground-truth", workers=0)
