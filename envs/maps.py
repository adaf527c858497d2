"""Real floor plans -> Floor: ROS map_server maps (YAML + PGM, PNG, BMP, JPEG or TIFF) and DungeonMaps PNGs.

Both loaders turn their image into one label array (FREE / OCC / UNKNOWN per source pixel, rows
growing with world y), resample it to the project's cell size with ``resample`` and hand it to
``envs.floor.make_floor``. Unknown cells become OUTSIDE: they stop rays and are not explorable.
Every problem raises ``FloorError`` naming the file, the field or problem and what was expected.
"""
import math
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage, sparse

from envs import safe_yaml
from envs.floor import AGENT_RADIUS, CELL_SIZE, FloorError, make_floor
from envs.safe_yaml import cut, short

FREE, OCC, UNKNOWN = 0, 1, 2
ROS_MODES = ("trinary", "scale", "raw")
ROS_REQUIRED = ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh")
MAP_EXTENSIONS = (".yaml", ".yml", ".png")
RASTER_EXTENSIONS = (".png", ".bmp", ".jpg", ".jpeg", ".tif", ".tiff")
IMAGE_EXTENSIONS = (".pgm",) + RASTER_EXTENSIONS

# DungeonMaps colours (RGB) and tolerances
MARKER_RGB = (255, 216, 0)
MARKER_TOL = 48        # max |channel - marker| for a marker pixel
GREY_SPREAD = 32       # max (max - min channel) for a grey pixel
LIGHT_GREY = 161       # grey >= this is free floor (midway between wall 127 and floor ~195)

_WS = b" \t\r\n\v\f"

# Caps checked before anything is decoded or allocated (a header may claim any size)
MAX_PIXELS = 1 << 25          # pixels of a source image (33,554,432: e.g. 5792 x 5792)
MAX_CELLS = 16384             # cells along a side of the resampled map
MAX_YAML_BYTES = 1 << 20      # a map YAML file


def _check_size(path, w, h, what):
    if w * h > MAX_PIXELS:
        raise FloorError(f"{path}: {what} header says {w} x {h} pixels, more than this loader's "
                         f"limit of {MAX_PIXELS:,} pixels (envs.maps.MAX_PIXELS)")


# ----------------------------------------------------------------------------- image readers

def read_pgm(path):
    """A PGM (P5 binary or P2 ascii, maxval 1..65535) as float grey values scaled to 0..255."""
    with open(path, "rb") as f:
        data = f.read(16 * MAX_PIXELS + 4096)   # ascii P2 pixels: up to 6 bytes and a space each
    if len(data) > 16 * MAX_PIXELS + 4095:
        raise FloorError(f"{path}: larger than any PGM of at most {MAX_PIXELS:,} pixels (envs.maps.MAX_PIXELS)")
    if data[:2] not in (b"P5", b"P2") or len(data) < 3 or data[2] not in _WS + b"#":
        raise FloorError(f"{path}: wrong magic number {data[:3]!r} for a PGM file; "
                         f"expected b'P5' (binary) or b'P2' (ascii) followed by whitespace")
    pos, fields = 2, []
    for name in ("width", "height", "maxval"):
        while pos < len(data) and (data[pos] in _WS or data[pos] == ord("#")):
            if data[pos] == ord("#"):               # comment to the end of the line
                while pos < len(data) and data[pos] not in b"\r\n":
                    pos += 1
            else:
                pos += 1
        start = pos
        while pos < len(data) and data[pos] not in _WS + b"#":
            pos += 1
        token = data[start:pos]
        if not token:
            raise FloorError(f"{path}: truncated PGM header: no {name}; expected "
                             f"'width height maxval' after the magic number")
        if not token.isdigit() or len(token) > 12:
            token = token[:40].decode(errors="replace")
            raise FloorError(f"{path}: bad PGM header: {name} is {token!r}; "
                             f"expected a positive integer (at most 12 digits)")
        fields.append(int(token))
    w, h, maxval = fields
    if w == 0 or h == 0:
        raise FloorError(f"{path}: bad PGM header: size {w} x {h}; "
                         f"expected a positive width and height")
    if not 1 <= maxval <= 65535:
        raise FloorError(f"{path}: bad PGM maxval {maxval}; expected 1..65535")
    _check_size(path, w, h, "PGM")
    if pos >= len(data) or data[pos] not in _WS:
        raise FloorError(f"{path}: truncated PGM: no pixel data after the header "
                         f"({w} x {h}, maxval {maxval})")
    body = data[pos + 1:]
    if data[:2] == b"P5":
        nbytes = 1 if maxval < 256 else 2
        n = len(body) // nbytes
        if n < w * h:
            raise FloorError(f"{path}: truncated PGM: {n} of {w * h} pixels ({w} x {h}, "
                             f"{nbytes} byte(s) each for maxval {maxval})")
        vals = np.frombuffer(body, np.uint8 if nbytes == 1 else ">u2", count=w * h)
    else:
        tokens = b" ".join(line.split(b"#")[0] for line in body.splitlines()).split()
        if len(tokens) < w * h:
            raise FloorError(f"{path}: truncated PGM: {len(tokens)} of {w * h} pixels "
                             f"({w} x {h}, ascii P2)")
        try:
            vals = np.array([int(t) for t in tokens[:w * h]], np.int64)
        except ValueError:
            raise FloorError(f"{path}: bad PGM pixel data: non-integer value; expected ascii "
                             f"integers 0..{maxval}") from None
    if vals.max(initial=0) > maxval:
        raise FloorError(f"{path}: bad PGM pixel data: value {int(vals.max())} exceeds maxval "
                         f"{maxval}")
    return vals.reshape(h, w).astype(np.float64) * (255.0 / maxval)


def raster_size(head):
    """(width, height) from the first bytes of a PNG, BMP, JPEG or (classic) TIFF file; None if
    they hold no such header. Read before decoding: a header may claim any size."""
    if head[:8] == b"\x89PNG\r\n\x1a\n":
        return (int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")) \
            if len(head) >= 24 and head[12:16] == b"IHDR" else None
    if head[:2] == b"BM" and len(head) >= 26:
        if int.from_bytes(head[14:18], "little") == 12:      # OS/2 BITMAPCOREHEADER
            return int.from_bytes(head[18:20], "little"), int.from_bytes(head[20:22], "little")
        w, h = (int.from_bytes(head[i:i + 4], "little", signed=True) for i in (18, 22))
        return abs(w), abs(h)
    if head[:2] == b"\xff\xd8":                             # JPEG: the first SOFn segment
        pos = 2
        while pos + 9 <= len(head):
            if head[pos] != 0xFF:
                return None
            marker = head[pos + 1]
            if marker == 0xFF:                                # fill byte
                pos += 1
                continue
            if 0xD0 <= marker <= 0xD9 or marker == 0x01:        # no length
                pos += 2
                continue
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                return int.from_bytes(head[pos + 7:pos + 9], "big"), int.from_bytes(head[pos + 5:pos + 7], "big")
            pos += 2 + int.from_bytes(head[pos + 2:pos + 4], "big")
        return None
    if head[:4] in (b"II*\x00", b"MM\x00*"):
        order = "little" if head[:2] == b"II" else "big"
        num = lambda a, n: int.from_bytes(head[a:a + n], order)
        ifd = num(4, 4)
        if ifd + 2 > len(head):
            return None
        found = {}
        for e in range(ifd + 2, min(ifd + 2 + 12 * num(ifd, 2), len(head) - 11), 12):
            tag, kind = num(e, 2), num(e + 2, 2)
            if tag in (256, 257):
                found[tag] = num(e + 8, 2) if kind == 3 else num(e + 8, 4)
        return (found[256], found[257]) if len(found) == 2 else None
    return None


def read_raster(path):
    """A PNG, BMP, JPEG or TIFF (decoded by cv2) as (colour float [H, W, C] 0..255, RGB order,
    C = 1 or 3; opacity float [H, W] 0..255, 255 opaque, None for an image without alpha)."""
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    if path.suffix.lower() == ".png" and head[:8] != b"\x89PNG\r\n\x1a\n":
        raise FloorError(f"{path}: not a PNG file: signature {head[:8]!r}; "
                         f"expected b'\\x89PNG\\r\\n\\x1a\\n'")
    size = raster_size(head)
    if size is None:
        raise FloorError(f"{path}: corrupt or truncated {path.suffix.lstrip('.').upper()} image: no "
                         "readable header with its width and height")
    _check_size(path, *size, path.suffix.lstrip(".").upper())
    # cv2 returns None for any decode error, truncated data or (libpng) a missing IEND chunk,
    # never a partial image (checked by tests/test_maps.py).
    try:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    except cv2.error as e:
        raise FloorError(f"{path}: OpenCV could not decode the image ({cut(' '.join(str(e).split()), 160)})") from None
    if img is None:
        raise FloorError(f"{path}: corrupt or truncated {path.suffix.lstrip('.').upper()} image "
                         "(cv2 could not decode it)")
    if img.shape[0] * (img.shape[1] if img.ndim > 1 else 1) > MAX_PIXELS:   # a header we misread
        raise FloorError(f"{path}: {img.shape[1]} x {img.shape[0]} pixels, more than this loader's "
                         f"limit of {MAX_PIXELS:,} pixels (envs.maps.MAX_PIXELS)")
    if img.dtype not in (np.uint8, np.uint16):
        raise FloorError(f"{path}: {img.dtype} pixels; expected 8- or 16-bit integer samples")
    img = img.astype(np.float64) * (255.0 / np.iinfo(img.dtype).max)
    if img.ndim == 2:
        return img[..., None], None
    if img.shape[2] not in (1, 2, 3, 4):
        raise FloorError(f"{path}: {img.shape[2]} channels; expected grey, grey + alpha, RGB or RGBA")
    opacity = img[..., -1] if img.shape[2] in (2, 4) else None
    return (img[..., :1] if img.shape[2] < 3 else img[..., 2::-1]), opacity   # BGR(A) -> RGB


def read_image(path):
    """(colour, opacity) of a .pgm (read_pgm; no alpha) or a raster image (read_raster)."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".pgm":
        return read_pgm(path)[..., None], None
    if ext in RASTER_EXTENSIONS:
        return read_raster(path)
    raise FloorError(f"{path}: unsupported image format '{ext}'; expected one of "
                     f"{', '.join(IMAGE_EXTENSIONS)}")


# ----------------------------------------------------------------------------- resampling

def _overlap_matrix(n_src, source_resolution, resolution):
    """Sparse [n_dst, n_src]: the fraction of each target cell's length covered by each pixel."""
    ratio = source_resolution / resolution           # target cells per source pixel
    n_dst = max(1, math.ceil(n_src * ratio - 1e-9))
    j = np.broadcast_to(np.arange(n_src)[:, None], (n_src, math.ceil(ratio) + 2))
    i = np.floor(j * ratio).astype(np.int64) + np.arange(j.shape[1])[None]
    w = np.minimum((j + 1) * ratio, i + 1) - np.maximum(j * ratio, i)
    keep = (w > 1e-9) & (i < n_dst)
    return sparse.csr_matrix((w[keep], (i[keep], j[keep])), shape=(n_dst, n_src))


def resampled_shape(shape, source_resolution, resolution=CELL_SIZE):
    """(rows, cols) of the target grid covering a source map of ``shape`` pixels."""
    return tuple(max(1, math.ceil(n * source_resolution / resolution - 1e-9)) for n in shape)


def resample(labels, source_resolution, resolution=CELL_SIZE):
    """Resample a FREE/OCC/UNKNOWN label array to ``resolution``; returns (occupied, outside).

    Both grids share the lower-left corner; the target grid covers the whole source extent.
    Rule, from the area of each target cell overlapped by each source pixel (exact, any ratio,
    down- or upsampling): the cell is occupied if any overlapping pixel is occupied (thin walls
    survive), else outside if more than half of its area is unknown (area beyond the source
    extent counts as unknown), else free.
    """
    rows = _overlap_matrix(labels.shape[0], source_resolution, resolution)
    cols = _overlap_matrix(labels.shape[1], source_resolution, resolution)

    def fraction(mask):
        return (cols @ (rows @ mask.astype(np.float64)).T).T

    occupied = fraction(labels == OCC) > 0
    covered = np.outer(rows.sum(axis=1), cols.sum(axis=1))
    unknown = fraction(labels == UNKNOWN) + (1.0 - covered)
    outside = ~occupied & (unknown > 0.5 + 1e-9)
    return occupied, outside


def source_to_cell(pixel, height, source_resolution, resolution=CELL_SIZE):
    """Target (row, col) of a source pixel (row from the image top, col; may be fractional)."""
    row, col = pixel
    y = (height - row - 0.5) * source_resolution
    x = (col + 0.5) * source_resolution
    return int(math.floor(y / resolution + 1e-9)), int(math.floor(x / resolution + 1e-9))


def floor_from_labels(labels, source_resolution, start=None, *, M, resolution=CELL_SIZE,
                      origin=(0.0, 0.0, 0.0), agent_radius=AGENT_RADIUS, rng=None, source):
    """Resample world-oriented labels (row 0 = lowest y) and build the Floor.

    ``start``: None (sampled) or a source pixel (row from the image top, col).
    """
    h, w = labels.shape
    if not max(h, w) * source_resolution / resolution <= MAX_CELLS:   # (before any huge number)
        raise FloorError(f"{source}: {h} x {w} pixels at {source_resolution:g} m are more than "
                         f"{MAX_CELLS} cells a side at {resolution} m, this loader's limit (envs.maps.MAX_CELLS)")
    shape = resampled_shape(labels.shape, source_resolution, resolution)
    if max(shape) > min(M, MAX_CELLS):   # fail before resampling or allocating anything
        need = int(np.ceil(max(shape) / 8) * 8)
        raise FloorError(f"{source}: map is {shape[0]} x {shape[1]} cells at {resolution} m ({h} x {w} "
                         f"pixels at {source_resolution:g} m), larger than the global map M={M}; "
                         + (f"it needs M >= {need}" if need <= MAX_CELLS else
                            f"this loader's limit is {MAX_CELLS} cells a side (envs.maps.MAX_CELLS)"))
    cell = None
    if start is not None:
        row, col = start
        if not (0 <= row < h and 0 <= col < w):
            raise FloorError(f"{source}: start pixel (row {row}, col {col}) is outside the "
                             f"{h} x {w} image; expected 0 <= row < {h}, 0 <= col < {w}")
        cell = source_to_cell(start, h, source_resolution, resolution)
        cell = (min(cell[0], shape[0] - 1), min(cell[1], shape[1] - 1))
    occupied, outside = resample(labels, source_resolution, resolution)
    return make_floor(occupied, outside, cell, M=M, resolution=resolution, origin=origin,
                      agent_radius=agent_radius, rng=rng, source=source)


# ----------------------------------------------------------------------------- ROS map_server

def _number(doc, key, path):
    v = doc[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise FloorError(f"{path}: field '{key}' is {short(v)}; expected a finite number")
    return float(v)


def read_ros_yaml(yaml_path):
    """Validated map_server metadata: dict(image (a Path), resolution, origin, negate, ...)."""
    path = Path(yaml_path)
    if not path.is_file():
        raise FloorError(f"{path}: map YAML file not found")
    with open(path, "rb") as f:
        text = f.read(MAX_YAML_BYTES + 1)
    if len(text) > MAX_YAML_BYTES:
        raise FloorError(f"{path}: larger than {MAX_YAML_BYTES:,} bytes; expected a map_server YAML file")
    try:   # floats as ROS 2 reads them (5e-2 is 0.05); no aliases
        doc = safe_yaml.load(text)
    except ValueError as e:
        raise FloorError(f"{path}: invalid YAML: {e}") from None
    if not isinstance(doc, dict):
        raise FloorError(f"{path}: expected a YAML mapping with keys {', '.join(ROS_REQUIRED)}; "
                         f"got {type(doc).__name__}")
    for key in ROS_REQUIRED:
        if key not in doc:
            raise FloorError(f"{path}: missing required key '{key}' (map_server needs "
                             f"{', '.join(ROS_REQUIRED)})")
    image = doc["image"]
    if not isinstance(image, str) or not image or len(image) > 4096 or "\0" in image:
        raise FloorError(f"{path}: field 'image' is {short(image)}; expected a file path")
    resolution = _number(doc, "resolution", path)
    if not 1e-6 <= resolution <= 1e6:
        raise FloorError(f"{path}: field 'resolution' is {resolution}; "
                         f"expected metres per pixel > 0 (and within 1e-6..1e6)")
    origin = doc["origin"]
    if (not isinstance(origin, (list, tuple)) or len(origin) != 3
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
                   for v in origin)):
        raise FloorError(f"{path}: field 'origin' is {short(origin)}; expected [x, y, yaw], "
                         f"3 finite numbers")
    negate = doc["negate"]
    if negate not in (0, 1) or not isinstance(negate, (int, bool)):
        raise FloorError(f"{path}: field 'negate' is {short(negate)}; expected 0 or 1")
    occ, free = _number(doc, "occupied_thresh", path), _number(doc, "free_thresh", path)
    if not 0.0 <= free < occ <= 1.0:
        raise FloorError(f"{path}: thresholds free_thresh={free}, occupied_thresh={occ}; "
                         f"expected 0 <= free_thresh < occupied_thresh <= 1")
    given = doc.get("mode", "trinary")
    mode = given.lower() if isinstance(given, str) else given     # Nav2 reads it case-insensitively
    if mode not in ROS_MODES:
        raise FloorError(f"{path}: field 'mode' is {short(given)}; "
                         f"expected one of {', '.join(ROS_MODES)} (any case)")
    image = Path(image) if Path(image).is_absolute() else path.parent / image
    return dict(image=image, resolution=resolution, origin=tuple(float(v) for v in origin),
                negate=bool(negate), occupied_thresh=occ, free_thresh=free, mode=mode)


def ros_labels(colour, opacity, *, negate, occupied_thresh, free_thresh, mode):
    """map_server value interpretation -> FREE/OCC/UNKNOWN labels (image orientation), as ROS 1's
    map_server and Nav2's map_io compute it.

    x = mean of the colour channels; trinary averages the opacity in as a fourth channel beside
    R, G, B (both implementations do, "to preserve existing behavior"); opacity is None without alpha.
    trinary/scale: p = (255 - x)/255 (x/255 if negate); in scale any pixel not fully opaque is
    unknown. raw: v = x (255 - x if negate, as ROS 1 does; alpha ignored) is an occupancy
    percent, p = v/100; v > 100 (255 is -1) is unknown. Then p > occupied_thresh is occupied,
    p < free_thresh free, anything else unknown (scale's graded values included).
    """
    x = colour.mean(axis=-1)
    if mode == "trinary" and opacity is not None:
        x = (3.0 * x + opacity) / 4.0          # grey counts as R = G = B
    if mode == "raw":
        v = np.rint(255.0 - x if negate else x)
        p = np.where(v <= 100, v / 100.0, np.nan)
    else:
        p = x / 255.0 if negate else (255.0 - x) / 255.0
        if mode == "scale" and opacity is not None:
            p = np.where(opacity < 255.0, np.nan, p)
    labels = np.where(p > occupied_thresh, OCC, np.where(p < free_thresh, FREE, UNKNOWN))
    return labels.astype(np.uint8)


def load_ros_map(yaml_path, *, M=480, resolution=CELL_SIZE, agent_radius=AGENT_RADIUS,
                 start=None, rng=None):
    """A ROS map_server map (YAML + .pgm/.png image) as a Floor at ``resolution``.

    ``start``: None (sampled with ``rng``) or a source pixel (row from the image top, col).
    Floor.origin is the YAML origin (x, y, yaw) moved by the padding.
    """
    meta = read_ros_yaml(yaml_path)
    if not meta["image"].is_file():
        raise FloorError(f"{yaml_path}: image file {meta['image']} (field 'image') not found")
    try:
        colour, opacity = read_image(meta["image"])
    except OSError as e:
        raise FloorError(f"{yaml_path}: image {meta['image']}: cannot read: {e}") from None
    except FloorError as e:
        raise FloorError(f"{yaml_path}: image {e}") from None
    labels = ros_labels(colour, opacity, negate=meta["negate"], mode=meta["mode"],
                        occupied_thresh=meta["occupied_thresh"], free_thresh=meta["free_thresh"])
    return floor_from_labels(labels[::-1], meta["resolution"], start, M=M, resolution=resolution,
                             origin=meta["origin"], agent_radius=agent_radius, rng=rng,
                             source=str(yaml_path))


# ----------------------------------------------------------------------------- DungeonMaps

def dungeon_labels(colour, transparent, source="<image>"):
    """(labels, marker mask) of a DungeonMaps image (image orientation).

    Marker yellow (within MARKER_TOL per channel) is free; a grey pixel (channel spread <=
    GREY_SPREAD) is free if light (>= LIGHT_GREY, floor ~195), occupied if dark (walls and the
    outside are 127); fully transparent pixels are unknown; anything else is an error.
    """
    marker = np.abs(colour - np.array(MARKER_RGB, np.float64)).max(axis=-1) <= MARKER_TOL
    grey = (colour.max(axis=-1) - colour.min(axis=-1)) <= GREY_SPREAD
    light = colour.mean(axis=-1) >= LIGHT_GREY
    labels = np.where(marker | (grey & light), FREE, OCC).astype(np.uint8)
    labels[transparent] = UNKNOWN
    bad = ~(marker | grey | transparent)
    if bad.any():
        r, c = map(int, np.argwhere(bad)[0])
        rgb = tuple(int(v) for v in colour[r, c])
        raise FloorError(f"{source}: {int(bad.sum())} of {bad.size} pixels match no DungeonMaps "
                         f"class (first at row {r}, col {c}: RGB {rgb}); "
                         f"expected grey (127 wall, ~195 free) or marker yellow {MARKER_RGB}")
    return labels, marker & ~transparent


def load_dungeon_png(png_path, *, M=480, source_resolution=0.025, resolution=CELL_SIZE,
                     agent_radius=AGENT_RADIUS, start="marker", rng=None):
    """A DungeonMaps PNG as a Floor (origin (0, 0, 0) at the image's lower-left corner).

    ``start``: "marker" (centre of the largest yellow square; error if there is none), None
    (sampled with ``rng``) or a source pixel (row from the image top, col).
    """
    path = Path(png_path)
    if not path.is_file():
        raise FloorError(f"{path}: DungeonMaps PNG file not found")
    colour, opacity = read_raster(path)
    transparent = np.zeros(colour.shape[:2], bool) if opacity is None else opacity == 0
    labels, marker = dungeon_labels(colour, transparent, str(path))
    if isinstance(start, str):
        if start != "marker":
            raise FloorError(f"{path}: start={short(start)}; expected 'marker', None or (row, col)")
        blobs, n = ndimage.label(marker, structure=np.ones((3, 3), bool))
        if n == 0:
            raise FloorError(f"{path}: no start marker (yellow RGB {MARKER_RGB}) in the image; "
                             f"expected one, or pass start=None to sample a start")
        biggest = np.argmax(np.bincount(blobs.ravel())[1:]) + 1
        start = tuple(float(v) for v in np.argwhere(blobs == biggest).mean(axis=0))
    return floor_from_labels(labels[::-1], source_resolution, start, M=M, resolution=resolution,
                             agent_radius=agent_radius, rng=rng, source=str(path))


# ----------------------------------------------------------------------------- dispatch

def load_map(path, **kw):
    """Load one map by extension: .yaml/.yml -> load_ros_map, .png -> load_dungeon_png."""
    ext = Path(path).suffix.lower()
    if ext in (".yaml", ".yml"):
        return load_ros_map(path, **kw)
    if ext == ".png":
        return load_dungeon_png(path, **kw)
    raise FloorError(f"{path}: unsupported map file extension '{ext}'; expected one of "
                     f"{', '.join(MAP_EXTENSIONS)} (.yaml/.yml: ROS map_server, .png: DungeonMaps)")


def map_files(folder):
    """The map files of a folder sorted by name: YAMLs and the PNGs that no YAML there uses; then
    the map YAMLs of its subfolders, sorted by path (a folder of map folders, ``NAME/map.yaml`` +
    ``map.pgm`` each, as ROS users keep them)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FloorError(f"{folder}: map folder not found")
    files = sorted(p for p in folder.iterdir()
                   if p.is_file() and p.suffix.lower() in MAP_EXTENSIONS)
    files += sorted(p for d in folder.iterdir() if d.is_dir() for p in d.iterdir()
                    if p.is_file() and p.suffix.lower() in (".yaml", ".yml"))
    used = set()
    for p in files:
        if p.suffix.lower() != ".png":
            try:
                used.add(read_ros_yaml(p)["image"].resolve())
            except FloorError:
                pass          # reported when the YAML itself is loaded
    files = [p for p in files if p.resolve() not in used]
    if not files:
        raise FloorError(f"{folder}: no map files in the folder; expected files ending in "
                         f"{', '.join(MAP_EXTENSIONS)}, or subfolders with a map YAML (NAME/map.yaml)")
    return files


def load_map_folder(folder, *, limit=None, **kw):
    """(floors, names) of the first ``limit`` maps of a folder (``map_files``); a name is the path
    in the folder ("a.png", "office/map.yaml")."""
    files = map_files(folder)[:limit]
    return [load_map(p, **kw) for p in files], [p.relative_to(folder).as_posix() for p in files]


def map_cells(path, resolution=CELL_SIZE, dungeon_resolution=0.025):
    """(rows, cols) of a map file's grid at ``resolution`` (what its Floor needs M to hold)."""
    path = Path(path)
    if path.suffix.lower() in (".yaml", ".yml"):
        meta = read_ros_yaml(path)
        if not meta["image"].is_file():
            raise FloorError(f"{path}: image file {meta['image']} (field 'image') not found")
        try:
            shape = read_image(meta["image"])[0].shape[:2]
        except FloorError as e:
            raise FloorError(f"{path}: image {e}") from None
        return resampled_shape(shape, meta["resolution"], resolution)
    return resampled_shape(read_raster(path)[0].shape[:2], dungeon_resolution, resolution)


def fit_M(files, multiple, min_M=0, resolution=CELL_SIZE):
    """(M, (rows, cols) of the largest map): the smallest multiple of ``multiple`` (the local map
    L) that holds every map of ``files`` and ``min_M`` (e.g. the checkpoints' training M)."""
    shapes = [map_cells(p, resolution) for p in files]
    big = max(shapes, key=max, default=(0, 0))
    need = max([min_M, *big])
    return -(-need // multiple) * multiple, big


# ----------------------------------------------------------------------------- map_server out

SAVE_PIXELS = {OCC: 0, FREE: 254, UNKNOWN: 205}    # as Nav2's and ROS 1's map_saver write trinary maps
# free_thresh 0.196 (ROS 1 map_saver's), not Nav2 map_saver's 0.25: Nav2's loadMapFromFile reads a pixel
# as free when (255 - v) / 255 < free_thresh, and unknown's 205 gives 0.196 < 0.25, so with 0.25 the
# unknown space would read back as free (slam_toolbox issue #587); with 0.196 it stays unknown.
SAVE_THRESHOLDS = {"occupied_thresh": 0.65, "free_thresh": 0.196}


def belief_labels(belief):
    """FREE/OCC/UNKNOWN of a belief map (envs.sensor flags): obstacle, else explored, else unknown."""
    from envs.sensor import EXPLORED, OBSTACLE
    b = np.asarray(belief)
    return np.where((b & OBSTACLE) > 0, OCC, np.where((b & EXPLORED) > 0, FREE, UNKNOWN)).astype(np.uint8)


def save_ros_map(yaml_path, labels, resolution, origin=(0.0, 0.0, 0.0)):
    """Write FREE/OCC/UNKNOWN ``labels`` [rows, cols] (rows growing with world y, row 0 the lowest)
    as a ROS map_server map: ``yaml_path`` and beside it a binary PGM (P5, 8 bit) of the same stem,
    trinary (occupied 0, free 254, unknown 205: ``SAVE_PIXELS``), image row 0 the top (highest y);
    ``origin`` (x, y, yaw) the world pose of the lower-left pixel's corner. Both files are written
    atomically (a temporary file, then renamed). Returns the YAML's path."""
    import os
    import tempfile
    labels = np.asarray(labels)
    if labels.ndim != 2 or labels.size == 0 or not np.isin(labels, (FREE, OCC, UNKNOWN)).all():
        raise FloorError(f"{yaml_path}: labels {labels.dtype}{list(labels.shape)}; expected a non-empty 2D "
                         f"array of FREE ({FREE}), OCC ({OCC}) and UNKNOWN ({UNKNOWN})")
    if not (math.isfinite(resolution) and resolution > 0):
        raise FloorError(f"{yaml_path}: resolution {resolution}; expected metres per pixel > 0")
    yaml_path = Path(yaml_path)
    pgm_path = yaml_path.with_suffix(".pgm")
    lut = np.zeros(3, np.uint8)
    for k, v in SAVE_PIXELS.items():
        lut[k] = v
    h, w = labels.shape
    pgm = f"P5\n# lite-jax envs.maps.save_ros_map {resolution:.3f} m/pix\n{w} {h}\n255\n".encode() + \
        lut[labels[::-1]].tobytes()
    x, y, yaw = (float(v) for v in origin)
    text = (f"image: {pgm_path.name}\nmode: trinary\nresolution: {float(resolution)!r}\n"
            f"origin: [{x!r}, {y!r}, {yaw!r}]\nnegate: 0\n"
            f"occupied_thresh: {SAVE_THRESHOLDS['occupied_thresh']}\nfree_thresh: {SAVE_THRESHOLDS['free_thresh']}\n")
    yaml_path.parent.mkdir(parents=True, exist_ok=True)
    for path, data in ((pgm_path, pgm), (yaml_path, text.encode())):
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.chmod(tmp, 0o644)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
    return yaml_path
