"""The floor-stair topology (lite_jax/topology.py): kernels against numpy references, Algorithm 2's
transitions on scripted sequences, the switcher's goals, and the cases that must not break it."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from envs.pytree import replace
from envs.sensor import EXPLORED
from lite_jax import topology as T

EF, GTS, OS, AE = T.EXPLORING_FLOOR, T.GOING_TO_STAIR, T.ON_STAIR, T.ALL_EXPLORED
M = 64
CFG = T.TopologyConfig(M=M, t_thre=8, floor_budget=200, stall_frames=6, arrive_frames=8,
                       on_stair_frames=40, min_stair_cells=10, match_margin=4.0,
                       on_stair_margin=1.0, beyond_stair=5.0, progress_cells=1.0,
                       stair_hysteresis=5.0)
FST = T.FloorStairTopology(CFG)
UPDATE = jax.jit(FST.update)
GOAL = jax.jit(FST.choose_goal)


# --- numpy references ----------------------------------------------------------------------------
def fit_rectangle_np(mask, z=None, min_rise=np.inf):
    r, c = np.nonzero(mask)
    p = np.stack([r + 0.5, c + 0.5], 1)
    centre = p.mean(0)
    d = p - centre
    lam, v = np.linalg.eigh(d.T @ d / len(p))
    moments = centre, v[:, 1], np.sqrt(3 * lam[1] + 0.25), np.sqrt(3 * lam[0] + 0.25)
    if z is None:
        return moments
    known = np.isfinite(z[r, c])                    # a plane z = g . (row, col) + z0 by least squares
    g = np.linalg.lstsq(np.c_[p[known], np.ones(known.sum())], z[r, c][known], rcond=None)[0][:2]
    if np.linalg.norm(g) < min_rise:
        return moments
    u = g / np.linalg.norm(g)
    spread = lambda e: np.sqrt(3 * np.mean((d @ e) ** 2) + 0.25)
    return centre, u, spread(u), spread(np.array([-u[1], u[0]]))


def stair_instances_np(stair_map, K, min_cells, join=0):
    grown = ndimage.binary_dilation(stair_map, np.ones((2 * join + 1,) * 2)) if join else stair_map
    lab, n = ndimage.label(grown, structure=np.ones((3, 3)))       # labels in raster order
    lab[~stair_map] = 0
    sizes = np.bincount(lab.ravel(), minlength=n + 1)[1:]
    big = [i for i in range(n) if sizes[i] >= min_cells][:K]
    return [(sizes[i],) + fit_rectangle_np(lab == i + 1) for i in big]


def stair_parts_np(stair_map, K, min_cells, join, below, above):
    """{part index: mask}: the components as stair_instances_np; one with cells both below and above
    split into those not below and those below, each side into its own components (grown by join
    as the map); the parts of min_cells numbered in raster order of their first cell, those not
    below first, the first 2K."""
    grow = lambda m: ndimage.binary_dilation(m, np.ones((2 * join + 1,) * 2)) if join else m

    def components(m):
        lab, n = ndimage.label(grow(m), structure=np.ones((3, 3)))
        lab[~m] = 0
        return [lab == i + 1 for i in range(n) if (lab == i + 1).sum() >= min_cells]

    sides = [[], []]
    for comp in components(stair_map)[:K]:
        split = (comp & below).any() and (comp & above).any()
        sides[0] += [comp & ~below] if split else [comp]
        sides[1] += [comp & below] if split else []
    parts = [p for side in sides for p in sorted(
        (q for m in side if m.any() for q in components(m)), key=lambda q: np.flatnonzero(q)[0])]
    return dict(enumerate(parts[:2 * K]))


def choose_stair_np(t, rc, hyst):
    """k* by the rule's words: open stairs of this floor (fewest fails, then nearest), else a
    traversed stair towards the nearest floor with work left (breadth-first over floors)."""
    F, S = len(t.seen), len(t.valid)
    open_ = [t.valid[e] and not t.visited[e] and not t.unreachable[e] for e in range(S)]
    pending = [t.seen[f] and (not t.done[f] or any(open_[e] and t.floor_a[e] == f for e in range(S)))
               for f in range(F)]
    trav = [t.valid[e] and t.visited[e] and not t.unreachable[e] and t.floor_b[e] >= 0 for e in range(S)]
    hops = [0 if pending[f] else np.inf for f in range(F)]
    for _ in range(F):
        for e in range(S):
            if trav[e]:
                a, b = t.floor_a[e], t.floor_b[e]
                hops[a] = min(hops[a], hops[b] + 1)
                hops[b] = min(hops[b], hops[a] + 1)
    f, cands = t.floor, []
    for e in range(S):
        d = np.hypot(*(np.asarray(t.centre[e], np.float64) - rc))
        if open_[e] and t.floor_a[e] == f:
            cands.append(((0, t.fails[e]), d, e))
        elif trav[e] and f in (t.floor_a[e], t.floor_b[e]):
            other = t.floor_b[e] if t.floor_a[e] == f else t.floor_a[e]
            if np.isfinite(hops[other]):
                cands.append(((1, hops[other], t.fails[e]), d, e))
    if not cands:
        return -1
    best = min(cands)
    held = [c for c in cands if c[2] == t.target and c[0] == best[0] and c[1] <= best[1] + hyst]
    return t.target if t.state == GTS and held else best[2]


def rotated_rect_mask(rng):
    cen = rng.uniform(20, 44, 2)
    th = rng.uniform(-np.pi, np.pi)
    hl, hw = rng.uniform(6, 14), rng.uniform(2, 4)
    r, c = np.mgrid[:M, :M] + 0.5
    d = np.stack([r - cen[0], c - cen[1]], -1)
    ax = np.array([np.cos(th), np.sin(th)])
    return (np.abs(d @ ax) <= hl) & (np.abs(d @ np.array([-ax[1], ax[0]])) <= hw)


# --- kernels against references ------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(4))
def test_fit_rectangle_matches_numpy(seed):
    rng = np.random.default_rng(seed)
    fit = jax.jit(T.fit_rectangle)
    for _ in range(5):
        m = rotated_rect_mask(rng)
        m &= rng.random(m.shape) > 0.1                    # detector holes
        got = fit(jnp.asarray(m))
        cen, ax, hl, hw = fit_rectangle_np(m)
        np.testing.assert_allclose(got.centre, cen, atol=1e-3)
        assert abs(float(np.dot(got.axis, ax))) > 1 - 1e-5
        np.testing.assert_allclose([got.half_len, got.half_wid], [hl, hw], atol=1e-3)
        assert int(got.cells) == m.sum()


@pytest.mark.parametrize("seed", range(3))
def test_fit_rectangle_with_heights_matches_numpy(seed):
    """A flight's cells with their heights (rising along a random run, NaN where unknown): the run
    is the heights' gradient, also where the cells seen are a strip across it (the top treads
    seen from above: the moments alone take its width for the run)."""
    rng = np.random.default_rng(seed)
    fit = jax.jit(T.fit_rectangle)
    rr, cc = np.mgrid[:M, :M] + 0.5
    for _ in range(4):
        th = rng.uniform(-np.pi, np.pi)
        run, side = np.array([np.cos(th), np.sin(th)]), np.array([-np.sin(th), np.cos(th)])
        p = np.stack([rr, cc], -1) - (M / 2 + rng.uniform(-3, 3, 2))
        along, across = p @ run, p @ side
        m = (np.abs(along) < rng.uniform(2.5, 5)) & (np.abs(across) < 12)           # 5-10 x 24
        z = (3.0 + 0.17 * np.floor(along / 5.1)).astype(np.float32)            # 0.17 m per 5.1 cells
        z[rng.random(z.shape) < 0.2] = np.nan
        got = fit(jnp.asarray(m), jnp.asarray(z), 0.2 * 0.05)
        cen, ax, hl, hw = fit_rectangle_np(m, z, 0.2 * 0.05)
        assert abs(float(np.dot(ax, run))) > 0.99 and abs(float(np.dot(got.axis, ax))) > 1 - 1e-4
        assert hl < hw                                                     # deeper than long: a strip
        np.testing.assert_allclose(got.centre, cen, atol=1e-3)
        np.testing.assert_allclose([got.half_len, got.half_wid], [hl, hw], atol=1e-2)
        assert abs(float(np.dot(T.fit_rectangle(jnp.asarray(m)).axis, run))) < 0.2
        flat = fit(jnp.asarray(m), jnp.full(m.shape, 3.0), 0.2 * 0.05)     # a landing: no slope
        assert abs(float(np.dot(flat.axis, run))) < 0.2


@pytest.mark.parametrize("seed", range(3))
def test_stair_instances_match_numpy(seed):
    rng = np.random.default_rng(seed)
    m = np.zeros((M, M), bool)
    for _ in range(rng.integers(2, 5)):
        m |= rotated_rect_mask(rng)
    m |= rng.random(m.shape) > 0.99                       # specks
    m &= (np.arange(M) % 5 < 2)[:, None] | (rng.random() < 0.5)   # treads' fronts only, or whole
    for K, join in ((CFG.S, 0), (2, 0), (CFG.S, 3)):
        got = jax.jit(lambda m, K, n, join: T.fit_parts(T.stair_components(m, K, n, join), K),
                      static_argnums=(1, 2, 3))(jnp.asarray(m), K, CFG.min_stair_cells, join)
        ref = stair_instances_np(m, K, CFG.min_stair_cells, join)
        if join:                                           # the strips of one stair are joined
            assert len(ref) <= len(stair_instances_np(m, CFG.S, CFG.min_stair_cells))
        n = len(ref)
        assert (np.asarray(got.cells[:n]) == [r[0] for r in ref]).all() and (got.cells[n:] == 0).all()
        for k, (_, cen, ax, hl, hw) in enumerate(ref):
            np.testing.assert_allclose(got.centre[k], cen, atol=1e-3)
            assert abs(float(np.dot(got.axis[k], ax))) > 1 - 1e-4
            np.testing.assert_allclose([got.half_len[k], got.half_wid[k]], [hl, hw], atol=1e-3)


@pytest.mark.parametrize("seed", range(3))
def test_stair_parts_and_their_heights_match_numpy(seed):
    """Stacked stairs: a component with cells both below and above the floor (z = 1 here) is split
    by height; each part's lowest and highest known height."""
    rng = np.random.default_rng(seed)
    m = np.zeros((M, M), bool)
    for _ in range(rng.integers(2, 5)):
        m |= rotated_rect_mask(rng)
    m |= rng.random(m.shape) > 0.99
    z = np.where(rng.random((M, M)) < 0.3, np.nan, rng.uniform(-1, 4, (M, M)) * (rng.random() < 0.5)
                 + rng.uniform(-1, 4, (M, M)) * (np.arange(M) > M / 2)[None]).astype(np.float32)
    below, above = z < 0.9, z > 1.1
    K, n = 4, CFG.min_stair_cells
    part = np.asarray(jax.jit(T.stair_components, static_argnums=(1, 2, 3))(
        jnp.asarray(m), K, n, 2, jnp.asarray(below), jnp.asarray(above)))
    ref = stair_parts_np(m, K, n, 2, below, above)
    whole = stair_parts_np(m, K, n, 2, below, np.zeros_like(above)).values()   # nothing split
    assert any(not any(np.array_equal(p, q) for q in whole) for p in ref.values())   # some were split
    assert set(np.unique(part[part >= 0])) == set(ref)
    for j, mask in ref.items():
        assert np.array_equal(part == j, mask), j
    lo, hi = (np.asarray(v) for v in T.height_range(jnp.asarray(part), 2 * K, jnp.asarray(z)))
    for j in range(2 * K):
        known = z[part == j][np.isfinite(z[part == j])]
        if known.size:
            assert (lo[j], hi[j]) == (known.min(), known.max())
        else:
            assert np.isnan(lo[j]) and np.isnan(hi[j])


def test_a_side_of_a_stairwell_seen_in_two_pieces_is_two_parts():
    """From a floor between two stacked stairs: the foot of the stair going up and a landing of it
    seen apart, joined in plan only through the stair coming up below them, are two parts (one
    part of both gave a rectangle reaching past the stairwell, entered from outside it)."""
    m = np.zeros((M, M), bool)
    m[10:20, 10:70] = True
    z = np.full((M, M), np.nan, np.float32)
    z[10:20, 10:22], z[10:20, 22:58], z[10:20, 58:70] = 1.0, 0.0, 2.0      # floor at z = 1
    part = np.asarray(jax.jit(T.stair_components, static_argnums=(1, 2, 3))(
        jnp.asarray(m), 4, 40, 2, jnp.asarray(z < 0.9), jnp.asarray(z > 1.1)))
    assert (part[10:20, 10:22] == 0).all() and (part[10:20, 58:70] == 1).all() and (part[10:20, 22:58] == 2).all()
    assert part.max() == 2 and (part[~m] == -1).all()


def random_topology(rng):
    F, S = CFG.F, CFG.S
    seen = np.r_[True, rng.random(F - 1) < 0.7]
    floors = np.flatnonzero(seen)
    valid = rng.random(S) < 0.7
    fa = np.where(valid, rng.choice(floors, S), -1)
    visited = valid & (rng.random(S) < 0.5) & (len(floors) > 1)
    fb = np.array([rng.choice(floors[floors != a]) if v else -1 for a, v in zip(fa, visited)])
    unreachable = valid & (rng.random(S) < 0.2)
    fails = np.where(unreachable, CFG.max_fails, rng.integers(0, CFG.max_fails, S))
    t = FST.init()
    return replace(t, seen=jnp.asarray(seen), done=jnp.asarray(seen & (rng.random(F) < 0.6)),
                   valid=jnp.asarray(valid), floor_a=jnp.asarray(fa, jnp.int32),
                   floor_b=jnp.asarray(fb, jnp.int32), visited=jnp.asarray(visited),
                   unreachable=jnp.asarray(unreachable), fails=jnp.asarray(fails, jnp.int32),
                   centre=jnp.asarray(rng.uniform(0, M, (S, 2)), jnp.float32),
                   floor=jnp.int32(rng.choice(floors)), state=jnp.int32(rng.choice([EF, GTS])),
                   target=jnp.int32(rng.integers(-1, S)))


def test_choose_stair_matches_numpy():
    rng = np.random.default_rng(0)
    choose = jax.jit(lambda t, rc: T.choose_stair(t, rc, 15.0))
    kinds = set()
    for _ in range(200):
        t = random_topology(rng)
        rc = rng.uniform(0, M, 2)
        got = int(choose(t, jnp.asarray(rc, jnp.float32)))
        tn = jax.tree.map(np.asarray, t)
        assert got == choose_stair_np(tn, rc, 15.0)
        kinds.add(-1 if got < 0 else int(tn.visited[got]))
    assert kinds == {-1, 0, 1}               # no stair, an open stair, a route: all exercised


# --- scripted sequences ----------------------------------------------------------------------------
STAIR = np.zeros((M, M), bool)
STAIR[30:34, 20:36] = True                    # c = (32, 28), run along +col, half 8 x 2 cells


class Script:
    """Feeds frames to one topology; each frame's belief adds one explored cell unless gain=False."""

    def __init__(self, topo=None):
        self.topo = FST.init() if topo is None else topo
        self.n = 0
        self.states = []

    def frame(self, row, col, z=0.0, cov=-1.0, stair=None, gain=True, times=1, stair_z=None):
        for _ in range(times):
            b = np.zeros(M * M, np.uint8)
            if gain:
                self.n += 1
                b[:self.n] = EXPLORED
            s = np.zeros((M, M), bool) if stair is None else stair
            self.topo = UPDATE(self.topo, jnp.array([row, col, z, 0.0]), b.reshape(M, M), s, cov, stair_z)
            self.states.append(int(self.topo.state))
        return self

    def goal(self, explorer=(1.0, 2.0)):
        g, stop = GOAL(self.topo, jnp.asarray(explorer, jnp.float32))
        return np.asarray(g), bool(stop)


def edge_at(topo, centre):
    """The index of the valid edge whose c_k is ``centre``."""
    d = np.where(topo.valid, np.linalg.norm(np.asarray(topo.centre) - centre, axis=1), np.inf)
    assert d.min() < 1e-3, d
    return int(np.argmin(d))


def climb(s, upto_col=40, z_top=3.0):
    """Walk along the stair's run from col 19.5 to ``upto_col`` while z rises, then stand there
    for floor_confirm frames."""
    for c_ in np.arange(19.5, upto_col + 0.1, 1.0):
        s.frame(32, c_, z=z_top * np.clip((c_ - 19.5) / 17, 0, 1), gain=False)
    return s.frame(32, upto_col, z=z_top, gain=False, times=CFG.floor_confirm)


def test_algorithm2_two_floors():
    s = Script().frame(15, 15, cov=0.5, stair=STAIR, times=3)
    t = s.topo
    assert s.states == [EF] * 3 and int(t.valid.sum()) == 1 and int(t.floor) == 0
    np.testing.assert_allclose(t.centre[0], [32, 28], atol=1e-4)
    assert (s.goal()[0] == [1, 2]).all()                          # ExploringFloor: the explorer's goal
    s.frame(15, 15, cov=0.96)                                     # f_done, a stair not visited
    assert s.states[-1] == GTS                                    # Cond 1
    g, stop = s.goal()
    np.testing.assert_allclose(g, [32, 28], atol=1e-4)            # c_{k*}
    assert not stop
    s.frame(32, 19.5, gain=False)
    assert s.states[-1] == OS and float(s.topo.entrance[0]) == -1  # Cond 2, entered at -axis
    np.testing.assert_allclose(s.goal()[0], [32, 28 + 8 + 5], atol=1e-3)  # far end, away from entrance
    climb(s)
    assert OS in s.states and s.states[-1] == EF                 # Cond 3 on leaving the rectangle
    t = s.topo
    assert int(t.floor) == 1 and bool(t.seen[1]) and abs(float(t.z[1]) - 3.0) < 1e-5
    assert int(t.floor_b[0]) == 1 and bool(t.visited[0]) and int(t.arriving) == -1
    top = np.zeros((M, M), bool)
    top[30:34, 28:36] = True                                      # the stair's top, seen from floor 1
    s.frame(32, 45, z=3.0, cov=0.3, stair=top, times=3)
    assert int(s.topo.valid.sum()) == 1 and s.states[-1] == EF    # the same edge, no duplicate
    s.frame(32, 45, z=3.0, cov=0.97)
    assert s.states[-1] == AE                                     # Cond 4
    g, stop = s.goal()
    assert stop and np.allclose(g, [32, 45])
    assert bool(s.topo.done[0]) and bool(s.topo.done[1])


def test_stair_seen_in_part_grows_while_climbing():
    """From below only the first half of the flight is seen. While on it, the cells seen ahead
    extend the rectangle's far end: Cond 3 waits for the top (not mid-flight, where z says no
    floor yet), the goal moves past the true end, and the new floor has the top's height."""
    part = np.zeros((M, M), bool)
    part[30:34, 20:28] = True                                     # cols 20-27 of the 20-35 flight
    s = Script().frame(15, 15, cov=0.5, stair=part, times=3).frame(15, 15, cov=0.96)
    assert s.states[-1] == GTS and abs(float(s.topo.half_len[0]) - 4) < 1e-4
    s.frame(32, 19.5, gain=False)
    assert s.states[-1] == OS
    np.testing.assert_allclose(s.goal()[0], [32, 24 + 4 + 5], atol=1e-3)   # past the part seen
    for c_ in np.arange(19.5, 30.6, 1.0):                        # climbing, the rest in sight
        s.frame(32, c_, z=3.0 * (c_ - 19.5) / 17, stair=STAIR, gain=False)
    assert s.states[-1] == OS                                     # mid-flight (z 2 m): still OnStair
    assert abs(float(s.topo.half_len[0]) - 8) < 1e-4              # the far end at col 36, entrance kept
    np.testing.assert_allclose(s.topo.centre[0], [32, 28], atol=1e-4)
    np.testing.assert_allclose(s.goal()[0], [32, 28 + 8 + 5], atol=1e-3)
    for c_ in np.arange(31.5, 40.6, 1.0):
        s.frame(32, c_, z=3.0 * np.clip((c_ - 19.5) / 17, 0, 1), gain=False)
    s.frame(32, 40, z=3.0, gain=False, times=CFG.floor_confirm)
    t = s.topo
    assert s.states[-1] == EF and int(t.floor) == 1 and abs(float(t.z[1]) - 3.0) < 1e-5
    assert int(t.floor_b[0]) == 1 and bool(t.visited[0]) and int(t.fails[0]) == 0
    with_old = Script().frame(15, 15, cov=0.5, stair=part, times=3).frame(15, 15, cov=0.96)
    with_old.frame(32, 19.5, gain=False)                          # climbing blind: the part seen only
    for c_ in np.arange(19.5, 30.6, 1.0):
        with_old.frame(32, c_, z=3.0 * (c_ - 19.5) / 17, gain=False)
    assert with_old.states[-1] == EF                              # Cond 3 mid-flight, as before


def test_stair_seen_as_a_corner_is_refitted_from_its_foot():
    """Seen from beside, a walled flight shows a corner whose moments give a skewed axis; entering
    OnStair at its foot, the whole flight in sight at floor height refits the rectangle (axis
    along the run), the entrance is the agent's side and the goal lies past the true far end."""
    rr, cc = np.mgrid[:M, :M]
    corner = STAIR & ((cc - 20) + 3 * (rr - 30) <= 12)            # a triangle at the flight's foot
    s = Script().frame(15, 15, cov=0.5, stair=corner, times=3).frame(15, 15, cov=0.96)
    assert s.states[-1] == GTS and abs(float(s.topo.axis[0, 0])) > 0.05     # skewed
    c0 = np.asarray(s.topo.centre[0])
    s.frame(float(c0[0]), float(c0[1]), gain=False)               # on it (z at the floor): OnStair
    assert s.states[-1] == OS
    s.frame(32, 19.5, stair=STAIR, gain=False)                    # at the foot, the flight in sight
    t = s.topo
    assert s.states[-1] == OS and abs(abs(float(t.axis[0, 1])) - 1) < 1e-5
    np.testing.assert_allclose(t.centre[0], [32, 28], atol=1e-4)
    np.testing.assert_allclose(s.goal()[0], [32, 28 + 8 + 5], atol=1e-3)   # past col 36, not back
    for c_ in np.arange(20.5, 40.6, 1.0):
        s.frame(32, c_, z=3.0 * np.clip((c_ - 19.5) / 17, 0, 1), gain=False)
    s.frame(32, 40, z=3.0, gain=False, times=CFG.floor_confirm)
    assert s.states[-1] == EF and int(s.topo.floor) == 1 and int(s.topo.fails[0]) == 0


def test_refit_at_the_foot_keeps_the_agent_on_the_stair():
    """OnStair entered on the margin of a skewed part's rectangle, which reaches past the true
    foot: the refit from there moves the entrance end past the agent, which must stay OnStair
    (it once left at once, and the climb that never began counted a failed attempt)."""
    rr, cc = np.mgrid[:M, :M]
    corner = STAIR & ((cc - 20) + 3 * (rr - 30) <= 12)
    s = Script().frame(15, 15, cov=0.5, stair=corner, times=3).frame(15, 15, cov=0.96)
    s.frame(32, 18.5, gain=False)                                 # 1.5 cells before the true foot (col 20)
    assert s.states[-1] == OS
    s.frame(32, 18.5, stair=STAIR, gain=False)                    # the refit: foot at col 20, margin 1
    assert s.states[-1] == OS and float(s.topo.entrance[0]) == -1
    np.testing.assert_allclose(s.goal()[0], [32, 28 + 8 + 5], atol=1e-3)
    for c_ in np.arange(19.5, 40.6, 1.0):
        s.frame(32, c_, z=3.0 * np.clip((c_ - 19.5) / 17, 0, 1), gain=False)
    s.frame(32, 40, z=3.0, gain=False, times=CFG.floor_confirm)
    assert s.states[-1] == EF and int(s.topo.floor) == 1 and int(s.topo.fails[0]) == 0
    s = Script().frame(15, 15, cov=0.5, stair=STAIR, times=3).frame(15, 15, cov=0.96)
    s.frame(32, 19.5, gain=False).frame(32, 19.5 - CFG.match_margin - 0.5, gain=False)
    assert s.states[-1] == EF                                     # walking away from the foot still leaves


def test_a_stair_beside_the_part_seen_is_not_taken_in_at_the_foot():
    """OnStair at the foot (z at the floor) of a part seen skewed: its climb strip points at
    another stair, a separate component; that stair is not taken into the climbed one (it once
    was, and the rectangle then spanned both for good, a goal no climb reached). The floor's
    stair map refits the climbed stair once it is in sight, and the climb goes as before."""
    rr, cc = np.mgrid[:M, :M]
    part = STAIR & ((cc - 20) + (rr - 30) <= 5)                   # a skewed corner of the foot
    other = np.zeros((M, M), bool)
    other[18:22, 36:50] = True                                    # 8 rows away, on the strip's line
    s = Script().frame(15, 15, cov=0.5, stair=part, times=3).frame(15, 15, cov=0.96)
    c0 = np.asarray(s.topo.centre[0])
    s.frame(float(c0[0]), float(c0[1]), gain=False)
    assert s.states[-1] == OS
    s.frame(float(c0[0]), float(c0[1]), stair=part | other, gain=False, times=2)
    t = s.topo
    assert int(t.valid.sum()) == 2 and not np.asarray(t.climb_map).any()
    np.testing.assert_allclose(t.centre[0], c0, atol=1e-3)        # the other stair is an edge of its own
    s.frame(32, 19.5, stair=STAIR | other, gain=False)
    t = s.topo
    assert s.states[-1] == OS and abs(abs(float(t.axis[0, 1])) - 1) < 1e-5
    np.testing.assert_allclose(t.centre[0], [32, 28], atol=1e-4)
    for c_ in np.arange(20.5, 40.6, 1.0):
        s.frame(32, c_, z=3.0 * np.clip((c_ - 19.5) / 17, 0, 1), gain=False)
    s.frame(32, 40, z=3.0, gain=False, times=CFG.floor_confirm)
    assert s.states[-1] == EF and int(s.topo.floor) == 1 and int(s.topo.fails[0]) == 0


def test_stair_seen_skewed_is_refitted_while_climbing():
    """A depth camera beside a flight sees a wedge of it; the wedge's moments give a skewed axis
    and no refit happens at the foot (nothing new is seen there). On the flight, above the floor,
    the treads seen ahead refit the axis along the run and the centre line onto the flight."""
    rr, cc = np.mgrid[:M, :M]
    wedge = STAIR & ((cc - 20) + 3 * (rr - 30) <= 12)              # the near corner of the flight
    s = Script().frame(15, 15, cov=0.5, stair=wedge, times=3).frame(15, 15, cov=0.96)
    assert s.states[-1] == GTS and abs(float(s.topo.axis[0, 0])) > 0.05     # skewed
    c0 = np.asarray(s.topo.centre[0])
    s.frame(float(c0[0]), float(c0[1]), gain=False)
    assert s.states[-1] == OS
    s.frame(float(c0[0]), float(c0[1]), z=0.6, stair=STAIR, gain=False)   # up the flight: z off the floor
    s.frame(32, 23.5, z=0.7, stair=STAIR, gain=False)
    t = s.topo
    assert s.states[-1] == OS and abs(abs(float(t.axis[0, 1])) - 1) < 1e-5
    assert abs(float(t.centre[0, 0]) - 32) < 1e-4                 # the centre line on the flight
    lo, hi = float(t.centre[0, 1] - t.half_len[0]), float(t.centre[0, 1] + t.half_len[0])
    assert 18.5 <= lo <= 20 and abs(hi - 36) < 1e-3               # the flight, never shrunk
    assert float(t.half_wid[0]) >= 2 - 1e-4
    g = s.goal()[0]
    assert abs(g[0] - 32) < 1e-4 and abs(g[1] - (36 + 5)) < 1e-3  # past the far end, on the line
    for c_ in np.arange(24.5, 40.6, 1.0):
        s.frame(32, c_, z=3.0 * np.clip((c_ - 19.5) / 17, 0, 1), gain=False)
    s.frame(32, 40, z=3.0, gain=False, times=CFG.floor_confirm)
    assert s.states[-1] == EF and int(s.topo.floor) == 1 and int(s.topo.fails[0]) == 0


def test_f_done_without_coverage():
    s = Script().frame(10, 10, times=5).frame(10, 10, gain=False, times=CFG.t_thre - 1)
    assert s.states[-1] == EF
    s.frame(10, 10, gain=False)                                   # T_thre frames with no new area
    assert s.states[-1] == AE                                     # no stair: Cond 4
    s = Script().frame(10, 10, times=CFG.floor_budget)
    assert s.states[-1] == EF
    s.frame(10, 10)                                               # the time budget
    assert s.states[-1] == AE


def test_graph_grows_without_duplicates():
    part = np.zeros((M, M), bool)
    part[30:34, 20:27] = True                                     # the near part of the stair first
    s = Script().frame(15, 15, stair=part)
    assert int(s.topo.valid.sum()) == 1 and float(s.topo.half_len[0]) < 5
    s.frame(15, 15, stair=STAIR, times=2)                         # the whole stair, twice
    t = s.topo
    assert int(t.valid.sum()) == 1 and abs(float(t.half_len[0]) - 8) < 1e-4   # refitted
    other = np.zeros((M, M), bool)
    other[5:20, 50:54] = True
    speck = np.zeros((M, M), bool)
    speck[55:58, 5:8] = True                                      # 9 cells < min_stair_cells
    s.frame(15, 15, stair=other | speck)
    t = s.topo
    assert int(t.valid.sum()) == 2 and int(t.floor_a[1]) == 0 and int(t.floor_b[1]) == -1
    np.testing.assert_allclose(t.centre[1], [12.5, 52], atol=1e-4)
    assert abs(abs(float(t.axis[1, 0])) - 1) < 1e-5               # run along rows


def test_pieces_of_one_stair_seen_apart_merge():
    """A flight's foot and its landing seen apart are two parts, two edges; once the flight
    between them is seen the part holding both refits one edge and the other is dropped."""
    whole = np.zeros((M, M), bool)
    whole[30:36, 14:44] = True
    col = np.arange(M)[None, :] + 0.5
    z = np.where(whole, np.clip((col - 14) / 22, 0, 1) * 1.5 * np.ones((M, 1)), np.nan).astype(np.float32)
    pieces = whole & ((col < 24) | (col > 36))
    s = Script().frame(15, 15, stair=pieces, stair_z=z)
    assert int(s.topo.valid.sum()) == 2
    s.frame(15, 15, stair=whole, stair_z=z)
    t = s.topo
    assert int(t.valid.sum()) == 1
    k = int(np.flatnonzero(np.asarray(t.valid))[0])
    np.testing.assert_allclose(t.centre[k], [33, 29], atol=1e-3)
    assert abs(float(t.half_len[k]) - 15) < 1e-3 and int(t.floor_b[k]) == -1


def test_going_to_the_nearest_stair():
    other = np.zeros((M, M), bool)
    other[5:20, 50:54] = True                                     # c = (12.5, 52)
    s = Script().frame(15, 45, stair=STAIR | other).frame(15, 45, cov=0.99)
    near, far = edge_at(s.topo, (12.5, 52)), edge_at(s.topo, (32, 28))
    assert s.states[-1] == GTS and int(s.topo.target) == near     # nearer to (15, 45)
    np.testing.assert_allclose(s.goal()[0], [12.5, 52], atol=1e-4)
    s.frame(23, 39, gain=False)                                   # 2.5 cells nearer the other:
    assert int(s.topo.target) == near                             # k* is held, no flipping
    s.frame(30, 25, gain=False)                                   # much nearer the other
    assert int(s.topo.target) == far


def test_on_stair_goal_hand_made():
    rect = T.Rect(jnp.array([10.0, 20.0]), jnp.array([0.6, 0.8]), jnp.float32(5), jnp.float32(2),
                  jnp.int32(0))
    # entrance on the +axis side: the goal is past the -axis short side, on the centre line
    np.testing.assert_allclose(T.on_stair_goal(rect, 1.0, 3.0), [10 - 0.6 * 8, 20 - 0.8 * 8], atol=1e-5)
    np.testing.assert_allclose(T.on_stair_goal(rect, -1.0, 3.0), [10 + 0.6 * 8, 20 + 0.8 * 8], atol=1e-5)
    assert bool(T.inside_rectangle(jnp.array([10 + 0.6 * 5, 20 + 0.8 * 5]), rect, 0.01))
    assert not bool(T.inside_rectangle(jnp.array([10 - 0.8 * 2.5, 20 + 0.6 * 2.5]), rect, 0.1))


def l_stair_heights():
    """An L stair on the 64 x 64 grid (0.05 m cells) from z 0 to 3: a flight rising along +col
    (rows 10-20, cols 10-30, 0 -> 1.35 m), a landing at 1.5 m (rows 10-20, cols 30-40) and a flight
    along +row (rows 20-44, cols 30-40, 1.5 -> 3 m); NaN off the stair."""
    z = np.full((M, M), np.nan, np.float32)
    r, c = np.mgrid[:M, :M]
    a, land, b = (r >= 10) & (r < 20) & (c >= 10) & (c < 30), (r >= 10) & (r < 20) & (c >= 30) & (c < 40), \
        (r >= 20) & (r < 44) & (c >= 30) & (c < 40)
    z[a] = 0.15 * np.floor((c[a] - 10) / 2.2)
    z[land] = 1.5
    z[b] = 1.5 + 0.125 * (np.floor((r[b] - 20) / 2.0) + 1)
    return z, a, land, b


def test_climb_goal_follows_a_turning_stair():
    """OnStair's goal by the heights seen: with a flight and its landing seen, the landing (short of
    the next floor), and once the agent is on it a point to its left (it turns to look); with the
    whole L seen, past the top of its second flight along that flight; going down from the top, the
    landing first, then past the foot of the first flight."""
    z, a, land, b = l_stair_heights()
    goal = jax.jit(lambda seen, pose, z_from: T.climb_goal(seen, jnp.asarray(z), pose, z_from, CFG))
    pose = lambda r, c, yaw=0.0, h=0.0: jnp.array([r, c, h, yaw], jnp.float32)
    g, ok, _ = goal(jnp.asarray(a | land), pose(15, 12), 0.0)
    assert ok and np.allclose(g, [15, 35], atol=0.5)                      # the landing's centre
    g, ok, _ = goal(jnp.asarray(a | land), pose(15, 35, yaw=0.0, h=1.5), 0.0)
    assert ok and np.allclose(g, [15 + CFG.beyond_stair, 35], atol=1e-3)  # heading +col: left is +row
    g, ok, way = goal(jnp.asarray(a | land | b), pose(15, 35, h=1.5), 0.0)
    assert ok and g[0] > 44 + CFG.beyond_stair - 2 and 33 < g[1] < 37     # past the top, along +row
    assert float(way.axis[0]) > 0.99 and 3.5 < float(way.half_wid) < 6.5
    g, ok, _ = goal(jnp.asarray(b | land), pose(43, 35, h=3.0), 3.0)       # down: the landing first
    assert ok and np.allclose(g, [15, 35], atol=0.5)
    g, ok, _ = goal(jnp.asarray(a | land | b), pose(15, 35, h=1.5), 3.0)
    assert ok and g[1] < 10 - CFG.beyond_stair + 2 and 13 < g[0] < 17      # then past the foot
    g, ok, _ = goal(jnp.zeros((M, M), bool), pose(15, 35), 0.0)
    assert not ok                                                          # nothing seen: the rectangle's


def test_climb_goal_past_a_wide_landing_goes_on_away_from_the_agent():
    """A wide landing seen with the first step of the next flight (as on a stacked stairwell's mid
    landing): the highest cells reach floor_gap_m above the floor left, but the heights within
    climb_band_m of them barely rise, so they give no direction. The goal is then beyond_stair past
    those cells on the way from the agent to them (it was the rectangle's goal, not ok)."""
    z, a, land, b = l_stair_heights()
    first = b & (np.mgrid[:M, :M][0] < 21)                             # 10 cells at 1.625 m
    cfg = dataclasses.replace(CFG, floor_gap_m=1.6)
    pose = jnp.array([15.0, 32.0, 1.5, 0.0], jnp.float32)
    g, ok, way = jax.jit(lambda seen: T.climb_goal(seen, jnp.asarray(z), pose, 0.0, cfg))(jnp.asarray(land | first))
    far = np.array([20.5, 35.0])
    to_far = (far - np.asarray(pose[:2])) / np.linalg.norm(far - np.asarray(pose[:2]))
    assert ok and np.allclose(g, far + cfg.beyond_stair * to_far, atol=1e-3)
    assert np.allclose(way.axis, to_far, atol=1e-3)


# --- cases that must not break it ------------------------------------------------------------------
def test_unreachable_stair():
    other = np.zeros((M, M), bool)
    other[5:20, 50:54] = True
    s = Script().frame(15, 15, stair=STAIR | other).frame(15, 15, cov=0.99)
    near, far = edge_at(s.topo, (32, 28)), edge_at(s.topo, (12.5, 52))
    assert s.states[-1] == GTS and int(s.topo.target) == near
    s.frame(15, 15, gain=False, times=CFG.stall_frames)           # no progress
    assert int(s.topo.fails[near]) == 1
    s.frame(15, 15, gain=False)
    assert int(s.topo.target) == far                              # the other one now
    s.frame(15, 15, gain=False, times=CFG.stall_frames * 4)       # neither can be approached
    t = s.topo
    assert bool(t.unreachable[near]) and bool(t.unreachable[far])
    first = s.states.index(AE)                                    # nothing reachable is left:
    assert set(s.states[first:]) == {AE}                          # it stopped, and stays stopped


def test_stair_leading_to_an_explored_floor():
    s = Script().frame(15, 15, cov=0.5, stair=STAIR).frame(15, 15, cov=0.99)
    s.frame(32, 19.5, gain=False)
    climb(s)
    down = np.zeros((M, M), bool)
    down[50:54, 40:60] = True                                     # another stair, seen on floor 1
    s.frame(52, 35, z=3.0, cov=0.5, stair=down).frame(52, 35, z=3.0, cov=0.99)
    assert s.states[-1] == GTS and int(s.topo.target) == 1 and int(s.topo.floor_a[1]) == 1
    s.frame(52, 39.5, z=3.0, gain=False)
    assert s.states[-1] == OS
    for c_ in np.arange(39.5, 62, 1.0):                            # it leads down to floor 0
        s.frame(52, c_, z=3.0 * (1 - np.clip((c_ - 39.5) / 21, 0, 1)), gain=False)
    s.frame(52, 62, z=0.0, gain=False, times=CFG.floor_confirm + 2)
    t = s.topo
    assert int(t.seen.sum()) == 2 and int(t.floor) == 0           # no third node
    assert int(t.floor_b[1]) == 0 and bool(t.visited[1])
    assert s.states[-1] == AE                                     # floor 0 done, all stairs visited


def test_routes_back_through_a_traversed_stair():
    other = np.zeros((M, M), bool)
    other[5:20, 50:54] = True
    s = Script().frame(15, 15, cov=0.5, stair=STAIR | other).frame(15, 15, cov=0.99)
    a, b = edge_at(s.topo, (32, 28)), edge_at(s.topo, (12.5, 52))
    assert int(s.topo.target) == a                                # the nearer one first
    s.frame(32, 19.5, gain=False)
    climb(s)                                                      # up to floor 1
    top = np.zeros((M, M), bool)
    top[30:34, 28:36] = True                                      # the stair's top, seen from floor 1
    s.frame(32, 41, z=3.0, cov=0.99, stair=top)                   # floor 1 done, b still open below
    t = s.topo
    assert s.states[-1] == GTS and int(t.target) == a and int(t.floor) == 1  # back through a
    s.frame(32, 36.5, z=3.0, gain=False)
    assert s.states[-1] == OS and float(s.topo.entrance[a]) == 1
    np.testing.assert_allclose(s.goal()[0], [32, 28 - 8 - 5], atol=1e-3)     # downwards
    for c_ in np.arange(36.5, 16, -1.0):
        s.frame(32, c_, z=3.0 * np.clip((c_ - 19.5) / 17, 0, 1), gain=False)
    s.frame(32, 16, gain=False, times=CFG.floor_confirm + 1)
    t = s.topo
    assert int(t.floor) == 0 and int(t.floor_a[a]) == 0 and int(t.floor_b[a]) == 1
    assert s.states[-1] == GTS and int(t.target) == b             # and on to the open stair


@pytest.mark.parametrize("rise", [0.0, 3.0])
def test_stair_seen_from_both_floors_is_one_edge(rise):
    """A second stair B is seen from floor 0 (heights 0 to 3 m) and, after climbing A, from floor 1.
    There its heights 0 to 3 m join the two floors: it is B's edge seen from its other end (resolved,
    nothing left to climb). Heights 3 to 6 m at the same place are another stair above B, stacked in
    its stairwell: a new edge."""
    other = np.zeros((M, M), bool)
    other[5:20, 50:54] = True
    z = np.where(other, 3.0 * (np.arange(M)[:, None] - 5) / 14, np.nan).astype(np.float32)
    s = Script().frame(15, 15, cov=0.5, stair=STAIR | other, stair_z=z).frame(15, 15, cov=0.99)
    b = edge_at(s.topo, (12.5, 52))
    assert int(s.topo.target) == edge_at(s.topo, (32, 28))       # the nearer stair, A, first
    np.testing.assert_allclose([s.topo.z_lo[b], s.topo.z_hi[b]], [0, 3], atol=1e-5)
    s.frame(32, 19.5, gain=False)
    climb(s)
    s.frame(32, 41, z=3.0, cov=0.5, stair=other, stair_z=z + rise, times=2)
    t = s.topo
    assert int(t.floor) == 1
    if rise == 0:
        assert int(t.valid.sum()) == 2 and bool(t.visited[b]) and int(t.floor_b[b]) == 1
        s.frame(32, 41, z=3.0, cov=0.99)
        assert s.states[-1] == AE                                 # not down B and up again
    else:
        assert int(t.valid.sum()) == 3 and not bool(t.visited[b]) and int(t.floor_b[b]) == -1
        up = int(np.flatnonzero(np.asarray(t.floor_a) == 1)[0])
        assert int(t.floor_b[up]) == -1 and float(t.z_lo[up]) > 2.9
        s.frame(32, 41, z=3.0, cov=0.99)
        assert s.states[-1] == GTS


def test_stairs_stacked_in_one_stairwell_are_two_edges():
    """A stair 1 -> 2 stacked on the stair 0 -> 1 (the same footprint, 3 m higher). From floor 1
    the cells nearest its height show the upper stair rising over the first half and the lower
    one falling over the second: one component in plan, split by heights into the stair arrived
    by (going down: the traversed edge) and a new edge going up, which is climbed next."""
    col = np.arange(M)[None, :] + 0.5
    ramp = np.clip((col - 20) / 16, 0, 1) * 3.0 * np.ones((M, 1))
    z0 = np.where(STAIR, ramp, np.nan).astype(np.float32)
    s = Script().frame(15, 15, cov=0.5, stair=STAIR, stair_z=z0).frame(15, 15, cov=0.99)
    s.frame(32, 19.5, gain=False)
    climb(s)
    lower, upper = z0, z0 + 3.0
    z1 = np.where(np.abs(upper - 3) < np.abs(lower - 3), upper, lower).astype(np.float32)
    s.frame(32, 41, z=3.0, cov=0.5, stair=STAIR, stair_z=z1, times=2)
    t = s.topo
    assert int(t.floor) == 1 and int(t.valid.sum()) == 2
    up = int(np.flatnonzero(np.asarray(t.valid) & (np.asarray(t.floor_a) == 1))[0])
    assert int(t.floor_b[up]) == -1 and float(t.z_lo[up]) >= 2.9 and float(t.z_hi[up]) > 4
    assert float(t.centre[up][1]) < 28                             # the half that rises
    s.frame(32, 41, z=3.0, cov=0.99)
    assert s.states[-1] == GTS and int(s.topo.target) == up


def test_a_stair_down_with_a_flush_top_is_one_stair():
    """From floor 1 the stair arrived by shows its heights, its top steps flush with the floor: a
    region with no cell above the floor is not split (its top is no stair of its own going up)."""
    col = np.arange(M)[None, :] + 0.5
    z0 = np.where(STAIR, np.clip((col - 20) / 16, 0, 1) * 3.0 * np.ones((M, 1)), np.nan).astype(np.float32)
    s = Script().frame(15, 15, cov=0.5, stair=STAIR, stair_z=z0).frame(15, 15, cov=0.99)
    s.frame(32, 19.5, gain=False)
    climb(s)
    z1 = z0.copy()
    z1[:, 33:36] = np.where(STAIR[:, 33:36], 3.0, np.nan)           # 12 cells at the floor's height
    s.frame(32, 41, z=3.0, cov=0.5, stair=STAIR, stair_z=z1, times=2).frame(32, 41, z=3.0, cov=0.99)
    assert int(s.topo.valid.sum()) == 1 and s.states[-1] == AE


def test_a_stair_is_stepped_on_at_its_floors_end():
    """GoingToStair enters OnStair within the stair's rectangle only where the stair cells near the
    agent include one at the floor's height: at the foot, not beside the walled top end (whose
    cells are 2.7 m up), where a rectangle fitted to a part seen may reach."""
    col = np.arange(M)[None, :] + 0.5
    z0 = np.where(STAIR, np.clip((col - 20) / 16, 0, 1) * 3.0 * np.ones((M, 1)), np.nan).astype(np.float32)
    s = Script().frame(15, 15, cov=0.5, stair=STAIR, stair_z=z0).frame(15, 15, cov=0.99)
    assert s.states[-1] == GTS
    s.frame(32, 36.5, gain=False)                                 # in the rectangle's margin, at the top
    assert s.states[-1] == GTS
    s.frame(32, 19.5, gain=False)                                 # the foot
    assert s.states[-1] == OS and float(s.topo.entrance[0]) == -1


@pytest.mark.parametrize("block_at_top", [True, False])
def test_a_stair_is_not_stepped_on_beside_it_where_its_rectangle_reaches_past(block_at_top):
    """A flight seen with a block of stair cells at one end (a landing at its top, 3 m up, or at
    its foot, at the floor's height) fits a rectangle wider than the flight: within it but beside
    the flight, with no stair cell near, the nearest stair cell within end_look_m decides: where
    it is 2.3 m up the agent stays in GoingToStair (the old rule stepped on there); by the block
    at the floor's height it steps on."""
    col = np.arange(M)[None, :] + 0.5
    stair = STAIR.copy()
    stair[24:40, slice(36, 44) if block_at_top else slice(12, 20)] = True
    z = np.where(stair, np.clip((col - 20) / 16, 0, 1) * 3.0 * np.ones((M, 1)), np.nan).astype(np.float32)
    s = Script().frame(15, 15, cov=0.5, stair=stair, stair_z=z).frame(15, 15, cov=0.99)
    assert s.states[-1] == GTS
    rect = jax.tree.map(lambda a: a[0], T.edge_rects(s.topo))
    rc = (26.0, 32.0) if block_at_top else (26.0, 23.0)             # 4.5 / 3.5 cells from the nearest
    assert bool(T.inside_rectangle(jnp.array(rc), rect, CFG.on_stair_margin))
    s.frame(*rc, gain=False)
    assert s.states[-1] == (GTS if block_at_top else OS)


def test_floor_without_stair():
    s = Script().frame(10, 10, cov=0.5, times=3).frame(10, 10, cov=0.96)
    assert s.states == [EF, EF, EF, AE] and int(s.topo.valid.sum()) == 0


def test_detector_misses_a_stair_for_a_while():
    part = np.zeros((M, M), bool)
    part[30:34, 26:36] = True
    s = Script().frame(15, 15, stair=part).frame(15, 15, times=5)  # seen once, then missed
    assert int(s.topo.valid.sum()) == 1
    shifted = np.zeros((M, M), bool)
    shifted[30:34, 20:30] = True                                   # seen again, another part
    s.frame(15, 15, stair=shifted).frame(15, 15, cov=0.99)
    t = s.topo
    assert int(t.valid.sum()) == 1 and s.states[-1] == GTS         # one edge: the masks accumulated
    assert bool(t.stair_map[0][STAIR].all()) and abs(float(t.half_len[0]) - 8) < 1e-4


def test_pose_jumps():
    s = Script().frame(15, 15, stair=STAIR, times=2)
    s.frame(900.0, -400.0, times=2)                               # x, y far off the map
    s.frame(15, 15, z=3.2)                                        # one frame of a wrong z
    s.frame(15, 15, times=2)
    t = s.topo
    assert int(t.seen.sum()) == 1 and int(t.floor) == 0 and int(t.valid.sum()) == 1
    assert s.states == [EF] * 7 and bool(t.pose_ok)
    before = t
    s.frame(np.nan, 15, z=0.0)
    t = s.topo
    assert not bool(t.pose_ok) and int(t.frame) == int(before.frame) + 1
    for name in ("state", "floor", "seen", "valid", "explored_cells", "pose"):
        np.testing.assert_array_equal(getattr(t, name), getattr(before, name))
    s.frame(15, 15)
    assert bool(s.topo.pose_ok)
    s.frame(15, 15, z=1.2, times=10)                              # between floors: no floor at all
    assert int(s.topo.seen.sum()) == 1


def test_climb_that_changes_no_floor():
    s = Script().frame(15, 15, stair=STAIR).frame(15, 15, cov=0.99)
    s.frame(32, 19.5, gain=False)
    assert s.states[-1] == OS
    s.frame(32, 15, gain=False)               # back out through the entrance, past match_margin
    assert s.states[-1] == EF and int(s.topo.arriving) == 0
    s.frame(32, 15, gain=False, times=CFG.arrive_frames)
    t = s.topo
    assert int(t.fails[0]) == 1 and int(t.arriving) == -1 and int(t.seen.sum()) == 1
    s.frame(32, 15, gain=False)
    assert s.states[-1] == GTS and int(s.topo.target) == 0         # and tries again


# --- batching, jit, helpers -----------------------------------------------------------------------
def test_vmap_matches_unbatched():
    rng = np.random.default_rng(1)
    B, n = 3, 12
    poses = np.stack([rng.uniform(10, 50, (n, B)), rng.uniform(10, 50, (n, B)),
                      np.where(rng.random((n, B)) < 0.3, 3.0, 0.0), np.zeros((n, B))], -1)
    beliefs = (rng.random((n, B, M, M)) < 0.02).astype(np.uint8) * EXPLORED
    stairs = np.zeros((n, B, M, M), bool)
    stairs[:, 1] = STAIR
    stairs[3:, 2, 5:20, 50:54] = True
    covs = rng.uniform(0.5, 1.0, (n, B)).astype(np.float32)
    batched = jax.jit(jax.vmap(FST.update))
    tb = jax.tree.map(lambda x: jnp.stack([x] * B), FST.init())
    singles = [FST.init() for _ in range(B)]
    for i in range(n):
        tb = batched(tb, poses[i].astype(np.float32), beliefs[i], stairs[i], covs[i])
        singles = [UPDATE(singles[b], poses[i, b], beliefs[i, b], stairs[i, b], covs[i, b]) for b in range(B)]
    for b in range(B):
        jax.tree.map(lambda x, y: np.testing.assert_array_equal(x[b], y), tb, singles[b])
    assert len({int(s.state) for s in singles} | {int(s.valid.sum()) for s in singles}) > 1
    # and without jit, one step is the same
    eager = FST.update(singles[1], poses[0, 1], beliefs[0, 1], stairs[0, 1], covs[0, 1])
    jitted = UPDATE(singles[1], poses[0, 1], beliefs[0, 1], stairs[0, 1], covs[0, 1])
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, atol=1e-5), eager, jitted)


def test_local_action_round_trip():
    pose = jnp.array([100.3, 57.8, 0.0, 1.0])
    goal = jnp.array([90.0, 70.5])
    a = T.local_action(goal, pose, 120)
    np.testing.assert_allclose(a, [70.5 - 57 + 60, 90 - 100 + 60])
    np.testing.assert_allclose(T.global_goal(a, pose, 120), goal)


def test_config_errors():
    with pytest.raises(ValueError, match="TopologyConfig.floor_tol_m"):
        T.TopologyConfig(floor_tol_m=3.0)
    with pytest.raises(ValueError, match="TopologyConfig.max_fails"):
        dataclasses.replace(CFG, max_fails=0)
