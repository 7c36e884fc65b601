"""MaskStack: a sweep's masks as each frame's box; the same masks as a dense stack, at a fraction of it."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.masks import MaskStack, mask_areas, to_stack


def _dense(n: int = 6, shape: tuple[int, int] = (40, 50)) -> np.ndarray:
    rng = np.random.default_rng(3)
    out = np.zeros((n, *shape), dtype=bool)
    for i in range(n):
        if i == 2:
            continue  # an empty frame
        r, c = rng.integers(0, shape[0] - 8), rng.integers(0, shape[1] - 8)
        out[i, r:r + 8, c:c + 6] = rng.random((8, 6)) > 0.3
    out[5, 0, 0] = out[5, -1, -1] = True  # a box that spans the frame
    return out


def test_a_stack_gives_back_the_dense_masks() -> None:
    dense = _dense()
    st = to_stack(dense)
    assert st.shape == dense.shape and len(st) == 6 and st.dtype == bool
    assert np.array_equal(np.asarray(st), dense)
    assert all(np.array_equal(st[i], dense[i]) for i in range(6)) and np.array_equal(st[-1], dense[5])
    assert np.array_equal(np.stack(list(st)), dense)
    assert np.array_equal(st.areas(), dense.reshape(6, -1).sum(axis=1)) and st.sum() == dense.sum()
    assert np.array_equal(mask_areas(st), mask_areas(dense))
    assert np.array_equal(st.nonempty(), dense.reshape(6, -1).any(axis=1)) and st.any()
    assert np.array_equal(st.union(), dense.any(axis=0))
    sel = np.array([True, False, True, True, False, False])
    assert np.array_equal(st.union(sel), dense[sel].any(axis=0))
    assert np.array_equal(np.asarray(st[1:4]), dense[1:4]) and np.array_equal(np.asarray(st[sel]), dense[sel])
    assert st.box(2) is None
    assert np.array_equal(st.window(0, 5, 30, 10, 45), dense[0, 5:30, 10:45])
    assert st[0, 3, 4] == dense[0, 3, 4]
    assert st.nbytes < dense.nbytes  # the frames' boxes, not the frames (but frame 5's box is the frame)


def test_a_stack_is_written_frame_by_frame() -> None:
    dense = _dense()
    st = MaskStack(6, (40, 50))
    assert not st.any() and np.asarray(st).sum() == 0
    for i in range(6):
        st[i] = dense[i]
    assert np.array_equal(np.asarray(st), dense)
    copy = st.copy()
    st[0] = np.zeros((40, 50), bool)  # replacing a frame leaves a copy alone
    assert np.array_equal(np.asarray(copy), dense) and not st[0].any()
    st.put(1, 10, 20, np.ones((3, 4), bool))
    expected = np.zeros((40, 50), bool)
    expected[10:13, 20:24] = True
    assert np.array_equal(st[1], expected) and st.box(1) == (10, 13, 20, 24)
    assert np.array_equal(np.asarray(MaskStack.from_masks(iter(dense), (40, 50))), dense)
    with pytest.raises(ValueError, match="does not match"):
        st[0] = np.zeros((4, 5), bool)
    with pytest.raises(IndexError):
        st[6]
