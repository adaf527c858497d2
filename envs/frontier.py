"""Frontiers: known free cells next to unknown ones, their clusters, and D_{f,g}.

A frontier edge cell is an EXPLORED, non-OBSTACLE cell with an unexplored 4-neighbour (paper V-B:
the frontier reward uses these edge cells directly, not clusters). Clusters (8-connected
components of frontier cells) serve the frontier baselines; ``frontier_regions`` keeps those of at
least a minimum size (Yamauchi's frontier regions: a gap smaller than the robot is not one).
"""
import jax
import jax.numpy as jnp

from envs.sensor import EXPLORED, OBSTACLE


def frontier_edges(belief):
    """bool mask of frontier edge cells of a belief map (cells beyond its border count as known)."""
    return edges_of((belief & EXPLORED) > 0, (belief & OBSTACLE) > 0)


def edges_of(known, obstacle):
    """``frontier_edges`` of the bool masks of known and of obstacle cells."""
    free = known & ~obstacle
    p = jnp.pad(known, 1, constant_values=True)
    unknown_nb = ~(p[:-2, 1:-1] & p[2:, 1:-1] & p[1:-1, :-2] & p[1:-1, 2:])
    return free & unknown_nb


def patches_with_edges(known, obstacle, P):
    """[P^2] float, row-major: 1 for each of the P x P patches of an L x L map that holds a
    ``edges_of`` cell, 0 for the others; all 1 where the map has none."""
    L = known.shape[-1]
    has = edges_of(known, obstacle).astype(jnp.float32).reshape(P, L // P, P, L // P).max((1, 3)).reshape(-1)
    return jnp.where(has.max() > 0, has, 1.0)


def crop(a, top_left, size, fill):
    """a[top:top+size, left:left+size] with out-of-range cells set to ``fill``."""
    h, w = a.shape
    r = top_left[0] + jnp.arange(size)
    c = top_left[1] + jnp.arange(size)
    ok = ((r >= 0) & (r < h))[:, None] & ((c >= 0) & (c < w))[None, :]
    v = a[jnp.clip(r, 0, h - 1)[:, None], jnp.clip(c, 0, w - 1)[None, :]]
    return jnp.where(ok, v, jnp.asarray(fill, a.dtype))


def goal_frontier_distance(belief, goal, d_max):
    """D_{f,g}: cells from the goal's cell to the nearest frontier edge cell; inf if none < d_max.

    Only frontiers within ``d_max`` matter for the reward, so the search is a (2 d_max + 1)^2
    crop around the goal (one cell more on each side for the neighbour test).
    """
    g = jnp.floor(goal).astype(jnp.int32)
    k = int(d_max)
    window = crop(belief, g - (k + 1), 2 * k + 3, EXPLORED | OBSTACLE)
    f = frontier_edges(window)[1:-1, 1:-1]
    d = jnp.arange(-k, k + 1, dtype=jnp.float32)
    dist = jnp.sqrt(d[:, None] ** 2 + d[None, :] ** 2)
    return jnp.min(jnp.where(f, dist, jnp.inf))


def frontier_reward(d, d_min, d_max):
    """r_f of the paper's equation: 0 for D >= D_max, 0.05 / D for D_min <= D < D_max, 0.005 below."""
    return jnp.where(d >= d_max, 0.0, jnp.where(d >= d_min, 0.05 / jnp.maximum(d, 1e-6), 0.005))


def frontier_clusters(mask, init=None):
    """8-connected components of ``mask``: int32 labels (the smallest flat index of the component's
    cells; -1 off the mask).

    Min-label propagation with pointer jumping (label = label[label]) until nothing changes: a
    few rounds for compact clusters, at most one per cell of the longest path in a component.
    ``init`` (int32 [h, w]): labels to start from, each the flat index of a cell of the same
    component (its own index, or a label known already: those components take one round).
    """
    h, w = mask.shape
    n = h * w
    big = jnp.int32(n)
    lab0 = jnp.where(mask, jnp.arange(n, dtype=jnp.int32).reshape(h, w) if init is None else init, big)

    def round_(lab):
        p = jnp.pad(lab, 1, constant_values=big)
        m = lab
        for dr in (0, 1, 2):
            for dc in (0, 1, 2):
                m = jnp.minimum(m, p[dr:dr + h, dc:dc + w])
        flat = jnp.append(jnp.where(mask, m, big).reshape(-1), big)
        return jnp.where(mask, flat[flat[m]], big)   # pointer jumping

    def cond(c):
        return c[1]

    def body(c):
        new = round_(c[0])
        return new, jnp.any(new != c[0])

    lab, _ = jax.lax.while_loop(cond, body, (lab0, jnp.array(True)))
    return jnp.where(mask, lab, -1)


def cluster_sizes(lab):
    """int32 [n]: cells of each label of ``frontier_clusters``' labels (flattened), at the label's
    flat index (0 where no component is labelled)."""
    lab = lab.reshape(-1)
    n = lab.shape[0]
    return jnp.zeros(n + 1, jnp.int32).at[jnp.where(lab >= 0, lab, n)].add(1)[:n]


def label_sums(lab, n, *values):
    """float32 [n, len(values)]: each value ([h, w], or a scalar) summed over the cells of each
    label of ``lab`` (int [h, w]: the cell's label in [0, n), -1: none). A scatter of h * w cells,
    not n masks of them."""
    x = jnp.stack([jnp.broadcast_to(jnp.asarray(v, jnp.float32), lab.shape).reshape(-1) for v in values], -1)
    if n == 1:                                                          # a mask: a plain sum is faster
        return jnp.sum(jnp.where(lab.reshape(-1, 1) == 0, x, 0.0), 0, keepdims=True)
    return jax.ops.segment_sum(x, jnp.where(lab >= 0, lab, n).reshape(-1), n + 1)[:n]


def frontier_regions(mask, min_cells):
    """Cells of ``mask`` in 8-connected components of at least ``min_cells`` cells."""
    lab = frontier_clusters(mask)
    return mask & (cluster_sizes(lab)[jnp.maximum(lab, 0)] >= min_cells)
