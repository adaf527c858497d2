"""Test fixtures: small floors (random boxes in a walled rectangle, not the procedural generator)
and a one-step task with the world's API for the learner."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs import floor as fl
from envs.pytree import pytree_dataclass
from envs.world import Observation


def box_floor(seed, M=96, size=(80, 80), boxes=8, agent_radius=0.18):
    rng = np.random.default_rng(seed)
    h, w = size
    occ = np.zeros((h, w), bool)
    occ[:2, :] = occ[-2:, :] = occ[:, :2] = occ[:, -2:] = True
    # boxes on a 16-cell grid, at most 6 cells wide: free gaps are 0 or >= 10 cells (0.5 m),
    # never just wider than the agent (the coarse planner treats those as closed)
    slots = [(r, c) for r in range(8, h - 12, 16) for c in range(8, w - 12, 16)]
    for i in rng.permutation(len(slots))[:boxes]:
        r, c = slots[i]
        occ[r:r + rng.integers(2, 7), c:c + rng.integers(2, 7)] = True
    return fl.make_floor(occ, np.zeros_like(occ), None, M=M, rng=rng, agent_radius=agent_radius)


@dataclasses.dataclass(frozen=True)
class _Cfg:
    L: int = 16
    M: int = 16
    frames_per_goal: int = 1


@pytree_dataclass
class _State:
    target: jax.Array


class GoalBandit:
    """A one-step task with the world's API: the explored channel shows a target cell, the
    reward is minus the goal's distance to it (in map widths). Random goals score about -0.52."""
    config = _Cfg()

    def _obs(self, target):
        L = self.config.L
        maps = jnp.zeros((8, L, L), jnp.uint8).at[1, target[1], target[0]].set(1)
        return Observation(maps=maps, orientation=jnp.int32(0), window=jnp.zeros(2, jnp.int32),
                           global_window=jnp.zeros(2, jnp.int32))

    def reset(self, key, params):
        t = jax.random.randint(key, (2,), 2, self.config.L - 2)
        return self._obs(t), _State(t)

    def transition(self, key, state, action, params):
        r = -jnp.linalg.norm(action - (state.target + 0.5)) / self.config.L
        info = {"coverage_ratio": -r, "success": jnp.bool_(False), "truncated": jnp.bool_(False)}
        return self._obs(state.target), state, r, jnp.bool_(True), info

    def auto_reset(self, key, obs, state, done, params):
        return self.reset(key, params)

    def step(self, key, state, action, params):
        k_step, k_reset = jax.random.split(key)
        obs, state, r, done, info = self.transition(k_step, state, action, params)
        return self.auto_reset(k_reset, obs, state, done, params) + (r, done, info)
