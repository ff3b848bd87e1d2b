"""Peak memory of the process tree, timers and the run-statistics record."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

import hybrid_mesher
from hybrid_mesher.stats import PeakMemoryMonitor, RunStats, RunTimer, TreeRss, descendants, tree_rss_bytes

MB = 2**20

# Allocates and touches 120 MiB, says so, and holds it until its stdin closes.
CHILD = (
    "import sys\n"
    "block = bytearray(b'\\x01') * (120 * 2**20)\n"
    "print('ready', flush=True)\n"
    "sys.stdin.read()\n"
)


def test_monitor_sees_child_allocation():
    import resource

    # ru_maxrss of the children only grows past the largest child this process ever waited for
    # (earlier tests may have had larger ones): only then is it reported
    earlier_children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024
    with PeakMemoryMonitor(interval=0.01) as mem:
        baseline = mem.sampled_peak_bytes
        child = subprocess.Popen([sys.executable, "-c", CHILD], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                 text=True)
        try:
            assert child.stdout.readline().strip() == "ready"
            # sample while the child holds its memory: no reliance on the thread's timing
            held = mem.sample()
        finally:
            child.communicate("")
    assert child.returncode == 0
    assert held - baseline >= 100 * MB
    assert mem.sampled_peak_bytes >= held
    # the child has exited and been waited for, so RUSAGE_CHILDREN knows its peak too
    if earlier_children < 100 * MB:
        assert mem.maxrss_children_bytes >= 100 * MB
    assert mem.peak_bytes >= mem.sampled_peak_bytes
    assert mem.peak_mb == mem.peak_bytes / MB
    assert mem.samples >= 3  # entry, the explicit one, exit


def test_monitor_background_thread_samples():
    with PeakMemoryMonitor(interval=0.005) as mem:
        baseline = mem.sampled_peak_bytes
        block = bytearray(b"\x01") * (50 * MB)
        # wait (bounded) until the thread, not this test, has recorded the allocation
        deadline = time.monotonic() + 10
        while mem.sampled_peak_bytes < baseline + 40 * MB and time.monotonic() < deadline:
            time.sleep(0.005)
        seen = mem.sampled_peak_bytes
        del block
    assert seen >= baseline + 40 * MB
    # the OS peak (this process alone) counts only if it grew during the block; the sampled
    # one covers the whole process tree, so neither bounds the other
    assert mem.peak_bytes >= max(seen, mem.maxrss_self_bytes)


def test_tree_rss_of_gone_process_is_zero():
    import psutil

    child = subprocess.Popen([sys.executable, "-c", "pass"])
    proc = psutil.Process(child.pid)
    child.wait()
    assert tree_rss_bytes(proc) == 0


def test_tree_rss_counts_the_children_found_before():
    import psutil

    # a child that holds 60 MB until its stdin closes
    code = "import sys; b = bytearray(b'x') * (60 * 2**20); print('ready', flush=True); sys.stdin.read()"
    child = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        me = psutil.Process()
        found = descendants(me)
        assert child.pid in [p.pid for p in found]
        own = tree_rss_bytes(me, [])
        with_child = tree_rss_bytes(me, found)
        assert with_child - own >= 50 * MB
        assert abs(tree_rss_bytes(me) - with_child) < 20 * MB  # (searched for again: the same tree)
    finally:
        child.stdin.close()
        child.wait()
    assert child.pid not in [p.pid for p in descendants(me)]


def test_tree_rss_sampler_searches_for_children_on_its_first_call_then_on_schedule():
    import psutil

    code = "import sys; b = bytearray(b'x') * (60 * 2**20); print('ready', flush=True); sys.stdin.read()"
    child = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        me = psutil.Process()
        alone = TreeRss(me)(search_children=False)  # (none searched for yet)
        sampler = TreeRss(me)
        assert sampler() - alone >= 50 * MB  # the first call searches
        assert sampler() - alone >= 50 * MB  # later ones keep what it found
    finally:
        child.stdin.close()
        child.wait()


def test_monitor_rejects_bad_interval():
    with pytest.raises(ValueError):
        PeakMemoryMonitor(interval=0)


def test_run_timer_phases():
    timer = RunTimer()
    with timer.phase("read"):
        sum(range(1000))
    with timer.phase("read"):
        pass
    timer.add("write", 1.5)
    timer.add("write", 0.25)
    assert set(timer.phases) == {"read", "write"}
    assert timer.phases["read"] >= 0.0
    assert timer.phases["write"] == 1.75
    assert timer.wall_time_s >= timer.phases["read"]
    assert timer.cpu_time_s >= 0.0
    with pytest.raises(RuntimeError), timer.phase("fail"):
        raise RuntimeError
    assert "fail" in timer.phases  # time is kept when the block raises


def test_run_stats_json_and_report():
    stats = RunStats(points=1000, points_used=990, points_dropped=10, triangles=1980, slices=3,
                     diameters=[0.048, 0.072], holes_filled=4, normals_source="estimated", orientation="up",
                     io_time_s={"read": 1.25, "write": 0.5},
                     cpu_time_s=3.0, wall_time_s=2.0, peak_memory_mb=123.45)
    assert stats.version == hybrid_mesher.__version__
    assert stats.faces_per_point == 2.0
    d = json.loads(stats.to_json())
    assert list(d) == ["points", "points_used", "points_dropped", "points_filtered", "triangles", "slices", "diameters",
                       "points_reached", "points_inserted", "holes_filled", "normals_source", "orientation", "height_field", "io_time_s", "cpu_time_s", "wall_time_s", "peak_memory_mb", "version",
                       "faces_per_point"]
    assert d["io_time_s"] == {"read": 1.25, "write": 0.5}
    assert d["faces_per_point"] == 2.0
    assert stats.to_json() == stats.to_json()  # stable text
    assert stats.format_report().splitlines() == [
        "points        1,000 read, 990 used, 10 dropped",
        "triangles     1,980 (2.00 per point)",
        "slices        3",
        "diameters     0.048, 0.072",
        "holes filled  4",
        "normals       estimated, facing up",
        "I/O time      read 1.25 s, write 0.50 s",
        "CPU time      3.00 s",
        "wall time     2.00 s",
        "peak memory   123.5 MiB",
        f"version       {hybrid_mesher.__version__}",
    ]


def test_run_stats_defaults_and_record():
    stats = RunStats()
    assert stats.faces_per_point == 0.0
    assert "diameters     -" in stats.format_report()
    assert "normals       -" in stats.format_report()
    reached = RunStats(diameters=[0.5, 0.75], points_reached=[1200, 34], points_inserted=5)
    assert "diameters     0.5, 0.75 (points reached 1,200, 34; 5 inserted)" in reached.format_report()
    timer = RunTimer()
    timer.add("read", 2.0)
    with PeakMemoryMonitor() as mem:
        pass
    assert stats.record(timer, mem) is stats
    assert stats.io_time_s == {"read": 2.0, "write": 0.0}
    assert stats.peak_memory_mb == mem.peak_mb > 0
    assert stats.wall_time_s >= 0 and stats.cpu_time_s >= 0


def test_peak_before_the_block_is_not_counted():
    """A lifetime ru_maxrss set before the block (as inherited from a large parent) must not
    become the block's peak."""
    import numpy as np

    big = np.ones(300 * 2**20 // 8)  # 300 MiB touched, then released
    big.sum()
    del big
    with PeakMemoryMonitor() as mem:
        small = np.ones(10 * 2**20 // 8)
        small.sum()
    assert mem.maxrss_self_bytes == 0 or mem.maxrss_self_bytes <= mem.sampled_peak_bytes + 64 * 2**20
    assert mem.peak_bytes < mem.sampled_peak_bytes + 64 * 2**20
