"""Plain numpy references of the world's kernels: sensor, map update, frontiers, planner, step.

Written for clarity (loops where the JAX code vectorises); tests check that the JAX kernels agree
with them, and the benchmark reports their speed as a ratio.
"""
import math

import numpy as np

from envs import floor as fl
from envs.planner import BIG, FORWARD, LEFT, RIGHT
from envs.sensor import EXPLORED, OBSTACLE, VISITED


def raycast(cells, pose, hfov, n_rays, range_cells):
    """Per ray, sample by sample (the sensor model of envs/sensor.py); returns (list of seen
    cells per ray, list of hit cell or None)."""
    from envs.sensor import SAMPLE_STEP, n_ray_samples
    M = cells.shape[0]
    S = n_ray_samples(range_cells)

    def blocked(rc):
        return not (0 <= rc[0] < M and 0 <= rc[1] < M) or bool(cells[rc] & fl.BLOCKED)

    seen_all, hits = [], []
    p = np.asarray(pose, np.float32)
    for theta in np.float32(p[2]) + np.linspace(-hfov / 2, hfov / 2, n_rays, dtype=np.float32):
        d = np.array([np.sin(theta), np.cos(theta)], np.float32)
        seen, hit, prev = [], None, None
        for k in range(S):
            t = np.float32(k * SAMPLE_STEP)
            cell = tuple(int(v) for v in np.floor(p[:2] + t * d))
            if prev is not None and cell[0] != prev[0] and cell[1] != prev[1]:
                s1, s2 = (cell[0], prev[1]), (prev[0], cell[1])
                if blocked(s1) or blocked(s2):
                    hit = s1 if blocked(s1) else s2
                    if t - SAMPLE_STEP / 2 >= range_cells:
                        hit = None
                    break
            if blocked(cell):
                hit = cell if t < range_cells else None
                break
            if t < range_cells and cell != prev:
                seen.append(cell)
            prev = cell
        seen_all.append(seen)
        hits.append(hit)
    return seen_all, hits


def update_belief(belief, seen_all, hits):
    M = belief.shape[0]
    b = belief.copy()
    for seen in seen_all:
        for r, c in seen:
            b[r, c] |= EXPLORED
    for h in hits:
        if h is not None and 0 <= h[0] < M and 0 <= h[1] < M:
            b[h] |= EXPLORED | OBSTACLE
    return b


def frontier_edges(belief):
    known = (belief & EXPLORED) > 0
    free = known & ((belief & OBSTACLE) == 0)
    h, w = belief.shape
    out = np.zeros_like(free)
    for r in range(h):
        for c in range(w):
            if free[r, c]:
                for rr, cc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
                    if 0 <= rr < h and 0 <= cc < w and not known[rr, cc]:
                        out[r, c] = True
    return out


def patches_with_edges(belief, P):
    """1.0 for each of the P x P patches (row-major) holding a frontier edge cell; all 1 if none."""
    e = frontier_edges(belief)
    n = belief.shape[0] // P
    has = np.array([e[i * n:(i + 1) * n, j * n:(j + 1) * n].any() for i in range(P) for j in range(P)], np.float32)
    return has if has.any() else np.ones(P * P, np.float32)


def frontier_components(mask):
    """The 8-connected components of ``mask`` (flood fill): lists of (row, col), in the order of
    their first cell in row-major order."""
    h, w = mask.shape
    done, comps = np.zeros_like(mask), []
    for r0, c0 in zip(*np.nonzero(mask)):
        if done[r0, c0]:
            continue
        comp, todo = [], [(r0, c0)]
        done[r0, c0] = True
        while todo:
            r, c = todo.pop()
            comp.append((r, c))
            for rr in (r - 1, r, r + 1):
                for cc in (c - 1, c, c + 1):
                    if 0 <= rr < h and 0 <= cc < w and mask[rr, cc] and not done[rr, cc]:
                        done[rr, cc] = True
                        todo.append((rr, cc))
        comps.append(comp)
    return comps


def frontier_regions(mask, min_cells):
    """Cells of ``mask`` in 8-connected components of at least ``min_cells`` cells."""
    out = np.zeros_like(mask)
    for comp in frontier_components(mask):
        if len(comp) >= min_cells:
            out[tuple(np.array(comp).T)] = True
    return out


def goal_frontier_distance(belief, goal, d_max):
    f = frontier_edges(belief)
    g = np.floor(goal).astype(int)
    rr, cc = np.nonzero(f)
    if rr.size == 0:
        return np.inf
    d = np.sqrt((rr - g[0]) ** 2 + (cc - g[1]) ** 2).min()
    return d if d <= d_max else np.inf


def frontier_reward(d, d_min, d_max):
    if d >= d_max:
        return 0.0
    return 0.05 / d if d >= d_min else 0.005


def eikonal_update(u):
    p = np.pad(u, 1, constant_values=BIG)
    a = np.minimum(p[:-2, 1:-1], p[2:, 1:-1])
    b = np.minimum(p[1:-1, :-2], p[1:-1, 2:])
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    two = 0.5 * (a + b + np.sqrt(np.maximum(2.0 - (a - b) ** 2, 0.0)))
    return np.where(hi - lo >= 1.0, lo + 1.0, two)


def relax(u, blocked, source, iters):
    red = np.add.outer(np.arange(u.shape[0]), np.arange(u.shape[1])) % 2 == 0
    for i in range(iters):
        t = np.minimum(source, eikonal_update(u))
        new = np.where(t > u + 1e-3, source, t)
        u = np.where(blocked, BIG, np.where(red if i % 2 == 0 else ~red, new, u))
    return u


def soft_source(shape, goal, w):
    r = np.arange(shape[0])[:, None] + 0.5
    c = np.arange(shape[1])[None, :] + 0.5
    d = np.sqrt((r - goal[0]) ** 2 + (c - goal[1]) ** 2)
    return np.where(d < 0.5, 0.0, w * d)


def crop(a, tl, size, fill):
    out = np.full((size, size), fill, a.dtype)
    h, w = a.shape
    r0, c0 = max(tl[0], 0), max(tl[1], 0)
    r1, c1 = min(tl[0] + size, h), min(tl[1] + size, w)
    if r1 > r0 and c1 > c0:
        out[r0 - tl[0]:r1 - tl[0], c0 - tl[1]:c1 - tl[1]] = a[r0:r1, c0:c1]
    return out


def observe_maps(belief, pose, L, G, agent_cells):
    """The 8 x L x L stacked map m_t: the local L x L window round the agent, then the G x G global
    window (the map in its middle when the map is no larger, else round the agent inside the
    map), each flag max-pooled over (G / L)^2 blocks; a channel per flag and the agent's disk."""
    M, k = belief.shape[0], G // L
    r0, c0 = int(math.floor(pose[0])), int(math.floor(pose[1]))
    if M <= G:
        gtl = ((M - G) // 2, (M - G) // 2)
    else:
        gtl = tuple(min(max(v - G // 2, 0), M - G) for v in (r0, c0))
    out = []
    for tl, size, step, radius in (((r0 - L // 2, c0 - L // 2), L, 1, max(agent_cells, 1.0)),
                                   (gtl, G, k, max(agent_cells, k))):
        m = crop(belief, tl, size, 0)
        blocks = m.reshape(L, step, L, step)
        flags = [np.bitwise_or.reduce(np.bitwise_or.reduce(blocks & f, axis=3), axis=1) > 0
                 for f in (OBSTACLE, EXPLORED, VISITED)]
        centre = (np.arange(L) + 0.5) * step
        pos = (centre[:, None] + tl[0] - pose[0]) ** 2 + (centre[None, :] + tl[1] - pose[1]) ** 2 <= radius ** 2
        out += [flags[0], flags[1], pos, flags[2]]
    return np.stack(out).astype(np.uint8), np.array(gtl)


def coarse_blocked(obstacle, stride, offsets):
    h, w = obstacle.shape
    pooled = obstacle.reshape(h // stride, stride, w // stride, stride).any(axis=(1, 3))
    return fl._shift_any(pooled, offsets)


def lookup(field, r, c):
    h, w = field.shape
    r, c = math.floor(r), math.floor(c)
    return field[r, c] if (0 <= r < h and 0 <= c < w) else BIG


def follow(field, pos, yaw, ring, ring_angles, turn, tolerance=1e-3):
    here = lookup(field, *pos)
    vals = [lookup(field, pos[0] + o[0], pos[1] + o[1]) for o in ring]
    k = int(np.argmin(vals))
    stg = (pos[0] + ring[k][0], pos[1] + ring[k][1])
    if vals[k] >= here - tolerance:
        return LEFT, True, stg
    d = ring_angles[k] - yaw
    delta = math.atan2(math.sin(d), math.cos(d))
    if abs(delta) <= turn:
        return FORWARD, False, stg
    return (LEFT if delta > 0 else RIGHT), False, stg


class NumpyWorld:
    """The world's step in numpy (no depth noise), mirroring envs.world.World on one floor."""

    def __init__(self, world):
        self.w = world
        self.c = world.config
        self.ring = np.asarray(world.ring, np.float64)
        self.ring_angles = np.asarray(world.ring_angles, np.float64)

    def sense(self, belief, cells, pose):
        seen, hits = raycast(cells, pose, self.w.hfov, self.c.n_rays, self.w.range_cells)
        b = update_belief(belief, seen, hits)
        b[int(math.floor(pose[0])), int(math.floor(pose[1]))] |= VISITED
        return b

    def reset(self, cells, start, yaw):
        pose = np.array([start[0] + 0.5, start[1] + 0.5, yaw])
        belief = self.sense(np.zeros(cells.shape, np.uint8), cells, pose)
        return dict(pose=pose, belief=belief, path_length=0.0, frame=0)

    def blocked(self, s):
        c, w = self.c, self.w
        b = coarse_blocked(crop((s["belief"] & OBSTACLE) > 0, s["window"], c.L, True),
                           c.plan_stride, w.plan_offsets)
        q = np.floor((s["pose"][:2] - s["window"]) / c.plan_stride).astype(int)
        b[max(q[0] - 1, 0):q[0] + 2, max(q[1] - 1, 0):q[1] + 2] = False
        return b | s["bumped"]

    def source(self, s):
        c = self.c
        return soft_source((self.w.P, self.w.P), (s["goal"] - s["window"]) / c.plan_stride,
                           c.plan_goal_weight)

    def frame(self, s, cells):
        """One frame: planner sweeps, the action that follows the field, the move, the sensing.
        ``s`` holds EnvState's fields as numpy arrays (pose, belief, field, bumped, window, goal,
        path_length, frame)."""
        c, w = self.c, self.w
        s = {k: np.array(v) for k, v in s.items()}
        field = relax(s["field"], self.blocked(s), self.source(s), c.plan_iters)
        pose = s["pose"].astype(np.float64)
        q = (pose[:2] - s["window"]) / c.plan_stride
        act, _, stg = follow(field, q, pose[2], self.ring, self.ring_angles, w.turn)
        yaw = pose[2] + (w.turn if act == LEFT else -w.turn if act == RIGHT else 0.0)
        yaw = math.atan2(math.sin(yaw), math.cos(yaw))
        target = pose[:2] + (w.forward_cells * np.array([math.sin(yaw), math.cos(yaw)])
                             if act == FORWARD else 0.0)
        mid = 0.5 * (target + pose[:2])
        ok = all(cells[int(math.floor(p[0])), int(math.floor(p[1]))] & fl.NAVIGABLE
                 for p in (target, mid))
        new = target if ok else pose[:2]
        if act == FORWARD and not ok:
            for p in ((target - s["window"]) / c.plan_stride, stg):
                br, bc = int(math.floor(p[0])), int(math.floor(p[1]))
                if 0 <= br < w.P and 0 <= bc < w.P:
                    s["bumped"][br, bc] = True
        s["path_length"] = s["path_length"] + float(np.linalg.norm(new - pose[:2])) * c.cell_size
        s["pose"] = np.array([new[0], new[1], yaw])
        s["belief"] = self.sense(s["belief"], cells, s["pose"])
        s["field"], s["frame"] = field, s["frame"] + 1
        return s, act

    def begin(self, s, action):
        """The start of a global step: the goal, the planning window, r_f."""
        c = self.c
        s = dict(s)
        tl = np.floor(s["pose"][:2]).astype(int) - c.L // 2
        goal = tl + np.array([action[1], action[0]], np.float64)   # clipped to the window or the map
        s["goal"], s["window"] = np.clip(goal, np.minimum(tl, 0), np.maximum(tl + c.L, c.M) - 1e-3), tl
        s["bumped"] = np.zeros((self.w.P, self.w.P), bool)
        r_f = frontier_reward(goal_frontier_distance(s["belief"], s["goal"], c.d_max), c.d_min, c.d_max)
        s["field"] = np.where(self.blocked(s), BIG, self.source(s))
        return s, r_f

    def step(self, s, cells, action):
        """One global step from a state dict; returns (state, reward)."""
        c = self.c
        explored0 = ((s["belief"] & EXPLORED) > 0).sum()
        s, r_f = self.begin(s, action)
        for _ in range(c.frames_per_goal):
            s, _ = self.frame(s, cells)
        r_g = (((s["belief"] & EXPLORED) > 0).sum() - explored0) * c.cell_size ** 2 * c.area_scale
        return s, r_g + c.frontier_weight * r_f
