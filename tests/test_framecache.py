"""cape_addon.core.framecache: the preview's memory-capped LRU of decoded frames."""
import numpy as np

from cape_addon.core.framecache import FrameCache, frame_key


def test_keys_tell_every_input_apart():
    a = np.zeros((2, 3), np.float32)
    b = a.copy()
    b[1, 2] = 1e-7
    assert frame_key(1, a) == frame_key(1, a.copy())
    assert len({frame_key(1, a), frame_key(1, b), frame_key(2, a), frame_key(1, a.astype(np.float64)),
                frame_key(1, a.reshape(3, 2)), frame_key(1, a, "no motion"), frame_key("1", a)}) == 7


def test_least_recently_used_frames_go_first_within_the_cap():
    frame = lambda v: np.full((10, 3), v, np.float32)  # noqa: E731  (120 bytes)
    c = FrameCache(3 * 120)
    for k in range(3):
        c.put(k, frame(k))
    assert c.get(0) is not None  # 0 is now the most recent
    c.put(3, frame(3))  # evicts 1, the least recently used
    assert c.get(1) is None and c.get(2) is not None and c.get(0) is not None and c.nbytes == 360
    assert (c.hits, c.misses) == (3, 1)
    c.put(4, np.zeros(1000, np.float32))  # larger than the whole cap: not kept, nothing evicted
    assert c.get(4) is None and len(c) == 3
    c.resize(120)
    assert len(c) == 1 and c.get(0) is not None  # the most recent stays
    c.resize(0)
    assert len(c) == 0 and c.nbytes == 0
