"""JAX kernels against their numpy references (envs/reference.py) on random floors and poses."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from envs import floor as fl
from envs import frontier, planner, reference as ref, sensor
from tests.helpers import box_floor


def random_pose(rng, f):
    rr, cc = np.nonzero(np.asarray(f.cells) & fl.NAVIGABLE)
    i = rng.integers(rr.size)
    return np.array([rr[i] + rng.random(), cc[i] + rng.random(), rng.uniform(-np.pi, np.pi)])


@pytest.mark.parametrize("seed", range(6))
def test_raycast_and_map_update_match_numpy(seed):
    rng = np.random.default_rng(seed)
    f = box_floor(seed)
    cells = np.asarray(f.cells)
    cast = jax.jit(sensor.raycast, static_argnums=(2, 3, 4))
    update = jax.jit(sensor.update_belief)
    belief = np.zeros_like(cells)
    belief_ref = belief.copy()
    for _ in range(5):
        pose = random_pose(rng, f)
        out = cast(cells, jnp.asarray(pose, jnp.float32), math.radians(79), 33, 40.0)
        belief = np.asarray(update(belief, *out[:4]))
        seen, hits = ref.raycast(cells, pose.astype(np.float32), math.radians(79), 33, 40.0)
        belief_ref = ref.update_belief(belief_ref, seen, hits)
    # float32 vs float64 ray maths may disagree on a ray grazing a cell corner: allow a few cells
    diff = (belief != belief_ref).sum()
    assert diff <= 3, diff
    assert (belief & sensor.EXPLORED).sum() > 100


@pytest.mark.parametrize("seed", range(4))
def test_nothing_behind_a_wall_is_explored(seed):
    """Explored free cells all lie in the agent's own 4-connected free component."""
    rng = np.random.default_rng(seed)
    f = box_floor(seed, boxes=14)
    cells = np.asarray(f.cells)
    free = (cells & fl.BLOCKED) == 0
    labels, _ = ndimage.label(free)
    for _ in range(10):
        pose = random_pose(rng, f)
        out = sensor.raycast(cells, jnp.asarray(pose, jnp.float32), math.radians(79), 64, 60.0)
        b = np.asarray(sensor.update_belief(np.zeros_like(cells), *out[:4]))
        seen_free = ((b & sensor.EXPLORED) > 0) & ((b & sensor.OBSTACLE) == 0)
        own = labels[int(pose[0]), int(pose[1])]
        assert set(np.unique(labels[seen_free])) == {own}
        # obstacle cells are truly blocked
        assert np.all(cells[(b & sensor.OBSTACLE) > 0] & fl.BLOCKED)


def random_belief(rng, n=64):
    b = np.zeros((n, n), np.uint8)
    known = ndimage.binary_dilation(rng.random((n, n)) < 0.05, iterations=4)
    b[known] |= sensor.EXPLORED
    b[known & (rng.random((n, n)) < 0.15)] |= sensor.OBSTACLE
    return b


@pytest.mark.parametrize("seed", range(5))
def test_frontiers_and_goal_distance_match_numpy(seed):
    rng = np.random.default_rng(seed)
    b = random_belief(rng)
    assert np.array_equal(np.asarray(frontier.frontier_edges(b)), ref.frontier_edges(b))
    for _ in range(10):
        goal = rng.uniform(-5, 69, 2)
        d = float(frontier.goal_frontier_distance(jnp.asarray(b), jnp.asarray(goal, jnp.float32), 20))
        d_ref = ref.goal_frontier_distance(b, goal, 20)
        assert (np.isinf(d) and np.isinf(d_ref)) or abs(d - d_ref) < 1e-4
        assert frontier.frontier_reward(d, 10.0, 20.0) == pytest.approx(ref.frontier_reward(d_ref, 10.0, 20.0))
    # the patches lite2d_frontier_patches may choose (4 x 4 patches of 16 cells), and a map with no frontier
    for belief in (b, np.full_like(b, sensor.EXPLORED)):
        got = frontier.patches_with_edges(jnp.asarray(belief & sensor.EXPLORED) > 0,
                                          jnp.asarray(belief & sensor.OBSTACLE) > 0, 4)
        np.testing.assert_array_equal(got, ref.patches_with_edges(belief, 4))
    assert 0 < ref.patches_with_edges(b, 4).sum() and ref.patches_with_edges(np.full_like(b, 1), 4).sum() == 16


def test_frontier_reward_is_the_papers_piecewise_function():
    d = jnp.array([1.0, 9.99, 10.0, 25.0, 39.9, 40.0, jnp.inf])
    r = np.asarray(frontier.frontier_reward(d, 10.0, 40.0))
    np.testing.assert_allclose(r, [0.005, 0.005, 0.005, 0.002, 0.05 / 39.9, 0.0, 0.0], rtol=1e-6)


@pytest.mark.parametrize("seed", range(3))
def test_frontier_clusters_match_scipy(seed):
    m = np.random.default_rng(seed).random((48, 48)) < 0.35
    lab = np.asarray(frontier.frontier_clusters(jnp.asarray(m)))
    ref_lab, n = ndimage.label(m, structure=np.ones((3, 3)))
    assert len(np.unique(lab[m])) == n
    for i in range(1, n + 1):
        assert len(np.unique(lab[ref_lab == i])) == 1
    assert np.all(lab[~m] == -1)


@pytest.mark.parametrize("seed", range(3))
def test_frontier_regions_match_numpy(seed):
    m = np.random.default_rng(seed).random((40, 40)) < 0.3
    for k in (1, 3, 8):
        got = np.asarray(frontier.frontier_regions(jnp.asarray(m), k))
        np.testing.assert_array_equal(got, ref.frontier_regions(m, k))
    assert ref.frontier_regions(m, 3).sum() < m.sum()      # some components are dropped


@pytest.mark.parametrize("seed", range(4))
def test_planner_relaxation_matches_numpy(seed):
    rng = np.random.default_rng(seed)
    blocked = ndimage.binary_dilation(rng.random((60, 60)) < 0.02, iterations=2)
    goal = np.array([rng.uniform(0, 60), rng.uniform(0, 60)])
    src = ref.soft_source(blocked.shape, goal, 20.0)
    u0 = np.where(blocked, planner.BIG, src)
    u = np.asarray(planner.relax(jnp.asarray(u0, jnp.float32), blocked,
                                 jnp.asarray(src, jnp.float32), 40))
    u_ref = ref.relax(u0, blocked, src, 40)
    np.testing.assert_allclose(u, u_ref, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(np.asarray(planner.soft_source(blocked.shape, jnp.asarray(goal), 20.0)),
                               src, rtol=1e-5, atol=1e-3)


def test_coarse_blocked_matches_numpy():
    rng = np.random.default_rng(0)
    for radius in (0.0, 1.8, 2.0, 3.6):
        obst = rng.random((48, 48)) < 0.03
        offs = fl.disk_offsets(radius)
        assert np.array_equal(np.asarray(planner.coarse_blocked(jnp.asarray(obst), 2, offs)),
                              ref.coarse_blocked(obst, 2, offs))
        assert np.array_equal(np.asarray(planner.dilate(jnp.asarray(obst), offs)),
                              fl._shift_any(obst, offs))


def test_lazy_cond_equals_cond_and_stays_a_branch_under_vmap():
    """envs.pytree.lazy_cond: lax.cond's values on random batches (branches closing over batched
    values, nested vmap, an unbatched predicate), and under vmap a cond on any(pred) is left in the
    program, where vmap turns lax.cond into a select of both branches."""
    from envs.pytree import lazy_cond
    rng = np.random.default_rng(0)

    def branches(cond):
        return lambda p, x, z, i: cond(p, lambda x: (x * z + i, i, jnp.sin(x)), lambda x: (x + z, 2 * i, x), x)

    lazy, plain = branches(lazy_cond), branches(jax.lax.cond)
    for p in (rng.random(5) < 0.4, np.zeros(5, bool), np.ones(5, bool)):
        x, z, i = rng.normal(size=(5, 3)), rng.normal(size=5)[:, None], rng.integers(-9, 9, 5)[:, None]
        args = tuple(jnp.asarray(a) for a in (p, x, z, i))
        for got, want in zip(jax.jit(jax.vmap(lazy))(*args), jax.jit(jax.vmap(plain))(*args)):
            np.testing.assert_array_equal(got, want)
        nested = jax.vmap(jax.vmap(lazy, (0, 0, None, None)), (0, 0, None, None))
        for got, want in zip(nested(args[0].reshape(5, 1), args[1][:, None], z[0], i[0]),
                             jax.vmap(jax.vmap(plain, (0, 0, None, None)), (0, 0, None, None))(
                                 args[0].reshape(5, 1), args[1][:, None], z[0], i[0])):
            np.testing.assert_array_equal(got, want)
        for got, want in zip(jax.vmap(lambda x: lazy(bool(p[0]), x, 2.0, 3))(args[1]),
                             jax.vmap(lambda x: plain(bool(p[0]), x, 2.0, 3))(args[1])):
            np.testing.assert_array_equal(got, want)
    args = (jnp.zeros(5, bool), jnp.zeros((5, 3)), jnp.zeros((5, 1)), jnp.zeros((5, 1), jnp.int32))
    prims = lambda f: {e.primitive.name for e in jax.make_jaxpr(jax.vmap(f))(*args).jaxpr.eqns}
    assert "cond" in prims(lazy) and "cond" not in prims(plain)
