"""envs/maps.py: broken files, value interpretation, resampling, DungeonMaps data."""
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from envs.floor import (BLOCKED, EXPLORABLE, NAVIGABLE, OCCUPIED, OUTSIDE, FloorError,
                        explorable_area_m2)
from envs.maps import (FREE, OCC, UNKNOWN, load_dungeon_png, load_map, load_map_folder,
                       load_ros_map, read_raster, resample, resampled_shape, source_to_cell)

DUNGEON = Path(__file__).resolve().parents[2] / "shared/data/dungeon/train"


# ----------------------------------------------------------------------------- file writers

def write_pgm(path, img, maxval=255, plain=False):
    """img: integer array in image orientation (row 0 = top)."""
    img = np.asarray(img)
    h, w = img.shape
    head = f"{'P2' if plain else 'P5'}\n# written by test_maps\n{w} {h}\n{maxval}\n".encode()
    if plain:
        body = "\n".join(" ".join(str(int(v)) for v in row) for row in img).encode() + b"\n"
    else:
        body = img.astype(np.uint8 if maxval < 256 else ">u2").tobytes()
    Path(path).write_bytes(head + body)
    return path


def write_raster(path, img):
    assert cv2.imwrite(str(path), img)
    return path


def write_yaml(path, image="map.pgm", **fields):
    doc = dict(image=image, resolution=0.05, origin="[0.0, 0.0, 0.0]", negate=0,
               occupied_thresh=0.65, free_thresh=0.196)
    doc.update(fields)
    Path(path).write_text("".join(f"{k}: {v}\n" for k, v in doc.items() if v is not None))
    return path


def room(h=40, w=40, free=254, wall=0):
    """A free room with a 1-pixel wall border (image orientation)."""
    img = np.full((h, w), free, np.uint8)
    img[0, :] = img[-1, :] = img[:, 0] = img[:, -1] = wall
    return img


def ros_map(tmp_path, img=None, name="map", **fields):
    write_pgm(tmp_path / f"{name}.pgm", room() if img is None else img)
    return write_yaml(tmp_path / f"{name}.yaml", **{"image": f"{name}.pgm", **fields})


def png_bytes(img):
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def dungeon_image(h=120, w=160, marker=(60, 80)):
    """A DungeonMaps-style BGRA image: grey 127 outside, 195 room, a 16x16 yellow marker."""
    img = np.full((h, w, 4), 255, np.uint8)
    img[..., :3] = 127
    img[10:h - 10, 10:w - 10, :3] = (195, 195, 194)
    if marker is not None:
        r, c = marker
        img[r:r + 16, c:c + 16, :3] = (0, 216, 255)      # BGR of RGB (255, 216, 0)
    return img


# ----------------------------------------------------------------------------- broken files

def _missing_image(t):
    return write_yaml(t / "m.yaml", image="nothere.pgm"), ["m.yaml", "nothere.pgm", "not found"]


def _pgm_case(data, words):
    def build(t):
        (t / "map.pgm").write_bytes(data)
        return write_yaml(t / "m.yaml"), ["m.yaml", "map.pgm"] + words
    return build


def _yaml_case(words, **fields):
    def build(t):
        return ros_map(t, name="m", **fields), ["m.yaml"] + words
    return build


def _missing_key(key):
    def build(t):
        return ros_map(t, name="m", **{key: None}), ["m.yaml", f"'{key}'", "missing"]
    return build


def _all_occupied(t):
    return ros_map(t, np.zeros((20, 20), np.uint8), name="m"), ["m.yaml", "no free cell"]


def _too_large(t):
    y = ros_map(t, room(100, 90), name="m")
    return y, ["m.yaml", "M=64", "M >= 104"]


def _png_case(mangle, words):
    def build(t):
        (t / "map.png").write_bytes(mangle(png_bytes(room())))
        return write_yaml(t / "m.yaml", image="map.png"), ["m.yaml", "map.png"] + words
    return build


def _flip(b):
    b = bytearray(b)
    b[len(b) // 2] ^= 0xFF
    return bytes(b)


def _dungeon_no_marker(t):
    return write_raster(t / "d.png", dungeon_image(marker=None)), ["d.png", "marker"]


def _dungeon_bad_colour(t):
    img = dungeon_image()
    img[50:53, 30:33, :3] = (255, 0, 0)
    return write_raster(t / "d.png", img), ["d.png", "9 of", "match no"]


def _dungeon_truncated(t):
    (t / "d.png").write_bytes(png_bytes(dungeon_image())[:-200])
    return t / "d.png", ["d.png", "corrupt or truncated"]


def _extension(t):
    (t / "m.txt").write_text("nothing")
    return t / "m.txt", ["m.txt", "extension", ".yaml"]


HEAD = b"P5\n40 40\n255\n"
BROKEN = {
    "missing image": _missing_image,
    "truncated PGM": _pgm_case(HEAD + bytes(100), ["truncated", "100 of 1600"]),
    "truncated PGM header": _pgm_case(b"P5\n40 ", ["truncated", "height"]),
    "no PGM data": _pgm_case(b"P5\n40 40 255", ["truncated", "no pixel data"]),
    "truncated P2": _pgm_case(b"P2\n40 40\n255\n" + b"1 2 3\n", ["truncated", "3 of 1600"]),
    "wrong magic": _pgm_case(b"P6\n40 40\n255\n" + bytes(4800), ["magic", "P5"]),
    "no magic": _pgm_case(b"", ["magic", "P5"]),
    "bad header": _pgm_case(b"P5\n40 x40\n255\n" + bytes(1600), ["header", "height", "x40"]),
    "zero maxval": _pgm_case(b"P5\n40 40\n0\n" + bytes(1600), ["maxval 0", "1..65535"]),
    "zero width": _pgm_case(b"P5\n0 40\n255\n", ["header", "0 x 40"]),
    "big maxval": _pgm_case(b"P5\n40 40\n70000\n" + bytes(3200), ["maxval", "1..65535"]),
    "value over maxval": _pgm_case(b"P5\n40 40\n100\n" + bytes([200]) * 1600, ["exceeds maxval"]),
    "unknown mode": _yaml_case(["'mode'", "ternary", "trinary, scale, raw"], mode="ternary"),
    "NaN resolution": _yaml_case(["'resolution'", "nan", "finite"], resolution=".nan"),
    "string resolution": _yaml_case(["'resolution'", "finite number"], resolution="fine"),
    "zero resolution": _yaml_case(["'resolution'", "> 0"], resolution=0),
    "negative resolution": _yaml_case(["'resolution'", "> 0"], resolution=-0.05),
    "thresholds out of order": _yaml_case(["0 <= free_thresh < occupied_thresh <= 1"],
                                          free_thresh=0.7, occupied_thresh=0.6),
    "occupied_thresh above 1": _yaml_case(["occupied_thresh=1.5", "<= 1"], occupied_thresh=1.5),
    "free_thresh below 0": _yaml_case(["free_thresh=-0.1", "0 <="], free_thresh=-0.1),
    "bad origin": _yaml_case(["'origin'", "3 finite numbers"], origin="[0.0, 0.0]"),
    "NaN origin": _yaml_case(["'origin'", "3 finite numbers"], origin="[0.0, .nan, 0.0]"),
    "bad negate": _yaml_case(["'negate'", "0 or 1"], negate=2),
    "invalid YAML": _yaml_case(["invalid YAML"], origin="[0.0, 0.0"),
    **{f"missing key {k}": _missing_key(k) for k in
       ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh")},
    "all occupied": _all_occupied,
    "larger than M": _too_large,
    "truncated PNG": _png_case(lambda b: b[:len(b) // 2], ["corrupt or truncated"]),
    "PNG without IEND": _png_case(lambda b: b[:-12], ["corrupt or truncated"]),
    "PNG bit flip": _png_case(_flip, ["corrupt or truncated"]),
    "PNG header only": _png_case(lambda b: b[:20], ["corrupt or truncated"]),
    "not a PNG": _png_case(lambda b: b"GIF89a" + b[6:], ["not a PNG", "signature"]),
    "unsupported image": _yaml_case(["map.svg", "unsupported image format", ".pgm", ".bmp"],
                                    image="map.svg"),
    "truncated JPEG": _yaml_case(["map.jpg", "corrupt or truncated JPG"], image="map.jpg"),
    "dungeon without marker": _dungeon_no_marker,
    "dungeon unknown colour": _dungeon_bad_colour,
    "dungeon truncated": _dungeon_truncated,
    "unsupported extension": _extension,
}


@pytest.mark.parametrize("case", BROKEN)
def test_broken_file_raises_precise_error(tmp_path, case):
    if case == "unsupported image":
        (tmp_path / "map.svg").write_bytes(b"<svg/>")
    if case == "truncated JPEG":
        (tmp_path / "map.jpg").write_bytes(b"\xff\xd8\xff")
    path, words = BROKEN[case](tmp_path)
    with pytest.raises(FloorError) as err:
        load_map(path, M=64)
    for word in words:
        assert word in str(err.value), (word, str(err.value))


def test_folder_errors(tmp_path):
    with pytest.raises(FloorError, match="no map files") as err:
        load_map_folder(tmp_path)
    assert str(tmp_path) in str(err.value)
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(FloorError, match="no map files"):
        load_map_folder(tmp_path)
    with pytest.raises(FloorError, match="not found"):
        load_map_folder(tmp_path / "absent")


def test_start_outside_image(tmp_path):
    with pytest.raises(FloorError, match="outside the 40 x 40 image"):
        load_ros_map(ros_map(tmp_path), M=64, start=(40, 3))


@pytest.mark.parametrize("cut", [0, 8, 33, 100, -12, -1])
def test_cv2_never_returns_partial_png(tmp_path, cut):
    """cv2.imread (libpng) returns None for truncated data, read_raster turns that into FloorError."""
    data = png_bytes(room(64, 64))
    data = data[:cut] if cut else b""
    (tmp_path / "x.png").write_bytes(data)
    assert cv2.imread(str(tmp_path / "x.png"), cv2.IMREAD_UNCHANGED) is None
    with pytest.raises(FloorError, match="x.png"):
        read_raster(tmp_path / "x.png")


# ----------------------------------------------------------------------------- value interpretation

H, W = 20, 24
ORIGIN = (1.5, -2.0, 0.3)
# image (row from top, col) -> expected flag, for the trinary test image below
PIXELS = {(1, 3): OCCUPIED,      # black, near the top row
          (2, 20): OUTSIDE,      # grey 128: p = 0.498, between the thresholds
          (17, 4): OUTSIDE,      # grey 128 near the bottom
          (18, 21): OCCUPIED,    # dark grey 40: p = 0.84
          (10, 12): EXPLORABLE}  # white room


def trinary_image():
    img = np.full((H, W), 254, np.uint8)
    img[0, :] = img[-1, :] = img[:, 0] = img[:, -1] = 0
    img[1, 3], img[2, 20], img[17, 4], img[18, 21] = 0, 128, 128, 40
    return img


def raw_image():
    img = np.zeros((H, W), np.uint8)                # 0 = free
    img[0, :] = img[-1, :] = img[:, 0] = img[:, -1] = 100
    img[1, 3], img[2, 20], img[17, 4], img[18, 21] = 100, 255, 50, 90   # occ, unk, unk, occ
    img[10, 12] = 10                                 # p = 0.1 < free_thresh
    return img


def flag_at_pixel(floor, row, col, res=0.05, origin=ORIGIN):
    """The Floor flags of the cell holding the centre of image pixel (row from top, col)."""
    def rot(yaw):
        return np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    # world point of the pixel's centre (ROS: the origin is the lower-left pixel's corner, rotated by yaw)
    p = np.asarray(origin[:2]) + rot(origin[2]) @ np.array([(col + 0.5) * res, (H - 1 - row + 0.5) * res])
    o = np.asarray(floor.origin, np.float64)
    local = rot(o[2]).T @ (p - o[:2])
    c, r = int(local[0] // res), int(local[1] // res)
    assert np.allclose(o[:2] + rot(o[2]) @ ((np.array([c, r]) + 0.5) * res), p, atol=1e-4)
    return int(np.asarray(floor.cells)[r, c])


def check_pixels(floor):
    assert np.isclose(float(floor.origin[2]), ORIGIN[2])
    for (r, c), flag in PIXELS.items():
        got = flag_at_pixel(floor, r, c)
        assert got & flag, ((r, c), got, flag)
        if flag != EXPLORABLE:
            assert not got & EXPLORABLE


def write_image(tmp_path, img, fmt):
    if fmt == "P5":
        return write_pgm(tmp_path / "map.pgm", img).name
    if fmt == "P2":
        return write_pgm(tmp_path / "map.pgm", img, plain=True).name
    if fmt == "P5-16bit":
        return write_pgm(tmp_path / "map.pgm", img.astype(np.int64) * 257, maxval=65535).name
    if fmt == "PNG":
        return write_raster(tmp_path / "map.png", img).name
    if fmt == "PNG-BGR":
        return write_raster(tmp_path / "map.png", np.repeat(img[..., None], 3, axis=2)).name
    if fmt in ("BMP", "TIFF"):                # other formats map_server reads (the lossless ones)
        return write_raster(tmp_path / f"map.{fmt.lower()}", np.repeat(img[..., None], 3, axis=2)).name


@pytest.mark.parametrize("fmt", ["P5", "P2", "P5-16bit", "PNG", "PNG-BGR", "BMP", "TIFF"])
@pytest.mark.parametrize("negate", [0, 1])
def test_trinary_values(tmp_path, fmt, negate):
    img = trinary_image()
    name = write_image(tmp_path, 255 - img if negate else img, fmt)
    y = write_yaml(tmp_path / "map.yaml", image=name, negate=negate, origin=list(ORIGIN))
    check_pixels(load_ros_map(y, M=64))


@pytest.mark.parametrize("negate", [0, 1])
def test_raw_values(tmp_path, negate):
    img = raw_image()
    write_pgm(tmp_path / "map.pgm", 255 - img if negate else img)
    mode = "Raw" if negate else "raw"                # Nav2 reads the mode in any case
    y = write_yaml(tmp_path / "map.yaml", negate=negate, mode=mode, origin=list(ORIGIN))
    check_pixels(load_ros_map(y, M=64))


def test_alpha_follows_map_server(tmp_path):
    """ROS 1 map_server and Nav2 map_io: trinary averages the opacity in as a fourth channel,
    scale makes any pixel not fully opaque unknown, raw ignores alpha."""
    img = np.repeat(trinary_image()[..., None], 4, axis=2)
    img[..., 3] = 255
    img[5, 5, 3] = 0                          # white, transparent: mean (3 * 254 + 0) / 4 -> p 0.25
    img[6, 6, :3], img[6, 6, 3] = 0, 0        # black, transparent: p 1
    img[7, 7, 3] = 254                        # white, almost opaque: p 0.004
    write_raster(tmp_path / "map.png", img)
    expect = {"trinary": (OUTSIDE, OCCUPIED, EXPLORABLE), "scale": (OUTSIDE, OUTSIDE, OUTSIDE)}
    for mode, flags in expect.items():
        y = write_yaml(tmp_path / "map.yaml", image="map.png", mode=mode, origin=list(ORIGIN))
        floor = load_ros_map(y, M=64)
        if mode == "scale":
            check_pixels(floor)
        else:   # opaque alpha lifts dark grey 40 to (3 * 40 + 255) / 4: p 0.63, below occupied_thresh
            assert flag_at_pixel(floor, 18, 21) & OUTSIDE
            assert flag_at_pixel(floor, 1, 3) & OCCUPIED and flag_at_pixel(floor, 10, 12) & EXPLORABLE
        for k, flag in enumerate(flags):
            assert flag_at_pixel(floor, 5 + k, 5 + k) & flag, (mode, k)
    raw = np.repeat(raw_image()[..., None], 4, axis=2)
    raw[..., 3] = 0                           # all transparent: raw reads the colour alone
    write_raster(tmp_path / "raw.png", raw)
    y = write_yaml(tmp_path / "map.yaml", image="raw.png", mode="raw", origin=list(ORIGIN))
    check_pixels(load_ros_map(y, M=64))


def test_absolute_image_path_and_start(tmp_path):
    write_pgm(tmp_path / "img.pgm", trinary_image())
    (tmp_path / "sub").mkdir()
    y = write_yaml(tmp_path / "sub/map.yaml", image=str(tmp_path / "img.pgm"), origin=list(ORIGIN))
    floor = load_ros_map(y, M=64, start=(10, 12))
    o = np.asarray(floor.origin, np.float64)
    r, c = np.asarray(floor.start)
    rot = lambda a: np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    centre = o[:2] + rot(o[2]) @ ((np.array([c, r]) + 0.5) * 0.05)
    expected = np.asarray(ORIGIN[:2]) + rot(ORIGIN[2]) @ np.array([12.5 * 0.05, (H - 10 - 0.5) * 0.05])
    assert np.allclose(centre, expected, atol=1e-4)
    assert np.asarray(floor.cells)[r, c] & NAVIGABLE


# ----------------------------------------------------------------------------- resampling

def test_resample_rule():
    lab = np.array([[UNKNOWN, UNKNOWN, UNKNOWN, FREE],
                    [UNKNOWN, FREE, UNKNOWN, FREE],
                    [FREE, FREE, FREE, FREE],
                    [FREE, OCC, FREE, FREE]], np.uint8)
    occ, out = resample(lab, 0.025, 0.05)
    assert occ.tolist() == [[False, False], [True, False]]
    assert out.tolist() == [[True, False], [False, False]]   # 3/4 unknown; 2/4 is not a majority
    # non-integer ratio: 7 px of 0.03 m = 0.21 m -> 5 cells, the last 1/5 covered (outside)
    occ, out = resample(np.full((7, 7), FREE, np.uint8), 0.03, 0.05)
    assert occ.shape == (5, 5) == resampled_shape((7, 7), 0.03, 0.05)
    assert not occ.any() and out[-1].all() and out[:, -1].all() and not out[:4, :4].any()


def test_source_to_cell():
    assert source_to_cell((0, 0), 4, 0.025, 0.05) == (1, 0)      # top-left pixel -> top row
    assert source_to_cell((3, 3), 4, 0.025, 0.05) == (0, 1)
    assert source_to_cell((0, 0), 3, 0.1, 0.05) == (5, 1)         # upsampling: centre of 2x2


@pytest.mark.parametrize("src_res", [0.025, 0.03])
@pytest.mark.parametrize("wall", [80, 81])
def test_thin_wall_survives(tmp_path, src_res, wall):
    img = room(120, 160)
    img[:, wall] = 0                                       # 1-pixel vertical wall
    img[wall - 40, :] = 0                                  # 1-pixel horizontal wall
    floor = load_ros_map(ros_map(tmp_path, img, resolution=src_res, origin="[0, 0, 0]"), M=160)
    o = np.asarray(floor.origin)
    cells = np.asarray(floor.cells)
    x = (wall + 0.5) * src_res                             # the vertical wall's centre line
    c = int((x - o[0]) // 0.05)
    rows = [int(((120 - 1 - i + 0.5) * src_res - o[1]) // 0.05) for i in range(120)]
    assert all(cells[r, c] & OCCUPIED for r in rows)
    y = (120 - 1 - (wall - 40) + 0.5) * src_res
    r = int((y - o[1]) // 0.05)
    cols = [int(((j + 0.5) * src_res - o[0]) // 0.05) for j in range(160)]
    assert all(cells[r, cc] & OCCUPIED for cc in cols)


@pytest.mark.parametrize("src_res, tol", [(0.1, 1e-9), (0.08, 0.05)])
def test_upsampling_keeps_area(tmp_path, src_res, tol):
    img = room(30, 40)
    img[10:20, 15] = 0                                     # an inner wall segment
    img[25:29, 30:39] = 128                                # an unknown patch
    floor = load_ros_map(ros_map(tmp_path, img, resolution=src_res), M=96)
    src_free = (img == 254).sum() * src_res ** 2
    free = ((np.asarray(floor.cells) & BLOCKED) == 0).sum() * 0.05 ** 2
    assert abs(free - src_free) <= tol * src_free, (free, src_free)
    if src_res == 0.1:
        assert floor.cells.shape == (96, 96)
        assert ((np.asarray(floor.cells) & OCCUPIED) > 0).sum() == (img == 0).sum() * 4


# ----------------------------------------------------------------------------- DungeonMaps

def test_dungeon_synthetic(tmp_path):
    p = write_raster(tmp_path / "d.png", dungeon_image(marker=(60, 80)))
    floor = load_dungeon_png(p, M=96)
    o, (r, c) = np.asarray(floor.origin), np.asarray(floor.start)
    centre = o[:2] + (np.array([c, r]) + 0.5) * 0.05
    assert np.allclose(centre, [(80 + 8) * 0.025, (120 - 60 - 8) * 0.025], atol=0.05)
    assert np.isclose(explorable_area_m2(floor), 140 * 100 * 0.025 ** 2, rtol=0.02)
    given = load_dungeon_png(p, M=96, start=(30, 40))          # a source pixel, row from the top
    o, (r, c) = np.asarray(given.origin), np.asarray(given.start)
    centre = o[:2] + (np.array([c, r]) + 0.5) * 0.05
    assert np.allclose(centre, [40.5 * 0.025, (120 - 30 - 0.5) * 0.025], atol=0.025)
    sampled = load_dungeon_png(write_raster(tmp_path / "n.png", dungeon_image(marker=None)), M=96,
                               start=None, rng=np.random.default_rng(1))
    assert np.asarray(sampled.cells)[tuple(np.asarray(sampled.start))] & NAVIGABLE


def test_folder_mixed(tmp_path):
    ros_map(tmp_path, name="b_ros")
    write_raster(tmp_path / "c_ros.png", room())
    write_yaml(tmp_path / "c_ros.yaml", image="c_ros.png")
    write_raster(tmp_path / "a_dungeon.png", dungeon_image())
    (tmp_path / "readme.txt").write_text("x")
    floors, names = load_map_folder(tmp_path, M=96)
    assert names == ["a_dungeon.png", "b_ros.yaml", "c_ros.yaml"]
    assert all(f.cells.shape == (96, 96) for f in floors)
    assert load_map_folder(tmp_path, limit=1, M=96)[1] == ["a_dungeon.png"]


@pytest.mark.skipif(not DUNGEON.is_dir(), reason="shared/data/dungeon not present")
def test_dungeon_maps_first_20():
    floors, names = load_map_folder(DUNGEON, limit=20, M=480)
    assert names == sorted(p.name for p in DUNGEON.iterdir())[:20]
    for floor, name in zip(floors, names):
        img = cv2.imread(str(DUNGEON / name), cv2.IMREAD_UNCHANGED)
        rr, cc = np.nonzero((img[..., 0] < 50) & (img[..., 2] > 200))   # yellow in BGR
        h = img.shape[0]
        marker = np.array([(cc.mean() + 0.5) * 0.025, (h - rr.mean() - 0.5) * 0.025])
        cells = np.asarray(floor.cells)
        assert cells.shape == (480, 480)
        r, c = np.asarray(floor.start)
        assert cells[r, c] & NAVIGABLE, name
        o = np.asarray(floor.origin)
        start_xy = o[:2] + (np.array([c, r]) + 0.5) * 0.05
        dist = np.linalg.norm(start_xy - marker)
        mc, mr = ((marker - o[:2]) // 0.05).astype(int)
        assert dist <= 2 * 0.05 * math.sqrt(2) or not cells[mr, mc] & NAVIGABLE, (name, dist)
        assert 20 <= explorable_area_m2(floor) <= 400, name


# ----------------------------------------------------------------------------- map_server out

def nav2_load_map_from_file(yaml_path):
    """Nav2 map_server's loadMapFromFile (nav2_map_server/src/map_io.cpp) for an 8-bit grey image,
    in numpy: shade = mean of R, G, B / 255 (grey: R = G = B; no alpha), occ = 1 - shade (negate 0)
    or shade; trinary: occupied_thresh < occ -> 100, occ < free_thresh -> 0, else -1; image row y
    goes to data row (height - y - 1). Returns (data int8 [height, width], origin, resolution)."""
    import yaml
    doc = yaml.safe_load(Path(yaml_path).read_text())
    img = cv2.imread(str(Path(yaml_path).parent / doc["image"]), cv2.IMREAD_GRAYSCALE)
    shade = img.astype(np.float64) / 255.0
    occ = shade if doc["negate"] else 1.0 - shade
    assert doc["mode"] == "trinary"
    cell = np.where(doc["occupied_thresh"] < occ, 100, np.where(occ < doc["free_thresh"], 0, -1))
    return cell[::-1].astype(np.int8), doc["origin"], doc["resolution"]


def test_saved_maps_read_back_to_the_same_cells(tmp_path):
    from envs.maps import read_image, read_ros_yaml, ros_labels, save_ros_map
    rng = np.random.default_rng(0)
    labels = rng.choice(np.array([FREE, OCC, UNKNOWN], np.uint8), (37, 53), p=[0.6, 0.2, 0.2])
    labels[5:30, 5:40] = FREE                                  # room to place a start
    labels[4, 5:40] = OCC
    path = save_ros_map(tmp_path / "floor.yaml", labels, 0.05, (-3.25, 1.5, 0.0))
    data = path.with_suffix(".pgm").read_bytes()
    assert data.startswith(b"P5\n") and set(data[-labels.size:]) == {0, 205, 254}
    # the project's loader: the same labels (row 0 of the image is the top, the highest y)
    meta = read_ros_yaml(path)
    back = ros_labels(*read_image(meta["image"]), negate=meta["negate"], mode=meta["mode"],
                      occupied_thresh=meta["occupied_thresh"], free_thresh=meta["free_thresh"])[::-1]
    np.testing.assert_array_equal(back, labels)
    assert meta["origin"] == (-3.25, 1.5, 0.0) and meta["resolution"] == 0.05 and meta["mode"] == "trinary"
    floor = load_ros_map(path, M=64)                       # and as a Floor, centred in M x M
    r0, c0 = (64 - 37) // 2, (64 - 53) // 2
    cells = np.asarray(floor.cells)[r0:r0 + 37, c0:c0 + 53]
    np.testing.assert_array_equal((cells & OCCUPIED) > 0, labels == OCC)
    np.testing.assert_array_equal((cells & OUTSIDE) > 0, labels == UNKNOWN)
    assert np.asarray(floor.origin)[:2] == pytest.approx((-3.25 - c0 * 0.05, 1.5 - r0 * 0.05), abs=1e-6)
    # Nav2's map_server: 100 occupied, 0 free, -1 unknown, data row 0 the lowest y, same origin
    grid, origin, res = nav2_load_map_from_file(path)
    np.testing.assert_array_equal(grid, np.select([labels == OCC, labels == FREE], [100, 0], -1))
    assert origin == [-3.25, 1.5, 0.0] and res == 0.05
    # with Nav2 map_saver's free_thresh 0.25, its unknown grey 205 would read back as free
    text = path.read_text().replace("free_thresh: 0.196", "free_thresh: 0.25")
    (tmp_path / "nav2.yaml").write_text(text)
    assert (nav2_load_map_from_file(tmp_path / "nav2.yaml")[0][labels == UNKNOWN] == 0).all()


def test_a_folder_of_map_folders(tmp_path):
    from envs.maps import fit_M, map_files, save_ros_map
    for name, shape in (("office", (760, 600)), ("lab", (50, 70))):
        save_ros_map(tmp_path / name / "map.yaml", np.full(shape, FREE, np.uint8), 0.05)
    (tmp_path / "notes").mkdir()
    files = map_files(tmp_path)
    assert [p.relative_to(tmp_path).as_posix() for p in files] == ["lab/map.yaml", "office/map.yaml"]
    assert fit_M(files, 240) == (960, (760, 600))            # 760 cells: not 768, a multiple of L
    assert fit_M(files[:1], 240) == (240, (50, 70))
    assert fit_M(files[:1], 240, min_M=480)[0] == 480          # the checkpoints' training M
    assert fit_M(files, 240, resolution=0.1)[0] == 480          # 380 cells at 0.1 m
