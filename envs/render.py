"""A PNG picture of a world state, for humans: true map, explored, obstacles, frontiers, trail, goal."""
import os
import tempfile

import cv2
import numpy as np

from envs import floor as fl
from envs.frontier import frontier_edges
from envs.sensor import EXPLORED, OBSTACLE, VISITED

# BGR colours
_OUTSIDE, _WALL, _FREE = (40, 40, 40), (90, 90, 90), (200, 200, 200)
_SEEN, _OBST, _FRONT, _TRAIL, _AGENT, _GOAL = (235, 206, 135), (60, 20, 160), (0, 200, 255), \
    (0, 150, 0), (255, 60, 0), (0, 0, 255)


def render_state(cells, belief, pose, goal=None, scale=2):
    """An RGB-free BGR image (uint8 [H, W, 3]) of one floor's state; world y points up."""
    cells, belief = np.asarray(cells), np.asarray(belief)
    img = np.empty(cells.shape + (3,), np.uint8)
    img[:] = _FREE
    img[(cells & fl.OUTSIDE) > 0] = _OUTSIDE
    img[(cells & fl.OCCUPIED) > 0] = _WALL
    seen = ((belief & EXPLORED) > 0) & ((cells & fl.BLOCKED) == 0)
    img[seen] = (0.5 * img[seen] + 0.5 * np.array(_SEEN)).astype(np.uint8)
    img[(belief & OBSTACLE) > 0] = _OBST
    img[np.asarray(frontier_edges(belief))] = _FRONT
    img[(belief & VISITED) > 0] = _TRAIL
    img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    p = np.asarray(pose, np.float64)
    centre = (int(p[1] * scale), int(p[0] * scale))
    cv2.circle(img, centre, max(2, int(0.18 / 0.05 * scale)), _AGENT, -1)
    tip = (int(centre[0] + 8 * scale * np.cos(p[2])), int(centre[1] + 8 * scale * np.sin(p[2])))
    cv2.line(img, centre, tip, _AGENT, max(1, scale // 2))
    if goal is not None:
        g = np.asarray(goal, np.float64)
        cv2.drawMarker(img, (int(g[1] * scale), int(g[0] * scale)), _GOAL, cv2.MARKER_CROSS,
                       6 * scale, max(1, scale // 2))
    return img[::-1]  # rows grow with world y: flip so that y points up in the picture


def write_png(path, img):
    """Write atomically (a temporary file renamed into place)."""
    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(suffix=".png", dir=d)
    os.close(fd)
    try:
        if not cv2.imwrite(tmp, img):
            raise OSError(f"{path}: could not encode the PNG")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def render_world_state(world, state, params, b=None):
    """Render env ``b`` of a (possibly batched) EnvState."""
    pick = (lambda x: np.asarray(x)[b]) if b is not None else np.asarray
    fid = int(pick(state.floor_id))
    return render_state(np.asarray(params.floors.cells)[fid], pick(state.belief), pick(state.pose),
                        pick(state.goal))
