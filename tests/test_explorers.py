"""The frontier baselines on a floor where the right answer is obvious, and against numpy references."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import floor as fl
from envs import reference as ref
from envs.sensor import EXPLORED, OBSTACLE
from envs.world import EnvParams, World, WorldConfig
from lite_jax.explorers import nearest_frontier, oracle_frontier, random_frontier, rh_nbv, utility_frontier
from lite_jax.explorers import random_goals
from lite_jax.rollout import run_episodes


def corridor_floor():
    """A 1.2 m x 7 m corridor, started at one end: the frontier is always straight ahead."""
    occ = np.zeros((30, 146), bool)
    occ[:3], occ[-3:], occ[:, :3], occ[:, -3:] = True, True, True, True
    return fl.make_floor(occ, np.zeros_like(occ), (15, 8), M=240)


CORRIDOR_WORLD = World(WorldConfig(L=120, M=240, episode_frames=400, success_coverage=1.0))


def corridor_episodes(make):
    params = EnvParams.from_floors(fl.stack_floors([corridor_floor()] * 2))
    choose = make(CORRIDOR_WORLD)
    return jax.jit(lambda k: run_episodes(CORRIDOR_WORLD, params, choose, k, jnp.arange(2)))(jax.random.PRNGKey(0))


@pytest.fixture(scope="module")
def corridor_random_cr():
    return float(np.asarray(corridor_episodes(lambda w: random_goals(w.config.L))[0]["coverage_ratio"]).mean())


@pytest.mark.parametrize("make", [nearest_frontier, utility_frontier, rh_nbv, random_frontier, oracle_frontier])
def test_frontier_baselines_finish_a_corridor(make, corridor_random_cr):
    """(And the oracle, which the episodes hand the states and floors.)"""
    info, curve = corridor_episodes(make)
    cr = np.asarray(info["coverage_ratio"])
    # 7 m at 0.25 m per frame needs ~30 forward frames plus turns; 16 decisions are plenty
    assert np.all(cr > 0.97), cr
    assert np.all(np.diff(np.asarray(curve), axis=0) >= -1e-6)   # coverage never drops
    assert cr.mean() >= corridor_random_cr


def test_eval_cli_errors_are_clear(tmp_path):
    import eval as ev
    with pytest.raises(SystemExit, match="unknown method 'bogus'; valid: random, nearest_frontier"):
        ev.main(["--methods", "bogus", "--floors", "1"])
    with pytest.raises(SystemExit, match="does not exist"):
        ev.main(["--checkpoint", str(tmp_path / "none.npz")])
    with pytest.raises(SystemExit, match="unknown preset 'nope'"):
        ev.main(["--preset", "nope", "--floors", "1"])
    with pytest.raises(SystemExit, match="--snap-bias -1.0: expected a finite number >= 0"):
        ev.main(["--snap-bias", "-1", "--floors", "1"])
    with pytest.raises(SystemExit, match="--snap and --snap-bias are two snaps"):
        ev.main(["--snap", "--snap-bias", "1", "--floors", "1"])
    with pytest.raises(SystemExit, match="--global-fallback is the snap's fallback"):
        ev.main(["--global-fallback", "--floors", "1"])
    with pytest.raises(SystemExit, match="--methods oracle_frontier: an oracle reads a 2D floor's true cells"):
        ev.main(["--multi-floor", "--methods", "nearest_frontier,oracle_frontier", "--buildings", "1"])


def test_nearest_frontier_skips_regions_smaller_than_the_robot():
    """A one-cell hole in the map 15 cells away (its frontier: 4 cells) is no frontier region for
    Yamauchi's explorer: it heads for the open side 49 cells away; with regions of any size it
    takes the hole."""
    from types import SimpleNamespace
    world = World(WorldConfig(L=120, M=240))
    explored = np.zeros((120, 120), np.uint8)
    obstacle = np.zeros_like(explored)
    explored[30:90, 50:110] = 1                    # known free, open (unknown) beyond column 109
    obstacle[29, 50:110] = obstacle[90, 50:110] = obstacle[29:91, 49] = 1
    explored[obstacle > 0] = 1
    explored[60, 75] = 0                           # the hole; the agent is at (60, 60)
    maps = np.zeros((1, 8, 120, 120), np.uint8)
    maps[0, 0], maps[0, 1] = obstacle, explored
    obs = SimpleNamespace(maps=jnp.asarray(maps), orientation=jnp.zeros(1, jnp.int32))
    key = jax.random.PRNGKey(0)
    x, y = np.asarray(nearest_frontier(world)(key, obs))[0]
    assert x >= 108 and 30 <= y < 90                # (x, y) = (col, row): the open side
    x, y = np.asarray(nearest_frontier(world, min_region_m=0.0)(key, obs))[0]
    assert abs(x - 75.5) <= 1.5 and abs(y - 60.5) <= 1.5


def test_frontier_snap_matches_numpy():
    """The snapped goal is the frontier-region cell nearest the policy's goal (numpy: reference
    edges and regions, then a plain nearest-cell search); with no frontier it is left alone."""
    from types import SimpleNamespace
    from lite_jax.explorers import frontier_snap, local_belief
    L = 48
    world = World(WorldConfig(L=L, M=240))
    rng = np.random.default_rng(0)
    B = 6
    maps = np.zeros((B, 8, L, L), np.uint8)
    for b in range(B - 1):
        explored = np.zeros((L, L), np.uint8)
        r0, c0 = rng.integers(4, 20, 2)
        explored[r0:r0 + rng.integers(10, 28), c0:c0 + rng.integers(10, 28)] = 1
        explored[rng.random((L, L)) < 0.05] = 0     # specks: frontier regions too small to count
        maps[b, 1], maps[b, 0] = explored, (rng.random((L, L)) < 0.05) & (explored > 0)
    maps[B - 1, 1] = 1                              # all known: no frontier anywhere
    goals = rng.uniform(0, L, (B, 2)).astype(np.float32)
    obs = SimpleNamespace(maps=jnp.asarray(maps), orientation=jnp.zeros(B, jnp.int32))
    got = np.asarray(frontier_snap(lambda k, o: jnp.asarray(goals), world)(jax.random.PRNGKey(0), obs))
    for b in range(B):
        belief = np.asarray(local_belief(jnp.asarray(maps[b])))
        f = ref.frontier_regions(ref.frontier_edges(belief), 8)
        if not f.any():
            np.testing.assert_array_equal(got[b], goals[b])
            continue
        cells = np.argwhere(f)                      # (row, col)
        d = np.hypot(cells[:, 1] + 0.5 - goals[b, 0], cells[:, 0] + 0.5 - goals[b, 1])
        r, c = int(got[b, 1]), int(got[b, 0])
        assert f[r, c], (b, got[b])                 # on a frontier region
        assert np.hypot(c + 0.5 - goals[b, 0], r + 0.5 - goals[b, 1]) <= d.min() + 1e-4
    assert (got != goals).any(axis=1)[:-1].all()     # every map with a frontier moved its goal


def test_random_global_goals_cover_the_global_map_wherever_the_window_is():
    """random_global: uniform goals in the global M x M map (the untrained control of lite2d_global),
    written in the local frame, so local goal + window (col, row) is the same global point for
    every window."""
    from types import SimpleNamespace
    from lite_jax.explorers import random_global
    world = World(WorldConfig(L=60, M=240))
    B, key = 4000, jax.random.PRNGKey(3)
    choose = random_global(world)
    g = {}
    for tl in ((0, 0), (150, 30), (-30, 200)):
        window = jnp.tile(jnp.array(tl, jnp.int32), (B, 1))
        obs = SimpleNamespace(orientation=jnp.zeros(B, jnp.int32), window=window)
        local = np.asarray(choose(key, obs))
        g[tl] = local + np.array(tl[::-1], np.float32)          # back to global (x, y)
        assert np.mean((local < 0) | (local >= 60)) > 0.5       # most lie beyond the 60-cell window
    np.testing.assert_allclose(g[(150, 30)], g[(0, 0)], atol=1e-3)
    np.testing.assert_allclose(g[(-30, 200)], g[(0, 0)], atol=1e-3)
    gg = g[(0, 0)]
    assert gg.min() >= 0 and gg.max() < 240
    hist = np.histogram2d(gg[:, 0], gg[:, 1], bins=4, range=[[0, 240], [0, 240]])[0]
    assert hist.min() > 0.7 * B / 16, hist                     # uniform over the whole map


def global_frontier_goal_np(maps, window, global_window, world, k, min_progress_m=0.5):
    """numpy reference: the pooled global map's frontier edge pixel nearest the agent outside the
    local window; the goal is the reachable local cell (geodesic_np) nearest it, None (random)
    where there is no such pixel or that cell is not min_progress_m nearer to it than the agent."""
    L = world.config.L
    edge = ref.frontier_edges((maps[5] * EXPLORED) | (maps[4] * OBSTACLE))
    best, target = np.inf, None
    for i, j in zip(*np.nonzero(edge)):
        r, c = global_window[0] + i * k + k / 2, global_window[1] + j * k + k / 2
        if window[0] <= r < window[0] + L and window[1] <= c < window[1] + L:
            continue
        d = (r - window[0] - L / 2) ** 2 + (c - window[1] - L / 2) ** 2
        if d < best:
            best, target = d, (c - window[1], r - window[0])
    if target is None:
        return None
    reach = np.isfinite(geodesic_np((maps[1] * EXPLORED) | (maps[0] * OBSTACLE), world, world.P * 2))
    rows, cols = np.nonzero(reach)
    e = np.hypot(cols + 0.5 - target[0], rows + 0.5 - target[1])
    n = np.argmin(e)
    if np.hypot(target[0] - L / 2, target[1] - L / 2) - e[n] < min_progress_m / world.config.cell_size:
        return None
    return np.array([cols[n] + 0.5, rows[n] + 0.5])


def test_global_frontier_goal_matches_numpy():
    """Nearest Frontier's global fallback on random pooled maps and windows, and local maps walled
    in on some sides: the numpy reference's goal (the reachable cell nearest the global frontier),
    or a random goal in the local map where no frontier lies outside it or the agent, walled in
    towards it, cannot get nearer (the agent of the last map is boxed in)."""
    from envs.world import Observation
    from lite_jax.explorers import global_frontier_goal
    world = World(WorldConfig(L=40, M=160))          # the pooled global map: 4 cells per pixel
    rng, B = np.random.default_rng(0), 14
    maps = np.zeros((B, 8, 40, 40), np.uint8)
    for b in range(B):
        lo, hi = sorted(rng.integers(0, 40, 2))
        maps[b, 5, lo:hi + 1] = rng.random((hi + 1 - lo, 40)) < 0.9    # explored rows, holes
        maps[b, 4] = maps[b, 5] & (rng.random((40, 40)) < 0.2)
        for side in np.nonzero(rng.random(4) < 0.5)[0]:                # local walls 6-10 cells away
            w = 20 + (-1) ** side * rng.integers(6, 11)
            if side < 2:
                maps[b, 0, w] = 1
            else:
                maps[b, 0, :, w] = 1
    maps[-2, 5] = 1                                    # all known: no frontier
    maps[-1, 0, [12, 28], 12:29] = maps[-1, 0, 12:29, [12, 28]] = 1   # boxed in
    maps[:, 1] = maps[:, 0]
    window = rng.integers(0, 120, (B, 2)).astype(np.int32)
    gwin = rng.integers(-20, 20, (B, 2)).astype(np.int32)
    obs = Observation(maps=jnp.asarray(maps), orientation=jnp.zeros(B, jnp.int32), window=jnp.asarray(window),
                      global_window=jnp.asarray(gwin))
    got = np.asarray(jax.jit(global_frontier_goal(world))(jax.random.PRNGKey(0), obs))
    found = []
    for b in range(B):
        want = global_frontier_goal_np(maps[b], window[b], gwin[b], world, 4)
        if want is None:
            assert np.all((got[b] >= 0) & (got[b] <= 40)), got[b]
        else:
            found.append(b)
            np.testing.assert_allclose(got[b], want, atol=1e-4, err_msg=str(b))
    assert 6 <= len(found) < B - 2 and B - 1 not in found, found


def one_with_a_frontier_one_without():
    """Two observations at L=40, M=160: env 0's local map all known (no frontier), env 1's unknown
    beyond column 30; both pooled global maps have a frontier at pixel column 11."""
    from envs.world import Observation
    maps = np.zeros((2, 8, 40, 40), np.uint8)
    maps[:, 1] = 1
    maps[1, 1, :, 30:] = 0
    maps[:, 5, :, :12] = 1
    return World(WorldConfig(L=40, M=160)), Observation(
        maps=jnp.asarray(maps), orientation=jnp.zeros(2, jnp.int32),
        window=jnp.array([[60, 60], [60, 60]], jnp.int32), global_window=jnp.zeros((2, 2), jnp.int32))


def test_snap_with_global_fallback_keeps_the_snap_where_the_local_map_has_a_frontier():
    """frontier_snap(global_fallback=True) (eval.py --snap-bias A --global-fallback): the snapped
    goal where the local map has a frontier; where it has none, global_frontier_goal's (the raw
    goal without the fallback)."""
    from lite_jax.explorers import frontier_snap, global_frontier_goal, snap_goals
    world, obs = one_with_a_frontier_one_without()
    raw = jnp.array([[20.0, 20.0], [20.0, 20.0]])
    key = jax.random.PRNGKey(0)
    for bias in (None, 0.3):
        got = np.asarray(frontier_snap(lambda k, o: raw, world, bias, global_fallback=True)(key, obs))
        plain = np.asarray(snap_goals(world, bias)(raw, obs.maps))
        elsewhere = np.asarray(global_frontier_goal(world)(key, obs))
        np.testing.assert_array_equal(plain[0], raw[0])                   # no frontier: the goal stays
        np.testing.assert_allclose(got[0], elsewhere[0])                  # ... or heads for the global one
        # the global goal: west (pixel column 11: cell 46), row 78: cells 17, 18 tie
        np.testing.assert_allclose(elsewhere[0], [0.5, 17.5])
        np.testing.assert_array_equal(got[1], plain[1])
        assert abs(plain[1][0] - 29.5) < 1.5                              # the frontier at column 29


def test_a_policy_as_nearest_frontiers_fallback_chooses_only_where_it_finds_no_target():
    """learned_goals(fallback_for=...) (eval.py --fallback-for, ppo.fallback_for): Nearest
    Frontier's target where it finds one (env 1), the policy's own goal where not (env 0)."""
    from lite_jax.explorers import nearest_frontier_target
    from lite_jax.policies import make_policy
    from lite_jax.goal_rule import GoalRule, learned_goals
    from lite_jax.rollout import policy_goals
    world, obs = one_with_a_frontier_one_without()
    key = jax.random.PRNGKey(0)
    policy = make_policy("lite2d", jax.random.PRNGKey(0), 40)
    got = np.asarray(learned_goals(policy, world, GoalRule(fallback_for="nearest_frontier"))(key, obs))
    own = np.asarray(policy_goals(policy, world.config)(key, obs))
    target, found = jax.vmap(nearest_frontier_target(world))(obs.maps)
    assert found.tolist() == [False, True]
    np.testing.assert_array_equal(got[0], own[0])
    np.testing.assert_array_equal(got[1], np.asarray(target[1]))


def test_one_goal_rule_reads_training_evaluation_and_saved_runs_alike():
    """goal_rule.read_goals is the one reading of a learned goal: PPOConfig.goal_rule and a saved
    run's rule (bundle.trained_rule) are the same GoalRule, and learned_goals equals the snap
    (explorers.frontier_snap) followed by the expert fallback (explorers.with_fallback) composed by
    hand, key for key, for every kind of rule."""
    import dataclasses

    from lite_jax.bundle import trained_rule
    from lite_jax.explorers import EXPERTS, frontier_snap, with_fallback
    from lite_jax.goal_rule import GoalRule, learned_goals
    from lite_jax.policies import make_policy
    from lite_jax.ppo import PPOConfig
    from lite_jax.rollout import policy_goals
    for fields, rule in (({}, GoalRule()), ({"snap": True}, GoalRule(snap=True)),
                         ({"snap_bias": 0.3, "fallback_for": "nearest_frontier"},
                          GoalRule(snap_bias=0.3, fallback_for="nearest_frontier"))):
        cfg = PPOConfig(**fields)
        assert cfg.goal_rule == rule == trained_rule({"ppo": dataclasses.asdict(cfg)})
    world, obs = one_with_a_frontier_one_without()
    policy = make_policy("lite2d", jax.random.PRNGKey(0), 40)
    for rule in (GoalRule(goal_std_scale=0.5, snap=True), GoalRule(snap_bias=0.3, global_fallback=True),
                 GoalRule(goal_std_scale=0.0, snap=True, global_fallback=True, fallback_for="nearest_frontier")):
        by_hand = policy_goals(policy, world.config, rule.goal_std_scale)
        by_hand = frontier_snap(by_hand, world, rule.snap_bias, rule.global_fallback)
        if rule.fallback_for:
            by_hand = with_fallback(EXPERTS[rule.fallback_for](world), world.config.L, by_hand)
        for seed in range(3):
            key = jax.random.PRNGKey(seed)
            np.testing.assert_array_equal(learned_goals(policy, world, rule)(key, obs), by_hand(key, obs))


# --- numpy references of the frontier baselines' goals ---------------------------------------------
def geodesic_np(belief, world, sweeps):
    """explorers.geodesic_from_agent in numpy: the coarse field from the local map's centre."""
    c, s = world.config, world.config.plan_stride
    blocked = ref.coarse_blocked((belief & OBSTACLE) > 0, s, world.plan_offsets)
    P, a = c.L // s, c.L // 2 // s
    blocked[a - 1:a + 2, a - 1:a + 2] = False
    src = np.full((P, P), ref.BIG)
    src[a, a] = 0.0
    d = np.repeat(np.repeat(ref.relax(src, blocked, src, sweeps), s, 0), s, 1)
    return np.where(d >= ref.BIG, np.inf, d * s)


def nearest_frontier_np(belief, d, min_cells, min_d):
    """(the frontier-region cells nearest by path beyond min_d, their distance); (None, inf) if none."""
    f = ref.frontier_regions(ref.frontier_edges(belief), min_cells)
    cost = np.where(f & (d >= min_d), d, np.inf)
    return (f if np.isfinite(cost.min()) else None), cost.min()


def utility_scores_np(belief, d, world, R, lam, stride=4):
    """Each frontier cluster (8-connected edges) with S = U exp(-lam C): U the unknown cells (counted
    on a stride-coarse grid, at its cell centres) within R of the cluster's centroid (of its cells'
    integer indices), C the path length (m) to its nearest cell."""
    L = world.config.L
    unknown = ((belief & EXPLORED) == 0).reshape(L // stride, stride, L // stride, stride).sum((1, 3))
    g = (np.arange(L // stride) + 0.5) * stride
    out = []
    for comp in ref.frontier_components(ref.frontier_edges(belief)):
        rc = np.array(comp)
        r0, c0 = rc.mean(0)
        U = unknown[(g[:, None] - r0) ** 2 + (g[None, :] - c0) ** 2 <= R * R].sum()
        C = d[tuple(rc.T)].min() * world.config.cell_size
        out.append((rc, U * np.exp(-lam * C) if np.isfinite(C) else -1.0, d[tuple(rc.T)]))
    return out


def random_local_maps(rng, L, B):
    """B local observations: an explored rectangle round the agent (the centre), specks of unknown,
    scattered obstacles and a wall with a door (the first: a hole 6 cells from the agent); the last
    map has no frontier at all."""
    maps = np.zeros((B, 8, L, L), np.uint8)
    for b in range(B - 1):
        explored = np.zeros((L, L), np.uint8)
        r0, c0 = rng.integers(2, L // 2 - 4, 2)
        explored[r0:r0 + rng.integers(L // 2 - r0 + 4, L - r0), c0:c0 + rng.integers(L // 2 - c0 + 4, L - c0)] = 1
        explored[rng.random((L, L)) < 0.03] = 0
        obstacle = (rng.random((L, L)) < 0.003) & (explored > 0)
        w, gap = rng.integers(4, L - 4), rng.integers(4, L - 12)
        obstacle[w, :gap] = obstacle[w, gap + 8:] = True              # a wall with an 8-cell door
        obstacle[L // 2 - 3:L // 2 + 3, L // 2 - 3:L // 2 + 3] = False
        explored[L // 2 - 3:L // 2 + 3, L // 2 - 3:L // 2 + 3] = 1
        if b == 0:
            explored[L // 2 - 8:L // 2 - 5, L // 2 - 1:L // 2 + 2] = 0   # unknown within min_dist_m
        maps[b, 1], maps[b, 0] = np.maximum(explored, obstacle), obstacle
    maps[B - 1, 1] = 1
    return maps


def test_nearest_and_utility_frontier_match_numpy():
    """On random local maps the JAX baselines' goals are the numpy references' (path lengths from
    the reference planner; a tie within 1e-3 cells may go either way): Nearest Frontier's goal is a
    cell of a region at least the robot's diameter, nearest by path beyond min_dist_m; Utility
    Frontier's is the nearest cell of the cluster of the best S. With no frontier both fall back."""
    from types import SimpleNamespace
    from lite_jax.explorers import geodesic_from_agent, local_belief, robot_cells
    L, B = 48, 7
    world = World(WorldConfig(L=L, M=240))
    sweeps, R, lam = world.P * 2, 0.6 / world.config.cell_size, 0.5
    maps = random_local_maps(np.random.default_rng(3), L, B)
    obs = SimpleNamespace(maps=jnp.asarray(maps), orientation=jnp.zeros(B, jnp.int32))
    key = jax.random.PRNGKey(0)
    nf = np.asarray(nearest_frontier(world)(key, obs))
    uf = np.asarray(utility_frontier(world, sensor_range_m=0.6)(key, obs))
    found = 0
    for b in range(B):
        belief = np.asarray(local_belief(jnp.asarray(maps[b])))
        d = geodesic_np(belief, world, sweeps)
        got = np.asarray(geodesic_from_agent(jnp.asarray(belief), world, sweeps))
        np.testing.assert_array_equal(np.isfinite(got), np.isfinite(d))
        np.testing.assert_allclose(got[np.isfinite(d)], d[np.isfinite(d)], rtol=1e-5, atol=1e-3)
        region, best = nearest_frontier_np(belief, d, robot_cells(world.config), 0.5 / world.config.cell_size)
        r, c = int(nf[b, 1]), int(nf[b, 0])
        if region is None:
            assert b == B - 1
            continue
        found += 1
        assert region[r, c] and abs(d[r, c] - best) <= 1e-3, (b, nf[b], d[r, c], best)
        clusters = utility_scores_np(belief, d, world, R, lam)
        assert 0 < len(clusters) <= 64
        top = max(S for _, S, _ in clusters)
        r, c = int(uf[b, 1]), int(uf[b, 0])
        mine = [(S, dd) for rc, S, dd in clusters if ((rc[:, 0] == r) & (rc[:, 1] == c)).any()]
        assert mine, (b, uf[b])
        S, dd = mine[0]
        assert S >= top * (1 - 1e-4) and abs(d[r, c] - dd.min()) <= 1e-3, (b, S, top, d[r, c], dd.min())
    assert found == B - 1


def test_goal_biased_snap_matches_numpy():
    """--snap-bias A: the snapped goal is the frontier-region cell, beyond min_dist_m by path, of
    least path length + A x distance from the policy's goal (the reference planner's paths; a tie
    within 1e-3 cells may go either way), so A = 0 is Nearest Frontier's cell and a large A a cell
    near the goal; with no frontier the goal stays."""
    from types import SimpleNamespace
    from lite_jax.explorers import frontier_snap, local_belief, robot_cells
    L, B = 48, 7
    world = World(WorldConfig(L=L, M=240))
    rng = np.random.default_rng(5)
    maps = random_local_maps(rng, L, B)
    goals = rng.uniform(0, L, (B, 2)).astype(np.float32)
    obs = SimpleNamespace(maps=jnp.asarray(maps), orientation=jnp.zeros(B, jnp.int32))
    picked = {}
    for A in (0.0, 0.3, 5.0):
        got = np.asarray(frontier_snap(lambda k, o: jnp.asarray(goals), world, A)(jax.random.PRNGKey(0), obs))
        for b in range(B):
            belief = np.asarray(local_belief(jnp.asarray(maps[b])))
            d = geodesic_np(belief, world, world.P * 2)
            f = ref.frontier_regions(ref.frontier_edges(belief), robot_cells(world.config))
            rr, cc = np.mgrid[:L, :L]
            cost = np.where(f & (d >= 0.5 / world.config.cell_size),
                            d + A * np.hypot(cc + 0.5 - goals[b, 0], rr + 0.5 - goals[b, 1]), np.inf)
            if not np.isfinite(cost.min()):
                assert b == B - 1
                np.testing.assert_array_equal(got[b], goals[b])
                continue
            r, c = int(got[b, 1]), int(got[b, 0])
            assert cost[r, c] <= cost.min() + 1e-3, (A, b, got[b], cost[r, c], cost.min())
        picked[A] = got
    assert (picked[0.0] != picked[5.0]).any(axis=1)[:-1].sum() >= 3      # the goal does move the choice


@pytest.mark.parametrize("reveal_m,path_offset_m", [(0.75, 1.0), (0.3, 4.0)])
def test_oracle_frontier_matches_numpy(reveal_m, path_offset_m):
    """The privileged oracle's goal is, of Nearest Frontier's candidates (the reference planner's
    paths), the one of most (n + 1) / (path + offset), n the true floor's explorable cells not yet
    explored within reveal_m of it (a square, clipped to the local map); ties within 1e-4 may go
    either way. On a true floor with nothing left to explore it is Nearest Frontier's cell; with no
    frontier it finds none and the explorer takes the global rule's goal. (The defaults and other
    constants.)"""
    import collections
    from lite_jax.explorers import (global_frontier_goal, local_belief, oracle_frontier, oracle_frontier_target,
                                    robot_cells)
    L, B, M = 48, 7, 240
    world = World(WorldConfig(L=L, M=M))
    c = world.config
    rng = np.random.default_rng(11)
    maps = random_local_maps(rng, L, B)
    cells = np.where(rng.random((2, M, M)) < 0.6, fl.EXPLORABLE, 0).astype(np.uint8)
    cells[1] = 0                                   # floor 1: nothing explorable
    floors = fl.Floor(cells=jnp.asarray(cells), start=jnp.zeros((2, 2), jnp.int32),
                      resolution=jnp.full(2, c.cell_size), origin=jnp.zeros((2, 3)))
    params = EnvParams.from_floors(floors)
    pose = np.stack([rng.uniform(30, 200, B), rng.uniform(30, 200, B), np.zeros(B)], 1).astype(np.float32)
    fid = np.array([0, 0, 0, 1, 0, 0, 0], np.int32)
    State = collections.namedtuple("State", "floor_id pose")
    state = State(jnp.asarray(fid), jnp.asarray(pose))
    kw = dict(reveal_m=reveal_m, path_offset_m=path_offset_m)
    goal, found = jax.vmap(oracle_frontier_target(world, **kw), (0, 0, None))(jnp.asarray(maps), state, params)
    goal, found = np.asarray(goal), np.asarray(found)
    h, offset = round(reveal_m / c.cell_size), path_offset_m / c.cell_size
    farther = 0   # envs where the true floor moves the choice past Nearest Frontier's cell
    for b in range(B):
        belief = np.asarray(local_belief(jnp.asarray(maps[b])))
        d = geodesic_np(belief, world, world.P * 2)
        f = ref.frontier_regions(ref.frontier_edges(belief), robot_cells(c))
        cand = f & (d >= 0.5 / c.cell_size) & np.isfinite(d)
        if not cand.any():
            assert b == B - 1 and not found[b]
            continue
        tl = np.floor(pose[b, :2]).astype(int) - L // 2
        true = cells[fid[b], tl[0]:tl[0] + L, tl[1]:tl[1] + L]
        unexplored = (true & fl.EXPLORABLE > 0) & (maps[b, 1] == 0)
        n = np.array([[unexplored[max(i - h, 0):i + h + 1, max(j - h, 0):j + h + 1].sum() for j in range(L)]
                      for i in range(L)])
        score = np.where(cand, (n + 1) / (d + offset), -1.0)
        r, col = int(goal[b, 1]), int(goal[b, 0])
        assert found[b] and cand[r, col] and score[r, col] >= score.max() * (1 - 1e-4), (b, score[r, col], score.max())
        if fid[b] == 1:                            # nothing to find: Nearest Frontier's cell
            assert abs(d[r, col] - d[cand].min()) <= 1e-3
        farther += d[r, col] > d[cand].min() + 1e-3
    assert farther >= 2
    obs = collections.namedtuple("Obs", "maps orientation window global_window")(
        jnp.asarray(maps), jnp.zeros(B, jnp.int32), jnp.zeros((B, 2), jnp.int32), jnp.zeros((B, 2), jnp.int32))
    key = jax.random.PRNGKey(0)
    choose = oracle_frontier(world, **kw)
    assert choose.privileged
    goals = np.asarray(choose(key, obs, state, params))
    np.testing.assert_array_equal(goals[:-1], goal[:-1])
    np.testing.assert_array_equal(goals[-1], np.asarray(global_frontier_goal(world)(key, obs))[-1])


def test_random_frontier_patch_picks_uniformly_among_the_patches_with_a_frontier():
    """lite2d_frontier_patches' control: the centre of a random 16 x 16 patch holding a frontier
    edge cell (envs.reference.patches_with_edges), each such patch about equally often."""
    from types import SimpleNamespace

    from lite_jax.explorers import random_frontier_patch
    world = World(WorldConfig(L=80, M=240))
    maps = np.zeros((1, 8, 80, 80), np.uint8)
    maps[0, 1, 30:50, 30:50] = 1                          # one explored square: its border is frontier
    belief = maps[0, 1] * EXPLORED | maps[0, 0] * OBSTACLE
    allowed = ref.patches_with_edges(belief, 5)
    assert allowed.sum() == 8                               # the ring round the centre patch
    obs = SimpleNamespace(maps=jnp.asarray(np.repeat(maps, 400, 0)), orientation=jnp.zeros(400, jnp.int32))
    goals = np.asarray(random_frontier_patch(world)(jax.random.PRNGKey(0), obs))
    col, row = (goals // 16).astype(int).T
    assert np.allclose(goals % 16, 8.0)                    # patch centres
    counts = np.bincount(row * 5 + col, minlength=25)
    assert set(np.nonzero(counts)[0]) == set(np.nonzero(allowed)[0])
    assert counts[allowed > 0].min() > 400 / 8 / 2         # none starved (expected 50 each)
