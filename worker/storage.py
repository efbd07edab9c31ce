"""Artifact storage: one prefix per scene and per render, in a local folder (the default, or any volume the API
and the workers share) or in an S3 bucket (`BULLETTIME_STORAGE=s3://BUCKET/PREFIX`; endpoint and credentials
from the standard AWS variables), so API and workers need share nothing but the network.

Keys are POSIX paths under the root: `scenes/ID/upload/...` (what the user sent), `scenes/ID/scene/...` (the
prepared scene), `scenes/ID/run/...` (training), `renders/ID/...`. Artifacts are never overwritten: a file
lands by temp file + rename in a folder, by a conditional put (If-None-Match: *) in a bucket. A stage works
in a local folder (`workdir`): the storage folder itself, or with a bucket a scratch copy pulled before and
pushed after (and meanwhile, `sync`: training's checkpoints as they are written).
"""
from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

S3_SCHEME = "s3://"
PART_BYTES = 8 * 1024**2  # one multipart part in memory at a time: an upload's RSS stays flat


def scene_key(scene_id: str) -> str:
    return f"scenes/{scene_id}"


def upload_key(scene_id: str) -> str:
    """What the user sent, kept as sent: a clip, or a frames-plus-poses archive."""
    return f"scenes/{scene_id}/upload"


def prepared_key(scene_id: str) -> str:
    return f"scenes/{scene_id}/scene"


def run_key(scene_id: str) -> str:
    return f"scenes/{scene_id}/run"


def moment_key(scene_id: str) -> str:
    """A trained run's frozen moments for the shot designer (nsff_core.moment: run/sources/moment)."""
    return f"{run_key(scene_id)}/sources/moment"


def live_key(scene_id: str) -> str:
    """A trained run's baked geometry for the page's live player (nsff_core.live_scene: run/sources/live)."""
    return f"{run_key(scene_id)}/sources/live"


def render_key(render_id: str) -> str:
    return f"renders/{render_id}"


def record_key(kind: str, rid: str) -> str:
    """The folder of everything a scene or render record keeps in storage."""
    return {"scene": scene_key, "render": render_key}[kind](rid)


def is_object_store(location: str | Path) -> bool:
    return str(location).startswith(S3_SCHEME)


def open_storage(location: str | Path, scratch: str | Path) -> Storage:
    """The storage at `location`: a folder, or `s3://BUCKET[/PREFIX]` with a local `scratch` folder for the
    stages' working copies."""
    if is_object_store(location):
        bucket, _, prefix = str(location)[len(S3_SCHEME):].partition("/")
        if not bucket:
            raise ValueError(f"storage {location!r} names no bucket: use s3://BUCKET/PREFIX")
        return S3Storage(bucket, prefix.strip("/"), Path(scratch))
    return LocalStorage(location)


class Storage:
    """What both backends offer; keys as above."""

    def put_file(self, key: str, src: Path, *, move: bool = False) -> None:
        """Store the finished file `src` at `key` (FileExistsError if there is one: never overwritten);
        `move` lets a local store take the file itself."""
        raise NotImplementedError

    def put_bytes(self, key: str, data: bytes) -> None:
        """Store `data` at `key`; FileExistsError if there is one."""
        raise NotImplementedError

    def read_bytes(self, key: str) -> bytes:
        """FileNotFoundError if there is no such object."""
        raise NotImplementedError

    def size(self, key: str) -> int | None:
        """Bytes of the object at `key`, None when there is none."""
        raise NotImplementedError

    def local_file(self, key: str) -> Path | None:
        """The object as a local file, where the store is a folder (else None: read it with `read_range`)."""
        return None

    def read_range(self, key: str, start: int, end: int) -> Iterator[bytes]:
        """Bytes start..end (inclusive) of the object at `key`, in chunks."""
        raise NotImplementedError

    def keys(self, prefix: str) -> list[str]:
        """Every key under the folder `prefix` (sorted)."""
        raise NotImplementedError

    def bytes_under(self, prefix: str) -> int:
        """The bytes stored under the folder `prefix` (what a tenant's quota counts)."""
        raise NotImplementedError

    def delete_prefix(self, prefix: str) -> None:
        raise NotImplementedError

    def move_prefix(self, src: str, dst: str) -> None:
        """Everything under `src` moved under `dst` (which must be empty)."""
        raise NotImplementedError

    def workdir(self, prefix: str, *, pull: bool, push: bool) -> contextlib.AbstractContextManager[Path]:
        """A local folder holding `prefix` for a stage: pulled from the store first (`pull`), its new or
        changed files pushed back when the block ends without an exception (`push`)."""
        raise NotImplementedError

    def sync(self, folder: Path, last: tuple[str, ...] = ()) -> None:
        """Push what changed in a `workdir` folder now (training's checkpoints, during the stage); files under
        the folders `last` go after the rest (a checkpoint after the log it ends, so that a host lost between
        the two leaves a log that reaches the newest stored checkpoint)."""

    def temp_path(self, suffix: str = "") -> Path:
        """A fresh local path for a file being received (an upload), removed by `sweep_tmp` if left behind: in
        the storage folder's own tmp (same filesystem, so `put_file(move=True)` is a rename), or in a bucket's
        local scratch (it is probed there, then put in the bucket)."""
        self.tmp_dir.mkdir(parents=True, exist_ok=True)
        return self.tmp_dir / f"{uuid.uuid4().hex}{suffix}"

    def sweep_tmp(self, older_than_s: float = 86400) -> int:
        """Remove temp files a crashed process left (an upload cut off by an API restart)."""
        n, cutoff = 0, time.time() - older_than_s
        self.tmp_dir.mkdir(parents=True, exist_ok=True)
        for p in self.tmp_dir.iterdir():
            if p.is_file() and p.stat().st_mtime < cutoff:
                p.unlink(missing_ok=True)
                n += 1
        return n

    def check(self) -> str:
        """The word ok, or why the storage cannot be written (for /readyz)."""
        raise NotImplementedError

    tmp_dir: Path

    # the layout, through whichever store
    def delete_scene(self, scene_id: str) -> None:
        self.delete_prefix(scene_key(scene_id))

    def delete_render(self, render_id: str) -> None:
        self.delete_prefix(render_key(render_id))


class LocalStorage(Storage):
    def __init__(self, root: str | Path):
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        self.tmp_dir = self.root / "tmp"

    def path(self, key: str) -> Path:
        return self.root / key

    def put_file(self, key: str, src: Path, *, move: bool = False) -> None:
        final = self.path(key)
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists():
            raise FileExistsError(f"{final} already exists; artifacts are never overwritten")
        if move:
            os.replace(src, final)  # src lies in tmp_dir, on the same filesystem: atomic
            return
        tmp = final.with_name(f".{final.name}.{uuid.uuid4().hex}.tmp")
        shutil.copyfile(src, tmp)
        os.replace(tmp, final)

    def put_bytes(self, key: str, data: bytes) -> None:
        final = self.path(key)
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists():
            raise FileExistsError(f"{final} already exists; artifacts are never overwritten")
        tmp = final.with_name(f".{final.name}.{uuid.uuid4().hex}.tmp")
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)

    def read_bytes(self, key: str) -> bytes:
        return self.path(key).read_bytes()

    def size(self, key: str) -> int | None:
        p = self.path(key)
        return p.stat().st_size if p.is_file() else None

    def local_file(self, key: str) -> Path | None:
        p = self.path(key)
        return p if p.is_file() else None

    def read_range(self, key: str, start: int, end: int) -> Iterator[bytes]:
        with open(self.path(key), "rb") as f:
            f.seek(start)
            left = end - start + 1
            while left > 0 and (chunk := f.read(min(left, 1024**2))):
                left -= len(chunk)
                yield chunk

    def keys(self, prefix: str) -> list[str]:
        base = self.path(prefix)
        if not base.is_dir():
            return []
        return sorted(p.relative_to(self.root).as_posix() for p in base.rglob("*") if p.is_file())

    def bytes_under(self, prefix: str) -> int:
        base = self.path(prefix)
        return sum(p.stat().st_size for p in base.rglob("*") if p.is_file()) if base.is_dir() else 0

    def delete_prefix(self, prefix: str) -> None:
        shutil.rmtree(self.path(prefix), ignore_errors=True)

    def move_prefix(self, src: str, dst: str) -> None:
        self.path(dst).parent.mkdir(parents=True, exist_ok=True)
        os.replace(self.path(src), self.path(dst))

    @contextlib.contextmanager
    def workdir(self, prefix: str, *, pull: bool, push: bool) -> Iterator[Path]:
        d = self.path(prefix)  # the stage works in the storage folder itself: nothing to copy
        d.mkdir(parents=True, exist_ok=True)
        yield d

    def check(self) -> str:
        return "ok" if self.root.is_dir() and os.access(self.root, os.W_OK) else f"{self.root} is not a writable folder"


# tries of each store request: botocore's "standard" retries (exponential backoff with jitter) take transient
# errors (5xx, InternalError, SlowDown and other throttling, dropped connections) again; only a lasting one
# reaches the API (503) or fails a job's stage, with the store's own message
S3_ATTEMPTS = 8


def store_failure(exc: BaseException) -> str | None:
    """What a lasting object-store failure says (the store's code and message, after every retry), or None
    for any other exception: the API answers it 503, naming it, instead of a 500 and a traceback."""
    if not type(exc).__module__.startswith("botocore"):
        return None
    err = getattr(exc, "response", {}).get("Error", {}) if hasattr(exc, "response") else {}
    return f"{err.get('Code', type(exc).__name__)}: {err.get('Message') or exc}"


class S3Storage(Storage):
    def __init__(self, bucket: str, prefix: str, scratch: Path):
        import boto3  # only where a bucket is the store
        from botocore.config import Config

        # endpoint, region and credentials: AWS_ENDPOINT_URL, AWS_DEFAULT_REGION, AWS_ACCESS_KEY_ID, ...
        self.client = boto3.client("s3", config=Config(retries={"max_attempts": S3_ATTEMPTS, "mode": "standard"}))
        self.bucket, self.prefix = bucket, prefix
        self.scratch = Path(scratch)
        self.tmp_dir = self.scratch / "tmp"
        self._pushed: dict[Path, dict[str, tuple[int, int]]] = {}  # workdir -> {relative path: (size, mtime)}
        self._prefixes: dict[Path, str] = {}

    def __repr__(self) -> str:
        return f"s3://{self.bucket}/{self.prefix}"

    def make_bucket(self) -> bool:
        """Create the bucket if it does not exist (a deployment's first start); True if this call made it."""
        from botocore.exceptions import ClientError

        try:
            self.client.head_bucket(Bucket=self.bucket)
            return False
        except ClientError as e:
            if e.response["Error"]["Code"] not in ("404", "NoSuchBucket", "NotFound"):
                raise
        try:
            self.client.create_bucket(Bucket=self.bucket)
        except ClientError as e:  # made meanwhile by another starting service
            if e.response["Error"]["Code"] not in ("BucketAlreadyOwnedByYou", "BucketAlreadyExists"):
                raise
            return False
        return True

    def _key(self, key: str) -> str:
        return f"{self.prefix}/{key}" if self.prefix else key

    @contextlib.contextmanager
    def _never_overwritten(self, key: str) -> Iterator[None]:
        """A conditional put the store refused (an object is there already) as FileExistsError."""
        from botocore.exceptions import ClientError

        try:
            yield
        except ClientError as e:
            if e.response.get("Error", {}).get("Code") in ("PreconditionFailed", "412"):
                raise FileExistsError(f"{self!r}/{key} already exists; artifacts are never overwritten") from None
            raise

    def _put(self, key: str, src: Path, *, overwrite: bool) -> None:
        """A multipart upload, one part in memory at a time; conditional (If-None-Match: *) unless `overwrite`."""
        cond = {} if overwrite else {"IfNoneMatch": "*"}
        k = self._key(key)
        with self._never_overwritten(key):
            if src.stat().st_size <= PART_BYTES:
                self.client.put_object(Bucket=self.bucket, Key=k, Body=src.read_bytes(), **cond)
                return
            up = self.client.create_multipart_upload(Bucket=self.bucket, Key=k)["UploadId"]
            try:
                parts = []
                with open(src, "rb") as f:
                    while chunk := f.read(PART_BYTES):
                        n = len(parts) + 1
                        etag = self.client.upload_part(Bucket=self.bucket, Key=k, UploadId=up, PartNumber=n,
                                                       Body=chunk)["ETag"]
                        parts.append({"ETag": etag, "PartNumber": n})
                self.client.complete_multipart_upload(Bucket=self.bucket, Key=k, UploadId=up,
                                                      MultipartUpload={"Parts": parts}, **cond)
            except BaseException:
                with contextlib.suppress(Exception):
                    self.client.abort_multipart_upload(Bucket=self.bucket, Key=k, UploadId=up)
                raise

    def put_file(self, key: str, src: Path, *, move: bool = False) -> None:
        self._put(key, src, overwrite=False)
        if move:
            src.unlink(missing_ok=True)

    def put_bytes(self, key: str, data: bytes) -> None:
        with self._never_overwritten(key):
            self.client.put_object(Bucket=self.bucket, Key=self._key(key), Body=data, IfNoneMatch="*")

    def read_bytes(self, key: str) -> bytes:
        from botocore.exceptions import ClientError

        try:
            return self.client.get_object(Bucket=self.bucket, Key=self._key(key))["Body"].read()
        except ClientError as e:
            if e.response.get("Error", {}).get("Code") in ("NoSuchKey", "404"):
                raise FileNotFoundError(f"{self!r}/{key}") from None
            raise

    def size(self, key: str) -> int | None:
        from botocore.exceptions import ClientError

        try:
            return int(self.client.head_object(Bucket=self.bucket, Key=self._key(key))["ContentLength"])
        except ClientError as e:
            if e.response.get("Error", {}).get("Code") in ("NoSuchKey", "404", "NotFound"):
                return None
            raise

    def read_range(self, key: str, start: int, end: int) -> Iterator[bytes]:
        body = self.client.get_object(Bucket=self.bucket, Key=self._key(key), Range=f"bytes={start}-{end}")["Body"]
        try:
            yield from body.iter_chunks(1024**2)
        finally:
            body.close()

    def _listing(self, prefix: str) -> Iterator[dict]:
        full = self._key(prefix.rstrip("/") + "/")
        for page in self.client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=full):
            yield from page.get("Contents", [])

    def keys(self, prefix: str) -> list[str]:
        cut = len(self._key(""))
        return sorted(o["Key"][cut:] for o in self._listing(prefix))

    def bytes_under(self, prefix: str) -> int:
        return sum(o["Size"] for o in self._listing(prefix))

    def delete_prefix(self, prefix: str) -> None:
        ks = self.keys(prefix)
        for i in range(0, len(ks), 1000):
            self.client.delete_objects(Bucket=self.bucket, Delete={
                "Objects": [{"Key": self._key(k)} for k in ks[i:i + 1000]], "Quiet": True})

    def move_prefix(self, src: str, dst: str) -> None:
        for k in self.keys(src):
            new = dst + k[len(src):]
            self.client.copy_object(Bucket=self.bucket, Key=self._key(new),
                                    CopySource={"Bucket": self.bucket, "Key": self._key(k)})
        self.delete_prefix(src)

    @contextlib.contextmanager
    def workdir(self, prefix: str, *, pull: bool, push: bool) -> Iterator[Path]:
        d = Path(tempfile.mkdtemp(prefix="stage-", dir=self._scratch_dir())) / Path(prefix).name
        d.mkdir()
        try:
            if pull:
                for k in self.keys(prefix):
                    dest = d / k[len(prefix) + 1:]
                    dest.parent.mkdir(parents=True, exist_ok=True)
                    self.client.download_file(self.bucket, self._key(k), str(dest))
            self._prefixes[d] = prefix
            self._pushed[d] = self._snapshot(d)  # what the store holds already
            yield d
            if push:
                self.sync(d)
        finally:
            self._prefixes.pop(d, None)
            self._pushed.pop(d, None)
            shutil.rmtree(d.parent, ignore_errors=True)  # scratch is cleaned after every stage

    def _scratch_dir(self) -> Path:
        self.scratch.mkdir(parents=True, exist_ok=True)
        return self.scratch

    @staticmethod
    def _snapshot(d: Path) -> dict[str, tuple[int, int]]:
        out = {}
        for p in d.rglob("*"):
            if p.is_file() and not p.name.startswith("."):  # dot files are writes in progress
                st = p.stat()
                out[p.relative_to(d).as_posix()] = (st.st_size, st.st_mtime_ns)
        return out

    def sync(self, folder: Path, last: tuple[str, ...] = ()) -> None:
        """Mirror the workdir into its prefix: new and changed files up (a stage's own, so a changed one,
        like log.jsonl, replaces its earlier copy), files the stage removed (older checkpoints) deleted."""
        prefix, before = self._prefixes[folder], self._pushed[folder]
        now = self._snapshot(folder)
        for rel, sig in sorted(now.items(), key=lambda kv: (kv[0].startswith(last), kv[0])):
            if before.get(rel) != sig:
                self._put(f"{prefix}/{rel}", folder / rel, overwrite=True)
        gone = [rel for rel in before if rel not in now]
        if gone:
            self.client.delete_objects(Bucket=self.bucket, Delete={
                "Objects": [{"Key": self._key(f"{prefix}/{rel}")} for rel in gone], "Quiet": True})
        self._pushed[folder] = now

    def check(self) -> str:
        from botocore.exceptions import BotoCoreError, ClientError

        try:
            self.client.head_bucket(Bucket=self.bucket)
            return "ok"
        except (BotoCoreError, ClientError) as e:
            return f"bucket {self.bucket} unreachable: {e}"
