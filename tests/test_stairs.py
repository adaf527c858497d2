"""Stair detectors (lite_jax/stairs.py): ground truth from labels, the YOLO11-seg ONNX decoder on a
tiny model with known outputs, and the geometric detector on synthetic point clouds."""
import sys

import numpy as np
import pytest

from lite_jax import stairs
from lite_jax.stairs import Frame, GeometricStairs, precision_recall


def test_ground_truth_instances():
    labels = np.zeros((40, 60), np.int32)
    labels[5:15, 5:25] = 7          # a stair (geom label 7)
    labels[20:35, 40:55] = 8        # another stair's label
    labels[20:35, 5:20] = 3         # a wall
    labels[38, 0] = 7               # a speck
    masks, scores = stairs.GroundTruthStairs([7, 8]).detect(Frame(labels=labels))
    assert masks.shape == (2, 40, 60) and np.all(scores == 1)
    assert masks[0].sum() == 15 * 15 and masks[0][20:35, 40:55].all()      # largest first
    assert masks[1].sum() == 10 * 20 and masks[1][5:15, 5:25].all()
    with pytest.raises(ValueError, match="needs frame.labels"):
        stairs.GroundTruthStairs(7).detect(Frame())


def test_precision_recall():
    pred = np.array([1, 1, 0, 0, 1], bool)
    true = np.array([1, 0, 1, 0, 1], bool)
    assert precision_recall(pred, true) == pytest.approx((2 / 3, 2 / 3))
    assert precision_recall(np.zeros(3, bool), np.zeros(3, bool)) == (1.0, 1.0)


# --- YOLO11-seg -------------------------------------------------------------------------------------
def test_nms_class_wise():
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [20, 20, 30, 30], [0, 0, 10, 10]], float)
    scores = np.array([0.9, 0.8, 0.7, 0.95])
    assert list(stairs.nms(boxes, scores, 0.5)) == [3, 2]
    assert list(stairs.nms(boxes, scores, 0.5, classes=np.array([0, 0, 0, 1]))) == [3, 0, 2]


IN, PROTO, NM = 64, 16, 32          # input 64 x 64, prototypes 16 x 16 (stride 4), 32 coefficients


def yolo_outputs():
    """output0 [1, 4 + 2 + 32, N] and output1 [1, 32, 16, 16] with known instances (input pixels):
    A stairs box (16, 16)-(32, 40), score 0.9, prototype 0 (on at input rows 8..48, cols 8..24);
    A' a shifted copy of A scoring 0.8 (NMS removes it); B stairs box (40, 32)-(56, 48), 0.6,
    prototype 1 (on everywhere); C a stairs box scoring 0.1 (below conf); D a 'person' box over A
    scoring 0.95 (another class: kept by class-wise NMS, not returned)."""
    protos = np.full((NM, PROTO, PROTO), -20.0, np.float32)
    protos[0, 2:12, 2:6] = 20.0
    protos[1] = 20.0
    rows = []
    for (cx, cy, w, h), cls_scores, proto in [
            ((24, 28, 16, 24), (0.9, 0.0), 0), ((25, 28, 16, 24), (0.8, 0.0), 0),
            ((48, 40, 16, 16), (0.6, 0.0), 1), ((8, 8, 8, 8), (0.1, 0.0), 1),
            ((24, 28, 16, 24), (0.0, 0.95), 1)]:
        coeff = np.zeros(NM)
        coeff[proto] = 1.0
        rows.append(np.r_[cx, cy, w, h, cls_scores, coeff])
    rows += [np.zeros(4 + 2 + NM)] * 3                      # empty anchors
    return np.asarray(rows, np.float32).T[None], protos[None]


def expected_instances():
    """In the letterboxed input (a 48 x 64 image padded 8 rows top and bottom): A's mask is its
    prototype's region inside its box, B's its whole box; bilinear upsampling (x4) rounds off each
    rectangle's corner pixel (0.625^2 < 0.5), as in Ultralytics."""
    def rect(r0, r1, c0, c1):
        m = np.zeros((48, 64), bool)
        m[r0:r1, c0:c1] = True
        for r in (r0, r1 - 1):
            m[r, [c0, c1 - 1]] = False
        return m
    return [(16, 8, 32, 32), (40, 24, 56, 40)], [0.9, 0.6], [rect(8, 32, 16, 24), rect(24, 40, 40, 56)]


def test_decode_yolo_seg_known_outputs():
    out0, out1 = yolo_outputs()
    boxes, scores, masks = stairs.decode_yolo_seg(out0, out1, (48, 64), (IN, IN), 1.0, (0, 8), 0)
    eb, es, em = expected_instances()
    np.testing.assert_allclose(boxes, eb)
    np.testing.assert_allclose(scores, es)
    assert masks.shape == (2, 48, 64)
    for m, e in zip(masks, em):
        np.testing.assert_array_equal(m, e)
    # a frame twice as large (gain 0.5): boxes and masks scale by 2
    boxes, _, masks = stairs.decode_yolo_seg(out0, out1, (96, 128), (IN, IN), 0.5, (0, 8), 0)
    np.testing.assert_allclose(boxes, 2 * np.asarray(eb))
    for m, e in zip(masks, em):
        e2 = np.kron(e, np.ones((2, 2), bool))
        assert (m & e2).sum() / (m | e2).sum() > 0.97
    with pytest.raises(ValueError, match="class 5 is not one of them"):
        stairs.decode_yolo_seg(out0, out1, (48, 64), (IN, IN), 1.0, (0, 8), 5)


def test_letterbox():
    img = np.zeros((96, 128, 3), np.uint8)
    out, gain, pad = stairs.letterbox(img, (64, 64))
    assert out.shape == (64, 64, 3) and gain == 0.5 and pad == (0, 8)
    assert (out[:8] == 114).all() and (out[8:56] == 0).all() and (out[56:] == 114).all()


@pytest.fixture
def tiny_yolo(tmp_path):
    onnx = pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from onnx import TensorProto, helper, numpy_helper
    out0, out1 = yolo_outputs()
    # the outputs are constants plus 0 * the image's mean, so that the graph uses its input
    nodes = [
        helper.make_node("ReduceMean", ["images"], ["m"], keepdims=0),
        helper.make_node("Constant", [], ["zero"], value=numpy_helper.from_array(np.float32(0.0), "zero")),
        helper.make_node("Mul", ["m", "zero"], ["z"]),
        helper.make_node("Constant", [], ["c0"], value=numpy_helper.from_array(out0, "c0")),
        helper.make_node("Constant", [], ["c1"], value=numpy_helper.from_array(out1, "c1")),
        helper.make_node("Add", ["c0", "z"], ["output0"]),
        helper.make_node("Add", ["c1", "z"], ["output1"]),
    ]
    graph = helper.make_graph(
        nodes, "tiny-yolo11-seg",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, IN, IN])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(out0.shape)),
         helper.make_tensor_value_info("output1", TensorProto.FLOAT, list(out1.shape))])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    helper.set_model_props(model, {"names": "{0: 'stairs', 1: 'person'}"})
    onnx.checker.check_model(model)
    path = tmp_path / "tiny-seg.onnx"
    onnx.save(model, str(path))
    return path


def test_yolo_detector_end_to_end(tiny_yolo):
    det = stairs.YoloSegDetector(tiny_yolo)
    assert det.input_hw == (IN, IN) and det.class_id == 0
    masks, scores = det.detect(Frame(rgb=np.zeros((48, 64, 3), np.uint8)))
    _, es, em = expected_instances()
    np.testing.assert_allclose(scores, es)
    for m, e in zip(masks, em):
        np.testing.assert_array_equal(m, e)
    person = stairs.YoloSegDetector(tiny_yolo, class_name="person")
    masks, scores = person.detect(Frame(rgb=np.zeros((48, 64, 3), np.uint8)))
    assert person.class_id == 1 and scores.tolist() == pytest.approx([0.95])
    with pytest.raises(ValueError, match="no class named 'door'"):
        stairs.YoloSegDetector(tiny_yolo, class_name="door")
    with pytest.raises(ValueError, match="needs frame.rgb"):
        det.detect(Frame())


def test_yolo_detector_errors(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        stairs.YoloSegDetector(tmp_path / "none.onnx")
    monkeypatch.setitem(sys.modules, "onnxruntime", None)       # as if it were not installed
    with pytest.raises(ImportError, match="needs onnxruntime: pip install"):
        stairs.YoloSegDetector(tmp_path / "none.onnx")


# --- the geometric detector ----------------------------------------------------------------------
def plane(rng, origin, u, v, noise, spacing=0.02):
    """Points on the parallelogram origin + s u + t v (s, t in [0, 1]) every ``spacing`` metres."""
    origin, u, v = (np.asarray(a, float) for a in (origin, u, v))
    ns, nt = max(int(np.linalg.norm(u) / spacing), 1), max(int(np.linalg.norm(v) / spacing), 1)
    s, t = np.meshgrid((np.arange(ns) + 0.5) / ns, (np.arange(nt) + 0.5) / nt, indexing="ij")
    p = origin + s.reshape(-1, 1) * u + t.reshape(-1, 1) * v
    return p + rng.normal(0, noise, p.shape)


def staircase_room(seed, rise=0.17, run=0.28, steps=10, noise=0.005, with_stair=True):
    """A 6 x 6 m room (floor, 2.6 m walls) with a 1 m wide flight of ``steps`` risers along +y
    (a wall on one side, open on the other) up to a 1.5 m landing, and things that are not stairs:
    a table top at 0.75 m, a 0.2 m box, a two-step platform. Returns points [N, 3] and whether each
    is a stair point (treads and risers of the flight)."""
    rng = np.random.default_rng(seed)
    parts = []
    x0, x1, y0 = 2.0, 3.0, 2.0
    y_land, top = y0 + run * (steps - 1), rise * steps
    fl = plane(rng, (0, 0, 0), (6, 0, 0), (0, 6, 0), noise)
    x, y = fl[:, 0], fl[:, 1]
    solid = ((x > x0) & (x < x1) & (y > y0)) | ((x > 0.6) & (x < 1.1) & (y > 0.8) & (y < 1.3)) \
        | ((x > 4.0) & (x < 5.5) & (y > 3.5) & (y < 5.5))
    parts.append((fl[~solid], False))
    if with_stair:
        for i in range(1, steps + 1):
            y = y0 + run * (i - 1)
            parts.append((plane(rng, (x0, y, rise * (i - 1)), (x1 - x0, 0, 0), (0, 0, rise), noise), True))
            if i < steps:
                parts.append((plane(rng, (x0, y, rise * i), (x1 - x0, 0, 0), (0, run, 0), noise), True))
            parts.append((plane(rng, (x0, y, 0), (0, run, 0), (0, 0, rise * i), noise), False))  # open side
        parts.append((plane(rng, (x0, y_land, top), (x1 - x0, 0, 0), (0, 6 - y_land, 0), noise), False))
        parts.append((plane(rng, (x0, y_land, 0), (0, 6 - y_land, 0), (0, 0, top), noise), False))
    for o, u in [((0, 0, 0), (6, 0, 0)), ((0, 6, 0), (6, 0, 0)), ((0, 0, 0), (0, 6, 0)),
                 ((6, 0, 0), (0, 6, 0)), ((x1, y0, 0), (0, 6 - y0, 0))]:
        parts.append((plane(rng, o, u, (0, 0, 2.6), noise), False))
    parts.append((plane(rng, (4.0, 0.8, 0.75), (1.2, 0, 0), (0, 0.8, 0), noise), False))
    parts.append((plane(rng, (0.6, 0.8, 0.2), (0.5, 0, 0), (0, 0.5, 0), noise), False))
    for k, ya in enumerate((3.5, 4.5)):
        h = 0.18 * (k + 1)
        parts.append((plane(rng, (4.0, ya, h), (1.5, 0, 0), (0, 5.5 - ya, 0), noise), False))
        parts.append((plane(rng, (4.0, ya, h - 0.18), (1.5, 0, 0), (0, 0, 0.18), noise), False))
    return np.concatenate([p for p, _ in parts]), np.concatenate([np.full(len(p), s) for p, s in parts])


def scored(det, pts, truth, floor_z=0.0):
    inst, cue1 = det.stair_points(pts, floor_z)
    near = np.abs(pts[:, 2] - floor_z) < det.max_height     # what the detector looks at
    return precision_recall(inst[near] >= 0, truth[near]), cue1


# Thresholds. Recall: the two cell columns where the flight's side faces (the open side, the wall)
# share cells with the treads are not surfaces (10% of a 1 m flight at 5 cm cells, at most); with
# more noise some tread edges stop being flat. Precision: the riser-edge cells of the floor and
# the landing next to the flight (a cell row at each end) are counted as stair.
@pytest.mark.parametrize("case,kw,floor_z,min_p,min_r", [
    ("clean", {}, 0.0, 0.95, 0.9),
    ("1 cm noise", {"noise": 0.01}, 0.0, 0.9, 0.85),
    ("low steep steps", {"rise": 0.22, "run": 0.22, "steps": 8}, 0.0, 0.93, 0.9),
    ("shallow steps", {"rise": 0.12, "run": 0.32, "steps": 14}, 0.0, 0.92, 0.9),
    ("seen from the landing, going down", {}, 1.7, 0.9, 0.85),
])
def test_geometric_stairs_precision_recall(case, kw, floor_z, min_p, min_r):
    pts, truth = staircase_room(0, **kw)
    (p, r), cue1 = scored(GeometricStairs(), pts, truth, floor_z)
    assert p >= min_p and r >= min_r, (case, p, r)
    assert any(cue1)                                        # found by its steps


def test_geometric_stairs_ignore_tables_boxes_and_two_steps():
    pts, truth = staircase_room(0, with_stair=False)
    inst, _ = GeometricStairs().stair_points(pts)
    assert not truth.any() and (inst < 0).all()


def test_geometric_slope_cue_finds_a_ramp():
    rng = np.random.default_rng(0)
    a, L = np.radians(15), 3.0                                # 15 degrees, climbing 0.78 m
    ramp = plane(rng, (1, 1, 0), (0, L * np.cos(a), L * np.sin(a)), (1.2, 0, 0), 0.005)
    fl = plane(rng, (0, 0, 0), (5, 0, 0), (0, 5, 0), 0.005)
    fl = fl[~((fl[:, 0] > 1) & (fl[:, 0] < 2.2) & (fl[:, 1] > 1) & (fl[:, 1] < 1 + L * np.cos(a)))]
    pts = np.concatenate([fl, ramp])
    truth = np.r_[np.zeros(len(fl), bool), np.ones(len(ramp), bool)]
    (p, r), cue1 = scored(GeometricStairs(), pts, truth)
    # the first 0.3 m of the ramp is within floor_clear of the floor; its open sides mix with it
    assert p >= 0.95 and r >= 0.8 and cue1 == [False], (p, r)


def test_geometric_detect_in_image_space():
    pts, truth = staircase_room(1)
    H = 500
    W = -(-len(pts) // H)
    img = np.full((H * W, 3), np.nan)
    img[:len(pts)] = pts                                    # an organised cloud, NaN: no return
    masks, scores = GeometricStairs().detect(Frame(points=img.reshape(H, W, 3)))
    assert masks.shape[1:] == (H, W) and len(masks) == 1 and scores.tolist() == [1.0]
    t = np.zeros(H * W, bool)
    t[:len(pts)] = truth & (pts[:, 2] < 2.0)
    p, r = precision_recall(masks[0].ravel(), t)
    assert p >= 0.95 and r >= 0.9
    with pytest.raises(ValueError, match=r"must be \[H, W, 3\]"):
        GeometricStairs().detect(Frame(points=pts))
