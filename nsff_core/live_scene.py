"""What the page's live player draws (issue 49): a run's baked geometry, as the rasterised render reads it, in a
form a browser draws with WebGL.

The page draws a view as `baked_render.BakedRenderer` does: the static meshes of the `meshes` source frames
nearest the view (the nearest one first, the others only into its holes), the moving mesh of the frame nearest
the view's time, holes filled by pull-push, the subject layer over it. Each mesh is a frame's grid of pixel
centres lifted by its depth, kept where `frame_meshes` keeps it, coloured by the frame's own pixels; the static
surface recoloured as the render recolours it (`sources.ViewTexture.colour_static` over the `candidates` nearest
frames: unstructured-lumigraph weights, each frame's depth for visibility, its static weight and sharpness).

Written beside the sources (`write_live`), in the frame of the scene's transforms.json (world units):
    sources/live/live.json     the step, the frames' size, each frame's name, time, camera (c2w row-major 16, fx,
                               fy, cx, cy), file and its bytes, its subjects' centroids; the view's rules (meshes,
                               typical depth, the subject's occlusion tolerance)
    sources/live/NAME.bin      one frame (little-endian, every part 4-byte aligned, so frames are sent back to
                               back and read in place):
        magic b"BTL1", u32 width W, u32 height H, u32 flags (1: a subject), u32 image bytes J
        f16 depth [H, W]                view-axis depth (world units; 0 where unknown)
        u8 static [T / 8], u8 moving [T / 8]   which of the T = 2 (H - 1) (W - 1) `raster.grid_faces` the
                                        static and moving meshes keep (bit k of byte k // 8, least significant first;
                                        the static mesh draws them merged, `raster.merged_faces`)
        u8 weight [H, W], u8 sharp [H, W]   the weight a static point may take its colour from each pixel
                                        (`images.static_weight`) and the pixel's sharpness (`texturing.sharpness`),
                                        0-255
        with a subject: u32 x0, y0, w, h (the box of its pixels); over the box: f16 depth [h, w] (its placed
                        depth), u8 alpha [h, w] (0-255), u8 label [h, w] (its id), u8 kept [2 (h - 1) (w - 1) / 8]
                        (its mesh's faces, of the box's grid)
        the frame's image: a PNG of J bytes (sRGB, W x H; lossless: a JPEG at quality 92, 35 dB from it,
                                        cost the live view 0.2 dB against the render)
"""
from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np
import torch

from nsff_core.cameras import Intrinsics
from nsff_core import texturing as tx
from nsff_core.config import SubjectConfig, TextureConfig
from nsff_core.files import partial_folder, read_json, replace_folder, write_json
from nsff_core.frame_meshes import CANDIDATES, EDGE_STEP, MESHES, moving_pixels, static_pixels
from nsff_core.images import read_mask, read_rgb, static_weight
from nsff_core.raster import grid_kept
from nsff_core.subject.layer import SUBJECT, SubjectLayer

LIVE = "live"  # the folder in a run's sources
MAGIC = b"BTL1"
HAS_SUBJECT = 1
_HEADER = struct.Struct("<4s4I")  # 20 bytes
_BOX = struct.Struct("<4I")


def _pad(b: bytes) -> bytes:
    return b + bytes(-len(b) % 4)


def _bits(kept: torch.Tensor) -> bytes:
    return _pad(np.packbits(kept.cpu().numpy(), bitorder="little").tobytes())


def _u8(a: np.ndarray) -> bytes:
    return _pad(np.round(255 * np.clip(a, 0, 1)).astype(np.uint8).tobytes())


def encode_frame(depth: np.ndarray, static: torch.Tensor, moving: torch.Tensor, weight: np.ndarray,
                 sharp: np.ndarray, image: np.ndarray, subject: dict | None = None) -> bytes:
    """One frame's block: depth [H, W] (world units, 0 unknown), the kept faces static / moving [T] (bool), the
    static weight and sharpness [H, W] in [0, 1], image [H, W, 3] uint8 sRGB, subject {"box" (x0, y0, w, h),
    "depth" [h, w], "alpha" [h, w] in [0, 1], "label" [h, w], "kept" [2 (h - 1) (w - 1)]} (over its box) or None."""
    H, W = depth.shape
    ok, png = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("OpenCV could not encode a frame as PNG")
    parts = [_HEADER.pack(MAGIC, W, H, HAS_SUBJECT if subject else 0, len(png)),
             _pad(depth.astype("<f2").tobytes()), _bits(static), _bits(moving), _u8(weight), _u8(sharp)]
    if subject:
        parts += [_BOX.pack(*subject["box"]), _pad(subject["depth"].astype("<f2").tobytes()),
                  _u8(subject["alpha"]),
                  _pad(subject["label"].astype(np.uint8).tobytes()), _bits(subject["kept"])]
    return b"".join(parts) + _pad(png.tobytes())


def decode_frame(data: bytes) -> dict:
    """A block back: {"width", "height", "depth", "static", "moving" ([T] bool), "weight", "sharp" ([H, W] in
    [0, 1]), "image" [H, W, 3], "subject"}."""
    magic, W, H, flags, image_bytes = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ValueError(f"not a live frame: magic {magic!r}")
    at, T = _HEADER.size, 2 * (H - 1) * (W - 1)

    def take(n: int, dtype: str, count: int) -> np.ndarray:
        nonlocal at
        a = np.frombuffer(data, dtype, count, at)
        at += n + (-n % 4)
        return a

    def bits() -> np.ndarray:
        return np.unpackbits(take((T + 7) // 8, np.uint8, (T + 7) // 8), bitorder="little")[:T].astype(bool)

    out = {"width": W, "height": H, "depth": take(2 * H * W, "<f2", H * W).reshape(H, W).astype(np.float32),
           "static": bits(), "moving": bits(), "subject": None}
    out["weight"], out["sharp"] = (take(H * W, np.uint8, H * W).reshape(H, W).astype(np.float32) / 255
                                   for _ in range(2))
    if flags & HAS_SUBJECT:
        x0, y0, w, h = _BOX.unpack_from(data, at)
        at += _BOX.size
        T = 2 * (h - 1) * (w - 1)
        out["subject"] = {"box": (x0, y0, w, h),
                          "depth": take(2 * h * w, "<f2", h * w).reshape(h, w).astype(np.float32),
                          "alpha": take(h * w, np.uint8, h * w).reshape(h, w).astype(np.float32) / 255,
                          "label": take(h * w, np.uint8, h * w).reshape(h, w), "kept": bits()}
    out["image"] = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8, image_bytes, at), cv2.IMREAD_COLOR),
                                cv2.COLOR_BGR2RGB)
    return out


def write_live(sources: str | Path, world_c2w: np.ndarray, average_pose: np.ndarray, scale: float,
               frame_intrinsics: list[Intrinsics], texture: TextureConfig, subject: SubjectConfig,
               near: float) -> Path:
    """Write sources/live (replaced whole) from a sources folder (`sources.write_sources`: its depth maps, masks,
    images and subject layer). world_c2w [N, 4, 4]: the frames' cameras in the frame of transforms.json;
    average_pose [4, 4], scale: the normalisation (world = average_pose @ (normalised / scale)); the sources'
    depths are normalised; near: the NDC near plane (normalised), whose disparities visibility is tested in."""
    sources = Path(sources)
    info = read_json(sources / "sources.json")
    names, times = info["names"], info["times"]
    layer = subject.layer and SubjectLayer.present(sources)
    centroids = ({f["name"]: {s["id"]: s["centroid"] for s in f["subjects"]}
                  for f in read_json(sources / SUBJECT / "subject.json")["frames"]} if layer else {})
    pose = np.asarray(average_pose, dtype=np.float64)
    tmp = partial_folder(sources, LIVE)
    frames = []
    for j, name in enumerate(names):
        intr = frame_intrinsics[j]
        maps = np.load(sources / "maps" / f"{name}.npz")
        depth = torch.from_numpy(maps["depth"].astype(np.float32))
        moving = torch.from_numpy(read_mask(sources / "masks" / f"{name}.png"))
        baked = np.load(sources / SUBJECT / f"{name}.npz") if layer else None
        on_subject = (torch.from_numpy(baked["alpha"].astype(np.float32) > 0) if baked is not None
                      else torch.zeros_like(moving))
        block_subject = None
        if baked is not None and bool(on_subject.any()):
            rows, cols = np.flatnonzero(on_subject.any(1).numpy()), np.flatnonzero(on_subject.any(0).numpy())
            y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
            y0, x0 = max(0, min(y0, y1 - 2)), max(0, min(x0, x1 - 2))  # at least 2 x 2: one grid cell
            y1, x1 = max(y1, y0 + 2), max(x1, x0 + 2)
            box = (slice(y0, y1), slice(x0, x1))
            s_depth = torch.from_numpy(baked["depth"].astype(np.float32))[box]
            block_subject = {"box": (int(x0), int(y0), int(x1 - x0), int(y1 - y0)), "depth": s_depth.numpy() / scale,
                             "alpha": baked["alpha"].astype(np.float32)[box], "label": baked["label"][box],
                             "kept": grid_kept(on_subject[box], s_depth, subject.edge_step)}
        static = grid_kept(static_pixels(depth, moving, texture.mask_dilate_px), depth, EDGE_STEP)
        sharp = (tx.sharpness(torch.from_numpy(maps["blur"].astype(np.float32)), texture.blur_px).numpy()
                 if "blur" in maps else np.ones(depth.shape, np.float32))
        weight = static_weight(moving.numpy(), texture.mask_dilate_px)
        mover = grid_kept(moving_pixels(depth, moving, on_subject), depth, EDGE_STEP)
        d = depth.numpy()
        world_depth = np.where(np.isfinite(d) & (d > 0), d / scale, 0.0)
        data = encode_frame(world_depth, static, mover, weight, sharp, read_rgb(sources / "images" / f"{name}.png"),
                            block_subject)
        (tmp / f"{name}.bin").write_bytes(data)
        world = {str(k): (pose @ np.append(np.asarray(c) / scale, 1.0))[:3].tolist()
                 for k, c in centroids.get(name, {}).items()}
        frames.append({"name": name, "time": float(times[j]), "file": f"{name}.bin", "bytes": len(data),
                       "c2w": np.asarray(world_c2w[j], dtype=np.float64).reshape(-1).tolist(),
                       "fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy,
                       "subject": block_subject is not None, "centroids": world})
    write_json(tmp / "live.json", {
        "step": info["step"], "size": [frame_intrinsics[0].width, frame_intrinsics[0].height],
        "typical_depth": float(info.get("typical_depth") or 1.0) / scale, "meshes": MESHES,
        "occlusion_tolerance": subject.occlusion_tolerance, "frames": frames,
        "texture": {"candidates": CANDIDATES, "blend": texture.blend, "depth_tolerance": texture.depth_tolerance,
                    "near": near / scale, "resolution_weight": texture.resolution_weight,
                    "hidden_penalty": tx.HIDDEN_PENALTY, "inside_ramp_px": tx.INSIDE_RAMP_PX},
        "bytes": sum(f["bytes"] for f in frames)})
    return replace_folder(tmp, sources / LIVE)
