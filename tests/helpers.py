"""Small floors for tests: random boxes in a walled rectangle (not the procedural generator)."""
import numpy as np

from envs import floor as fl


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
