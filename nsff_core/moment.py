"""A frozen moment as coloured 3D points: what a shot designer draws so a studio sees the scene and its subject.

Baked from a run's source frames (`sources`: each frame's rendered depth, its pixels, its motion mask), in the frame
of the scene's transforms.json, as the textured renders lift the clip's pixels:
    static layer   every source frame's pixels outside its (grown) motion mask, lifted by its depth, thinned to
                   one point per voxel of about a pixel's footprint at the scene's typical depth, then each frame's
                   own pixels added where no point covers them from its camera (`fill_holes`: the capture's ends,
                   seen by few frames); where prepare found the subject, a point any frame saw as the subject
                   dropped (`seen_as_subject`)
    dynamic layer  at frame n's time: frame n's pixels inside its motion mask, lifted by its depth (the subject
                   layer's silhouette and placed depth where the sources have one, `subject.layer`); between frames
                   n and n+1 (`BETWEEN` moments each), the nearer frame's moving points carried there by the run's
                   scene flow (`carry`), as NSFF renders a time between frames
Depths are median-filtered and depth edges dropped (`smooth_depth`): the surface render blends foreground and
background there and would leave a trail of points between them.

Written beside the sources (`write_moment`):
    sources/moment/moment.json        the step, the frames' names and times, each layer's file and point count
    sources/moment/static.bin         one block
    sources/moment/dynamic/NAME.bin   one block per frame; NAME+K.bin the K-th moment after it (K = 1..BETWEEN)
A block (little-endian, every part 4-byte aligned, so blocks can be sent back to back and read in place):
    magic b"BTM1", u8 layer (0 static, 1 dynamic), 3 bytes zero, u32 count N, f32 origin [3], f32 step [3],
    f32 time; i16 positions [N, 3] (world = origin + step * (q + 32768)); zero pad to 4; u8 colours [N, 3]
    (sRGB); zero pad to 4.
"""
from __future__ import annotations

import struct
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from nsff_core.cameras import Intrinsics, pixel_grid, project
from nsff_core.files import partial_folder, read_json, replace_folder, write_json
from nsff_core.images import grow_mask, read_mask, read_rgb
from nsff_core.subject.layer import SILHOUETTES, SUBJECT
from nsff_core.subject.placement import lift_pixels

MOMENT = "moment"  # the folder in a run's sources
MAGIC = b"BTM1"
STATIC, DYNAMIC = 0, 1
_HEADER = struct.Struct("<4sB3xI3f3ff")  # 40 bytes
STATIC_POINTS = 200_000  # the static layer's cap: with a dynamic layer, a few MB that a laptop draws at 60 fps
DYNAMIC_POINTS = 50_000  # one frame's cap
EDGE_TOLERANCE = 0.05  # relative depth step to a neighbour that makes a pixel a depth edge
VOXEL_PX = 1.5  # the static layer's voxel: this many pixels' footprint at the scene's typical depth
POINT_PX = 2  # the designer draws a static point 2 px wide: a frame's pixel is a hole when no point covers it so
SUBJECT_TOLERANCE = 0.2  # a static point this far behind a frame's subject (relative depth) is behind it, kept: the
# placement is 15-20% off in its worst frames (docs/designer.md)
BETWEEN = 3  # moments baked between two frames: the designer's slider (steps of 0.01) finds one within 1/8 frame
# carry(points [N, 3], n, direction +1 / -1, alpha) -> points [N, 3]: frame n's points moved the share alpha of the
# way to frame n + direction by the scene flow (world units of transforms.json)
Carry = Callable[[np.ndarray, int, int, float], np.ndarray]


def lift(depth: np.ndarray, c2w: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Pixel centres lifted to 3D: depth [H, W] along the camera's -z axis (OpenGL), c2w [4, 4] -> points [H, W, 3]
    in c2w's frame."""
    return lift_pixels(pixel_grid(intr.width, intr.height), depth, c2w, intr)


def depth_edges(depth: np.ndarray, tolerance: float = EDGE_TOLERANCE) -> np.ndarray:
    """[H, W] bool: pixels whose depth differs from a 4-neighbour's by more than `tolerance` of the smaller one
    (both sides of a step are marked)."""
    d = depth.astype(np.float64)
    edge = np.zeros(d.shape, bool)
    down = np.abs(d[1:] - d[:-1]) > tolerance * np.minimum(d[1:], d[:-1])
    edge[1:] |= down
    edge[:-1] |= down
    across = np.abs(d[:, 1:] - d[:, :-1]) > tolerance * np.minimum(d[:, 1:], d[:, :-1])
    edge[:, 1:] |= across
    edge[:, :-1] |= across
    return edge


def thin_to_voxels(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one point per occupied voxel of side `voxel` (the first point that falls in it), ascending:
    points [P, 3]."""
    if not len(points):
        return np.zeros(0, np.int64)
    keys = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(first)


def encode_block(layer: int, points: np.ndarray, colours: np.ndarray, time: float = 0.0) -> bytes:
    """One block (module docstring): points [N, 3] float, colours [N, 3] uint8."""
    n = len(points)
    lo = points.min(0) if n else np.zeros(3)
    hi = points.max(0) if n else np.ones(3)
    step = np.maximum(hi - lo, 1e-9) / 65535.0
    q = (np.rint((points - lo) / step) - 32768).clip(-32768, 32767).astype("<i2") if n else np.zeros((0, 3), "<i2")
    pos = q.tobytes()
    col = np.ascontiguousarray(colours, np.uint8).tobytes()
    pad = lambda b: b + b"\0" * (-len(b) % 4)  # noqa: E731
    return _HEADER.pack(MAGIC, layer, n, *map(float, lo), *map(float, step), float(time)) + pad(pos) + pad(col)


def decode_blocks(data: bytes) -> list[dict]:
    """Blocks back to back -> [{layer, time, points [N, 3] float32, colours [N, 3] uint8}] (what the page reads)."""
    out, at = [], 0
    while at < len(data):
        magic, layer, n, *rest = _HEADER.unpack_from(data, at)
        if magic != MAGIC:
            raise ValueError(f"not a moment block at byte {at}")
        origin, step, time = np.array(rest[:3]), np.array(rest[3:6]), rest[6]
        at += _HEADER.size
        q = np.frombuffer(data, "<i2", 3 * n, at).reshape(n, 3)
        at += 6 * n + (-6 * n % 4)
        colours = np.frombuffer(data, np.uint8, 3 * n, at).reshape(n, 3)
        at += 3 * n + (-3 * n % 4)
        points = (origin + step * (q.astype(np.float64) + 32768)).astype(np.float32)
        out.append({"layer": layer, "time": time, "points": points, "colours": colours})
    return out


def smooth_depth(depth: np.ndarray, tolerance: float = EDGE_TOLERANCE) -> tuple[np.ndarray, np.ndarray]:
    """A rendered depth map [H, W] -> (its 5x5 median [H, W], usable [H, W] bool): a pixel is usable where its own
    depth is within `tolerance` of the median (not a lone flyer) and the median has no step there (`depth_edges`).
    The renders' depth is noisy pixel to pixel (on the real clips 10% of pixels are off their median by > 5%),
    which a step test on the raw map would take for edges nearly everywhere."""
    d = np.nan_to_num(depth.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    med = cv2.medianBlur(d, 5)
    ok = (med > 0) & (np.abs(d - med) <= tolerance * med) & ~depth_edges(med, tolerance)
    return med, ok


def _pixels(points: np.ndarray, c2w: np.ndarray, intr: Intrinsics
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Points [P, 3] seen by camera c2w -> (column [P], row [P] of the pixel each falls in, view-axis depth [P],
    in front of the camera [P] bool; a point behind it falls at (-1, -1), off the image)."""
    uv, z = project(points, c2w, intr.matrix())
    front = z > 1e-9
    col, row = np.floor(np.where(front[:, None], uv, -1.0)).astype(np.int64).T
    return col, row, z, front


def seen_as_subject(points: np.ndarray, world_c2w: np.ndarray, frame_intrinsics: list[Intrinsics],
                    subject_depths: list[np.ndarray | None], tolerance: float = SUBJECT_TOLERANCE) -> np.ndarray:
    """[P] bool: the points [P, 3] some frame saw as its subject: inside that frame's subject and not behind it
    (view-axis depth at most (1 + tolerance) x the subject's there). subject_depths: each frame's [H, W], in the
    points' units, inf where it has no subject (None: none in the frame). A wall point the subject passed in front
    of is behind it and kept; a piece of the subject that a frame's mask missed (lifted into the static layer from
    there) lies where other frames have the subject, and goes."""
    seen = np.zeros(len(points), bool)
    for c2w, intr, depth in zip(world_c2w, frame_intrinsics, subject_depths):
        if depth is None:  # no subject in that frame
            continue
        col, row, z, _ = _pixels(points, c2w, intr)
        idx = np.flatnonzero((col >= 0) & (row >= 0) & (col < intr.width) & (row < intr.height))
        d = depth[row[idx], col[idx]]
        seen[idx[np.isfinite(d) & (z[idx] <= (1 + tolerance) * d)]] = True
    return seen


def covered(points: np.ndarray, c2w: np.ndarray, intr: Intrinsics, px: int = POINT_PX) -> np.ndarray:
    """[H, W] bool: the pixels a camera sees covered by points [P, 3] drawn px x px (no depth test)."""
    col, row, _, front = _pixels(points, c2w, intr)
    col, row = col[front], row[front]
    out = np.zeros((intr.height, intr.width), bool)
    for du in range(px):
        for dv in range(px):
            ok = (col + du >= 0) & (row + dv >= 0) & (col + du < intr.width) & (row + dv < intr.height)
            out[row[ok] + dv, col[ok] + du] = True
    return out


def fill_holes(points: np.ndarray, colours: np.ndarray, world_c2w: np.ndarray, frame_intrinsics: list[Intrinsics],
               usable: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """The static points [P, 3] and colours [P, 3] with each frame's own pixels added where, seen from that frame's
    camera, no point covers them: usable[j] = (its static pixels [H, W] bool, its depth [H, W] in the points'
    units, colours [H, W, 3]). The thinned layer is sparse where few frames saw the scene (the capture's ends);
    this fills it from the frames that saw it, frame by frame (each sees the points the earlier ones added)."""
    pts, cols = [points], [colours]
    for c2w, intr, (static, depth, rgb) in zip(world_c2w, frame_intrinsics, usable):
        holes = static & ~covered(np.concatenate(pts), c2w, intr)
        pts.append(lift_pixels(pixel_grid(intr.width, intr.height)[holes], depth[holes], c2w, intr))
        cols.append(rgb[holes])
    return np.concatenate(pts), np.concatenate(cols)


def _frame(folder: Path, name: str):
    depth, ok = smooth_depth(np.load(folder / "maps" / f"{name}.npz")["depth"])
    rgb = read_rgb(folder / "images" / f"{name}.png")
    mask = read_mask(folder / "masks" / f"{name}.png")
    return depth, rgb, mask, ok


def _grown_depth(depth: np.ndarray, px: int) -> np.ndarray:
    """A subject's depth [H, W] (inf off it) grown by px pixels, each new pixel at the smallest depth within px of
    it: the silhouette grown as the static layer's mask is, for the pixels its outline misses. Its own pixels keep
    their depth (the smallest nearby would put the edges of a rounded subject in front of themselves)."""
    if px <= 0:
        return depth
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    grown = cv2.erode(depth.astype(np.float32), disc, borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
    return np.where(np.isfinite(depth), depth, grown)


def _baked_subject(folder: Path, name: str) -> tuple[np.ndarray, np.ndarray] | None:
    """The subject layer's (silhouette [H, W] bool, placed view-axis depth [H, W] normalised) in a frame, None where
    none is baked."""
    baked = folder / SUBJECT / f"{name}.npz"
    if not baked.is_file():
        return None
    layer = np.load(baked)
    return layer["alpha"].astype(np.float32) > 0.5, layer["depth"].astype(np.float32)


def write_moment(sources: str | Path, world_c2w: np.ndarray, scale: float, frame_intrinsics: list[Intrinsics],
                 mask_dilate_px: int = 3, far: float = 4.0, carry: Carry | None = None) -> Path:
    """Bake the frozen-moment layers of a run's sources folder into sources/moment (replaced whole). world_c2w
    [N, 4, 4]: the frames' cameras in the frame of transforms.json; scale: normalised units per world unit (the
    sources' depths are normalised); far: points beyond this many typical depths are dropped (the NDC far plane's
    background would stretch the view); carry: the scene flow, for the moments between frames (None: none)."""
    sources = Path(sources)
    info = read_json(sources / "sources.json")
    names, times = info["names"], info["times"]
    typical = float(info.get("typical_depth") or 1.0)
    tmp = partial_folder(sources, MOMENT)
    (tmp / "dynamic").mkdir()
    # about 4x the static cap in candidates before thinning, spread evenly over the frames
    pixels = sum(i.width * i.height for i in frame_intrinsics)
    stride = max(1, int(np.ceil(np.sqrt(pixels / (4 * STATIC_POINTS)))))
    static_pts, static_rgb, frames, moving_layers, subject_depths, usable = [], [], [], [], [], []
    found = (sources / SILHOUETTES).is_dir()
    for j, name in enumerate(names):
        intr = frame_intrinsics[j]
        depth, rgb, mask, ok = _frame(sources, name)
        ok &= depth < far * typical
        pts = lift(depth / scale, world_c2w[j], intr)
        # the subject where the shots draw it: its own silhouette at its placed depth (the fields' own depth
        # there would put it on the wall behind it); static points are tested against it only where prepare found
        # the subject (placed where the cameras aim or boxed): movers placed from motion masks alone are too often
        # at the wrong depth, and the wall they pass would go with them
        baked = _baked_subject(sources, name)
        baked = baked if found else None  # a layer baked without prepare's silhouettes holds no subject
        subject_depths.append(_grown_depth(np.where(baked[0], baked[1] / scale, np.inf), mask_dilate_px)
                              if baked else None)
        keep = ok & ~grow_mask(mask, mask_dilate_px)
        sub = np.zeros_like(keep)
        sub[stride // 2::stride, stride // 2::stride] = True
        static_pts.append(pts[keep & sub])
        static_rgb.append(rgb[keep & sub])
        usable.append((keep, (depth / scale).astype(np.float32), rgb))
        moving = ok & mask
        dp, dc = pts[moving], rgb[moving]
        if baked is not None:
            moving = baked[0]
            dp, dc = lift(np.where(moving, baked[1], 0) / scale, world_c2w[j], intr)[moving], rgb[moving]
        if len(dp) > DYNAMIC_POINTS:
            pick = np.linspace(0, len(dp) - 1, DYNAMIC_POINTS).astype(np.int64)
            dp, dc = dp[pick], dc[pick]
        moving_layers.append((dp, dc))
        (tmp / "dynamic" / f"{name}.bin").write_bytes(encode_block(DYNAMIC, dp, dc, times[j]))
        frames.append({"name": name, "time": float(times[j]), "points": int(len(dp)),
                       "file": f"dynamic/{name}.bin"})
    for j in range(len(names) - 1) if carry is not None else ():
        for k in range(1, BETWEEN + 1):
            alpha = k / (BETWEEN + 1)
            t = times[j] + alpha * (times[j + 1] - times[j])
            # from the nearer frame: frame j forward, or frame j + 1 backward
            src, direction, share = (j, 1, alpha) if alpha <= 0.5 else (j + 1, -1, 1 - alpha)
            dp, dc = moving_layers[src]
            dp = carry(dp, src, direction, share) if len(dp) else dp
            file = f"dynamic/{names[j]}+{k}.bin"
            (tmp / file).write_bytes(encode_block(DYNAMIC, dp, dc, t))
            frames.append({"name": names[src], "time": float(t), "points": int(len(dp)), "file": file})
    frames.sort(key=lambda f: f["time"])
    pts, rgb = np.concatenate(static_pts), np.concatenate(static_rgb)
    fx = float(np.median([i.fx for i in frame_intrinsics]))
    keep = thin_to_voxels(pts, VOXEL_PX * typical / scale / fx)
    pts, rgb = fill_holes(pts[keep], rgb[keep], world_c2w, frame_intrinsics, usable)
    keep = np.flatnonzero(~seen_as_subject(pts, world_c2w, frame_intrinsics, subject_depths))
    if len(keep) > STATIC_POINTS:
        keep = keep[np.linspace(0, len(keep) - 1, STATIC_POINTS).astype(np.int64)]
    (tmp / "static.bin").write_bytes(encode_block(STATIC, pts[keep], rgb[keep]))
    write_json(tmp / "moment.json", {"step": info["step"], "static": {"file": "static.bin", "points": int(len(keep))},
                                     "frames": frames})
    return replace_folder(tmp, sources / MOMENT)

