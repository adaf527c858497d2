"""Procedural floors (envs/procedural.py): reproducible, exact flags, plausible geometry."""
import jax
import numpy as np
import pytest
from scipy import ndimage

from envs.floor import BLOCKED, EXPLORABLE, NAVIGABLE, OUTSIDE, navigable_and_explorable
from envs.procedural import (DOOR_MAX, DOOR_MIN, PAD, PRESETS, RADIUS_CELLS, RES, floor_key,
                             floor_layout, generate_floor, generate_split)

COUNT = 16                      # floors per preset; every test below reuses these batches
EIGHT = np.ones((3, 3), bool)   # 8-connectivity


@pytest.fixture(scope="module", params=sorted(PRESETS))   # hm3d, mp3d, small
def batch(request):
    name = request.param
    f = generate_split(name, "train", 0, COUNT)
    return name, np.asarray(f.cells), np.asarray(f.start)


def test_shapes_and_types(batch):
    name, cells, start = batch
    M = PRESETS[name].default_M
    assert M % 240 == 0 and cells.shape == (COUNT, M, M) and cells.dtype == np.uint8
    assert start.shape == (COUNT, 2) and start.dtype == np.int32


def test_flags_equal_numpy_reference(batch):
    _, cells, start = batch
    for c, s in zip(cells, start):
        free = (c & BLOCKED) == 0
        nav, exp = navigable_and_explorable(free, s, RADIUS_CELLS)
        np.testing.assert_array_equal((c & NAVIGABLE) > 0, nav)
        np.testing.assert_array_equal((c & EXPLORABLE) > 0, exp)


def test_start_is_navigable_and_navigable_is_one_component(batch):
    _, cells, start = batch
    for c, (r, col) in zip(cells, start):
        assert c[r, col] & NAVIGABLE
        _, n = ndimage.label((c & NAVIGABLE) > 0, structure=EIGHT)
        assert n == 1


def test_explorable_area_in_preset_range(batch):
    name, cells, _ = batch
    lo, hi = PRESETS[name].area
    area = ((cells & EXPLORABLE) > 0).sum((1, 2)) * RES**2
    assert np.mean((area >= lo) & (area <= hi)) >= 0.8          # ~97% over 1024 floors
    assert np.all((area >= 0.8 * lo) & (area <= 1.2 * hi))


def test_free_space_is_reachable(batch):
    """Free but unexplorable cells are only slivers (room corners): no unreachable room."""
    _, cells, _ = batch
    for c in cells:
        free = (c & BLOCKED) == 0
        lost = free & ((c & EXPLORABLE) == 0)
        assert lost.sum() < 0.02 * free.sum()
        labels, n = ndimage.label(lost, structure=EIGHT)
        if n:
            assert np.bincount(labels.ravel())[1:].max() <= 8       # cells (corners: 3)


def test_outline_is_irregular_and_fits(batch):
    name, cells, _ = batch
    irregular = 0
    for c in cells:
        inside = (c & OUTSIDE) == 0
        rr, cc = np.nonzero(inside)
        assert rr.min() >= PAD and cc.min() >= PAD and rr.max() < c.shape[0] - PAD
        assert cc.max() < c.shape[1] - PAD
        irregular += (~inside[rr.min():rr.max() + 1, cc.min():cc.max() + 1]).any()
    assert irregular >= 0.75 * COUNT


def test_doors_wide_enough_and_clear(batch):
    name, cells, _ = batch
    keys = jax.vmap(lambda i: floor_key(name, "train", i))(np.arange(COUNT))
    lay = jax.jit(jax.vmap(lambda k: floor_layout(k, name)))(keys)
    lay = jax.tree.map(np.asarray, lay)
    widths = []
    for i, c in enumerate(cells):
        assert 2 <= lay["wall"][i] <= 4                          # walls 0.1-0.2 m
        for (r0, r1, c0, c1), on, arch in zip(lay["openings"][i], lay["opening_on"][i],
                                              lay["arch"][i]):
            if not on:
                continue
            width, depth = max(r1 - r0, c1 - c0), min(r1 - r0, c1 - c0)
            assert width >= DOOR_MIN and depth == lay["wall"][i]
            assert ((c[r0:r1, c0:c1] & BLOCKED) == 0).all()        # no furniture in a doorway
            assert (c[r0:r1, c0:c1] & NAVIGABLE).any()             # the agent passes through
            if not arch:
                assert width <= DOOR_MAX
                widths.append(width)
    assert min(widths) <= DOOR_MIN + 1                             # narrow passages occur


def test_reproducible_and_vmap_equals_single_key():
    a = generate_split("hm3d", "train", 0, COUNT)
    b = generate_split("hm3d", "train", 8, COUNT)                # overlapping index range
    np.testing.assert_array_equal(a.cells[8:], b.cells[:8])
    np.testing.assert_array_equal(a.start[8:], b.start[:8])
    single = jax.jit(generate_floor, static_argnums=(1, 2))(floor_key("hm3d", "train", 3), "hm3d")
    np.testing.assert_array_equal(single.cells, a.cells[3])
    np.testing.assert_array_equal(single.start, a.start[3])
    assert single.resolution == np.float32(RES) and single.origin.shape == (3,)


def test_splits_differ():
    splits = ("train", "val", "test")
    floors = [np.asarray(generate_split("hm3d", s, 0, COUNT).cells) for s in splits]
    digests = {f.tobytes() for cells in floors for f in cells}
    assert len(digests) == 3 * COUNT
    keys = {tuple(np.asarray(jax.random.key_data(floor_key("hm3d", s, i))).ravel())
            for s in splits for i in range(4)}
    assert len(keys) == 12
