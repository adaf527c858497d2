"""Stair detection behind one interface, per camera frame, in image space:

  masks, scores = detector.detect(frame)      # bool [K, H, W], float [K] (K may be 0)

* ``GroundTruthStairs``: the simulator's label image (pixels whose geom label is a stair's).
* ``YoloSegDetector``: a YOLO11-seg (Ultralytics) model exported to ONNX, run by onnxruntime
  (optional: imported when the detector is made); the paper's detector (section V-C 1).
* ``GeometricStairs``: no model; stairs from the depth point cloud (a regular rise / run of treads,
  or a traversable slope rising from the floor). ``precision_recall`` scores it against the truth.

The masks feed the semantic map (stair cells l_t of lite_jax/topology.py). Numpy, on the host.
"""
import ast
import dataclasses
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

_EIGHT = np.ones((3, 3), bool)


@dataclasses.dataclass
class Frame:
    """One camera frame: whichever fields a detector needs."""
    rgb: np.ndarray | None = None     # uint8 [H, W, 3] RGB (YoloSegDetector)
    labels: np.ndarray | None = None  # int [H, W] the simulator's semantic label per pixel (GroundTruthStairs)
    points: np.ndarray | None = None  # float [H, W, 3] world frame, z up, metres; NaN: no return (GeometricStairs)
    floor_z: float = 0.0              # height of the floor the robot stands on (m)


def _need(frame, field, who):
    v = getattr(frame, field)
    if v is None:
        raise ValueError(f"{who}.detect needs frame.{field}")
    return np.asarray(v)


def instances(mask, min_pixels):
    """8-connected components of ``mask`` with at least ``min_pixels`` pixels, largest first:
    bool [K, H, W]."""
    lab, n = ndimage.label(mask, structure=_EIGHT)
    sizes = np.bincount(lab.ravel(), minlength=n + 1)[1:]
    keep = [i + 1 for i in np.argsort(-sizes, kind="stable") if sizes[i] >= min_pixels]
    return np.stack([lab == i for i in keep]) if keep else np.zeros((0,) + mask.shape, bool)


def precision_recall(pred, true):
    """Precision and recall of a predicted mask against the true one (1.0 where the denominator is
    empty: nothing predicted is nothing wrongly predicted, nothing to find is nothing missed)."""
    pred, true = np.asarray(pred, bool), np.asarray(true, bool)
    tp = np.sum(pred & true)
    return (tp / pred.sum() if pred.any() else 1.0), (tp / true.sum() if true.any() else 1.0)


# --- (1) ground truth ---------------------------------------------------------------------------
class GroundTruthStairs:
    """Stairs from the label image: pixels whose label is in ``stair_ids`` (the simulator's geom
    labels of stairs), one instance per 8-connected component, score 1."""

    def __init__(self, stair_ids, min_pixels=20):
        self.stair_ids = np.atleast_1d(np.asarray(stair_ids))
        self.min_pixels = min_pixels

    def detect(self, frame):
        labels = _need(frame, "labels", "GroundTruthStairs")
        masks = instances(np.isin(labels, self.stair_ids), self.min_pixels)
        return masks, np.ones(len(masks), np.float32)


# --- (2) YOLO11-seg in ONNX ---------------------------------------------------------------------
def letterbox(image, shape):
    """Resize keeping the aspect ratio and pad with grey 114 to ``shape`` (h, w), as Ultralytics'
    LetterBox does. Returns the image, the gain and the (left, top) padding."""
    h, w = image.shape[:2]
    r = min(shape[0] / h, shape[1] / w)
    nw, nh = int(round(w * r)), int(round(h * r))
    dw, dh = (shape[1] - nw) / 2, (shape[0] - nh) / 2
    if (nw, nh) != (w, h):
        image = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR)
    top, bottom = int(round(dh - 0.1)), int(round(dh + 0.1))
    left, right = int(round(dw - 0.1)), int(round(dw + 0.1))
    image = cv2.copyMakeBorder(image, top, bottom, left, right, cv2.BORDER_CONSTANT, value=(114, 114, 114))
    return image, r, (left, top)


def nms(boxes, scores, iou, classes=None):
    """Greedy non-maximum suppression of xyxy ``boxes``, class by class when ``classes`` is given.
    Returns the kept indices, best score first."""
    boxes = np.asarray(boxes, np.float64)
    if classes is not None:                      # boxes of different classes never overlap
        boxes = boxes + (np.asarray(classes)[:, None] * (boxes.max(initial=0) + 1))
    order = np.argsort(-np.asarray(scores), kind="stable")
    area = np.prod(np.clip(boxes[:, 2:] - boxes[:, :2], 0, None), axis=1)
    keep = []
    while order.size:
        i, rest = order[0], order[1:]
        keep.append(i)
        lt = np.maximum(boxes[i, :2], boxes[rest, :2])
        rb = np.minimum(boxes[i, 2:], boxes[rest, 2:])
        inter = np.prod(np.clip(rb - lt, 0, None), axis=1)
        order = rest[inter / (area[i] + area[rest] - inter + 1e-9) <= iou]
    return np.asarray(keep, np.int64)


def decode_yolo_seg(output0, output1, image_hw, input_hw, gain, pad, class_id, conf=0.25, iou=0.7):
    """Instances of one class from the two outputs of an Ultralytics YOLO11-seg model.

    ``output0`` [1, 4 + nc + nm, N]: per anchor the box (cx, cy, w, h in input pixels), nc class
    scores and nm mask coefficients; ``output1`` [1, nm, mh, mw]: the mask prototypes. Anchors
    scoring above ``conf`` go through class-wise NMS; a mask is sigmoid(coefficients @ prototypes)
    cropped to its box, upsampled to the input, un-letterboxed (``gain``, ``pad`` = (left, top)) to
    ``image_hw`` and thresholded at 0.5. Returns (boxes [K, 4] xyxy image pixels, scores [K],
    masks bool [K, H, W]).
    """
    protos = np.asarray(output1)[0]
    nm, mh, mw = protos.shape
    p = np.asarray(output0)[0].T                                          # [N, 4 + nc + nm]
    nc = p.shape[1] - 4 - nm
    if nc < 1 or not 0 <= class_id < nc:
        raise ValueError(f"YOLO-seg outputs {output0.shape}, {output1.shape} give {nc} classes; "
                         f"class {class_id} is not one of them")
    cls = np.argmax(p[:, 4:4 + nc], axis=1)
    score = p[np.arange(len(p)), 4 + cls]
    i = np.flatnonzero(score > conf)
    xy, wh = p[i, :2], p[i, 2:4]
    boxes = np.concatenate([xy - wh / 2, xy + wh / 2], 1)
    k = nms(boxes, score[i], iou, cls[i])
    k = k[cls[i][k] == class_id]
    boxes, score, coeff = boxes[k], score[i][k], p[i[k], 4 + nc:]
    H, W = image_hw
    ih, iw = input_hw
    left, top = pad
    nh, nw = int(round(H * gain)), int(round(W * gain))
    logits = (coeff @ protos.reshape(nm, -1)).reshape(-1, mh, mw)
    soft = 1 / (1 + np.exp(-np.clip(logits, -50, 50)))
    pb = boxes * np.array([mw / iw, mh / ih, mw / iw, mh / ih])           # boxes on the prototype grid
    cols, rows = np.arange(mw), np.arange(mh)
    img_boxes = np.clip((boxes - np.array([left, top, left, top])) / gain, 0, [W, H, W, H])
    masks = np.zeros((len(k), H, W), bool)
    for j in range(len(k)):
        inside = ((rows >= pb[j, 1]) & (rows < pb[j, 3]))[:, None] & ((cols >= pb[j, 0]) & (cols < pb[j, 2]))[None]
        m = cv2.resize((soft[j] * inside).astype(np.float32), (iw, ih), interpolation=cv2.INTER_LINEAR)
        m = cv2.resize(m[top:top + nh, left:left + nw], (W, H), interpolation=cv2.INTER_LINEAR)
        x1, y1, x2, y2 = img_boxes[j]
        in_box = ((np.arange(H) + 0.5 >= y1) & (np.arange(H) + 0.5 < y2))[:, None] \
            & ((np.arange(W) + 0.5 >= x1) & (np.arange(W) + 0.5 < x2))[None]
        masks[j] = (m > 0.5) & in_box
    return img_boxes.astype(np.float32), score.astype(np.float32), masks


class YoloSegDetector:
    """The paper's stair segmenter: a YOLO11-seg (Ultralytics) model exported to ONNX.

    The class is ``class_id`` or the index of ``class_name`` in the model's ``names`` metadata (as
    Ultralytics writes it), or 0 for a one-class model. The input size is the model's (640 x 640
    for a static export; 640 where it is dynamic). Frames need ``rgb``.
    """

    def __init__(self, onnx_path, class_name="stairs", class_id=None, conf=0.25, iou=0.7,
                 providers=("CPUExecutionProvider",)):
        try:
            import onnxruntime as ort
        except ImportError as e:
            raise ImportError("YoloSegDetector needs onnxruntime: pip install onnxruntime==1.32.0 "
                              "(or the project's export extra)") from e
        path = Path(onnx_path)
        if not path.is_file():
            raise FileNotFoundError(f"YOLO11-seg ONNX model {path} does not exist")
        self.session = ort.InferenceSession(str(path), providers=list(providers))
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        dims = [d if isinstance(d, int) else 640 for d in inp.shape[2:4]]
        self.input_hw = (dims[0], dims[1])
        names = self.session.get_modelmeta().custom_metadata_map.get("names")
        names = ast.literal_eval(names) if names else {}
        if class_id is None:
            ids = [i for i, n in names.items() if n == class_name]
            if ids:
                class_id = int(ids[0])
            elif len(names) <= 1:
                class_id = 0
            else:
                raise ValueError(f"{path}: no class named {class_name!r} in the model's names {names}; "
                                 "pass class_id")
        self.class_id, self.conf, self.iou = class_id, conf, iou

    def detect(self, frame):
        rgb = _need(frame, "rgb", "YoloSegDetector")
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"YoloSegDetector.detect: frame.rgb must be [H, W, 3], got {rgb.shape}")
        image, gain, pad = letterbox(rgb, self.input_hw)
        x = np.ascontiguousarray(image.transpose(2, 0, 1)[None], np.float32) / 255.0
        outs = self.session.run(None, {self.input_name: x})
        out0 = next(o for o in outs if o.ndim == 3)
        out1 = next(o for o in outs if o.ndim == 4)
        _, scores, masks = decode_yolo_seg(out0, out1, rgb.shape[:2], self.input_hw, gain, pad,
                                           self.class_id, self.conf, self.iou)
        return masks, scores


# --- (3) geometry of the depth point cloud -------------------------------------------------------
class GeometricStairs:
    """Stairs from the point cloud, without a model.

    Points (world frame, z up) within ``max_height`` of the floor go to a top-down grid of ``cell``
    metres; a cell is a surface where its points span less than ``surface_tol`` (walls span more),
    and flat where its surface neighbours lie within ``flat_tol`` of it.
    Cue 1, the regular rise / run: level flat regions between floor levels (|h| >= ``floor_clear``)
    as deep as a tread (``tread``, m, the flat core: cells beside a riser are not flat) and at least
    ``min_width`` long are treads; treads side by side whose heights differ by a rise (``rise``, m)
    chain into a stair of at least ``min_steps`` treads, with the riser cells between them.
    Cue 2, a traversable slope: surface cells outside large level regions whose height gradient over
    ``slope_reach`` cells (about two treads: a staircase's mean slope) lies within ``slope_deg``,
    in a connected region that starts at the floor and climbs at least ``min_climb`` m.
    A point is a stair point where its cell is a stair cell of either cue. Instances: 8-connected
    groups of stair cells; score 1 where cue 1 found steps, else 0.5.
    """

    def __init__(self, cell=0.05, rise=(0.10, 0.25), tread=(0.08, 0.45), min_width=0.4,
                 min_steps=3, flat_tol=0.04, surface_tol=0.3, floor_clear=0.08, max_height=2.0,
                 slope_deg=(10.0, 40.0), slope_reach=11, min_climb=0.5, min_pixels=20):
        self.cell, self.rise, self.tread, self.min_width = cell, rise, tread, min_width
        self.min_steps, self.flat_tol, self.surface_tol = min_steps, flat_tol, surface_tol
        self.floor_clear, self.max_height, self.min_climb = floor_clear, max_height, min_climb
        self.slope = np.tan(np.radians(slope_deg))
        self.slope_reach = slope_reach
        self.min_pixels = min_pixels

    def stair_points(self, points, floor_z=0.0):
        """Per point of ``points`` [..., 3]: the stair instance (int, -1: none); and per instance
        whether cue 1 (steps) found it."""
        pts = np.asarray(points, np.float64)
        shape = pts.shape[:-1]
        pts = pts.reshape(-1, 3)
        ok = np.all(np.isfinite(pts), axis=1)
        ok[ok] = np.abs(pts[ok, 2] - floor_z) < self.max_height
        inst = np.full(len(pts), -1)
        if ok.sum() < 2:
            return inst.reshape(shape), []
        p = pts[ok]
        ix = np.floor((p[:, 0] - p[:, 0].min()) / self.cell).astype(np.int64)
        iy = np.floor((p[:, 1] - p[:, 1].min()) / self.cell).astype(np.int64)
        cells, cue1 = self.stair_cells(iy, ix, p[:, 2] - floor_z, (iy.max() + 1, ix.max() + 1))
        lab, n = ndimage.label(cells, structure=_EIGHT)
        inst[ok] = lab[iy, ix] - 1
        return inst.reshape(shape), [bool(np.any(cue1[lab == i + 1])) for i in range(n)]

    def stair_cells(self, iy, ix, h, grid):
        """The top-down stair cells (bool [grid]) of points at cells (iy, ix) with heights h above
        the floor, and those of cue 1."""
        flat_i = iy * grid[1] + ix
        n = grid[0] * grid[1]
        top = np.full(n, -np.inf)
        low = np.full(n, np.inf)
        np.maximum.at(top, flat_i, h)
        np.minimum.at(low, flat_i, h)
        surface = (np.isfinite(top) & (top - low < self.surface_tol)).reshape(grid)
        z = np.where(surface, top.reshape(grid), np.nan)
        flat = self._flat(z, surface)
        lab, _ = ndimage.label(flat, structure=_EIGHT)
        treads, heights, big_flat = [], {}, np.zeros(grid, bool)
        for i, sl in enumerate(ndimage.find_objects(lab), start=1):
            region = lab[sl] == i
            lo, hz, hi = np.percentile(z[sl][region], [5, 50, 95])
            if hi - lo > 2 * self.flat_tol:            # locally flat but not level: a gentle slope
                continue
            depth, length = self._extents(region)
            if abs(hz) >= self.floor_clear and self.tread[0] <= depth <= self.tread[1] \
                    and length >= self.min_width:
                treads.append(i)
                heights[i] = float(hz)
            elif depth > self.tread[1]:
                big_flat[sl] |= region
        cue1 = self._steps(lab, treads, heights, z, surface, flat)
        cue2 = self._slopes(z, surface, big_flat)
        return cue1 | cue2, cue1

    def _flat(self, z, surface):
        """Surface cells with >= 4 surface neighbours, all within flat_tol of their height."""
        zp = np.pad(z, 1, constant_values=np.nan)
        h, w = z.shape
        bad = np.zeros(z.shape, bool)
        count = np.zeros(z.shape, int)
        for dr in (0, 1, 2):
            for dc in (0, 1, 2):
                if dr == dc == 1:
                    continue
                nb = zp[dr:dr + h, dc:dc + w]
                has = np.isfinite(nb)
                count += has
                bad |= has & (np.abs(np.nan_to_num(nb) - np.nan_to_num(z)) >= self.flat_tol)
        return surface & ~bad & (count >= 4)

    def _extents(self, region):
        """(depth, length) in metres: the region's extents across and along its principal axis."""
        r, c = np.nonzero(region)
        d = np.stack([r, c], 1) - [r.mean(), c.mean()]
        if len(r) < 3:
            return self.cell * 1.0, self.cell * 1.0
        _, v = np.linalg.eigh(d.T @ d)
        return tuple(self.cell * (np.ptp(d @ v[:, j]) + 1) for j in (0, 1))

    def _steps(self, lab, treads, heights, z, surface, flat):
        """Cue 1: chains of treads a rise apart, and the riser cells between their treads."""
        parent = {i: i for i in treads}

        def root(i):
            while parent[i] != i:
                i = parent[i]
            return i
        grow = np.ones((7, 7), bool)                  # treads are this close across a riser
        lo, hi = self.rise[0] - self.flat_tol, self.rise[1] + self.flat_tol
        tread_set = set(treads)
        for i in treads:
            near = np.unique(lab[ndimage.binary_dilation(lab == i, grow)])
            for j in near:
                if j in tread_set and j != i and lo <= abs(heights[i] - heights[j]) <= hi:
                    parent[root(i)] = root(j)
        groups = {}
        for i in treads:
            groups.setdefault(root(i), []).append(i)
        cells = np.zeros(lab.shape, bool)
        for members in groups.values():
            if len(members) < self.min_steps:
                continue
            hs = [heights[i] for i in members]
            steps = np.isin(lab, members)
            edge = ndimage.binary_dilation(steps, grow) & surface & ~flat \
                & (np.abs(np.nan_to_num(z)) >= self.floor_clear) \
                & (np.nan_to_num(z) >= min(hs) - self.rise[1]) & (np.nan_to_num(z) <= max(hs) + self.rise[1])
            cells |= steps | edge
        return cells

    def _slopes(self, z, surface, big_flat):
        """Cue 2: slopes within slope_deg that start at the floor and climb min_climb. The gradient
        along rows and along columns is the smaller of the forward and backward differences over
        slope_reach cells (so a step beside a slope's edge does not count)."""
        k = self.slope_reach
        zz = np.pad(np.where(surface, z, np.nan), k, constant_values=np.nan)
        h, w = z.shape
        mid = zz[k:k + h, k:k + w]
        grad = []
        for fwd, bwd in ((zz[2 * k:, k:k + w], zz[:h, k:k + w]), (zz[k:k + h, 2 * k:], zz[k:k + h, :w])):
            grad.append(np.fmin(np.abs(fwd - mid), np.abs(mid - bwd)) / (k * self.cell))
        with np.errstate(invalid="ignore"):
            g = np.hypot(*grad)
            cand = surface & ~big_flat & (g > self.slope[0]) & (g < self.slope[1]) \
                & (np.abs(np.nan_to_num(z)) >= self.floor_clear)
        out = np.zeros(z.shape, bool)
        lab, _ = ndimage.label(cand, structure=_EIGHT)
        for i, sl in enumerate(ndimage.find_objects(lab), start=1):
            region = lab[sl] == i
            hr = z[sl][region]
            if np.ptp(hr) >= self.min_climb and np.min(np.abs(hr)) <= self.rise[1] + self.flat_tol:
                out[sl] |= region
        return out

    def detect(self, frame):
        points = _need(frame, "points", "GeometricStairs")
        if points.ndim != 3 or points.shape[2] != 3:
            raise ValueError(f"GeometricStairs.detect: frame.points must be [H, W, 3], got {points.shape}")
        inst, cue1 = self.stair_points(points, frame.floor_z)
        keep = [i for i in range(len(cue1)) if np.sum(inst == i) >= self.min_pixels]
        masks = np.stack([inst == i for i in keep]) if keep else np.zeros((0,) + points.shape[:2], bool)
        return masks, np.asarray([1.0 if cue1[i] else 0.5 for i in keep], np.float32)
