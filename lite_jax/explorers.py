"""Non-learned explorers behind the policies' interface: ``choose(key, obs) -> goals [B, 2]``.

They see what the policy sees (the local L x L channels of the observation) and answer with a goal
in the local map every 25 frames, as the paper transfers the frontier methods to LITE-2D's
framework. Path lengths are geodesic, from the same Eikonal solver as the local planner (on its
coarse grid), over known obstacles dilated by the agent; frontiers are envs.frontier's edges.
"""
import math

import jax
import jax.numpy as jnp

from envs import floor as fl
from envs import frontier, planner
from envs.sensor import EXPLORED, OBSTACLE


def local_belief(maps):
    """The local belief map (EXPLORED | OBSTACLE flags) of one observation's channels."""
    return (maps[1] * EXPLORED) | (maps[0] * OBSTACLE)


def geodesic_from_agent(belief, world, sweeps):
    """Coarse geodesic distance (in fine cells) from the agent, at the local map's centre."""
    c = world.config
    s = c.plan_stride
    blocked = planner.coarse_blocked((belief & OBSTACLE) > 0, s, world.plan_offsets)
    P = c.L // s
    a = c.L // 2 // s
    i = jnp.arange(P)
    near = (jnp.abs(i - a) <= 1)[:, None] & (jnp.abs(i - a) <= 1)[None, :]
    blocked = blocked & ~near
    src = jnp.full((P, P), planner.BIG).at[a, a].set(0.0)
    d = planner.relax(src, blocked, src, sweeps)
    d = jnp.repeat(jnp.repeat(d, s, 0), s, 1)   # back to fine cells
    return jnp.where(d >= planner.BIG, jnp.inf, d * s)


def _fallback(key, L):
    return jax.random.uniform(key, (2,), minval=0, maxval=L)


def _cell_to_goal(idx, L):
    r, cidx = idx // L, idx % L
    return jnp.stack([cidx, r]).astype(jnp.float32) + 0.5     # (x, y) = (col, row)


def robot_cells(c):
    """The robot's diameter (2 x agent_radius) in cells: the smallest frontier region that counts."""
    return math.ceil(2 * c.agent_radius / c.cell_size)


def frontier_cell(world, bias=None):
    """``(goal [2], maps) -> (cell [2], found)``: the nearest (straight-line) cell centre of a
    frontier region at least the robot's diameter in the local map; ``goal`` where there is none.
    With ``bias`` A: of ``nearest_frontier_paths``' candidates, the one of least path length from
    the agent + A x distance from ``goal`` (cells): the goal biases Nearest Frontier's order."""
    L, min_cells = world.config.L, robot_cells(world.config)
    r, col = jnp.meshgrid(jnp.arange(L), jnp.arange(L), indexing="ij")
    paths = None if bias is None else nearest_frontier_paths(world)

    def one(goal, maps):
        d2 = (col + 0.5 - goal[0]) ** 2 + (r + 0.5 - goal[1]) ** 2
        if bias is None:
            f = frontier.frontier_regions(frontier.frontier_edges(local_belief(maps)), min_cells)
            cost = jnp.where(f, d2, jnp.inf)
        else:
            cost = paths(maps) + bias * jnp.sqrt(d2)
        k = jnp.argmin(cost.reshape(-1))
        found = jnp.isfinite(cost.reshape(-1)[k])
        return jnp.where(found, _cell_to_goal(k, L), goal), found
    return one


def snap_goals(world, bias=None):
    """``(goals [B, 2], maps [B, 8, L, L]) -> goals``, each moved to its ``frontier_cell`` (a goal
    stays where there is no frontier): eval.py's ``--snap`` / ``--snap-bias`` and ``ppo.snap``."""
    cell = jax.vmap(frontier_cell(world, bias))
    return lambda goals, maps: cell(goals, maps)[0]


def snap_to_frontiers(world, bias=None, global_fallback=False):
    """``(key, goals [B, 2], obs) -> goals`` through ``snap_goals``; with ``global_fallback``, a goal
    with no frontier to snap to in the local map becomes ``global_frontier_goal``'s (drawn with
    ``key``; else it stays, and ``key`` is unused)."""
    if not global_fallback:
        snap = snap_goals(world, bias)
        return lambda key, goals, obs: snap(goals, obs.maps)
    cell, elsewhere = jax.vmap(frontier_cell(world, bias)), global_frontier_goal(world)

    def snapped(key, goals, obs):
        goal, found = cell(goals, obs.maps)
        return jnp.where(found[:, None], goal, elsewhere(key, obs))
    return snapped


def frontier_snap(choose, world, bias=None, global_fallback=False):
    """``choose`` through ``snap_to_frontiers`` (with ``global_fallback`` its key split in two, the
    first for ``choose``). Not the paper's LITE-2D: a post-process measured in RESULTS.md (the
    learned goals land metres from a frontier)."""
    snap = snap_to_frontiers(world, bias, global_fallback)
    if not global_fallback:
        return lambda key, obs: snap(None, choose(key, obs), obs)

    def snapped(key, obs):
        k_goal, k_fallback = jax.random.split(key)
        return snap(k_fallback, choose(k_goal, obs), obs)
    return snapped


def snap_label(snap, bias, global_fallback=False):
    """A snapped explorer's row-label suffix ('' for none)."""
    label = f" + goal-biased NF snap (A={bias:g})" if bias is not None else " + frontier snap" if snap else ""
    return label + (" + global fallback" if label and global_fallback else "")


def with_fallback(target, L, fallback=None):
    """``choose(key, obs)`` of a per-observation ``target(maps) -> (goal [2], found)``: where no
    target is found, ``fallback(key, obs)``'s goal (an explorer), by default a uniform random goal
    in the local map."""
    def uniform(key, obs):
        return jax.vmap(lambda k: _fallback(k, L))(jax.random.split(key, obs.orientation.shape[0]))
    fallback = fallback or uniform

    def choose(key, obs):
        goal, found = jax.vmap(target)(obs.maps)
        return jnp.where(found[:, None], goal, fallback(key, obs))
    return choose


def global_frontier_goal(world, min_progress_m=0.5, sweeps=None):
    """``choose(key, obs)``: towards the frontier edge pixel of the pooled global map (its
    obstacle and explored channels) nearest the agent in a straight line, of those outside the
    local map: the local cell reachable from the agent (``geodesic_from_agent``; unknown space
    counts as free, as for the planner) nearest that pixel. A uniform random goal where there is no
    such pixel, or where that cell is not ``min_progress_m`` nearer to it than the agent: the
    planner would park the agent against the wall in between, and a deterministic explorer would
    stand there for good. Nearest Frontier's fallback in ``nearest_frontier_global`` (beyond the paper)."""
    c = world.config
    L = c.L
    k = c.observed_global // L
    sweeps = sweeps or world.P * 2
    cells = jnp.arange(L, dtype=jnp.float32) + 0.5

    def one(key, maps, window, global_window):
        f = frontier.edges_of(maps[5] > 0, maps[4] > 0)
        i = jnp.arange(L, dtype=jnp.float32) * k + k / 2
        r, col = global_window[0] + i[:, None], global_window[1] + i[None, :]   # global cells
        outside = (r < window[0]) | (r >= window[0] + L) | (col < window[1]) | (col >= window[1] + L)
        d = jnp.where(f & outside, (r - window[0] - L / 2) ** 2 + (col - window[1] - L / 2) ** 2, jnp.inf)
        j = jnp.argmin(d.reshape(-1))
        tx, ty = col[0, j % L] - window[1], r[j // L, 0] - window[0]           # local (x, y)
        reach = jnp.isfinite(geodesic_from_agent(local_belief(maps), world, sweeps))
        e2 = jnp.where(reach, (cells[None, :] - tx) ** 2 + (cells[:, None] - ty) ** 2, jnp.inf)
        n = jnp.argmin(e2.reshape(-1))
        progress = jnp.hypot(tx - L / 2, ty - L / 2) - jnp.sqrt(e2.reshape(-1)[n])
        ok = jnp.isfinite(d.reshape(-1)[j]) & (progress >= min_progress_m / c.cell_size)
        return jnp.where(ok, _cell_to_goal(n, L), _fallback(key, L))

    def choose(key, obs):
        keys = jax.random.split(key, obs.orientation.shape[0])
        return jax.vmap(one)(keys, obs.maps, obs.window, obs.global_window)
    return choose


def nearest_frontier_paths(world, min_dist_m=0.5, min_region_m=None, sweeps=None):
    """``paths(maps) -> [L, L]``: Nearest Frontier's candidates, the path length from the agent
    (cells) of each frontier edge cell beyond ``min_dist_m`` of the frontier regions at least
    ``min_region_m`` long (default the robot's diameter); inf elsewhere."""
    c = world.config
    sweeps = sweeps or world.P * 2
    min_d = min_dist_m / c.cell_size
    min_cells = robot_cells(c) if min_region_m is None else math.ceil(min_region_m / c.cell_size)

    def paths(maps):
        b = local_belief(maps)
        f = frontier.frontier_regions(frontier.frontier_edges(b), min_cells)
        d = geodesic_from_agent(b, world, sweeps)
        return jnp.where(f & (d >= min_d), d, jnp.inf)
    return paths


def nearest_frontier_target(world, min_dist_m=0.5, min_region_m=None, sweeps=None):
    """Yamauchi (1997): the frontier edge cell nearest by path length (beyond ``min_dist_m``) of
    the frontier regions at least ``min_region_m`` long (default the robot's diameter, as there:
    a smaller gap cannot be passed, nor a sliver behind a corner seen from it).
    ``target(maps) -> (goal, found)``."""
    L = world.config.L
    paths = nearest_frontier_paths(world, min_dist_m, min_region_m, sweeps)

    def target(maps):
        cost = paths(maps).reshape(-1)
        k = jnp.argmin(cost)
        return _cell_to_goal(k, L), jnp.isfinite(cost[k])
    return target


def nearest_frontier(world, **kw):
    """Nearest Frontier (``nearest_frontier_target``) as an explorer."""
    return with_fallback(nearest_frontier_target(world, **kw), world.config.L)


def nearest_frontier_global(world, **kw):
    """Nearest Frontier that, where its local map holds no frontier it can reach, heads for the
    global map's nearest frontier (``global_frontier_goal``) instead of a random goal (beyond the
    paper: the explorer that the global channels could teach LITE-2D)."""
    return with_fallback(nearest_frontier_target(world, **kw), world.config.L, global_frontier_goal(world))


def box_sums(x, h):
    """Sum of ``x`` [L, L] over the (2h + 1)-square around each cell, clipped to the map: a
    summed-area table, so its cost does not grow with h."""
    s = jnp.pad(jnp.cumsum(jnp.cumsum(x, 0), 1), ((1, 0), (1, 0)))
    L = x.shape[0]
    lo, hi = jnp.clip(jnp.arange(L) - h, 0, L), jnp.clip(jnp.arange(L) + h + 1, 0, L)
    return s[hi][:, hi] - s[lo][:, hi] - s[hi][:, lo] + s[lo][:, lo]


ORACLE_REVEAL_M, ORACLE_PATH_OFFSET_M = 0.75, 1.0   # chosen on val floors (session 37)


def check_oracle_constants(reveal_m, path_offset_m, names):
    """ValueError naming ``names`` unless reveal_m >= 0 and path_offset_m > 0 (finite metres)."""
    if not (reveal_m >= 0 and path_offset_m > 0 and math.isfinite(reveal_m + path_offset_m)):
        raise ValueError(f"{names}: expected finite metres, >= 0 / > 0, got {reveal_m} / {path_offset_m}")


def oracle_frontier_target(world, reveal_m=ORACLE_REVEAL_M, path_offset_m=ORACLE_PATH_OFFSET_M):
    """Privileged (it reads the true floor; a teacher and an upper bound, never a robot's explorer):
    of ``nearest_frontier_paths``' candidates, the one with the most explorable cells of the true
    floor not yet explored within ``reveal_m`` (a square) per path length + ``path_offset_m``:
    (n + 1) / (path + offset), so with nothing to find it is Nearest Frontier. A smaller offset
    charges the path more (towards Nearest Frontier), a larger one less (towards the most to find).
    ``target(maps, state, params) -> (goal, found)``, ``state`` the observation's EnvState."""
    c = world.config
    check_oracle_constants(reveal_m, path_offset_m, "oracle_frontier: reveal_m / path_offset_m")
    L, h = c.L, round(reveal_m / c.cell_size)
    offset = path_offset_m / c.cell_size
    paths = nearest_frontier_paths(world)

    def target(maps, state, params):
        true = frontier.crop(params.floors.cells[state.floor_id], world.local_top_left(state.pose), L, 0)
        unexplored = (((true & fl.EXPLORABLE) > 0) & (maps[1] == 0)).astype(jnp.int32)
        n = box_sums(unexplored, h)
        p = paths(maps)
        score = jnp.where(jnp.isfinite(p), (n + 1) / (p + offset), -1.0).reshape(-1)
        k = jnp.argmax(score)
        return _cell_to_goal(k, L), score[k] > 0
    return target


def oracle_frontier(world, **kw):
    """``oracle_frontier_target`` with the global rule's fallback (``nearest_frontier_global``'s),
    as a privileged explorer: ``choose(key, obs, state, params)``."""
    target, elsewhere = oracle_frontier_target(world, **kw), global_frontier_goal(world)

    def choose(key, obs, state, params):
        goal, found = jax.vmap(target, (0, 0, None))(obs.maps, state, params)
        return jnp.where(found[:, None], goal, elsewhere(key, obs))
    choose.privileged = True
    return choose


def oracle_label(reveal_m=ORACLE_REVEAL_M, path_offset_m=ORACLE_PATH_OFFSET_M):
    """The oracle's row label, with its constants where they are not the defaults."""
    label = ORACLES["oracle_frontier"][0]
    if (reveal_m, path_offset_m) != (ORACLE_REVEAL_M, ORACLE_PATH_OFFSET_M):
        label += f" (reveal {reveal_m:g} m, path offset {path_offset_m:g} m)"
    return label


def utility_frontier_target(world, lam=None, sensor_range_m=None, sweeps=None):
    """Kulich et al. (2011) style: the frontier cluster f maximising S(f) = U(f) exp(-lambda C(f)),
    U = unknown cells within the sensor's range of the cluster's centroid (what it could reveal),
    C = geodesic path length (m) to the cluster's nearest cell; the goal is that cell.
    ``target(maps) -> (goal, found)``."""
    c = world.config
    L = c.L
    sweeps = sweeps or world.P * 2
    lam = 0.5 if lam is None else lam                    # per metre
    R = (sensor_range_m or c.range_m) / c.cell_size
    stride = 4                                           # utility counted on a 4x coarser grid

    def target(maps):
        b = local_belief(maps)
        f = frontier.frontier_edges(b)
        lab = frontier.frontier_clusters(f).reshape(-1)
        d = geodesic_from_agent(b, world, sweeps).reshape(-1)
        n = L * L
        seg = jnp.where(lab >= 0, lab, n)
        size = frontier.cluster_sizes(lab)
        cr, ccol = (frontier.label_sums(lab, n, jnp.arange(n) // L, jnp.arange(n) % L)
                    / jnp.maximum(size, 1)[:, None]).T
        nearest = jax.ops.segment_min(jnp.where(lab >= 0, d, jnp.inf), seg, n + 1)[:n]
        # U: unknown cells within R of each cluster centroid, on a coarse grid
        unknown = ((b & EXPLORED) == 0).reshape(L // stride, stride, L // stride, stride).sum((1, 3))
        g = (jnp.arange(L // stride) + 0.5) * stride
        within = lambda r0, c0: ((g[:, None] - r0) ** 2 + (g[None, :] - c0) ** 2) <= R * R
        # only clusters' representative cells (label == own index) carry a score
        is_rep = (lab == jnp.arange(n)) & (size > 0)
        reps = jnp.nonzero(is_rep, size=64, fill_value=n)[0]          # up to 64 clusters
        ok = reps < n
        repc = jnp.minimum(reps, n - 1)
        U = jax.vmap(lambda r0, c0: jnp.sum(jnp.where(within(r0, c0), unknown, 0)))(cr[repc], ccol[repc])
        C = nearest[repc] * c.cell_size
        S = jnp.where(ok & jnp.isfinite(C), U * jnp.exp(-lam * C), -1.0)
        best = repc[jnp.argmax(S)]
        # the goal: the best cluster's member nearest by path
        member = jnp.where(lab == best, d, jnp.inf)
        k = jnp.argmin(member)
        return _cell_to_goal(k, L), jnp.max(S) >= 0
    return target


def utility_frontier(world, **kw):
    """Utility Frontier (``utility_frontier_target``) as an explorer."""
    return with_fallback(utility_frontier_target(world, **kw), world.config.L)


def rh_nbv(world, n_nodes=32, step_m=1.0, lam=0.5, n_rays=36):
    """Receding-horizon next-best-view (Bircher et al. 2016 style), on the local map.

    A rapidly-exploring random tree grows ``n_nodes`` nodes in known free space from the agent
    (each step at most ``step_m``, every segment collision-free on the planner's dilated map);
    a node's gain is the unknown cells its 360-degree view would reveal (the same raycasting as
    the sensor, unknown space transparent), discounted by exp(-lambda * path length) and summed
    along its branch. The best node is the global goal (the paper's transfer of RH-NBV).
    """
    from envs import sensor
    c = world.config
    L, s = c.L, c.plan_stride
    step = step_m / c.cell_size
    R = c.range_m / c.cell_size
    centre = jnp.array([L / 2, L / 2], jnp.float32)

    def one(key, maps):
        b = local_belief(maps)
        blocked = planner.coarse_blocked((b & OBSTACLE) > 0, s, world.plan_offsets)
        known = ((b & EXPLORED) > 0).reshape(L // s, s, L // s, s).all(axis=(1, 3))
        free = known & ~blocked

        def free_segment(p, q):
            t = jnp.linspace(0.0, 1.0, 12)[:, None]
            pts = jnp.floor((p + t * (q - p)) / s).astype(jnp.int32)
            ok = (pts >= 0).all(1) & (pts < L // s).all(1)
            return jnp.all(ok & free[jnp.clip(pts[:, 0], 0, L // s - 1), jnp.clip(pts[:, 1], 0, L // s - 1)])

        def grow(i, tree):
            nodes, parent, cost, n, k = tree
            k, ks = jax.random.split(k)
            sample = jax.random.uniform(ks, (2,), minval=0, maxval=L)
            d = jnp.where(jnp.arange(n_nodes) < n, jnp.linalg.norm(nodes - sample, axis=1), jnp.inf)
            j = jnp.argmin(d)
            q = nodes[j] + (sample - nodes[j]) * jnp.minimum(1.0, step / jnp.maximum(d[j], 1e-6))
            ok = free_segment(nodes[j], q) & (n < n_nodes)
            nodes = nodes.at[n].set(jnp.where(ok, q, nodes[n]))
            parent = parent.at[n].set(jnp.where(ok, j, parent[n]))
            cost = cost.at[n].set(jnp.where(ok, cost[j] + jnp.linalg.norm(q - nodes[j]), cost[n]))
            return nodes, parent, cost, n + ok.astype(jnp.int32), k

        nodes = jnp.zeros((n_nodes, 2)).at[0].set(centre)
        tree = (nodes, jnp.zeros(n_nodes, jnp.int32), jnp.zeros(n_nodes), jnp.int32(1), key)
        nodes, parent, cost, n, _ = jax.lax.fori_loop(0, 4 * n_nodes, grow, tree)

        # gain of each node: unknown cells its 360-degree view reveals (unknown is transparent)
        pseudo = jnp.where((b & OBSTACLE) > 0, fl.OCCUPIED, 0).astype(jnp.uint8)

        def gain(p):
            seen, ok, _, _, _ = sensor.raycast(pseudo, jnp.concatenate([p, jnp.zeros(1)]),
                                               2 * math.pi * (1 - 1 / n_rays), n_rays, R)
            r, cc = seen[..., 0], seen[..., 1]
            unk = (b[jnp.clip(r, 0, L - 1), jnp.clip(cc, 0, L - 1)] & EXPLORED) == 0
            return jnp.sum(ok & unk)
        g = jax.vmap(gain)(nodes) * jnp.exp(-lam * cost * c.cell_size)
        g = jnp.where(jnp.arange(n_nodes) < n, g, 0.0)

        # branch score: a node's gain plus its ancestors' (parents come before children)
        def acc(i, score):
            return score.at[i].add(jnp.where(i > 0, score[parent[i]], 0.0))
        score = jax.lax.fori_loop(1, n_nodes, acc, g)
        score = jnp.where(jnp.arange(n_nodes) < n, score, -1.0).at[0].set(-1.0)
        best = jnp.argmax(score)
        goal = nodes[best]
        return jnp.where(score[best] > 0, jnp.stack([goal[1], goal[0]]), _fallback(key, L))

    def choose(key, obs):
        B = obs.orientation.shape[0]
        return jax.vmap(one)(jax.random.split(key, B), obs.maps)
    return choose


def random_goals(L):
    """The random-goal explorer: the floor of every table."""
    def choose(key, obs):
        B = obs.orientation.shape[0]
        return jax.random.uniform(key, (B, 2), minval=0, maxval=L)
    return choose


def _random(world):
    return random_goals(world.config.L)


def random_frontier(world, bias=None, global_fallback=False):
    """Uniform random goals through ``snap_goals``: a random frontier region's cell, each likelier
    the more of the local map lies nearest it. The control of ``eval.py --snap`` (what the snap
    gives without a policy); with ``bias``, of ``--snap-bias`` (and ``--global-fallback``)."""
    return frontier_snap(_random(world), world, bias, global_fallback)


def random_frontier_patch(world):
    """The centre of a uniformly random 16 x 16-cell patch of the local map among those holding a
    frontier edge cell (any patch where there is none): ``lite2d_frontier_patches`` fed random
    logits, its control (what that head gives without a network)."""
    L = world.config.L
    P = L // 16
    centres = (jnp.arange(P, dtype=jnp.float32) + 0.5) * (L / P)

    def one(key, maps):
        k = jax.random.categorical(key, jnp.log(frontier.patches_with_edges(maps[1] > 0, maps[0] > 0, P)))
        return jnp.stack([centres[k % P], centres[k // P]])     # (x, y) = (col, row)

    def choose(key, obs):
        return jax.vmap(one)(jax.random.split(key, obs.maps.shape[0]), obs.maps)
    return choose


def random_global(world):
    """Uniform random goals anywhere in the global M x M map, written in the local frame (beyond
    the local map where they fall outside it): the untrained control of ``lite2d_global``."""
    M = world.config.M

    def choose(key, obs):
        g = jax.random.uniform(key, (obs.orientation.shape[0], 2), minval=0, maxval=M)
        return g - obs.window[:, ::-1].astype(jnp.float32)
    return choose


# name: (label in the tables, explorer of a World) -- eval.py's methods, the runtime's explorers
BASELINES = {
    "random": ("Random goals", _random),
    "nearest_frontier": ("Nearest Frontier", nearest_frontier),
    "nearest_frontier_global": ("Nearest Frontier + global fallback", nearest_frontier_global),
    "utility_frontier": ("Utility Frontier", utility_frontier),
    "rh_nbv": ("RH-NBV", rh_nbv),
    "random_global": ("Random global goals", random_global),
    "random_frontier": ("Random frontier", random_frontier),
    "random_frontier_patch": ("Random frontier patch", random_frontier_patch),
}
# name: target(maps) -> (goal, found) of a World: the experts PPO can imitate (ppo.imitate)
EXPERTS = {"nearest_frontier": nearest_frontier_target, "utility_frontier": utility_frontier_target}
# name: (label, explorer) that read the true floor, ``choose(key, obs, state, params)``: eval.py's
# upper bounds (2D only); and target(maps, state, params) -> (goal, found), PPO's privileged experts
ORACLES = {"oracle_frontier": ("Oracle frontier order (reads the true floor)", oracle_frontier)}
PRIVILEGED_EXPERTS = {"oracle_frontier": oracle_frontier_target}
TABLE_METHODS = ("random", "nearest_frontier", "utility_frontier", "rh_nbv")   # eval.py's default


def baseline(name, snap_bias=None, global_fallback=False):
    """(label, make) of ``BASELINES[name]``; ``random_frontier`` takes the learned policies'
    ``snap_bias`` and ``global_fallback`` (it is that snap's control: the snap without a policy)."""
    label, make = BASELINES[name]
    if name == "random_frontier" and (snap_bias is not None or global_fallback):
        return (label + snap_label(snap_bias is None, snap_bias, global_fallback),
                lambda world: make(world, snap_bias, global_fallback))
    return label, make
