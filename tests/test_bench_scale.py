"""``bench scale``'s bookkeeping, with a stand-in for the bakes: the alternated pairs, the
ratio as the median of the pairs' ratios, the growth exponents of a known power law, and
the cost model's arithmetic."""

import pytest

from translume.app import bench_scale as bs


def test_pairs_alternate_which_mode_runs_first():
    assert bs.pair_order("local:2", 1) == [(0, None), (0, "local:2")]
    assert bs.pair_order("local:2", 3) == [(0, None), (0, "local:2"), (1, "local:2"), (1, None),
                                          (2, None), (2, "local:2")]
    assert bs.pair_order(None, 2) == [(0, None), (1, None)]


def _no_torus(path, n):
    path.write_bytes(b"")
    return n


def _fake_runner(times):
    """A run_one stand-in: seconds from ``times[(vertices, mode)]``, one list per key,
    consumed in call order; records the calls."""
    calls = []

    def run(mesh, material, mode, memory_limit, max_samples, work):
        nv = int(mesh.stem.split("-")[1])
        seconds = times[(nv, mode)].pop(0)
        calls.append((nv, mode))
        return {"seconds": seconds, "samples": 1000, "bytes": nv * 800, "peak_rss": nv * 1000,
                "peak_rss_tree": nv * 2000, "chunks": {}, "stages": {"integration": {"seconds": seconds / 2}}}

    return run, calls


def test_the_cluster_ratio_is_the_median_of_alternated_pairs(monkeypatch):
    monkeypatch.setattr(bs, "write_torus", _no_torus)
    times = {(1000, None): [10.0, 12.0, 20.0], (1000, "local:2"): [11.0, 30.0, 21.0]}
    run, calls = _fake_runner(times)
    out = bs.bench_scale([1000], dask="local:2", pairs=3, runner=run, log=lambda line: None)
    assert calls == [(1000, None), (1000, "local:2"), (1000, "local:2"), (1000, None), (1000, None),
                     (1000, "local:2")]
    # pairs: single 10 / cluster 11, cluster 30 / single 12, single 20 / cluster 21
    (entry,) = out["dask_over_single"]
    assert entry["pair_ratios"] == [1.1, 2.5, 1.05]
    assert entry["ratio"] == 1.1          # the median of the pairs, not 62/42 of the sums
    assert [r["pair"] for r in out["rows"]] == [0, 0, 1, 1, 2, 2]


def test_an_even_count_of_pairs_takes_the_lower_middle_ratio_and_a_repeated_size_runs_once(monkeypatch):
    monkeypatch.setattr(bs, "write_torus", _no_torus)
    times = {(1000, None): [10.0, 10.0, 10.0, 10.0], (1000, "local:2"): [11.0, 14.0, 12.0, 13.0]}
    run, calls = _fake_runner(times)
    out = bs.bench_scale([1000, 1000], dask="local:2", pairs=4, runner=run, log=lambda line: None)
    assert len(calls) == 8                  # the second 1000 is the same torus: not baked again
    (entry,) = out["dask_over_single"]
    assert entry["pair_ratios"] == [1.1, 1.4, 1.2, 1.3] and entry["ratio"] == 1.2


def test_one_pair_reports_the_plain_ratio(monkeypatch):
    monkeypatch.setattr(bs, "write_torus", _no_torus)
    run, _ = _fake_runner({(1000, None): [40.0], (1000, "local:2"): [46.0]})
    out = bs.bench_scale([1000], dask="local:2", runner=run, log=lambda line: None)
    assert out["dask_over_single"] == [{"vertices": 1000, "ratio": 1.15}]


def test_exponents_and_cost_model_of_a_known_power_law(monkeypatch):
    monkeypatch.setattr(bs, "write_torus", _no_torus)
    sizes = [100_000, 400_000, 1_600_000]
    # time ~ n^0.9; per size three runs (pairs=3), the median run, neither the first nor the
    # fastest, is the power law
    times = {(n, None): [3e-3 * n ** 0.9 * 1.5, 3e-3 * n ** 0.9, 3e-3 * n ** 0.9 * 0.8] for n in sizes}
    run, _ = _fake_runner(times)
    out = bs.bench_scale(sizes, dask=None, pairs=3, runner=run, log=lambda line: None)
    assert out["time_exponent"] == pytest.approx(0.9, abs=1e-3)
    assert out["memory_exponent"] == pytest.approx(1.0, abs=1e-3)
    assert "dask_over_single" not in out
    # the cost model: half the bake is the parallel stage (the stand-in's integration)
    m = {row["machines"]: row for row in out["cost_model"]["machines"]}
    total = 3e-3 * sizes[-1] ** 0.9
    assert m[1]["seconds"] == pytest.approx(total, abs=0.06)
    assert m[4]["parallel_s"] == pytest.approx(total / 8, abs=0.06)
    assert m[4]["serial_s"] == pytest.approx(total / 2, abs=0.06)


def test_pairs_below_one_is_refused(capsys):
    from translume.app.cli import main

    assert main(["bench", "scale", "--sizes", "1000", "--pairs", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--pairs" in err[0]
