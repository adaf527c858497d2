"""Multi-floor exploration: the 2D world's explorer and planner inside the floor-stair topology
(paper V-C), in the 3D buildings of ``envs.building``.

  mfw = MultiFloorWorld(WorldConfig(...), sensing="2d")        # or "depth" with model=...
  state = mfw.reset(key, building)                             # building: jnp arrays
  obs = mfw.observe(state)                                     # the 2D world's Observation (of
                                                               # the planner's map: stairs blocked)
  state = mfw.step(key, state, action, building)               # one decision (25 frames)

The state holds the 2D world's EnvState for the agent on its current floor (its belief is that
floor node's map, ``topo.belief[topo.floor]``, with the frame just sensed and, off the floor on
a stair, what the frames there saw), the 3D pose
(x, y, z, yaw) and the building's floor under the agent (``envs.building.step_pose``), and the
Topology. One frame (``frame_step``):
  1. the 2D local planner moves the agent on the current floor's map (``planning_belief``): the
     floor's stair cells are obstacles to it but those of the stair it heads for in GoingToStair
     and OnStair, and in OnStair the stair's centre line out to the OnStair goal is free too (the
     map of the floor being left shows the stair's far end closed); heading for a stair, the
     planner's field is kept from one decision to the next;
  2. step_pose gives z and the floor (it switches at the stair's midpoint);
  3. the sensor maps the frame: "2d" the 2D raycaster on the floor's true cells, the STAIR cells it
     sees being the stairs detected (a ground-truth detector); "depth" the mjx depth camera and
     semantic mapping (``envs.semantic_map``, heights from the agent's ground z) with the stair
     label (ground truth too);
  4. FloorStairTopology.update takes the frame (``perceive``, the part a robot runtime shares);
     when the FSM enters GoingToStair, OnStair or AllExplored the switcher's goal is taken at once.
On decisions (``step``) the 2D explorer's goal goes through ``FloorStairTopology.choose_goal``.
An episode stops at AllExplored or after ``frames_per_floor`` x the building's floors; a stopped
state no longer changes. Nothing assumes a batch: ``jax.vmap`` over buildings for simulation,
called as it is for one robot. ``run_building_episodes`` runs a batch of buildings in one
compiled ``lax.scan``.
"""

import jax
import jax.numpy as jnp
import numpy as np

from envs import sensor
from envs.building import STAIR, building_boxes, generate_building, mjx_scene, step_pose
from envs.depth import CAMERA_HEIGHT, CAMERA_PITCH_DEG
from envs.floor import EXPLORABLE
from envs.procedural import floor_key
from envs.pytree import lazy_cond, pytree_dataclass, replace
from envs.sensor import EXPLORED, OBSTACLE
from envs.world import EnvState, World, WorldConfig
from lite_jax.topology import (EXPLORING_FLOOR, GOING_TO_STAIR, ON_STAIR, FloorStairTopology,
                               Topology, TopologyConfig, cell_centres, edge_rects,
                               inside_rectangle, local_action)

SENSING = ("2d", "depth")
MOVED_M = 0.25           # a decision whose path is shorter than this (m) stood still (see _aim)


@pytree_dataclass
class MultiFloorState:
    world: EnvState          # the 2D world on the current floor (belief: its node's map | this frame)
    topo: Topology
    pose: jnp.ndarray        # float32 [4] (x, y, z, yaw): metres, z up
    floor: jnp.ndarray       # int32 the building's floor under the agent (step_pose)
    budget: jnp.ndarray      # int32 frames allowed
    done_frame: jnp.ndarray  # int32 frame at which AllExplored was reached (-1: not yet)
    done: jnp.ndarray        # bool AllExplored or the budget: the episode has stopped
    aim_path: jnp.ndarray    # float32 the world's path length (m) at the last decision


def topology_for(wc):
    """The topology's config for world config ``wc``: its M, cell size and success coverage, and
    ``floor_budget`` = its episode."""
    return TopologyConfig(M=wc.M, cell_size=wc.cell_size, success_coverage=wc.success_coverage,
                          floor_budget=wc.episode_frames)


class MultiFloorWorld:
    """The 2D world (``world_config``) on each floor, the topology (``topology_config``; default:
    the world's M, cell size and success coverage, ``floor_budget`` = the world's episode) and a
    sensor (``sensing`` "2d" or "depth"; depth needs ``model``, the mjx Model of
    ``envs.depth.scene_model`` shared by the buildings' scenes, and images of ``depth_hw`` pixels at
    ``camera_height`` m, pitched down by ``camera_pitch_deg``). ``frames_per_floor``: the frame
    budget per floor of a building (default 1.5 x the world's episode). ``known_coverage``: f_done
    may use the floor's true explored ratio (simulation); False: only T_thre and the time budget, as
    on a robot."""

    def __init__(self, world_config=WorldConfig(), topology_config=None, sensing="2d", *,
                 frames_per_floor=None, model=None, depth_hw=(64, 80), camera_height=CAMERA_HEIGHT,
                 camera_pitch_deg=CAMERA_PITCH_DEG, known_coverage=True):
        wc = world_config
        tc = topology_config or topology_for(wc)
        if sensing not in SENSING:
            raise ValueError(f"MultiFloorWorld: sensing is {sensing!r}; expected one of {SENSING}")
        if sensing == "depth" and model is None:
            raise ValueError("MultiFloorWorld: sensing='depth' needs model (envs.depth.scene_model)")
        if not (np.isfinite(camera_pitch_deg) and abs(camera_pitch_deg) < 90):
            raise ValueError(f"MultiFloorWorld: camera_pitch_deg is {camera_pitch_deg!r}; expected degrees "
                             "down from level, in (-90, 90)")
        if not (np.isfinite(camera_height) and camera_height > 0):
            raise ValueError(f"MultiFloorWorld: camera_height is {camera_height!r}; expected metres > 0")
        if (tc.M, tc.cell_size) != (wc.M, wc.cell_size):
            raise ValueError(f"MultiFloorWorld: topology M={tc.M}, cell_size={tc.cell_size} differ "
                             f"from the world's M={wc.M}, cell_size={wc.cell_size}")
        self.world, self.fst, self.sensing, self.model = World(wc), FloorStairTopology(tc), sensing, model
        self.frames_per_floor = frames_per_floor or (3 * wc.episode_frames) // 2
        self.depth_hw, self.known_coverage = depth_hw, known_coverage
        self.camera_height, self.camera_pitch_deg = camera_height, camera_pitch_deg

    @property
    def config(self):
        return self.world.config

    # --- the pieces of a frame ----------------------------------------------------------------
    def planning_belief(self, topo, belief):
        """The map the planner plans on: the current floor's stair cells are obstacles (the 2D
        explorer explores the floor; stairs are the topology's) except, in GoingToStair and OnStair,
        those of the stair it heads for (its rectangle grown by match_margin), and in OnStair the
        stair cells seen from on it and the way out to its goal (``FloorStairTopology.climb``:
        the map is the floor left, whose walls at the far end the other floor does not have) are
        free as well."""
        c = self.fst.config
        M = belief.shape[-1]
        on = topo.state == ON_STAIR
        k = jnp.where(on, topo.stair, jnp.where(topo.state == GOING_TO_STAIR, topo.target, -1))
        stair = jax.tree.map(lambda a: a[jnp.maximum(k, 0)], edge_rects(topo))
        rc = cell_centres(M)
        stairs = topo.stair_map[jnp.maximum(topo.floor, 0)]
        mine = (k >= 0) & inside_rectangle(rc, stair, c.match_margin)
        _, way = self.fst.climb(topo)
        free = (stairs & mine) | (on & (k >= 0) & (inside_rectangle(rc, way, 0.0) | topo.climb_seen))
        belief = jnp.where(stairs, belief | jnp.uint8(OBSTACLE), belief)
        return jnp.where(free, belief & ~jnp.uint8(OBSTACLE), belief)

    def sense(self, building, scene, floor, rc_pose, pose, key):
        """(this frame's map uint8 [M, M], stair cells seen bool [M, M], their world z float32
        [M, M] (NaN: not a stair cell seen; "2d": the building's stair heights, as a depth camera
        measures them: where stairs are stacked in a stairwell, the one nearest the agent's z, as
        ``step_pose`` walks), the camera's (depth, labels) [H, W] (depth sensing; [1, 1] zeros
        with "2d")) on ``floor`` at ``rc_pose`` (row, col, yaw) = ``pose`` (x, y, z, yaw)."""
        c = self.config
        empty = jnp.zeros((c.M, c.M), jnp.uint8)
        if self.sensing == "2d":
            cells = building.cells[floor]
            m = self.world.sense(empty, cells, rc_pose, key)
            raw = (jnp.zeros((1, 1), jnp.float32), jnp.zeros((1, 1), jnp.int32))
            stair = ((m & EXPLORED) > 0) & ((cells & STAIR) > 0)
            h = building.stair_height.astype(jnp.float32)                  # [F, M, M]: per floor,
            near = jnp.argmin(jnp.where(jnp.isnan(h), jnp.inf, jnp.abs(h - pose[2])), 0)   # its pieces
            z = jnp.take_along_axis(h, near[None], 0)[0]
            return m, stair, jnp.where(stair, z, jnp.nan), raw
        from envs import depth
        d, label = depth.depth_camera(self.model, scene, pose, height=self.depth_hw[0],
                                      width=self.depth_hw[1], hfov_deg=c.hfov_deg,
                                      range_m=c.range_m, camera_height=self.camera_height,
                                      camera_pitch_deg=self.camera_pitch_deg)
        return (*self.map_depth(d, label, pose, rc_pose, building.origin), (d, label))

    def map_depth(self, depth, labels, pose, rc_pose, origin, intrinsics=None, max_dist=None):
        """(this frame's map, stair cells seen, their z) of a z-depth image and its stair labels (the
        semantic sensor's, or a detector's mask as LABEL_STAIR) at ``pose`` (x, y, z, yaw) =
        ``rc_pose`` (row, col, yaw), heights from the pose's z, the agent's cells VISITED: the
        simulator's camera, or a robot's (``intrinsics``, lite_jax.runtime)."""
        from envs import semantic_map
        c = self.config
        M = c.M
        m, stair, stair_z = semantic_map.map_frame(
            jnp.zeros((M, M), jnp.uint8), jnp.zeros((M, M), bool), depth, labels, pose,
            floor_z=pose[2], origin=origin, resolution=c.cell_size, intrinsics=intrinsics,
            hfov_deg=c.hfov_deg, camera_height=self.camera_height,
            camera_pitch_deg=self.camera_pitch_deg, range_m=c.range_m,
            max_dist=max_dist)
        return sensor.mark_visited(m, rc_pose), stair, stair_z

    def coverage(self, topo, frame_map, z, cells):
        """The current floor node's explored ratio of ``cells``' explorable area with this frame,
        where z is at that node's height (else -1: the node and the floor may differ)."""
        f = jnp.maximum(topo.floor, 0)
        on_node = self.fst.on_floor(topo, z)
        explorable = (cells & EXPLORABLE) > 0
        seen = ((topo.belief[f] | frame_map) & EXPLORED) > 0
        cr = jnp.sum(seen & explorable) / jnp.maximum(jnp.sum(explorable), 1)
        return jnp.where(on_node, cr, -1.0)

    def _aim(self, ws, topo, goal, moved=True):
        """The 2D world heads for the global goal (row, col), planning on planning_belief. In
        GoingToStair and OnStair the same goal, with the agent still in the middle half of the
        planning window, keeps the window and the planner's field: the field of a far goal (a
        stair round a detour) takes longer than a decision to reach the agent, and restarting it
        every decision would leave the agent waiting where it is. Only while the agent moves
        (``moved``: over the last decision): one that stands still is held by the soft source's
        give-up point because the way round lies outside the kept window, which then moves to it."""
        L = self.config.L
        plan = replace(ws, belief=self.planning_belief(topo, ws.belief))
        new = self.world.aim(plan, local_action(goal, ws.pose, L))
        keep = ((topo.state == GOING_TO_STAIR) | (topo.state == ON_STAIR)) & moved \
            & jnp.all(new.goal == ws.goal) & jnp.all(jnp.abs(ws.pose[:2] - ws.window - L / 2) <= L / 4)
        return replace(new, belief=ws.belief, window=jnp.where(keep, ws.window, new.window),
                       field=jnp.where(keep, ws.field, new.field))

    def perceive(self, state, frame_map, stair_obs, coverage=-1.0, stair_z=None):
        """The topology takes a sensed frame (at ``state.pose``, ``state.world.pose``; ``stair_z``
        the stair cells' world z, None: unknown): maps, FSM,
        the current floor's map, and the switcher's goal at once on entering GoingToStair,
        OnStair or AllExplored; the episode stops at AllExplored or the budget."""
        topo0, ws = state.topo, state.world
        pose = jnp.stack([ws.pose[0], ws.pose[1], state.pose[2], ws.pose[2]])
        topo = self.fst.update(topo0, pose, frame_map, stair_obs, coverage, stair_z)
        # off the floor (on a stair) the topology's floor map stands still; the planner keeps what
        # the frames there see while the floor stays, so an obstacle turned out of view does not
        # open a way that the next look closes (an agent on a landing turned to and fro for
        # hundreds of frames)
        f = jnp.maximum(topo.floor, 0)
        off = (topo.floor == topo0.floor) & ~self.fst.on_floor(topo, state.pose[2])
        kept = jnp.where(off, ws.belief, topo.belief[f])
        ws = replace(ws, belief=kept | topo.belief[f] | frame_map)
        goal, stop = self.fst.choose_goal(topo, ws.goal)
        switch = (topo.state != topo0.state) & (topo.state != EXPLORING_FLOOR)
        ws = lazy_cond(switch, lambda w: self._aim(w, topo, goal), lambda w: w, ws)
        done_frame = jnp.where(stop & (state.done_frame < 0), ws.frame, state.done_frame)
        return replace(state, world=ws, topo=topo, done_frame=done_frame,
                       done=stop | (ws.frame >= state.budget))

    def _sense_and_perceive(self, state, building, scene, key):
        """(state, the frame as a robot records it: depth, labels, pose)."""
        x, y = world_xy(state.world.pose, building.origin, building.resolution)
        pose, floor = step_pose(building, state.floor, x, y, state.world.pose[2], state.pose[2])
        # the agent's cells from its world pose, as a robot's runtime has them (bit for bit)
        ws = replace(state.world, pose=cell_pose(pose, building.origin, building.resolution))
        frame_map, stair_obs, stair_z, (d, label) = self.sense(building, scene, floor, ws.pose, pose, key)
        cov = self.coverage(state.topo, frame_map, pose[2], building.cells[floor]) \
            if self.known_coverage else -1.0
        state = self.perceive(replace(state, world=ws, pose=pose, floor=floor), frame_map, stair_obs, cov,
                              stair_z)
        return state, {"depth": d, "labels": label, "pose": pose}

    # --- the API ------------------------------------------------------------------------------
    def initial_state(self, rc_pose, budget, floor=0):
        """Before the first frame: the agent at ``rc_pose`` (row, col, yaw), ``budget`` frames."""
        c, P = self.config, self.world.P
        ws = EnvState(floor_id=jnp.int32(0), pose=rc_pose, belief=jnp.zeros((c.M, c.M), jnp.uint8),
                      field=jnp.zeros((P, P), jnp.float32), bumped=jnp.zeros((P, P), bool),
                      window=self.world.local_top_left(rc_pose), goal=rc_pose[:2], frame=jnp.int32(0),
                      path_length=jnp.float32(0), explored=jnp.int32(0), covered=jnp.int32(0))
        return MultiFloorState(
            world=ws, topo=self.fst.init(), pose=jnp.zeros(4, jnp.float32),
            floor=jnp.asarray(floor, jnp.int32), budget=jnp.asarray(budget, jnp.int32),
            done_frame=jnp.int32(-1), done=jnp.bool_(False), aim_path=jnp.float32(0))

    def reset(self, key, building, scene=None):
        """The agent at its start floor's start cell, a random yaw, its first frame sensed."""
        return self.recorded_reset(key, building, scene)[0]

    def recorded_reset(self, key, building, scene=None):
        """``reset`` and its first frame as a robot records it (``recorded_frame_step``)."""
        k_yaw, k_sense = jax.random.split(key)
        f = jnp.asarray(building.start_floor, jnp.int32)
        start = building.starts[f].astype(jnp.float32) + 0.5
        yaw = jax.random.uniform(k_yaw, (), minval=-jnp.pi, maxval=jnp.pi)
        rc_pose = jnp.concatenate([start, yaw[None]])
        state = self.initial_state(rc_pose, self.frames_per_floor * building.n_floors, f)
        state = replace(state, pose=state.pose.at[2].set(building.floor_z[f]))   # z before the first step
        return self._sense_and_perceive(state, building, scene, k_sense)

    def observe(self, state):
        """The 2D world's observation of the current floor (what the 2D explorer sees), of the
        planner's map: in ExploringFloor every stair cell seen is an obstacle, so no frontier, and
        no goal, lies on a stair the planner may not enter (a stairwell's far end, out of sight
        behind its walls, held Nearest Frontier still there until the floor's budget ran out)."""
        ws = state.world
        return self.world.observe(replace(ws, belief=self.planning_belief(state.topo, ws.belief)))

    def decide(self, state, action):
        """The policy switcher on a decision: the 2D explorer's local goal ``action`` (x, y) in
        ExploringFloor, the topology's goal otherwise."""
        explorer_goal = self.world.goal_from_action(state.world, action)
        goal, _ = self.fst.choose_goal(state.topo, explorer_goal)
        moved = state.world.path_length - state.aim_path >= MOVED_M
        return jax.lax.cond(state.done, lambda s: s,
                            lambda s: replace(s, world=self._aim(s.world, s.topo, goal, moved),
                                              aim_path=s.world.path_length), state)

    def frame_step(self, state, building, key, scene=None):
        """One frame: plan and move on the current floor, z and floor, sense, the topology."""
        return self.recorded_frame_step(state, building, key, scene)[0]

    def recorded_frame_step(self, state, building, key, scene=None):
        """``frame_step`` and the frame as a robot records it (depth, labels, pose; unchanged and
        zero depth once stopped)."""
        def frame(state):
            ws = state.world
            plan = replace(ws, belief=self.planning_belief(state.topo, ws.belief))
            moved = replace(self.world.move(plan, building.cells[state.floor]), belief=ws.belief)
            return self._sense_and_perceive(replace(state, world=moved), building, scene, key)

        def stopped(state):
            raw = jax.eval_shape(frame, state)[1]
            return state, jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), raw)
        return jax.lax.cond(state.done, stopped, frame, state)

    def step(self, key, state, action, building, scene=None):
        """One decision: ``decide`` then ``frames_per_goal`` frames."""
        state = self.decide(state, action)

        def body(s, k):
            return self.frame_step(s, building, k, scene), None
        state, _ = jax.lax.scan(body, state, jax.random.split(key, self.config.frames_per_goal))
        return state


def world_xy(rc_pose, origin, resolution):
    """World (x, y) m of a (row, col, ...) pose in cells of a map whose cell (0, 0) is at ``origin``."""
    return origin[0] + rc_pose[1] * resolution, origin[1] + rc_pose[0] * resolution


def cell_pose(pose, origin, resolution):
    """(row, col, yaw) in cells of a world pose (x, y, z, yaw)."""
    return jnp.stack([(pose[1] - origin[1]) / resolution, (pose[0] - origin[0]) / resolution, pose[3]])


# --- metrics and batches ------------------------------------------------------------------------
def floor_coverage(topo, building, floor_tol_m):
    """CR of each of the building's floors [F]: explored explorable cells of the node mapped at its
    height (within ``floor_tol_m``) over its explorable cells; 0 for a floor never reached."""
    match = topo.seen[:, None] & (jnp.abs(topo.z[:, None] - building.floor_z[None, :]) <= floor_tol_m)
    node = jnp.argmax(match, axis=0)
    explored = ((topo.belief[node] & EXPLORED) > 0) & jnp.any(match, axis=0)[:, None, None]
    explorable = (building.cells & EXPLORABLE) > 0
    return jnp.sum(explored & explorable, (1, 2)) / jnp.maximum(jnp.sum(explorable, (1, 2)), 1)


def run_building_episodes(mfw, buildings, choose_goal, key, max_frames=None, scenes=None, record=None):
    """One episode in each building of a batch (``envs.building.stack_buildings``, jnp arrays),
    goals from ``choose_goal(key, obs) -> [B, 2]`` local goals (any 2D explorer), all in one
    ``lax.scan`` over decisions of ``frames_per_goal`` frames, up to ``max_frames`` (default:
    frames_per_floor x the batch's floors). Returns per building: ``coverage`` [B, F] (CR of each
    floor, ``floor_coverage``), ``frames`` until AllExplored (or the frames run), ``all_explored``,
    ``path_length`` (m), ``floors_reached``, the final ``topology`` and ``world`` states, and the
    FSM ``state``, ``floor`` and ``frame`` after every decision [T, B]. ``record`` (a building's
    index, static): the trace's ``episode`` holds that episode's ``pose`` (x, y, z, yaw), ``goal``
    (row, col), current node's ``belief`` and ``stair_map``, FSM ``state``, ``node``, ``frame`` and
    ``done`` after every decision (what eval.py --mcap writes), the same episode as the batch's."""
    B, F, M = buildings.cells.shape[:3]
    if M != mfw.config.M or F > mfw.fst.config.F:
        raise ValueError(f"run_building_episodes: buildings of {F} floors of {M} x {M} cells; the world "
                         f"takes M={mfw.config.M} and the topology at most F={mfw.fst.config.F} floors")
    fpg = mfw.config.frames_per_goal
    T = -(-(max_frames or mfw.frames_per_floor * F) // fpg)
    k_reset, key = jax.random.split(key)
    state = jax.vmap(mfw.reset)(jax.random.split(k_reset, B), buildings, scenes)

    def decision(state, k):
        k_goal, k_env = jax.random.split(k)
        action = choose_goal(k_goal, jax.vmap(mfw.observe)(state))
        return jax.vmap(mfw.step)(jax.random.split(k_env, B), state, action, buildings, scenes)

    def body(state, k):   # once every episode has stopped, the decisions left cost nothing
        state = jax.lax.cond(jnp.all(state.done), lambda s, k: s, decision, state, k)
        out = {"state": state.topo.state, "floor": state.floor, "frame": state.world.frame}
        if record is not None:
            j = record
            node = jnp.maximum(state.topo.floor[j], 0)
            out["episode"] = {"pose": state.pose[j], "goal": state.world.goal[j], "belief": state.world.belief[j],
                              "stair_map": state.topo.stair_map[j, node], "state": state.topo.state[j],
                              "node": state.topo.floor[j], "frame": state.world.frame[j], "done": state.done[j]}
        return state, out

    state, trace = jax.lax.scan(body, state, jax.random.split(key, T))
    cov = jax.vmap(floor_coverage, (0, 0, None))(state.topo, buildings, mfw.fst.config.floor_tol_m)
    reached = jax.vmap(lambda t, b: jnp.sum(jnp.any(
        t.seen[:, None] & (jnp.abs(t.z[:, None] - b.floor_z[None]) <= mfw.fst.config.floor_tol_m), 0)))
    return {"coverage": cov, "frames": jnp.where(state.done_frame >= 0, state.done_frame, state.world.frame),
            "all_explored": state.done_frame >= 0, "path_length": state.world.path_length,
            "floors_reached": reached(state.topo, buildings), "topology": state.topo,
            "world": state.world, "trace": trace}


def record_episode(mfw, building, scene, choose_goal, key, max_frames=None, seed=0):
    """One depth-sensing episode in one building, recorded as a robot would record it for the
    deployment runtime (``lite_jax.runtime``, ``python -m lite_jax.runtime replay``): per frame
    ``depth`` [N, H, W], ``labels``, ``pose`` [N, 4] (x, y, z, yaw), the camera's ``intrinsics``,
    ``camera_height`` and ``camera_pitch_deg``, the map ``origin``, the episode's ``budget`` and
    ``floor_budget``, and the decisions taken there (``goal`` [N, 2] (row, col), FSM ``state`` and
    topology ``floor``), up to AllExplored or ``max_frames``. The
    explorer's key at decision n is ``fold_in(key(seed), n)``, as the runtime's; ``mfw`` should
    have ``known_coverage=False`` (a robot has no true map). Host loop over decisions."""
    from envs.depth import hfov_intrinsics
    c = mfw.config
    fpg = c.frames_per_goal
    building, scene = jax.tree.map(jnp.asarray, (building, scene))
    base = jax.random.key(seed)

    def decide(state, n):
        obs = jax.tree.map(lambda x: x[None], mfw.observe(state))
        return mfw.decide(state, choose_goal(jax.random.fold_in(base, n), obs)[0])

    @jax.jit
    def first(key):
        state, raw = mfw.recorded_reset(key, building, scene)
        return decide(state, 0), raw

    @jax.jit
    def chunk(state, key, n):   # fpg frames, then decision n
        def body(s, k):
            s, raw = mfw.recorded_frame_step(s, building, k, scene)
            return s, dict(raw, goal=s.world.goal, state=s.topo.state, floor=s.topo.floor, done=s.done)
        state, rec = jax.lax.scan(body, state, jax.random.split(key, fpg))
        state = decide(state, n)
        rec["goal"] = rec["goal"].at[-1].set(state.world.goal)
        return state, rec

    k0, key = jax.random.split(key)
    state, raw = first(k0)
    recs = [jax.tree.map(lambda a: np.asarray(a)[None], dict(
        raw, goal=state.world.goal, state=state.topo.state, floor=state.topo.floor, done=state.done))]
    n, frames = 1, 1
    limit = max_frames or int(state.budget)
    while frames < limit and not bool(state.done):
        state, rec = chunk(state, jax.random.fold_in(key, n), n)
        recs.append(jax.tree.map(np.asarray, rec))
        n, frames = n + 1, frames + fpg
    out = {k: np.concatenate([r[k] for r in recs])[:limit] for k in recs[0]}
    stop = np.nonzero(out.pop("done"))[0]
    if stop.size:
        out = {k: v[:stop[0] + 1] for k, v in out.items()}
    H, W = out["depth"].shape[1:]
    out.update(intrinsics=np.asarray(hfov_intrinsics(H, W, c.hfov_deg), np.float64),
               origin=np.asarray(building.origin, np.float32), budget=np.int64(state.budget),
               floor_budget=np.int64(mfw.fst.config.floor_budget),
               camera_height=np.float64(mfw.camera_height),
               camera_pitch_deg=np.float64(mfw.camera_pitch_deg))
    return out


def building_key(split, index, preset="small"):
    """PRNG key of building ``index`` of ``split`` ("train", "val", "test"): disjoint by
    construction (``envs.procedural.floor_key`` of the name "building-<preset>")."""
    return floor_key(f"building-{preset}", split, index)


def generate_buildings(split, start, count, n_floors=None, preset="small", M=None):
    """Buildings ``start`` .. ``start + count - 1`` of a split (numpy, unpadded)."""
    return [generate_building(building_key(split, i, preset), n_floors, preset, M)
            for i in range(start, start + count)]


def depth_scenes(buildings):
    """(mujoco MjModel, SceneArrays stacked [B]) of buildings padded to one geom count."""
    G = max(len(building_boxes(b)[3]) for b in buildings)
    scenes = [mjx_scene(b, G) for b in buildings]
    return scenes[0][0], jax.tree.map(lambda *x: np.stack(x), *[s for _, s in scenes])
