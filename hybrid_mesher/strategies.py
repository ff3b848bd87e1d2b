"""One file-to-file entry point over the three ways to run the pipeline.

:func:`mesh` picks the strategy for its inputs and options (:func:`choose_strategy`) and
calls its driver: a scan set (:func:`hybrid_mesher.scans.mesh_scans`), sliced
(:func:`hybrid_mesher.streaming.mesh_file_streaming`) or in core
(:func:`hybrid_mesher.files.mesh_file`). All three check the output path before any work,
time the run under the peak-memory monitor, write the input's vertex properties
(:func:`hybrid_mesher.files.output_vertices`) through a temporary file, say array errors of
their file, and return a :class:`~hybrid_mesher.stats.RunStats` with their own details.
"""

from __future__ import annotations

import enum
import logging
import os
from collections.abc import Sequence
from typing import Any

from .config import Settings
from .errors import ConfigError
from .io.filters import PointFilter
from .io.inputs import is_scan_set_file
from .stats import ProgressCallback, RunStats

__all__ = ["Strategy", "choose_strategy", "mesh"]

logger = logging.getLogger(__name__)


class Strategy(str, enum.Enum):
    """How a run holds its cloud."""

    #: the whole cloud in memory
    IN_CORE = "in core"
    #: one slice and its overlap per task (out of core)
    SLICED = "sliced"
    #: several scans, merged in memory
    SCAN_SET = "scan set"


def choose_strategy(input_paths: Sequence[str | os.PathLike], *, n_slices: int | None = None,
                    memory_limit: int | None = None, executor: Any = None) -> Strategy:
    """The strategy for these inputs: a scan set for several inputs or a scan-set file,
    sliced when slices, a memory limit or an executor are given or the cloud would not fit
    in memory, else in core.

    Raises
    ------
    ConfigError
        Slices or an executor asked for a scan set.
    """
    paths = [os.fspath(p) for p in input_paths]
    if len(paths) > 1 or is_scan_set_file(paths[0]):
        if n_slices is not None or executor is not None:
            raise ConfigError.naming("$n_slices and an executor need a single input cloud; scan sets are meshed in core")
        return Strategy.SCAN_SET
    from .streaming.plan import needs_streaming  # (the slice tasks are loaded only to slice)

    if executor is not None or n_slices is not None or memory_limit is not None or needs_streaming(paths[0]):
        return Strategy.SLICED
    return Strategy.IN_CORE


def mesh(
    input_paths: Sequence[str | os.PathLike],
    output_path: str | os.PathLike,
    settings: Settings | None = None,
    *,
    strategy: Strategy | None = None,
    ascii: bool = False,
    progress: ProgressCallback | None = None,
    workers: int = 1,
    point_filter: PointFilter | None = None,
    n_slices: int | None = None,
    memory_limit: int | None = None,
    executor: Any = None,
    workspace: str | os.PathLike | None = None,
) -> tuple[RunStats, Strategy]:
    """Mesh ``input_paths`` into the PLY mesh ``output_path`` by ``strategy`` (default:
    :func:`choose_strategy`); returns the run's statistics and the strategy it took.

    The sliced options (``n_slices``, ``memory_limit``, ``executor``, ``workspace``) are
    those of :func:`~hybrid_mesher.streaming.mesh_file_streaming`; a scan set takes no
    ``point_filter`` and meshes in this process.

    Raises
    ------
    InputError, OutputError, ConfigError, ReconstructionError
    """
    if strategy is None:
        strategy = choose_strategy(input_paths, n_slices=n_slices, memory_limit=memory_limit, executor=executor)
    first = os.fspath(input_paths[0])
    if strategy == Strategy.SCAN_SET:
        if point_filter is not None:
            raise ConfigError.naming("$classes and $returns need a single input cloud, not a scan set")
        from .scans import mesh_scans  # numba kernels of its own: loaded only for scan sets

        return mesh_scans(list(input_paths), output_path, settings, ascii=ascii, progress=progress), strategy
    if strategy == Strategy.SLICED:
        from .streaming import mesh_file_streaming

        stats = mesh_file_streaming(
            first, output_path, settings, n_slices=n_slices, memory_limit=memory_limit, ascii=ascii,
            progress=progress, workers=workers, point_filter=point_filter, executor=executor, workspace=workspace,
        )
        return stats, strategy
    from .files import mesh_file

    stats = mesh_file(first, output_path, settings, ascii=ascii, progress=progress, workers=workers,
                      point_filter=point_filter)
    return stats, strategy
