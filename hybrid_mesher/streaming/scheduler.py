"""Steps with declared dependencies, run on an executor as their inputs become ready.

A streamed run is a small graph: the first pass's normals of every slice (no
dependencies), the orientation the driver decides from all of them (run here, in the
driver), the even slices (after the orientation), and the odd slices (after both even
neighbours). :class:`TaskGraph` holds the steps in a fixed order of preference and
submits every step whose dependencies are done, at most the executor's capacity at a
time; which step finishes first never matters, as a step's task is built only once its
dependencies' results are in.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Collection, Hashable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

from .executors import SliceExecutor, TaskFunction, first_completed, task_result
from .tasks import SliceTask

__all__ = ["Step", "TaskGraph"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Step:
    """One step of a :class:`TaskGraph`.

    Attributes
    ----------
    key : hashable
        Names the step (e.g. ``("mesh", 3)``).
    needs : tuple
        Keys of the steps that must be done before this one starts.
    make : callable
        Called once the needs are done: ``() -> (fn, task)`` for a task run on the
        executor, or, for a ``local`` step, ``() -> result`` (the step itself, run in
        the driver).
    local : bool
        Run in the driver, not on the executor (and not counted in its capacity).
    """

    key: Hashable
    needs: tuple[Hashable, ...]
    make: Callable[[], Any]
    local: bool = False


class TaskGraph:
    """Steps in order of preference, each with the keys of the steps it needs.

    Parameters
    ----------
    name : str
        Names the run in messages (the input file).
    """

    def __init__(self, name: str = "") -> None:
        self.name = name
        self._steps: list[Step] = []
        self._keys: set[Hashable] = set()

    def add(self, key: Hashable, needs: Collection[Hashable] = (),
            make: Callable[[], tuple[TaskFunction, SliceTask]] | Callable[[], Any] | None = None, *,
            local: bool = False) -> None:
        """Add a step (the steps it needs may be added later, before :meth:`run`).

        Raises
        ------
        ValueError
            A repeated key, or nothing to run.
        """
        if key in self._keys:
            raise ValueError(f"step {key!r} is already in the graph")
        if make is None:
            raise ValueError(f"step {key!r} has nothing to run")
        self._steps.append(Step(key, tuple(needs), make, local))
        self._keys.add(key)

    def __len__(self) -> int:
        return len(self._steps)

    def run(self, executor: SliceExecutor, on_done: Callable[[Hashable, Any], None]) -> None:
        """Run every step, each once its needs are done; ``on_done(key, result)`` for each
        as it finishes (in the driver, one at a time).

        Of the steps that are ready, the first added is submitted first; at most
        ``executor.capacity`` tasks are in flight. The steps that finish together are
        handed to ``on_done`` in the order they were added.
        """
        for step in self._steps:
            missing = [k for k in step.needs if k not in self._keys]
            if missing:
                raise ValueError(f"step {step.key!r} needs {missing[0]!r}, which is not in the graph")
        wait_for = getattr(executor, "wait", None) or first_completed
        order = {step.key: n for n, step in enumerate(self._steps)}
        todo = list(self._steps)
        done: set[Hashable] = set()
        in_flight: dict[Future, Hashable] = {}

        def next_ready(local: bool) -> Step | None:
            for step in todo:
                if step.local == local and all(k in done for k in step.needs):
                    return step
            return None

        while todo or in_flight:
            while (step := next_ready(local=True)) is not None:
                todo.remove(step)
                on_done(step.key, step.make())
                done.add(step.key)
            while len(in_flight) < max(1, executor.capacity) and (step := next_ready(local=False)) is not None:
                todo.remove(step)
                fn, task = step.make()
                in_flight[executor.submit(fn, task)] = step.key
            if not in_flight:
                if todo:
                    raise RuntimeError(f"steps {[s.key for s in todo]!r} wait for each other")
                return
            finished = [f for f in wait_for(list(in_flight)) if f in in_flight]
            for future in sorted(finished, key=lambda f: order[in_flight[f]]):
                key = in_flight.pop(future)
                on_done(key, task_result(future, self.name))
                done.add(key)
