"""The local planner: agreement with scikit-fmm, and behaviour on goals that are hard to reach."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from envs import floor as fl, planner
from envs.world import EnvParams, World, WorldConfig

skfmm = pytest.importorskip("skfmm")


@pytest.mark.parametrize("seed", range(3))
def test_eikonal_field_agrees_with_scikit_fmm(seed):
    """Run to convergence, the red-black Eikonal field equals scikit-fmm's first-order FMM distance
    within 1e-3 cells (measured: < 3e-5), and both leave the same cells unreachable."""
    rng = np.random.default_rng(seed)
    n = 80
    blocked = ndimage.binary_dilation(rng.random((n, n)) < 0.01, iterations=3)
    g = tuple(rng.integers(10, 70, 2))
    blocked[g] = False
    phi = np.ones((n, n))
    phi[g] = 0
    d_ref = skfmm.distance(np.ma.MaskedArray(phi, blocked), dx=1, order=1)
    src = np.full((n, n), planner.BIG, np.float32)
    src[g] = 0
    u = np.asarray(planner.relax(jnp.asarray(src), blocked, jnp.asarray(src), 600))
    unreachable = np.ma.getmaskarray(d_ref) | blocked
    assert np.array_equal(u >= planner.BIG, unreachable)
    np.testing.assert_allclose(u[~unreachable], d_ref.data[~unreachable], atol=1e-3)


def test_a_stale_field_settles_to_the_fresh_one():
    """A field whose values no longer hold (pits everywhere, as when the map changes under a kept
    field) reaches the field relaxed from the source within 200 sweeps, in each of 16 random
    maps. Sweeping all cells at once (Jacobi, before red-black) missed it in 3 of these 16:
    neighbours that hold each other up swap a raised and a lowered value every sweep."""
    for trial in range(16):
        rng = np.random.default_rng(trial)
        n = 30
        blocked = ndimage.binary_dilation(rng.random((n, n)) < 0.03, iterations=1)
        src = jnp.asarray(planner.soft_source((n, n), jnp.asarray(rng.uniform(0, n, 2)), 20.0))
        fresh = planner.relax(jnp.where(blocked, planner.BIG, src), blocked, src, 300)
        stale = jnp.asarray(np.where(blocked, planner.BIG, rng.uniform(0, 50, (n, n))), jnp.float32)
        np.testing.assert_allclose(planner.relax(stale, blocked, src, 200), fresh, atol=1e-2, err_msg=f"map {trial}")


def room_world(L=96, M=96):
    """An empty 3 m x 3 m room with a pillar, and a closed 1 m box in one corner."""
    occ = np.zeros((70, 70), bool)
    occ[:2], occ[-2:], occ[:, :2], occ[:, -2:] = True, True, True, True
    occ[30:40, 30:40] = True            # pillar
    occ[50:68, 50:52] = occ[50:52, 50:68] = True  # a closed box (corner region 52..68)
    f = fl.make_floor(occ, np.zeros_like(occ), (10, 10), M=M)
    cfg = WorldConfig(L=L, M=M, range_m=2.0, episode_frames=1000, success_coverage=1.0)
    return World(cfg), EnvParams.from_floors(fl.stack_floors([f])), f


def run_to(world, params, goal_global, frames=4):
    """Reset, then give one goal (global cells) for several global steps; return the final state."""
    obs, s = world.reset(jax.random.PRNGKey(0), params)
    step = jax.jit(world.step)
    for i in range(frames):
        tl = world.local_top_left(s.pose)
        a = jnp.array([goal_global[1] - tl[1], goal_global[0] - tl[0]], jnp.float32)
        obs, s, r, d, info = step(jax.random.PRNGKey(i), s, a, params)
    return s


def test_agent_reaches_a_reachable_goal_around_an_obstacle():
    world, params, f = room_world()
    r0, c0 = (96 - 70) // 2, (96 - 70) // 2
    goal = np.array([r0 + 45.0, c0 + 45.0])       # beyond the pillar from the start
    s = run_to(world, params, goal)
    assert np.linalg.norm(np.asarray(s.pose[:2]) - goal) < 4.0   # within 0.2 m


def test_goal_inside_a_closed_box_leads_to_the_nearest_reachable_cell():
    world, params, f = room_world()
    r0 = (96 - 70) // 2
    goal = np.array([r0 + 60.0, r0 + 60.0])       # inside the closed box
    s = run_to(world, params, goal, frames=16)   # it first looks for a way in along unseen walls
    pos = np.asarray(s.pose[:2])
    nav = np.asarray(f.cells) & fl.NAVIGABLE > 0
    rr, cc = np.nonzero(nav)
    best = np.sqrt((rr + 0.5 - goal[0]) ** 2 + (cc + 0.5 - goal[1]) ** 2).min()
    # it waits at the box's wall, close to the best reachable distance (within 0.35 m)
    assert np.linalg.norm(pos - goal) < best + 7
    assert nav[int(pos[0]), int(pos[1])]
