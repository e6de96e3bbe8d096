"""Rendering a scenario's frames in worker processes.

Each worker rebuilds the scenario from its recipe (the :func:`~model.synthetic.make_scenario` arguments,
deterministic), so nothing large is pickled and the frames are identical to the ones rendered in-process.
Workers start with the ``spawn`` method: no state (threads, open files) leaks from the parent.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from model.sequence import StereoFrame, StereoSequence

_SCENARIO = None  # the scenario of this worker process


def _init(recipe: dict) -> None:
    global _SCENARIO
    from model.synthetic import make_scenario

    _SCENARIO = make_scenario(**recipe)


def worker_scenario():
    """The scenario a worker process built (for functions mapped over frame indices)."""
    return _SCENARIO


def render_pair(index: int) -> tuple[np.ndarray, np.ndarray]:
    """Worker task: the left and right images of frame ``index``."""
    view = _SCENARIO.render(index, with_flow=False)
    return view.left, view.right


def pool(recipe: dict, workers: int) -> ProcessPoolExecutor:
    """A process pool of ``workers`` processes, each holding the scenario built from ``recipe``."""
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_init, initargs=(recipe,))


def map_frames(recipe: dict, workers: int, task: Callable[[Any], Any], items) -> Iterator[Any]:
    """``task(item)`` for every item, in order, computed by ``workers`` processes."""
    with pool(recipe, workers) as executor:
        yield from executor.map(task, items, chunksize=2)


def iter_frames_parallel(scenario, workers: int) -> Iterator[StereoFrame]:
    """The scenario's frames in order, rendered by ``workers`` processes (1 = in this process)."""
    if workers <= 1:
        yield from scenario.iter_frames()
        return
    stamps = scenario.ground_truth.timestamps_s
    for i, (left, right) in enumerate(map_frames(scenario.recipe, workers, render_pair, range(scenario.frames))):
        yield StereoFrame(i, float(stamps[i]), left, right)


def parallel_sequence(scenario, workers: int) -> StereoSequence:
    """``scenario.sequence()`` whose frames are rendered by ``workers`` processes when iterated."""
    sequence = scenario.sequence()
    sequence.open_frames = lambda: iter_frames_parallel(scenario, workers)
    return sequence
