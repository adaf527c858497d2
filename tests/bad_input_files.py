"""Small valid input files of every reader (maps, bundles, checkpoints, recordings, configs) and
tampered ones: shared by tests/test_bad_input.py and tests/test_fuzz.py."""
import dataclasses
import json
import os
import struct
import zlib

import cv2
import numpy as np

L = 32   # a bundle's policy: the smallest LITE-2D (no big program is compiled; weights only)

ROS_YAML = "image: map.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\n" \
           "occupied_thresh: 0.65\nfree_thresh: 0.196\n"


def free_room(h=40, w=48):
    """A grey image (map_server trinary values): free 254 inside a wall of 0."""
    img = np.full((h, w), 254, np.uint8)
    img[0], img[-1], img[:, 0], img[:, -1] = 0, 0, 0, 0
    return img


def pgm_bytes(img):
    return f"P5\n{img.shape[1]} {img.shape[0]}\n255\n".encode() + img.tobytes()


def png_bytes(img):
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def _chunk(kind, data):
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_claiming(w, h, body=390_000):
    """A PNG whose IHDR says w x h (8-bit grey) followed by ``body`` bytes of compressed zeros."""
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    data = zlib.compress(b"\0" * (body * 50))[:body]
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", data) + _chunk(b"IEND", b"")


def write_ros_map(folder, yaml_text=ROS_YAML, image=None, name="map.pgm"):
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, name), "wb") as f:
        f.write(pgm_bytes(free_room()) if image is None else image)
    path = os.path.join(folder, "map.yaml")
    with open(path, "w") as f:
        f.write(yaml_text)
    return path


def billion_laughs(levels=9):
    """A YAML map file whose origin is a 9^levels-leaf structure made of aliases."""
    text = 'a: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]\n'
    prev = "a"
    for i in range(levels - 1):
        name = f"l{i}"
        text += f"{name}: &{name} [" + ", ".join([f"*{prev}"] * 9) + "]\n"
        prev = name
    return ROS_YAML.replace("origin: [0.0, 0.0, 0.0]", f"origin: *{prev}").replace("image:", text + "image:", 1)


def tiny_bundle(folder):
    """A LITE-2D bundle at L=32 (no ONNX): (folder, policy)."""
    import jax

    from envs.world import WorldConfig
    from lite_jax.bundle import save_bundle
    from lite_jax.policies import make_policy
    policy = make_policy("lite2d", jax.random.key(0), L)
    meta = {"policy": "lite2d", "iteration": 1, "frames": 1,
            "config": {"world": dataclasses.asdict(WorldConfig(L=L, M=2 * L)), "ppo": {},
                       "train": {"preset": "small"}}}
    save_bundle(policy, "lite2d", meta, str(folder))
    return str(folder), policy, meta


def rewrite_weights(folder, change):
    """Apply ``change`` to the bundle's tensors ({name: array}) and write them back with a matching
    sha256 in bundle.json (a tampered bundle that its checksum cannot catch)."""
    from lite_jax.bundle import (
        BUNDLE_JSON,
        WEIGHTS,
        _sha256,
        read_safetensors,
        safetensors_bytes,
    )
    arrays, meta = read_safetensors(os.path.join(folder, WEIGHTS))
    change(arrays)
    with open(os.path.join(folder, WEIGHTS), "wb") as f:
        f.write(safetensors_bytes(arrays, meta))
    with open(os.path.join(folder, BUNDLE_JSON)) as f:
        spec = json.load(f)
    spec["weights"]["sha256"] = _sha256(os.path.join(folder, WEIGHTS))
    with open(os.path.join(folder, BUNDLE_JSON), "w") as f:
        json.dump(spec, f)


K = np.array([12.0, 12.0, 7.5, 5.5])   # a 16 x 12 depth camera's (fx, fy, cx, cy)


def recording(n=4, h=12, w=16):
    """Arrays of a small valid recording (.npz form): a robot turning in place before a wall 2 m away."""
    pose = np.zeros((n, 4), np.float32)
    pose[:, 3] = np.linspace(0, 0.3, n)
    return {"depth": np.full((n, h, w), 2.0, np.float32), "pose": pose, "intrinsics": K.copy()}


def write_npz(path, arrays):
    np.savez(path, **arrays)
    return str(path)


def write_folder_recording(folder, n=3, h=12, w=16):
    os.makedirs(os.path.join(folder, "depth"), exist_ok=True)
    with open(os.path.join(folder, "intrinsics.json"), "w") as f:
        json.dump(dict(zip(("fx", "fy", "cx", "cy"), K.tolist())), f)
    with open(os.path.join(folder, "poses.csv"), "w") as f:
        f.write("frame,x,y,z,yaw\n" + "".join(f"{i},0,0,0,{0.1 * i}\n" for i in range(n)))
    for i in range(n):
        cv2.imwrite(os.path.join(folder, "depth", f"{i:06d}.png"), np.full((h, w), 2000, np.uint16))
    return str(folder)
