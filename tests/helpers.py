"""Small floors for tests: random boxes in a walled rectangle (not the procedural generator)."""
import numpy as np

from envs import floor as fl


def box_floor(seed, M=96, size=(80, 80), boxes=8, agent_radius=0.18):
    rng = np.random.default_rng(seed)
    h, w = size
    occ = np.zeros((h, w), bool)
    occ[:2, :] = occ[-2:, :] = occ[:, :2] = occ[:, -2:] = True
    for _ in range(boxes):
        r, c = rng.integers(4, h - 12), rng.integers(4, w - 12)
        occ[r:r + rng.integers(2, 12), c:c + rng.integers(2, 12)] = True
    return fl.make_floor(occ, np.zeros_like(occ), None, M=M, rng=rng, agent_radius=agent_radius)
