"""Bounded-memory bakes: chunking never changes a number (bake.chunks), the streamed entry
writer writes the bytes ``save`` writes (cache.stream), and the memory limit picks the chunks."""

import json
from dataclasses import dataclass

import numpy as np
import pytest

from translume.bake import chunks as ck
from translume.bake.transport import allocate_terms
from translume.cache.store import CacheStore
from translume.cache.stream import StreamWriter


def _entry_body(path):
    """The header's meta and array table plus the data bytes: everything but ``created``,
    ``key`` and the offsets (which move with the length of ``created``'s text)."""
    raw = path.read_bytes()
    n = int.from_bytes(raw[16:24], "little")
    head = json.loads(raw[40:40 + n])
    rows = [{k: v for k, v in a.items() if k != "offset"} for a in head["arrays"]]
    data = b"".join(raw[a["offset"]:a["offset"] + a["stored_nbytes"]] for a in head["arrays"])
    return head["meta"], rows, data


def test_streamed_entry_equals_saved_entry(tmp_path):
    store = CacheStore(tmp_path)
    rng = np.random.default_rng(1)
    arrays = {"a": rng.normal(size=(1000, 3)).astype(np.float32),
              "idx": (rng.integers(0, 100, size=50000)).astype(np.uint16),
              "noise": rng.integers(0, 255, size=777).astype(np.uint8),  # zlib would grow it: raw
              "empty": np.zeros((0, 3), np.int8)}
    saved = store.save("x", "ab" * 10, arrays, {"m": 1}, compress={"idx", "noise"})
    with StreamWriter(store, "x", "cd" * 10, compress={"idx", "noise"}) as w:
        for name, a in arrays.items():
            w.declare(name, a.dtype, a.shape[1:])
            for lo in range(0, len(a), 333):
                w.append(name, a[lo:lo + 333])
        streamed = w.commit({"m": 1})
    assert _entry_body(saved.path) == _entry_body(streamed.path)
    loaded = store.load("x", "cd" * 10)
    for name, a in arrays.items():
        np.testing.assert_array_equal(loaded.arrays[name], a)
        np.testing.assert_array_equal(streamed.arrays[name], a)
    leftovers = sorted(p.name for p in streamed.path.parent.iterdir())
    assert leftovers == ["cdcdcdcdcdcdcdcdcdcd.lock", "cdcdcdcdcdcdcdcdcdcd.tlc"]


def test_aborted_stream_leaves_nothing(tmp_path):
    store = CacheStore(tmp_path)
    with pytest.raises(RuntimeError):
        with StreamWriter(store, "x", "ef" * 10) as w:
            w.put("a", np.arange(10))
            raise RuntimeError("stop")
    assert store.load("x", "ef" * 10) is None
    assert not any(p.suffix == ".tmp" for p in tmp_path.rglob("*"))


@dataclass
class _Integ:
    size: int = 6144


def _candidates(rng, n, k, ties):
    count = rng.integers(0, k + 1, size=n)
    val = rng.normal(size=(n, k, 3)).astype(np.float32)
    if ties:  # few distinct values: many ties at any threshold
        val = np.round(val * 2) / 2
    val[np.arange(k)[None, :] >= count[:, None]] = 0
    return count, val


@pytest.mark.parametrize("ties", [False, True])
@pytest.mark.parametrize("terms", [4, 16, 40])
def test_chunked_allocation_is_exact(ties, terms):
    rng = np.random.default_rng(terms + ties)
    n, k = 3001, 32
    count, val = _candidates(rng, n, k, ties)
    want = allocate_terms(count, val, terms, terms // 4)
    job = ck.TransportJob(_Integ(), k, True, terms, 8, None)
    for chunk in (n, 1000, 257):
        parts = [ck.Candidates(lo, count[lo:hi], np.zeros((hi - lo, k), np.int32), val[lo:hi], 0.0, 0.0)
                 for lo, hi in ck.spans(n, chunk)]
        stats = [ck.candidate_stats(job, c) for c in parts]
        sels = ck.select_threshold(stats, lambda high: [ck.candidate_low_hist(job, c, high) for c in parts], terms)
        got = np.concatenate([ck.keep_mask(job, c, s) for c, s in zip(parts, sels)])
        np.testing.assert_array_equal(got, want, err_msg=f"chunk {chunk}")


def test_chunked_packing_keeps_the_dither():
    from translume.bake.transport_kernels import pack_sparse_parallel

    rng = np.random.default_rng(5)
    n, k = 900, 24
    idx = np.tile(np.arange(k, dtype=np.int32), (n, 1))
    val = rng.normal(size=(n, k, 3)).astype(np.float32)
    whole = pack_sparse_parallel(idx, val, 8, 6144, 11)
    parts = [pack_sparse_parallel(idx[lo:hi], val[lo:hi], 8, 6144, ck.shifted_seed(11, lo, val))
             for lo, hi in ck.spans(n, 250)]
    np.testing.assert_array_equal(np.concatenate([p.q for p in parts]), whole.q)
    np.testing.assert_array_equal(np.concatenate([p.scale for p in parts]), whole.scale)


@pytest.mark.parametrize("material", ["skin1", "ketchup"])
def test_chunked_single_matches_the_whole_pass(material):
    """Vertex chunks of whole parts give single_transport's vectors, dither and colour decision."""
    from translume.assets.materials import get_material
    from translume.bake.phase import factor_phase
    from translume.bake.single import refinement_rows, single_transport
    from translume.bake.transport import concat_sparse

    rng = np.random.default_rng(2)
    n = 2 * ck.SINGLE_PART + 1500
    vis16 = rng.integers(0, 256, size=(n, 192), dtype=np.uint8)
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    thick = rng.uniform(0.1, 20, size=n).astype(np.float32)
    mat = get_material(material)
    factors = factor_phase(mat.g, 3, mat.eta)
    # a random edge refinement (ascending texels per vertex, any sub-ray bits)
    counts = rng.integers(0, 40, size=n)
    sub = (np.concatenate([[0], np.cumsum(counts)]),
           np.concatenate([np.sort(rng.choice(1536, c, replace=False)) for c in counts]).astype(np.uint16),
           rng.integers(0, 16, size=int(counts.sum())).astype(np.uint8))
    report = {}
    ss, bl, sky = single_transport(vis16, nrm, thick, mat, factors, 4, 16, 32, 8, 7, report=report, refinement=sub,
                                   allocation="adaptive")
    job = ck.SingleJob(nrm, mat, factors, 4, 16, 32, 8, 7, 32, "adaptive")
    spans = ck.spans(n, 2 * ck.SINGLE_PART)
    vis = {(lo, hi): (vis16[lo:hi], *refinement_rows(*sub, lo, hi)) for lo, hi in spans}
    res = [ck.single_chunk(job, vis[lo, hi], thick[lo:hi], (lo, hi)) for lo, hi in spans]
    factored, err = ck.colour_decision([f for r in res for f in r[1]])
    assert factored == report["colour_factored"]
    assert [round(float(e), 6) for e in err] == report["colour_fit_error"]
    got_ss = concat_sparse([r[2] for r in res]) if factored else \
        concat_sparse([ck.single_rgb_chunk(job, vis[lo, hi], thick[lo:hi], (lo, hi)) for lo, hi in spans])
    got_bl = concat_sparse([r[3] for r in res])
    np.testing.assert_array_equal(np.concatenate([r[4] for r in res]), sky)
    assert sky.any()  # random visibility: some vertices store T - A
    for a, b in ((got_ss, ss), (got_bl, bl)):
        for name in ("offsets", "index", "q", "scale"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.mark.parametrize("vertices", [10_082, 39_762, 150_152, 600_608, 1_201_250])
def test_a_cluster_splits_vertex_visibility_evenly_over_its_workers(vertices):
    """The single stage's chunks are whole parts of SINGLE_PART vertices, at least 4 per
    worker where the mesh has the parts (5 chunks of 8192 at 40k vertices left one of two
    workers idle for a third of the stage); vertex visibility, per vertex, gets a multiple
    of the workers, at least 4 each, none larger than a single chunk.  One process keeps
    one chunk size for both."""
    one = ck.plan_chunks(12 << 30, vertices, 256)
    assert one.vertex_visibility_chunk == one.single_chunk
    for workers in (2, 3):
        plan = ck.plan_chunks(6 << 30, vertices, 256, workers=workers)
        n = len(ck.spans(vertices, plan.vertex_visibility_chunk))
        assert n % workers == 0 and n >= 4 * workers, (vertices, workers, n)
        assert plan.vertex_visibility_chunk <= plan.single_chunk
        assert plan.single_chunk % ck.SINGLE_PART == 0
        assert len(ck.spans(vertices, plan.single_chunk)) >= min(4 * workers, -(-vertices // ck.SINGLE_PART))
        sizes = [hi - lo for lo, hi in ck.spans(vertices, plan.vertex_visibility_chunk)]
        assert max(sizes) - min(sizes) <= max(sizes) // n + 1  # the last one is not a stub
        assert plan.report()["visibility_chunk"] == plan.vertex_visibility_chunk


def test_memory_limit_sets_the_chunks():
    small = ck.plan_chunks(1 << 30, 1_200_000, 256)
    big = ck.plan_chunks(8 << 30, 1_200_000, 256)
    assert 1024 <= small.vertex_chunk < big.vertex_chunk
    assert small.single_chunk % ck.SINGLE_PART == 0
    assert ck.parse_memory("4G") == 4 << 30 and ck.parse_memory("512M") == 512 << 20
    for bad in ("lots", "-1G", "1K"):
        with pytest.raises(ValueError):
            ck.parse_memory(bad)


@pytest.mark.parametrize("single_terms, terms, phase_terms", [(32, 128, 9), (64, 256, 3)])
def test_the_plan_counts_the_single_kernels_output_as_it_is_allocated(monkeypatch, single_terms, terms,
                                                                      phase_terms):
    """single_part_bytes (what plan_chunks holds back for the single stage) is the kernel's own
    output per part, at the defaults and at larger --single-terms / --terms (which it
    under-counted when it was a constant of the defaults); more of it leaves smaller chunks."""
    import translume.bake.single_kernels as sk
    from translume.assets.materials import get_material
    from translume.bake.phase import factor_phase
    from translume.bake.single import empty_refinement

    mat = get_material("paper-teapot")
    factors = factor_phase(mat.g, phase_terms, mat.eta)  # at most phase_terms (8 of 9 at g = 0.5)
    seen = []
    real = sk.single_kernel

    def spy(*a):
        out = real(*a)
        seen.append((len(a[0]), sum(x.nbytes for x in (out[1], out[2], out[4], out[5]))))
        return out

    monkeypatch.setattr(sk, "single_kernel", spy)
    rng = np.random.default_rng(5)
    n = 40
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    job = ck.SingleJob(nrm, mat, factors, 0, single_terms, min(terms, 1536), 8, 3, 32, "adaptive")
    vis = (rng.integers(0, 256, size=(n, 192), dtype=np.uint8), *empty_refinement(n))
    ck.single_chunk(job, vis, rng.uniform(1, 20, size=n), (0, n))
    (rows, nbytes), = seen
    assert nbytes * ck.SINGLE_PART == ck.single_part_bytes(single_terms, terms, factors.terms, "adaptive") * rows
    want = ck.single_part_bytes(single_terms, terms, phase_terms, "adaptive")  # what the bake plans for
    assert want >= nbytes * ck.SINGLE_PART // rows
    assert (want == ck.single_part_bytes()) == ((single_terms, terms, phase_terms) == (32, 128, 9))
    # more output per part leaves a smaller single chunk under a limit that binds
    base = ck.plan_chunks(1200 << 20, 100_000, 256)
    assert base == ck.plan_chunks(1200 << 20, 100_000, 256, single_bytes=ck.single_part_bytes())
    big = ck.plan_chunks(1200 << 20, 100_000, 256, single_bytes=ck.single_part_bytes(128, 128, 9))
    assert ck.SINGLE_PART <= big.single_chunk < base.single_chunk and big.vertex_chunk == base.vertex_chunk


@pytest.mark.slow
def test_bake_many_bakes_then_skips(tmp_path, capsys):
    from translume.app.cli import main

    scenes = tmp_path / "scenes"
    scenes.mkdir()
    for mat in ("skin1", "marble"):
        (scenes / f"{mat}.toml").write_text(f'mesh = "teapot-small"\n[material]\npreset = "{mat}"\n'
                                            "[bake]\nmax_samples = 300\nsingle = false\n")
    cache = str(tmp_path / "cache")
    assert main(["bake-many", str(scenes), "--cache-dir", cache, "--json"]) == 0
    rows = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [r.get("cache_hit") for r in rows[:2]] == [False, False]
    assert rows[2]["summary"] == {"scenes": 2, "baked": 2, "cached": 0, "failed": 0}
    listing = tmp_path / "list.toml"
    listing.write_text('scenes = ["scenes/marble.toml", "scenes/skin1.toml"]\n')
    assert main(["bake-many", str(listing), "--cache-dir", cache, "--json"]) == 0
    rows = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert rows[2]["summary"]["cached"] == 2


@pytest.mark.parametrize("text, message", [
    ("scenes = []\n", "non-empty list"),
    ('scenes = ["missing.toml"]\n', "does not exist"),
    ('scenes = ["a.toml"]\nextra = 1\n', "unknown key"),
    ("scenes = [\n", "not a readable TOML"),
])
def test_bake_many_bad_lists_are_one_line(tmp_path, capsys, text, message):
    from translume.app.cli import main

    (tmp_path / "a.toml").write_text('mesh = "teapot-small"\n')
    bad = tmp_path / "list.toml"
    bad.write_text(text)
    assert main(["bake-many", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


@pytest.mark.parametrize("fields", [dict(single_chunk=1000), dict(single_chunk=1536), dict(single_chunk=0),
                                    dict(vertex_chunk=0), dict(sample_chunk=-1), dict(workers=0)])
def test_a_chunk_plan_that_splits_single_parts_or_has_empty_chunks_is_refused(fields):
    """Single scattering's dither seeds and colour sums are per part of SINGLE_PART
    vertices: a caller's plan whose single chunk splits a part would change the entry.
    An empty chunk would fail mid-bake. Both are refused when the plan is made."""
    args = dict(memory_limit=0, vertex_chunk=1024, single_chunk=2048, sample_chunk=512)
    ck.ChunkPlan(**args)
    with pytest.raises(ValueError, match="chunk plan"):
        ck.ChunkPlan(**{**args, **fields})
