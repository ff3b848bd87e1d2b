"""Slice planning, ownership, overlap membership, bounds pass and bucketing to slice files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import plyfile
import psutil
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hybrid_mesher.errors import ConfigError, InputError
from hybrid_mesher.io.chunked import PlyVertexSource
from hybrid_mesher.config import parse_size
from hybrid_mesher.streaming.bounds import Bounds, GrowingHistogram, scan_bounds
from hybrid_mesher.streaming.plan import (
    DEFAULT_MEMORY_SHARE,
    MAX_SLICES,
    SlicePlan,
    default_memory_limit,
    plan_slices,
    plan_slices_from_histogram,
)
from hybrid_mesher.streaming.workspace import bucket_points, load_slice, slice_workspace

# ---------------------------------------------------------------- sizes


@pytest.mark.parametrize(
    "text, expected",
    [
        ("1000000", 1_000_000),
        (123, 123),
        ("512MB", 512 * 10**6),
        ("512mb", 512 * 10**6),
        ("2GB", 2 * 10**9),
        ("1.5GiB", 3 * 2**29),
        ("1.5 GiB", 3 * 2**29),
        ("64KiB", 65536),
        ("10kb", 10_000),
        ("3M", 3 * 2**20),
        ("2g", 2 * 2**30),
        ("1TB", 10**12),
        ("7B", 7),
        (" 42 ", 42),
        (".5KB", 500),
    ],
)
def test_parse_size(text, expected):
    assert parse_size(text) == expected


@pytest.mark.parametrize(
    "text, message",
    [
        ("", "$memory_limit: cannot read '' as a size; expected a number with an optional unit, "
             "e.g. 512MB, 2GB, 1.5GiB or 1000000 (bytes)"),
        ("lots", "$memory_limit: cannot read 'lots' as a size; expected a number with an optional unit, "
                 "e.g. 512MB, 2GB, 1.5GiB or 1000000 (bytes)"),
        ("-1GB", "$memory_limit: cannot read '-1GB' as a size; expected a number with an optional unit, "
                 "e.g. 512MB, 2GB, 1.5GiB or 1000000 (bytes)"),
        ("1.2.3MB", "$memory_limit: cannot read '1.2.3MB' as a size; expected a number with an optional unit, "
                    "e.g. 512MB, 2GB, 1.5GiB or 1000000 (bytes)"),
        ("5 parsecs", "$memory_limit: unknown unit 'parsecs' in '5 parsecs'; "
                      "use B, KB, MB, GB, TB, KiB, MiB, GiB or TiB"),
        ("0", "$memory_limit must be positive, got '0'"),
        ("0.1B", "$memory_limit must be positive, got '0.1B'"),
        (0, "$memory_limit must be positive, got 0"),
    ],
)
def test_parse_size_errors(text, message):
    """The library names the option by its keyword, the command line by its flag."""
    with pytest.raises(ConfigError) as e:
        parse_size(text)
    assert str(e.value) == message.replace("$memory_limit", "memory_limit")
    assert e.value.said_with(lambda name: "--" + name.replace("_", "-")) == message.replace("$memory_limit", "--memory-limit")


def test_parse_size_option_name():
    with pytest.raises(ConfigError, match=r"^budget: ") as e:
        parse_size("x", option="budget")
    assert e.value.said_with(lambda name: f"--{name}").startswith("--budget: ")


def test_default_memory_limit_is_a_share_of_available():
    before = psutil.virtual_memory().available
    limit = default_memory_limit()
    after = psutil.virtual_memory().available
    lo, hi = sorted((before, after))
    assert DEFAULT_MEMORY_SHARE * lo * 0.9 <= limit <= DEFAULT_MEMORY_SHARE * hi * 1.1
    assert default_memory_limit(0.25) < limit


# ---------------------------------------------------------------- planning


def brute_core(plan: SlicePlan, c: np.ndarray) -> np.ndarray:
    """(k, s) bool: core membership straight from the documented definition."""
    e = plan.edges
    m = (c[:, None] >= e[None, :-1]) & (c[:, None] < e[None, 1:])
    m[:, -1] |= c == e[-1]
    m[:, 0] |= c < e[0]  # outside the bounds: nearest end slice
    m[:, -1] |= c > e[-1]
    return m


def brute_extended(plan: SlicePlan, c: np.ndarray) -> np.ndarray:
    rng = np.array([plan.extended_range(i) for i in range(plan.n_slices)])
    return (c[:, None] >= rng[None, :, 0]) & (c[:, None] <= rng[None, :, 1])


def check_plan(plan: SlicePlan, lo: np.ndarray, hi: np.ndarray, coords: np.ndarray) -> None:
    assert plan.axis == int(np.argmax(hi - lo))
    e = plan.edges
    assert e[0] == lo[plan.axis]
    if hi[plan.axis] > lo[plan.axis]:
        assert e[-1] == hi[plan.axis]
    assert np.all(np.diff(e) > 0)  # cores tile [lo, hi] with no gap and no overlap
    assert plan.n_slices == len(e) - 1
    for i in range(plan.n_slices - 1):
        assert plan.core_range(i)[1] == plan.core_range(i + 1)[0]
    # probe the edges themselves and their float neighbours, where off-by-one bugs live
    probes = np.concatenate([coords, e, np.nextafter(e, -np.inf), np.nextafter(e, np.inf)])
    core = brute_core(plan, probes)
    assert np.all(core.sum(axis=1) == 1)  # every coordinate owned by exactly one core
    owner = plan.slice_of(probes)
    np.testing.assert_array_equal(owner, np.argmax(core, axis=1))
    first, last = plan.slices_touching(probes)
    ext = brute_extended(plan, probes)
    idx = np.arange(plan.n_slices)[None, :]
    np.testing.assert_array_equal((idx >= first[:, None]) & (idx <= last[:, None]), ext)
    assert np.all((first <= owner) & (owner <= last))
    # the overlap band really reaches `overlap` past each core edge
    for i in range(1, plan.n_slices):
        lo_i, _ = plan.extended_range(i)
        assert lo_i <= e[i] - plan.overlap * (1 - 1e-12)


finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)


@settings(max_examples=150, deadline=None, derandomize=True, database=None)
@given(
    lo=st.tuples(finite, finite, finite),
    ext=st.tuples(st.floats(0, 1e3), st.floats(0, 1e3), st.floats(0, 1e3)),
    n_slices=st.integers(1, 40),
    overlap_frac=st.floats(0, 0.5),
    seed=st.integers(0, 2**31),
)
def test_plan_slices_properties(lo, ext, n_slices, overlap_frac, seed):
    lo = np.array(lo)
    hi = lo + np.array(ext)
    overlap = overlap_frac * float(np.max(hi - lo))
    plan = plan_slices(lo, hi, 1000, n_slices=n_slices, bytes_per_point=100, overlap=overlap)
    assert 1 <= plan.n_slices <= n_slices
    a = plan.axis
    coords = np.random.default_rng(seed).uniform(lo[a], hi[a], 200)
    check_plan(plan, lo, hi, coords)


def test_plan_uses_longest_axis_and_equal_widths():
    plan = plan_slices([0, -5, 0], [1, 5, 2], 10, n_slices=4, bytes_per_point=1, overlap=0.5)
    assert plan.axis == 1
    np.testing.assert_allclose(plan.edges, [-5, -2.5, 0, 2.5, 5])
    assert plan.extended_range(1) == (-3.0, 0.5)
    assert plan.extended_range(0) == (-math.inf, -2.0)  # end slices reach outwards without limit


def test_plan_from_memory_limit_is_smallest_fitting_count():
    n, bpp, overlap, length = 1_000_000, 200, 0.01, 10.0
    limit = 50_000_000
    plan = plan_slices([0, 0, 0], [length, 1, 1], n, memory_limit_bytes=limit, bytes_per_point=bpp, overlap=overlap)

    def held(s):  # points in a slice's core plus both bands, evenly spread
        return n / s + 2 * n * overlap / length

    s = plan.n_slices
    assert held(s) * bpp <= limit < held(s - 1) * bpp
    # explicit count wins over the limit
    assert plan_slices([0, 0, 0], [length, 1, 1], n, n_slices=3, memory_limit_bytes=limit,
                       bytes_per_point=bpp, overlap=overlap).n_slices == 3
    # everything fits: one slice
    assert plan_slices([0, 0, 0], [length, 1, 1], n, memory_limit_bytes=10**12,
                       bytes_per_point=bpp, overlap=overlap).n_slices == 1


def test_plan_memory_too_small_for_overlap():
    with pytest.raises(ConfigError) as e:
        plan_slices([0, 0, 0], [10, 1, 1], 1_000_000, memory_limit_bytes=1000, bytes_per_point=100, overlap=1.0)
    assert str(e.value) == (
        "memory_limit of 1000 bytes is too small: the overlap bands alone (width 1) hold about 200000 points"
    )
    # (the command line says the option as its flag)
    assert e.value.said_with(lambda name: "--" + name.replace("_", "-")).startswith("--memory-limit of 1000 bytes")


def test_plan_degenerate_bounds():
    plan = plan_slices([1, 2, 3], [1, 2, 3], 5, n_slices=8, bytes_per_point=1, overlap=0.1)
    assert plan.n_slices == 1
    assert plan.slice_of(np.array([1.0]))[0] == 0
    np.testing.assert_array_equal(plan.slices_touching(np.array([1.0])), [[0], [0]])


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(n_slices=0), f"n_slices must be between 1 and {MAX_SLICES}, got 0"),
        (dict(overlap=-1.0), "slice overlap must be a finite number >= 0, got -1.0"),
        (dict(overlap=math.nan), "slice overlap must be a finite number >= 0, got nan"),
        (dict(bytes_per_point=0), "bytes per point must be positive, got 0"),
        (dict(memory_limit_bytes=0), "memory_limit must be positive, got 0"),
    ],
)
def test_plan_argument_errors(kwargs, message):
    args = dict(bytes_per_point=10, overlap=0.1) | kwargs
    with pytest.raises(ConfigError) as e:
        plan_slices([0, 0, 0], [1, 1, 1], 100, **args)
    assert str(e.value) == message


def test_plan_bad_bounds():
    with pytest.raises(ConfigError, match="slice bounds must be finite"):
        plan_slices([0, 0, 0], [1, np.nan, 1], 100, bytes_per_point=1, overlap=0)


def test_plan_is_frozen():
    plan = plan_slices([0, 0, 0], [1, 1, 1], 100, n_slices=2, bytes_per_point=1, overlap=0)
    with pytest.raises(ValueError):
        plan.edges[0] = 5
    with pytest.raises(AttributeError):
        plan.overlap = 3.0


# ---------------------------------------------------------------- histogram


@settings(max_examples=100, deadline=None, derandomize=True, database=None)
@given(st.lists(st.lists(finite, min_size=0, max_size=30), min_size=1, max_size=8), st.randoms(use_true_random=False))
def test_growing_histogram_is_exact_and_chunking_independent(chunks, rnd):
    h = GrowingHistogram(16)
    for c in chunks:
        h.add(np.array(c, dtype=np.float64))
    values = np.array([v for c in chunks for v in c], dtype=np.float64)
    if len(values) == 0:
        return
    f = h.freeze()
    assert f.counts.sum() == len(values)
    w = f.width
    assert math.frexp(w)[0] == 0.5  # a power of two
    k = np.floor(values / w).astype(np.int64) - round(f.start / w)
    assert k.min() == 0 and k.max() < 16  # first bin holds the minimum; all values in range
    np.testing.assert_array_equal(f.counts, np.bincount(k, minlength=16))
    # resolution: unless at its floor, the width is the smallest that fits
    m, M = values.min(), values.max()
    if w > GrowingHistogram.floor_width(max(abs(m), abs(M))):
        assert math.floor(M / (w / 2)) - math.floor(m / (w / 2)) >= 16
    # the same values in other chunks and another order give the same histogram
    shuffled = values.copy()
    rnd.shuffle(shuffled)
    g = GrowingHistogram(16)
    cuts = sorted(rnd.sample(range(len(values) + 1), min(3, len(values) + 1)))
    for part in np.split(shuffled, cuts):
        g.add(part)
    f2 = g.freeze()
    assert (f2.start, f2.width) == (f.start, f.width)
    np.testing.assert_array_equal(f2.counts, f.counts)


def test_growing_histogram_constant_then_spread():
    h = GrowingHistogram(64)
    h.add(np.full(10, 3.0))
    h.add(np.full(5, 3.0))
    f = h.freeze()
    assert f.counts.sum() == 15 and f.counts[0] == 15
    h.add(np.array([-100.0, 100.0]))
    f = h.freeze()
    assert f.counts.sum() == 17
    assert f.start <= -100 and f.start + 64 * f.width > 100


def make_bounds(points: np.ndarray, n_bins: int = 4096, chunk: int = 1000) -> Bounds:
    hists = [GrowingHistogram(n_bins) for _ in range(3)]
    for s in range(0, len(points), chunk):
        for j in range(3):
            hists[j].add(points[s:s + chunk, j])
    return Bounds(points.min(axis=0), points.max(axis=0), len(points), len(points), 0,
                  tuple(h.freeze() for h in hists))


def clustered_cloud(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = rng.uniform(0, 1, (n, 3)) * [10, 2, 1]
    dense = rng.random(n) < 0.8
    p[dense, 0] = rng.normal(7.0, 0.3, dense.sum()).clip(0, 10)  # 80% of points in a narrow band
    return p


def test_histogram_plan_balances_points():
    p = clustered_cloud(40_000)
    plan = plan_slices_from_histogram(make_bounds(p), n_slices=8, bytes_per_point=1, overlap=0.0)
    check_plan(plan, p.min(axis=0), p.max(axis=0), p[:500, plan.axis])
    counts = np.bincount(plan.slice_of(p[:, 0]), minlength=plan.n_slices)
    assert plan.n_slices == 8
    assert counts.max() <= 1.05 * len(p) / 8
    # the equal-width plan is far from balanced on this cloud
    uniform = plan_slices(p.min(axis=0), p.max(axis=0), len(p), n_slices=8, bytes_per_point=1, overlap=0.0)
    assert np.bincount(uniform.slice_of(p[:, 0]), minlength=8).max() > 2 * len(p) / 8


def test_histogram_plan_fits_memory_limit():
    p = clustered_cloud(40_000, seed=1)
    bpp, overlap, limit = 100, 0.005, 500_000  # room for 5000 points per slice

    def held(plan):
        first, last = plan.slices_touching(p[:, plan.axis])
        return np.array([np.count_nonzero((first <= i) & (i <= last)) for i in range(plan.n_slices)])

    plan = plan_slices_from_histogram(make_bounds(p), memory_limit_bytes=limit, bytes_per_point=bpp, overlap=overlap)
    assert held(plan).max() * bpp <= 1.03 * limit  # the histogram estimate is coarse, not exact
    assert plan.n_slices <= 1.2 * math.ceil(len(p) * bpp / limit)
    # one fewer slice would not fit (by the histogram's estimate, so allow its error)
    fewer = plan_slices_from_histogram(make_bounds(p), n_slices=plan.n_slices - 1, bytes_per_point=bpp,
                                       overlap=overlap)
    assert held(fewer).max() * bpp > 0.97 * limit
    # the equal-width plan, which assumes an even spread, overflows on this cloud
    uniform = plan_slices(p.min(axis=0), p.max(axis=0), len(p), memory_limit_bytes=limit, bytes_per_point=bpp,
                          overlap=overlap)
    assert held(uniform).max() * bpp > 2 * limit


def test_histogram_plan_overlap_too_dense():
    p = clustered_cloud(40_000, seed=2)
    with pytest.raises(ConfigError, match=r"^memory_limit of 100000 bytes is too small: an overlap band pair"):
        plan_slices_from_histogram(make_bounds(p), memory_limit_bytes=100_000, bytes_per_point=100, overlap=0.5)


def test_histogram_plan_degenerate():
    p = np.ones((10, 3))
    plan = plan_slices_from_histogram(make_bounds(p), n_slices=4, bytes_per_point=1, overlap=0.1)
    assert plan.n_slices == 1


# ---------------------------------------------------------------- bounds pass and bucketing


def write_cloud(path: Path, points: np.ndarray, normals: np.ndarray | None = None, *, fmt="binary_little_endian"):
    fields = [("x", "f8"), ("y", "f8"), ("z", "f8")]
    if normals is not None:
        fields += [("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
    fields.append(("intensity", "u2"))
    v = np.zeros(len(points), dtype=fields)
    v["x"], v["y"], v["z"] = points.T
    if normals is not None:
        v["nx"], v["ny"], v["nz"] = normals.T
    el = plyfile.PlyElement.describe(v, "vertex")
    text = fmt == "ascii"
    plyfile.PlyData([el], text=text, byte_order="<" if fmt == "binary_little_endian" else ">").write(str(path))
    return path


def cloud_with_nonfinite(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    p = rng.uniform(-1, 1, (n, 3)) * [5, 1, 2]
    nrm = rng.normal(size=(n, 3)).astype(np.float32)
    bad = rng.choice(n, 17, replace=False)
    p[bad[:6], 0] = np.nan
    p[bad[6:12], 1] = np.inf
    p[bad[12:], 2] = -np.inf
    return p, nrm, np.sort(bad)


def test_scan_bounds(tmp_path):
    p, nrm, bad = cloud_with_nonfinite(3000)
    src = PlyVertexSource(write_cloud(tmp_path / "c.ply", p, nrm))
    b = scan_bounds(src, chunk_points=333)
    ok = np.isfinite(p).all(axis=1)
    np.testing.assert_array_equal(b.lo, p[ok].min(axis=0))
    np.testing.assert_array_equal(b.hi, p[ok].max(axis=0))
    assert (b.n_points, b.n_finite, b.n_nonfinite) == (3000, 3000 - 17, 17)
    for j in range(3):
        assert b.histograms[j].counts.sum() == 3000 - 17


def test_scan_bounds_no_finite_point(tmp_path):
    path = write_cloud(tmp_path / "c.ply", np.full((4, 3), np.nan))
    with pytest.raises(InputError) as e:
        scan_bounds(PlyVertexSource(path))
    assert str(e.value) == f"{path}: no vertex with finite x, y, z (4 vertices)"


@pytest.mark.parametrize("with_normals, fmt", [(True, "binary_little_endian"), (False, "ascii"),
                                               (True, "binary_big_endian")])
@pytest.mark.parametrize("balanced", [False, True])
def test_bucketing_round_trip(tmp_path, with_normals, fmt, balanced):
    p, nrm, bad = cloud_with_nonfinite(2500, seed=4)
    src = PlyVertexSource(write_cloud(tmp_path / "c.ply", p, nrm if with_normals else None, fmt=fmt))
    bounds = scan_bounds(src, chunk_points=401)
    kw = dict(n_slices=6, bytes_per_point=64, overlap=0.4)
    plan = plan_slices_from_histogram(bounds, **kw) if balanced else plan_slices(bounds.lo, bounds.hi, 2500, **kw)
    assert plan.axis == 0
    with slice_workspace(tmp_path) as work:
        files = bucket_points(src, plan, work, chunk_points=97)
        assert [f.index for f in files] == list(range(plan.n_slices))
        finite_idx = np.flatnonzero(np.isfinite(p).all(axis=1))
        owner = plan.slice_of(p[finite_idx, 0])
        first, last = plan.slices_touching(p[finite_idx, 0])
        seen_core = []
        for f in files:
            d = load_slice(f)
            i = f.index
            assert len(d.global_index) == f.n_points and int(d.in_core.sum()) == f.n_core
            assert np.all(np.diff(d.global_index) > 0)  # input order, no duplicates
            # exactly the points whose extended range holds them, core flag from ownership
            expected = finite_idx[(first <= i) & (i <= last)]
            np.testing.assert_array_equal(d.global_index, expected)
            np.testing.assert_array_equal(d.in_core, owner[np.searchsorted(finite_idx, d.global_index)] == i)
            np.testing.assert_array_equal(d.points, p[d.global_index])
            assert d.points.dtype == np.float64 and d.points.shape == (len(expected), 3)
            if with_normals:
                np.testing.assert_array_equal(d.normals, nrm[d.global_index])
            else:
                assert d.normals is None
            seen_core.append(d.global_index[d.in_core])
            # overlap copies lie within the band around the core
            lo_e, hi_e = plan.extended_range(i)
            assert np.all((d.points[:, 0] >= lo_e) & (d.points[:, 0] <= hi_e))
        core_all = np.concatenate(seen_core)
        assert len(core_all) == len(finite_idx)  # every finite point owned exactly once
        np.testing.assert_array_equal(np.sort(core_all), finite_idx)
        assert not np.isin(bad, core_all).any()
        assert sum(f.n_points for f in files) > len(finite_idx)  # there are overlap copies
    assert not work.exists()


def test_bucketing_does_not_depend_on_chunk_size(tmp_path):
    p, nrm, _ = cloud_with_nonfinite(3000, seed=7)
    src = PlyVertexSource(write_cloud(tmp_path / "c.ply", p, nrm))
    outputs = []
    for chunk_points in (61, 3000):
        bounds = scan_bounds(src, chunk_points=chunk_points)
        plan = plan_slices_from_histogram(bounds, n_slices=5, bytes_per_point=64, overlap=0.3)
        with slice_workspace(tmp_path) as work:
            files = bucket_points(src, plan, work, chunk_points=chunk_points)
            outputs.append((plan.edges.tolist(), [f.path.read_bytes() for f in files]))
    assert outputs[0] == outputs[1]


def test_bucketing_many_slices_some_empty(tmp_path):
    rng = np.random.default_rng(5)
    p = np.concatenate([rng.uniform(0, 1, (200, 3)), rng.uniform(9, 10, (200, 3))])
    src = PlyVertexSource(write_cloud(tmp_path / "c.ply", p))
    plan = plan_slices(p.min(axis=0), p.max(axis=0), len(p), n_slices=20, bytes_per_point=1, overlap=0.0)
    with slice_workspace(tmp_path) as work:
        files = bucket_points(src, plan, work, chunk_points=64)
        counts = [f.n_points for f in files]
        assert 0 in counts and sum(counts) == 400  # no overlap: one record per point
        empty = load_slice(files[counts.index(0)])
        assert empty.points.shape == (0, 3)


def test_workspace_removed_on_error_and_interrupt(tmp_path):
    for exc in (RuntimeError, KeyboardInterrupt):
        with pytest.raises(exc):
            with slice_workspace(tmp_path) as work:
                (work / "slice_00000.bin").write_bytes(b"x" * 10)
                raise exc()
        assert not work.exists()
    assert list(tmp_path.iterdir()) == []
