"""Pass 1's frames decoded, and their markers detected, ahead of the loop that uses them.

    with FramePipeline(iter_frames(video), detector, site.known_ids()) as frames:
        for item in frames:          # PipelineFrame: frame, stamp_ns, image, detections, detect_s
            ...

Stages run at once, joined by short bounded queues (a 4K BGR frame is 25 MB;
`queue_frames` frames wait at most between stages):

1. decoding, in its own thread (OpenCV's decoder releases the GIL);
2. the search, in its own thread: frames in video order through the detector
   (skygraph.frontend.roi_detection.RoiDetector is stateful), its regions searched by a
   pool of `workers` threads (OpenCV releases the GIL in detectMarkers);
3. for a detector that splits its work (RoiDetector.search, then .finish: the
   edge refinement of the corners, numpy, mostly holding the GIL), the finish
   in a thread of its own, so that one frame's refinement runs while the next
   frames are decoded and searched in OpenCV, which needs no GIL;
4. the caller's loop (PnP, the log's JPEGs, homographies), in the caller's
   thread, overlapping the next frames' decoding and detection.

An error in a stage (an unreadable video: skygraph.datasets.errors.DataFileError)
is raised in the caller's loop, in order, after the frames before it.
`close()` (or leaving the `with` block, or a Ctrl-C in the caller's loop)
stops every thread and closes the frame source: nothing keeps decoding.
"""

from __future__ import annotations

import inspect
import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable, Collection, Iterable, Iterator

import numpy as np

from skygraph.frames import Frame
from skygraph.frontend.types import FrameDetections


@dataclass(frozen=True, eq=False)
class PipelineFrame:
    """A decoded frame and its markers."""

    frame: int
    stamp_ns: int
    image: np.ndarray
    """BGR as decoded (the pipeline never writes into it)."""
    detections: FrameDetections
    detect_s: float
    """Wall seconds the detector spent on this frame (its regions in parallel)."""


@dataclass(frozen=True, eq=False)
class _Searched:
    """A frame between the search and the finish."""

    source: Frame
    result: object
    search_s: float


_END = object()


class _Failure:
    def __init__(self, error: BaseException):
        self.error = error


class FramePipeline:
    """Frames of `frames` with `detector.detect(image, frame, stamp_ns, known_ids[, map_fn])`
    already run, in video order. A detector with a `map_fn` parameter (RoiDetector)
    gets the worker pool's map; one with `search` and `finish` (RoiDetector) has them
    run in two threads, `finish(search(image, frame, stamp_ns, known_ids, map_fn))`;
    others (MarkerDetector) are called as they are."""

    def __init__(self, frames: Iterable[Frame], detector, known_ids: Collection[int] | None = None,
                 workers: int = 2, queue_frames: int = 3):
        if workers < 1:
            raise ValueError(f"workers: expected at least 1, got {workers}")
        if queue_frames < 1:
            raise ValueError(f"queue_frames: expected at least 1, got {queue_frames}")
        self._frames = frames
        self._detector = detector
        self._known_ids = None if known_ids is None else frozenset(known_ids)
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="skygraph-roi") if workers > 1 else None
        self._takes_map = "map_fn" in inspect.signature(detector.detect).parameters
        self._split = callable(getattr(detector, "search", None)) and callable(getattr(detector, "finish", None))
        self._decoded: queue.Queue = queue.Queue(maxsize=queue_frames)
        self._detected: queue.Queue = queue.Queue(maxsize=queue_frames)
        self._queues = [self._decoded, self._detected]
        self._stop = threading.Event()
        self.decode_s = 0.0
        """Wall seconds the decoding thread spent in the frame source (not waiting to hand frames on)."""
        self._threads = [threading.Thread(target=self._decode, name="skygraph-decode", daemon=True)]
        if self._split:
            searched: queue.Queue = queue.Queue(maxsize=queue_frames)
            self._queues.insert(1, searched)
            self._threads += [
                threading.Thread(target=self._stage, args=(self._decoded, searched, self._search),
                                 name="skygraph-search", daemon=True),
                threading.Thread(target=self._stage, args=(searched, self._detected, self._finish),
                                 name="skygraph-finish", daemon=True)]
        else:
            self._threads.append(threading.Thread(target=self._stage, args=(self._decoded, self._detected, self._detect),
                                                  name="skygraph-detect", daemon=True))
        self._started = False
        self._closed = False

    # -- the caller's side ---------------------------------------------------

    def __iter__(self) -> Iterator[PipelineFrame]:
        if self._closed:
            raise RuntimeError("FramePipeline: closed")
        if not self._started:
            self._started = True
            for thread in self._threads:
                thread.start()
        try:
            while True:
                item = self._detected.get()
                if item is _END:
                    return
                if isinstance(item, _Failure):
                    raise item.error
                yield item
        finally:
            self.close()

    def close(self) -> None:
        """Stop decoding and detection, release the frame source; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        for stage in self._threads:
            while stage.is_alive():
                # A stage blocked on a full queue wakes up when the queue is drained.
                for q in self._queues:
                    try:
                        while True:
                            q.get_nowait()
                    except queue.Empty:
                        pass
                stage.join(timeout=0.05)
        if self._pool is not None:
            self._pool.shutdown(wait=True)
        close = getattr(self._frames, "close", None)
        if close is not None and not self._started:
            close()

    def __enter__(self) -> "FramePipeline":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the stages ----------------------------------------------------------

    def _put(self, q: queue.Queue, item) -> bool:
        """Hand `item` on; False when the pipeline is closing."""
        while not self._stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _decode(self) -> None:
        source = iter(self._frames)
        try:
            while not self._stop.is_set():
                started = time.perf_counter()
                try:
                    frame = next(source)
                except StopIteration:
                    break
                self.decode_s += time.perf_counter() - started
                if not self._put(self._decoded, frame):
                    return
            self._put(self._decoded, _END)
        except BaseException as exc:  # handed to the caller, who raises it in order
            self._put(self._decoded, _Failure(exc))
        finally:
            close = getattr(source, "close", None)
            if close is not None:
                close()  # the decoder is released in the thread that used it

    def _stage(self, inbox: queue.Queue, outbox: queue.Queue, work: Callable) -> None:
        """Items of `inbox` through `work`, in order, into `outbox`; the end and
        failures passed on as they come."""
        try:
            while not self._stop.is_set():
                try:
                    item = inbox.get(timeout=0.1)
                except queue.Empty:
                    continue
                if item is _END or isinstance(item, _Failure):
                    self._put(outbox, item)
                    return
                if not self._put(outbox, work(item)):
                    return
        except BaseException as exc:
            self._put(outbox, _Failure(exc))

    def _map(self) -> dict:
        return {"map_fn": self._pool.map} if self._takes_map and self._pool is not None else {}

    def _detect(self, frame: Frame) -> PipelineFrame:
        started = time.perf_counter()
        found = self._detector.detect(frame.image, frame.frame, frame.stamp_ns, self._known_ids, **self._map())
        return PipelineFrame(frame.frame, frame.stamp_ns, frame.image, found, time.perf_counter() - started)

    def _search(self, frame: Frame) -> _Searched:
        started = time.perf_counter()
        result = self._detector.search(frame.image, frame.frame, frame.stamp_ns, self._known_ids, **self._map())
        return _Searched(frame, result, time.perf_counter() - started)

    def _finish(self, searched: _Searched) -> PipelineFrame:
        started = time.perf_counter()
        found = self._detector.finish(searched.result)
        frame = searched.source
        return PipelineFrame(frame.frame, frame.stamp_ns, frame.image, found,
                             searched.search_s + time.perf_counter() - started)
