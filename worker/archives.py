"""What a frames-plus-poses zip must be, read from its central directory alone (nothing is unpacked): the
API checks an upload with it before accepting the scene, the worker again before unpacking it."""
from __future__ import annotations

import shutil
import stat
import zipfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from nsff_core.prepare.options import PrepareOptions

MAX_ENTRIES = 100_000
MAX_BYTES = 64 * 1024**3  # unpacked
# frames (PNG, JPEG) barely compress and poses are small: an entry of over 1 MiB that expands more than this
# is a zip bomb, not a capture
MAX_RATIO = 100
RATIO_FLOOR_BYTES = 1024**2
POSE_FILES = ("transforms.json", "poses_bounds.npy")
MIN_FRAMES = PrepareOptions.min_frames
MAX_POSE_FILE_BYTES = 64 * 1024**2  # a transforms.json of 100,000 frames is about 60 MB
DISK_MARGIN_BYTES = 256 * 1024**2  # left free after unpacking, for the scene's own outputs to start


@dataclass
class ArchiveProblem(Exception):
    code: str  # invalid_archive, archive_too_large, no_poses, too_few_frames, disk_full
    message: str  # what is wrong
    hint: str  # what to do

    def __str__(self) -> str:
        return f"{self.message}; {self.hint}"


def _bad_name(name: str) -> bool:
    p = PurePosixPath(name.replace("\\", "/"))
    return p.is_absolute() or ".." in p.parts or (len(name) > 1 and name[1] == ":")


def _check_frames_listed(z: zipfile.ZipFile, pose_file: str) -> None:
    """The pose file lists at least MIN_FRAMES frames (what prepare needs), read without unpacking."""
    import io
    import json

    import numpy as np

    info = z.getinfo(pose_file)
    if info.file_size > MAX_POSE_FILE_BYTES:
        raise ArchiveProblem("invalid_archive", f"{pose_file} is {info.file_size} bytes, over "
                             f"{MAX_POSE_FILE_BYTES // 1024**2} MiB", "give the poses of the frames in the zip only")
    try:
        if pose_file.endswith(".json"):
            frames = json.loads(z.read(info)).get("frames")
            n = len(frames) if isinstance(frames, list) else None
        else:
            arr = np.load(io.BytesIO(z.read(info)), allow_pickle=False)
            n = arr.shape[0] if arr.ndim == 2 else None
    except (ValueError, AttributeError, OSError, zipfile.BadZipFile, EOFError) as e:
        raise ArchiveProblem("invalid_archive", f"{pose_file} cannot be read ({e})",
                             "write it again (nerfstudio's transforms.json or LLFF's poses_bounds.npy)") from None
    if n is None:
        raise ArchiveProblem("invalid_archive", f"{pose_file} lists no frames (a transforms.json needs a 'frames' "
                             "list; poses_bounds.npy one row per frame)", "write the poses of the zip's frames")
    if n < MIN_FRAMES:
        raise ArchiveProblem("too_few_frames", f"{pose_file} lists {n} frame{'s' * (n != 1)}; a scene needs at "
                             f"least {MIN_FRAMES}", "zip more frames of the capture, with their poses")


def check(path: Path, unpack_to: Path | None = None) -> list[zipfile.ZipInfo]:
    """The archive's entries, or ArchiveProblem: not a zip, empty, too many entries or bytes, an entry that
    expands over MAX_RATIO times, a name that leaves the archive (absolute, `..`) or a link, no
    transforms.json / poses_bounds.npy at the top or in one top folder, one that lists under MIN_FRAMES frames, an
    entry whose data does not match the directory (every entry is read through, nothing written), or (with
    `unpack_to`) not enough free disk there to unpack it."""
    try:
        with zipfile.ZipFile(path) as z:
            infos = z.infolist()
    except (zipfile.BadZipFile, OSError) as e:
        raise ArchiveProblem("invalid_archive", f"the upload is not a readable zip ({e})",
                             "upload a .zip of the frames with transforms.json or poses_bounds.npy") from None
    files = [i for i in infos if not i.is_dir()]
    if not files:
        raise ArchiveProblem("invalid_archive", "the zip is empty",
                             "zip the frames folder with its transforms.json or poses_bounds.npy")
    total = sum(i.file_size for i in infos)
    if len(infos) > MAX_ENTRIES or total > MAX_BYTES:
        raise ArchiveProblem("archive_too_large", f"the archive unpacks to {len(infos)} files, "
                             f"{total / 1024**3:.1f} GiB; the limit is {MAX_ENTRIES} files, "
                             f"{MAX_BYTES / 1024**3:.0f} GiB", "upload fewer or smaller frames")
    for i in files:
        if i.file_size > RATIO_FLOOR_BYTES and i.file_size > MAX_RATIO * max(i.compress_size, 1):
            raise ArchiveProblem("archive_too_large", f"the entry {i.filename!r} expands from {i.compress_size} to "
                                 f"{i.file_size} bytes, over {MAX_RATIO} times: frames and poses never compress so "
                                 "far", "zip the frames themselves (PNG or JPEG) with their poses")
    for i in infos:
        if _bad_name(i.filename):
            raise ArchiveProblem("invalid_archive", f"the archive entry {i.filename!r} points outside the archive",
                                 "zip the frames folder itself, with relative paths")
        if stat.S_ISLNK(i.external_attr >> 16):
            raise ArchiveProblem("invalid_archive", f"the archive entry {i.filename!r} is a symbolic link",
                                 "zip the files themselves, not links to them")
    names = {PurePosixPath(i.filename) for i in files}
    tops = {p.parts[0] for p in names if len(p.parts) > 1}
    poses = [str(c) for f in POSE_FILES for c in (PurePosixPath(f), *(PurePosixPath(t, f) for t in tops))
             if c in names]
    if not poses:
        raise ArchiveProblem("no_poses", "the archive holds no transforms.json or poses_bounds.npy at its top or in "
                             "its top folder", "put the frames and transforms.json (or poses_bounds.npy) at the top "
                             "of the zip")
    with zipfile.ZipFile(path) as z:
        _check_frames_listed(z, poses[0])
        try:
            damaged = z.testzip()  # every entry read through: its size and CRC against the directory's
        except Exception as e:  # noqa: BLE001 - a damaged stream fails in many ways (zlib, struct, EOF)
            damaged = f"({type(e).__name__}: {e})"
    if damaged:
        raise ArchiveProblem("invalid_archive", f"the archive entry {damaged} is damaged: its data does not match "
                             "the zip's directory (size or checksum)", "zip the frames again and upload the new zip")
    if unpack_to is not None:
        free = shutil.disk_usage(unpack_to).free
        if free < total + DISK_MARGIN_BYTES:
            raise ArchiveProblem("disk_full", f"unpacking the archive needs {total / 1024**3:.2f} GiB and the "
                                 f"worker's disk has {free / 1024**3:.2f} GiB free", "the server's administrator "
                                 "must free disk space; then retry the scene")
    return infos
