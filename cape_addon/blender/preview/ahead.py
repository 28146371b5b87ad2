"""Decode ahead: for a rig driven by its action, a worker thread decodes the frames ahead of the
playhead in batches, so that playing the timeline meets frames already decoded.

The poses and motion windows of the coming frames are read on the main thread from the action's
F-curves (:class:`.poses.ActionPoses`, no frame change); the worker runs only the pure core
(:meth:`cape_addon.core.dressing.Dresser.coordinates`: onnxruntime releases the GIL), on
:data:`THREADS` onnxruntime threads that do not spin, so that between batches the cores are
Blender's. Results are taken
into the frame cache on the main thread, at the next frame change; shape keys are written on the
main thread only (by the live preview). A frame the playhead reaches while the worker is on it
is waited for (less than decoding it again); any other frame not yet decoded is decoded on the
spot, as without decode-ahead.

Frames decoded ahead are keyed by the frame number and everything else the frame depends on
(the Dresser, the settings and the action's fingerprint, :meth:`.poses.ActionPoses.fingerprint`):
an edited keyframe, a new setting or a new Dresser gives other keys, so nothing stale is ever
shown; the work queued under old keys is dropped at the next schedule. A bake starting drops
the queue (:func:`drop`); :func:`stop` (file load, disabling the extension) also lets the worker
thread go.
"""
from __future__ import annotations

import threading
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

from ...core.runtime import Decoder

#: how many frames ahead of the playhead are decoded, and how many per worker call
AHEAD_FRAMES = 24
BATCH = 8
#: off: every frame is decoded when the playhead reaches it (the bench's cold frame)
ENABLED = True
#: onnxruntime threads of the worker's decoder (they do not spin: between batches, and while
#: the main thread works, the cores are Blender's)
THREADS = 2

_POOL: ThreadPoolExecutor | None = None
_LOCK = threading.Lock()
#: frame key → (future of a batch, row in it); ``_PREFIX``: the key prefix (everything but the
#: frame) the queued work belongs to
_JOBS: dict[bytes, tuple[Future, int]] = {}
_PREFIX: list = [None]
_SPAN = [0.0, -1.0]  # the frames the queued (or cached) work covers
_DECODERS: dict[int, Decoder] = {}
#: (perf_counter time, frames) of each batch the worker finished: the bench's timeline picture
TIMELINE: list[tuple[float, list[float]]] = []


def _pool() -> ThreadPoolExecutor:
    global _POOL
    with _LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cape-decode-ahead")
        return _POOL


def _decoder(dresser) -> Decoder:
    """The worker's decoder of ``dresser``'s bundle (:data:`THREADS` threads, not spinning)."""
    d = _DECODERS.get(id(dresser.bundle))
    if d is None or d.bundle is not dresser.bundle:
        d = _DECODERS[id(dresser.bundle)] = Decoder(dresser.bundle, threads=THREADS, max_batch=BATCH, spinning=False)
    return d


def _run(dresser, decoder, args: dict, frames: list[float]) -> np.ndarray:
    import time

    out = dresser.coordinates(decoder=decoder, **args)
    TIMELINE.append((time.perf_counter(), frames))
    return out


def take(key: bytes) -> np.ndarray | None:
    """The frame ``key`` if the worker has it or is on it (waits for it then), else None."""
    job = _JOBS.pop(key, None)
    if job is None:
        return None
    fut, row = job
    try:
        return fut.result()[row:row + 1].copy()  # a frame of its own (the cache counts its bytes)
    except Exception:  # noqa: BLE001 (cancelled, or failed: the caller decodes the frame itself)
        return None


def harvest(cache) -> None:
    """Move every frame the worker has finished into ``cache``."""
    for key, (fut, row) in list(_JOBS.items()):
        if fut.done():
            del _JOBS[key]
            if not fut.cancelled() and fut.exception() is None:
                cache.put(key, fut.result()[row:row + 1].copy())


def pending() -> int:
    return len(_JOBS)


def wait() -> None:
    """Wait for every queued frame (tests, the bench)."""
    for fut in {f for f, _ in list(_JOBS.values())}:
        try:
            fut.result()
        except Exception:  # noqa: BLE001
            pass


def wanted(prefix: bytes, frame: float) -> bool:
    """Whether the frames ahead of ``frame`` need looking at: another prefix than the queued
    work's, the playhead outside the span covered, or within half of it from its end (so the
    bookkeeping runs about every AHEAD_FRAMES / 2 frames of playing, not on every frame)."""
    lo, hi = _SPAN
    return ENABLED and (_PREFIX[0] != prefix or not lo <= frame <= hi - AHEAD_FRAMES / 2)


def schedule(prefix: bytes, key_of, frames: list[float], until: float, inputs) -> None:
    """Queue the decoding of those ``frames`` not cached or queued yet, in batches.

    Args:
        prefix: the digest of the frames' key prefix (work queued under another is dropped).
        key_of: frame → its cache key (cached frames are skipped by the caller's filter).
        frames: the frames wanted ahead, in playing order.
        until: the last frame this covers (with the ones already cached or queued).
        inputs: callable(frames) → (dresser, keyword arguments of ``Dresser.coordinates``),
            run now on the main thread (it reads Blender data).
    """
    if _PREFIX[0] != prefix:
        drop()
        _PREFIX[0] = prefix
    _SPAN[:] = [until - AHEAD_FRAMES, until]  # from the playhead on
    todo = [f for f in frames if key_of(f) not in _JOBS]
    for s in range(0, len(todo), BATCH):
        part = todo[s:s + BATCH]
        dresser, args = inputs(part)
        fut = _pool().submit(_run, dresser, _decoder(dresser), args, part)
        for row, f in enumerate(part):
            _JOBS[key_of(f)] = (fut, row)


def drop() -> None:
    """Forget the queued work (what has not started is cancelled)."""
    for fut, _ in list(_JOBS.values()):
        fut.cancel()
    _JOBS.clear()
    _PREFIX[0] = None
    _SPAN[:] = [0.0, -1.0]


def stop(wait: bool = False) -> None:
    """Drop everything and let the worker thread go (file load, disabling the extension);
    ``wait``: until the batch it is on is done (at exit, before its decoder is released)."""
    global _POOL
    drop()
    with _LOCK:
        pool, _POOL = _POOL, None
    if pool is not None:
        pool.shutdown(wait=wait, cancel_futures=True)
    _DECODERS.clear()
