"""The 2D exploration world: a gymnax-style pure-JAX environment over a bank of floors.

``World(config)`` holds the static configuration (shapes: changing them recompiles);
``EnvParams`` holds the floor bank (arrays, may be regenerated without recompiling).

  obs, state = world.reset(key, params)
  obs, state, reward, done, info = world.step(key, state, action, params)

One ``step`` is one global step of the paper: the policy gives a goal (x, y) in the local L x L
map, the local planner drives the agent towards it for ``frames_per_goal`` frames (25), the
sensor maps as it goes, and the reward r = r_g + lambda * r_f is returned. Episodes last
``episode_frames`` (1000 = 40 decisions) or end early on success (coverage > 95%); a finished
episode resets inside the step onto a new floor drawn from the bank. ``jax.jit(jax.vmap(...))``
steps B different floors at once.
"""
import dataclasses
import math

import jax
import jax.numpy as jnp

from envs import floor as fl
from envs import frontier, planner, sensor
from envs.checks import check
from envs.floor import Floor
from envs.pytree import pytree_dataclass
from envs.sensor import EXPLORED, OBSTACLE, VISITED


@dataclasses.dataclass(frozen=True)
class WorldConfig:
    """Every constant of the world, spelled as in the paper where it has a name there."""
    L: int = 240                  # local map size L (cells); paper: 240
    M: int = 480                  # global map size M (cells); paper: 480
    G: int = 0                    # global map the policy observes (cells): the G x G window of the
                                  # M x M map (``global_top_left``); 0: G = M, the paper's
    cell_size: float = 0.05       # m per cell; paper: 0.05
    frames_per_goal: int = 25     # low-level steps per global goal; paper: 25
    episode_frames: int = 1000    # frames per episode (40 decisions); paper: 1000
    success_coverage: float = 0.95  # success when CR exceeds this; paper: 95%
    forward_m: float = 0.25       # forward action (m)
    turn_deg: float = 10.0        # turn action (degrees)
    agent_radius: float = 0.18    # m
    hfov_deg: float = 79.0        # depth camera horizontal FOV
    range_m: float = 5.0          # depth range (m)
    n_rays: int = 128             # rays per frame (128 keeps gaps < 1.1 cells at 5 m)
    depth_noise_m: float = 0.0    # std of Gaussian depth noise (m)
    plan_stride: int = 2          # planner cell = plan_stride x cell_size
    plan_iters: int = 8           # red-black sweeps (one colour each) of the Eikonal field per frame
    plan_goal_weight: float = 20.0  # soft-source weight (detour ratio beyond which a goal counts as unreachable)
    plan_dirs: int = 24           # directions on the planner's look-ahead ring
    d_min: float = 10.0           # D_min (cells); 10 makes r_f continuous
    d_max: float = 40.0           # D_max (cells)
    frontier_weight: float = 10.0  # lambda
    area_scale: float = 0.1       # r_g = area gain (m^2) x area_scale
    success_bonus: float = 0.0    # added to r on the decision that succeeds; not the paper's (0)

    def __post_init__(self):
        pos = "must be a number > 0"
        check(self, [   # in order: a rule may rely on those before it (M % L after L >= 1)
            ("L", lambda c: c.L >= 1, "must be a positive integer (cells)"),
            ("M", lambda c: c.M >= c.L and c.M % c.L == 0, lambda c: f"must be a positive multiple of L={c.L}"),
            ("G", lambda c: c.G >= 0 and c.G % c.L == 0, lambda c: f"must be 0 or a multiple of L={c.L}"),
            ("cell_size", lambda c: c.cell_size > 0, pos),
            ("frames_per_goal", lambda c: c.frames_per_goal >= 1, "must be a positive integer"),
            ("episode_frames", lambda c: c.episode_frames >= c.frames_per_goal
             and c.episode_frames % c.frames_per_goal == 0,
             lambda c: f"must be a positive multiple of frames_per_goal={c.frames_per_goal}"),
            ("success_coverage", lambda c: 0 < c.success_coverage <= 1, "must be in (0, 1]"),
            ("forward_m", lambda c: c.forward_m > 0, pos),
            ("turn_deg", lambda c: 0 < c.turn_deg <= 180, "must be in (0, 180]"),
            ("agent_radius", lambda c: c.agent_radius > 0, pos),
            ("hfov_deg", lambda c: 0 < c.hfov_deg < 180, "must be in (0, 180)"),
            ("range_m", lambda c: c.range_m > 0, pos),
            ("n_rays", lambda c: c.n_rays >= 2, "must be an integer >= 2 (rays per frame)"),
            ("depth_noise_m", lambda c: c.depth_noise_m >= 0, "must be a number >= 0"),
            ("plan_stride", lambda c: c.plan_stride >= 1 and c.L % c.plan_stride == 0,
             lambda c: f"must be a positive divisor of L={c.L}"),
            ("plan_iters", lambda c: c.plan_iters >= 1, "must be a positive integer"),
            ("plan_goal_weight", lambda c: c.plan_goal_weight > 0, pos),
            ("plan_dirs", lambda c: c.plan_dirs >= 1, "must be a positive integer"),
            ("d_min", lambda c: 0 < c.d_min <= c.d_max, lambda c: f"must satisfy 0 < d_min <= d_max={c.d_max}"),
            ("frontier_weight", lambda c: c.frontier_weight >= 0, "must be a number >= 0 (lambda)"),
            ("area_scale", lambda c: c.area_scale >= 0, "must be a number >= 0"),
        ])

    @property
    def decisions_per_episode(self):
        return self.episode_frames // self.frames_per_goal

    @property
    def observed_global(self):
        """G, the observed global map's size in cells (M when G is 0)."""
        return self.G or self.M


def trained_world(fields):
    """A saved world config (dict) with G set to what its policy observed in training: G, or the
    M it was trained at (configs from before G, or G = 0, observed the whole M x M map). Loading a
    checkpoint with this keeps the global channels at the trained scale when M is overridden."""
    return dict(fields, G=int(fields.get("G") or fields.get("M", WorldConfig.M)))


@pytree_dataclass
class EnvParams:
    floors: Floor               # a bank: every leaf has a leading axis N
    explorable_cells: jnp.ndarray  # int32 [N]
    reset_floors: jnp.ndarray   # int32 []: a reset draws from the bank's first reset_floors floors; the
                                # rest hold floors of episodes still running from an earlier bank

    @staticmethod
    def from_floors(floors, reset_floors=None):
        cells = jnp.asarray(floors.cells)
        n = jnp.sum((cells & fl.EXPLORABLE) > 0, axis=(-2, -1)).astype(jnp.int32)
        drawn = cells.shape[0] if reset_floors is None else reset_floors
        return EnvParams(floors=jax.tree.map(jnp.asarray, floors), explorable_cells=n,
                         reset_floors=jnp.int32(drawn))

    @property
    def num_floors(self):
        return self.floors.cells.shape[0]


@pytree_dataclass
class Observation:
    maps: jnp.ndarray         # uint8 [8, L, L] in {0, 1}: local (obstacle, explored, position,
                              # trail) then the same four of the global map max-pooled to L x L
    orientation: jnp.ndarray  # int32 [] heading in 5-degree bins, 0..71
    window: jnp.ndarray       # int32 [2] top-left (row, col) of the local map in the global map
    global_window: jnp.ndarray  # int32 [2] top-left (row, col) of the observed G x G global map


@pytree_dataclass
class EnvState:
    floor_id: jnp.ndarray     # int32 [] index into the floor bank
    pose: jnp.ndarray         # float32 [3] (row, col) in cells, continuous; yaw (rad, +col towards +row)
    belief: jnp.ndarray       # uint8 [M, M] EXPLORED | OBSTACLE | VISITED
    field: jnp.ndarray        # float32 [L/s, L/s] planner distance field (coarse window)
    bumped: jnp.ndarray       # bool [L/s, L/s] planner cells where a forward move collided
    window: jnp.ndarray       # int32 [2] top-left cell of the local map at the last decision
    goal: jnp.ndarray         # float32 [2] global goal (row, col) in cells
    frame: jnp.ndarray        # int32 [] frames into the episode
    path_length: jnp.ndarray  # float32 [] m
    explored: jnp.ndarray     # int32 [] explored cells (M_f u M_o): the covered area A of r_g
    covered: jnp.ndarray      # int32 [] explored explorable cells: the numerator of CR


ORIENTATION_BINS = 72


class World:
    def __init__(self, config=WorldConfig()):
        c = self.config = config
        self.range_cells = c.range_m / c.cell_size
        self.forward_cells = c.forward_m / c.cell_size
        self.turn = math.radians(c.turn_deg)
        self.hfov = math.radians(c.hfov_deg)
        self.P = c.L // c.plan_stride
        # known obstacles grow by the agent's radius, rounded up to whole planner cells
        self.plan_offsets = fl.disk_offsets(math.ceil(c.agent_radius / (c.cell_size * c.plan_stride)))
        ring, self.ring_angles = planner.ring_offsets(c.plan_dirs, self.forward_cells / c.plan_stride)
        self.ring = jnp.asarray(ring, jnp.float32)
        self.ring_angles = jnp.asarray(self.ring_angles, jnp.float32)
        self.agent_cells = c.agent_radius / c.cell_size

    # --- sensing and maps -------------------------------------------------------------------
    def sense(self, belief, cells, pose, key):
        seen, seen_ok, hit, hit_ok, _ = sensor.raycast(
            cells, pose, self.hfov, self.config.n_rays, self.range_cells,
            self.config.depth_noise_m / self.config.cell_size, key)
        belief = sensor.update_belief(belief, seen, seen_ok, hit, hit_ok)
        return sensor.mark_visited(belief, pose)

    def local_top_left(self, pose):
        return jnp.floor(pose[:2]).astype(jnp.int32) - self.config.L // 2

    def global_top_left(self, pose):
        """Top-left cell of the G x G global map the policy observes: the M x M map itself when
        G = M; a smaller map in its middle (cells outside it unknown: a floor on a small grid
        looks as on the training grid); a larger one's G x G window round the agent, kept inside
        the map."""
        M, G = self.config.M, self.config.observed_global
        if M <= G:
            return jnp.full(2, (M - G) // 2, jnp.int32)
        return jnp.clip(jnp.floor(pose[:2]).astype(jnp.int32) - G // 2, 0, M - G)

    def observe(self, state):
        c = self.config
        L, G = c.L, c.observed_global
        k = G // L
        b = state.belief
        tl = self.local_top_left(state.pose)
        gtl = self.global_top_left(state.pose)
        local = frontier.crop(b, tl, L, 0)
        # the agent's current position: a disk of its radius
        rr = jnp.arange(L, dtype=jnp.float32)[:, None] + 0.5
        cc = jnp.arange(L, dtype=jnp.float32)[None, :] + 0.5
        pos_local = (rr + tl[0] - state.pose[0]) ** 2 + (cc + tl[1] - state.pose[1]) ** 2 \
            <= max(self.agent_cells, 1.0) ** 2
        pos_global = (rr * k + gtl[0] - state.pose[0]) ** 2 + (cc * k + gtl[1] - state.pose[1]) ** 2 \
            <= max(self.agent_cells, k) ** 2
        pooled = _or_pool(b if G == c.M else frontier.crop(b, gtl, G, 0), k)

        def chans(m, pos):
            return [(m & OBSTACLE) > 0, (m & EXPLORED) > 0, pos, (m & VISITED) > 0]
        maps = jnp.stack(chans(local, pos_local) + chans(pooled, pos_global)).astype(jnp.uint8)
        yaw = jnp.mod(state.pose[2], 2 * jnp.pi)
        orient = jnp.floor(yaw / (2 * jnp.pi) * ORIENTATION_BINS).astype(jnp.int32) % ORIENTATION_BINS
        return Observation(maps=maps, orientation=orient, window=tl, global_window=gtl)

    def coverage(self, state, params):
        cells = params.floors.cells[state.floor_id]
        explored = (state.belief & EXPLORED) > 0
        covered = explored & ((cells & fl.EXPLORABLE) > 0)
        return jnp.sum(explored, dtype=jnp.int32), jnp.sum(covered, dtype=jnp.int32)

    # --- reset ------------------------------------------------------------------------------
    def reset(self, key, params):
        k_floor, k_yaw, k_sense = jax.random.split(key, 3)
        fid = jax.random.randint(k_floor, (), 0, params.reset_floors)
        return self.reset_to(k_yaw, k_sense, fid, params)

    def reset_to(self, k_yaw, k_sense, fid, params):
        c = self.config
        start = params.floors.start[fid].astype(jnp.float32) + 0.5
        yaw = jax.random.uniform(k_yaw, (), minval=-jnp.pi, maxval=jnp.pi)
        pose = jnp.concatenate([start, yaw[None]])
        belief = self.sense(jnp.zeros((c.M, c.M), jnp.uint8), params.floors.cells[fid], pose, k_sense)
        state = EnvState(
            floor_id=fid.astype(jnp.int32), pose=pose, belief=belief,
            field=jnp.zeros((self.P, self.P), jnp.float32),
            bumped=jnp.zeros((self.P, self.P), bool),
            window=self.local_top_left(pose), goal=start,
            frame=jnp.int32(0), path_length=jnp.float32(0),
            explored=jnp.int32(0), covered=jnp.int32(0))
        explored, covered = self.coverage(state, params)
        state = dataclasses.replace(state, explored=explored, covered=covered)
        return self.observe(state), state

    # --- one frame --------------------------------------------------------------------------
    def plan_inputs(self, state):
        """Blocked cells and soft source of the coarse planning window.

        The agent's own planner cell and its 8 neighbours are never blocked by dilation (the
        agent stands there, so it fits), only by cells where it collided.
        """
        c = self.config
        obstacle = frontier.crop((state.belief & OBSTACLE) > 0, state.window, c.L, True)
        blocked = planner.coarse_blocked(obstacle, c.plan_stride, self.plan_offsets)
        q = jnp.floor((state.pose[:2] - state.window) / c.plan_stride).astype(jnp.int32)
        i = jnp.arange(self.P)
        near = (jnp.abs(i - q[0]) <= 1)[:, None] & (jnp.abs(i - q[1]) <= 1)[None, :]
        blocked = (blocked & ~near) | state.bumped
        goal = (state.goal - state.window) / c.plan_stride
        source = planner.soft_source((self.P, self.P), goal, c.plan_goal_weight)
        return blocked, source

    def frame_step(self, state, cells, key):
        state = self.move(state, cells)
        return dataclasses.replace(state, belief=self.sense(state.belief, cells, state.pose, key))

    def move(self, state, cells):
        """One frame of the local planner towards ``state.goal`` on ``state.belief``, the move
        collision-checked against ``cells``; no sensing."""
        c = self.config
        blocked, source = self.plan_inputs(state)
        # unrolled: XLA fuses the frame's sweeps (1.4x faster on an H100, BENCHMARKS.md)
        field = planner.relax(state.field, blocked, source, c.plan_iters, unroll=c.plan_iters)
        q = (state.pose[:2] - state.window) / c.plan_stride
        action, _, stg = planner.follow(field, q, state.pose[2], self.ring, self.ring_angles, self.turn)
        yaw = state.pose[2] + jnp.where(action == planner.LEFT, self.turn,
                                        jnp.where(action == planner.RIGHT, -self.turn, 0.0))
        yaw = jnp.arctan2(jnp.sin(yaw), jnp.cos(yaw))
        step = self.forward_cells * jnp.stack([jnp.sin(yaw), jnp.cos(yaw)])
        target = state.pose[:2] + jnp.where(action == planner.FORWARD, step, 0.0)
        ok = self.navigable(cells, target) & self.navigable(cells, 0.5 * (target + state.pose[:2]))
        pos = jnp.where(ok, target, state.pose[:2])
        # a forward move that collided marks the planner cell ahead as blocked (like ANS's
        # collision map), so the planner routes around what the map has not shown yet
        bump = (action == planner.FORWARD) & ~ok
        ahead = jnp.stack([(target - state.window) / c.plan_stride, stg])
        br, bc = jnp.floor(ahead).astype(jnp.int32).T
        bumped = state.bumped.at[br, bc].max(bump, mode="drop")
        moved = jnp.linalg.norm(pos - state.pose[:2]) * c.cell_size
        pose = jnp.concatenate([pos, yaw[None]])
        return dataclasses.replace(state, pose=pose, field=field, bumped=bumped,
                                   frame=state.frame + 1, path_length=state.path_length + moved)

    @staticmethod
    def navigable(cells, rc):
        M = cells.shape[-1]
        r, c = jnp.floor(rc[0]).astype(jnp.int32), jnp.floor(rc[1]).astype(jnp.int32)
        inside = (r >= 0) & (r < M) & (c >= 0) & (c < M)
        return inside & ((cells[jnp.clip(r, 0, M - 1), jnp.clip(c, 0, M - 1)] & fl.NAVIGABLE) > 0)

    # --- one global step --------------------------------------------------------------------
    def goal_from_action(self, state, action):
        """Global goal (row, col) of an action (x, y) = (col, row) in local-map cells, clipped to
        the local L x L map or the global M x M map, whichever reaches further on each side (a
        global-goal policy's goal may lie beyond the local map; the planner then heads for the
        reachable cell of the window nearest to it)."""
        c = self.config
        tl = self.local_top_left(state.pose).astype(jnp.float32)
        goal = tl + jnp.stack([action[1], action[0]])
        return jnp.clip(goal, jnp.minimum(tl, 0.0), jnp.maximum(tl + c.L, c.M) - 1e-3)

    def aim(self, state, action):
        """A new goal: the local map's window moves to the agent, the collision map is cleared and
        the planner's field restarts from the goal's soft source."""
        state = dataclasses.replace(state, goal=self.goal_from_action(state, action),
                                    window=self.local_top_left(state.pose),
                                    bumped=jnp.zeros_like(state.bumped))
        blocked, source = self.plan_inputs(state)
        return dataclasses.replace(state, field=jnp.where(blocked, planner.BIG, source))

    def step(self, key, state, action, params):
        k_step, k_reset = jax.random.split(key)
        obs, state, reward, done, info = self.transition(k_step, state, action, params)
        obs, state = self.auto_reset(k_reset, obs, state, done, params)
        return obs, state, reward, done, info

    def auto_reset(self, key, obs, state, done, params):
        """Where ``done``, a new episode on a floor drawn from the bank instead of (obs, state)."""
        obs_reset, state_reset = self.reset(key, params)
        state = jax.tree.map(lambda a, b: jnp.where(done, a, b), state_reset, state)
        obs = jax.tree.map(lambda a, b: jnp.where(done, a, b), obs_reset, obs)
        return obs, state

    def transition(self, key, state, action, params):
        """``step`` without the reset: the observation and state after the decision even where the
        episode ended (a learner bootstraps a time limit's return from that last observation).
        ``info["truncated"]``: the episode ended at its frame budget without success (a time
        limit, not a terminal state)."""
        c = self.config
        state = self.aim(state, action)
        d_fg = frontier.goal_frontier_distance(state.belief, state.goal, c.d_max)
        r_f = frontier.frontier_reward(d_fg, c.d_min, c.d_max)
        cells = params.floors.cells[state.floor_id]

        def body(s, k):
            return self.frame_step(s, cells, k), None
        state, _ = jax.lax.scan(body, state, jax.random.split(key, c.frames_per_goal))

        explored, covered = self.coverage(state, params)
        r_g = (explored - state.explored).astype(jnp.float32) * c.cell_size ** 2 * c.area_scale
        state = dataclasses.replace(state, explored=explored, covered=covered)
        cr = covered / jnp.maximum(params.explorable_cells[state.floor_id], 1)
        area = covered * c.cell_size ** 2
        success = cr > c.success_coverage
        reward = r_g + c.frontier_weight * r_f + c.success_bonus * success
        truncated = (state.frame >= c.episode_frames) & ~success
        done = truncated | success
        info = {
            "coverage_ratio": cr, "coverage_area": area, "path_length": state.path_length,
            "apl": jnp.where(state.path_length > 0, area / jnp.maximum(state.path_length, 1e-6), 0.0),
            "success": success, "frames": state.frame, "r_g": r_g, "r_f": r_f, "d_fg": d_fg,
            "floor_id": state.floor_id, "truncated": truncated,
        }
        return self.observe(state), state, reward, done, info


def _or_pool(b, k):
    """Bitwise OR over k x k blocks of a uint8 map (max-pooling of every flag at once)."""
    L = b.shape[0] // k
    blocks = b.reshape(L, k, L, k)
    out = jnp.zeros((L, L), b.dtype)
    for i in range(k):
        for j in range(k):
            out = out | blocks[:, i, :, j]
    return out
