"""Stores on object storage: any fsspec URL (``s3://bucket/store``; ``gs://``, ``az://``... with their
fsspec package installed). A remote store has exactly a local store's layout and bytes.

Reading. The manifest is fetched when the store is opened. Table parts and shards are fetched whole
(one sequential read each), checked against the manifest's sha256 and size, and kept in a local
content-addressed cache (``$VTDATA_CACHE``, default ``~/.cache/vtdata``): every reader of a local store
(the loader's memory-mapped shards, Parquet footers by statistics, ``vtdata validate``) then reads them
unchanged, and since a part rewritten on the remote has another sha256 the cache is never stale.
``ds.image`` reads one JPEG with a ranged read at its recorded offset, never the whole shard. The cache
is bounded by ``$VTDATA_CACHE_BYTES`` (e.g. ``20G``; least recently used shards are removed first).

Writing. ``vtdata.Writer(URL)`` writes into a local staging folder; each time it publishes, the new
parts are uploaded under their final names and the manifest is put last (one PUT, which object storage
makes visible atomically): a reader never sees a manifest that names a missing part. Part names come
from the manifest's counters, so a part left unpublished by a killed run is overwritten by the next
run and is never named by any manifest. One writer per store: :class:`RemoteLock` creates
``.vtdata.lock`` with a conditional PUT (``If-None-Match: *``).

Credentials, endpoint and region come from the filesystem's own configuration (S3: the AWS environment
variables, ``AWS_PROFILE`` and ``~/.aws``, ``AWS_ENDPOINT_URL``); vtdex has no flags for secrets.

Why by hand and not fsspec's ``filecache::``/``simplecache::``: those key their cache by path (stale
after a store is rewritten at the same URL), do not check the manifest's sha256, and do not bound the
cache's size; the transfer itself is fsspec's.
"""

from __future__ import annotations

import errno
import hashlib
import os
import re
import secrets
import shutil
import socket
import time
from collections.abc import Callable
from pathlib import Path

from vtdata.store.files import json_bytes

_CHUNK = 8 << 20
_SIZE = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([KMGT]?)i?B?\s*$", re.I)
FAULT_ENV = "VTDATA_FAULT"
"""Fault injection for tests only: ``before-manifest`` ends the process (exit 137, as kill -9 would)
after a publishing's parts are uploaded and before its manifest is put; ``after-manifest-once`` raises an
OSError once, after a publishing's manifest PUT landed; ``task-dies-once:MARKER``
ends the first Ray ingest task's worker (:mod:`vtdata.ingest.cluster`); ``before-commit`` and
``after-commit`` end a transaction's process (exit 137) before its manifest is published and after
(before the retired files are removed) (:class:`vtdata.store.writer.Writer` with ``atomic=True``)."""


def fault(point: str) -> None:
    """End the process as kill -9 would (exit 137) when :data:`FAULT_ENV` names ``point`` (tests only)."""
    if os.environ.get(FAULT_ENV) == point:
        os._exit(137)


class RemoteError(OSError):
    """A remote store operation failed; the message is one line naming the URL and the cause."""


def is_url(path) -> bool:
    """Whether ``path`` names a remote store (``scheme://...``, other than ``file://``)."""
    text = str(path)
    return "://" in text and not text.startswith("file://")


def store_arg(text: str) -> str | Path:
    """A store given on the command line (argparse ``type``): a URL as given, else a path. The URL is
    checked where it is used (:func:`store_root`), so that a bad one is the command's one line."""
    return text if is_url(text) else Path(text)


def store_root(root: str | Path) -> str | Path:
    """A store's root as the store code uses it: a path, or a URL checked by :func:`check_url` with no
    trailing slash."""
    if not is_url(root):
        return Path(root)
    scheme, rest = str(root).split("://", 1)
    return check_url(f"{scheme}://{rest.rstrip('/')}")


def check_url(url: str) -> str:
    """``url`` if it names a place in a bucket (``scheme://BUCKET[/PREFIX]``), else a one-line :class:`RemoteError`:
    no bucket name, or a prefix that climbs (``..``) or holds empty or control characters."""
    scheme, _, rest = str(url).partition("://")
    bucket, _, prefix = rest.partition("/")
    if not bucket:
        raise RemoteError(f"{url}: no bucket name (expected {scheme}://BUCKET/PREFIX)")
    parts = prefix.rstrip("/").split("/") if prefix else []
    if any(p in ("", ".", "..") for p in parts) or any(ord(c) < 32 for c in str(url)):
        raise RemoteError(f"{url}: the prefix must be plain names separated by single '/' (no '..', '.', '//' or "
                          "control characters)")
    return url


def join(root: str | Path, name: str) -> str:
    """``root/name`` for a URL or a local path alike (as a string)."""
    return f"{store_root(root)}/{name}" if is_url(root) else str(Path(root) / name)


def filesystem(url: str):
    """``(fsspec filesystem, path inside it)`` of ``url``; a one-line :class:`RemoteError` when the URL's
    scheme has no filesystem installed."""
    import fsspec.core

    check_url(url)
    kwargs = {}
    if url.startswith(("s3://", "s3a://")):
        kwargs["use_listings_cache"] = False  # other processes write the store: a cached listing would hide their objects
        if os.environ.get("AWS_ENDPOINT_URL"):
            kwargs["endpoint_url"] = os.environ["AWS_ENDPOINT_URL"]  # botocore's own variable; also keys fsspec's instance cache
    try:
        return fsspec.core.url_to_fs(url, **kwargs)
    except (ImportError, ValueError) as exc:
        scheme = url.split("://", 1)[0]
        hint = " (pip install s3fs, or the vtdex[scale] extra)" if scheme in ("s3", "s3a") else ""
        raise RemoteError(f"{url}: no filesystem for {scheme}:// ({exc}){hint}") from None


def explain(url: str, what: str, exc: BaseException) -> RemoteError:
    """``exc`` of a remote ``what`` as one line naming ``url`` and what to check."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    if isinstance(exc, RemoteError):
        return exc
    if isinstance(exc, FileNotFoundError):
        why = "the bucket does not exist" if "bucket does not exist" in text.lower() else "no such object"
    elif isinstance(exc, PermissionError):
        why = (f"access denied ({text}); credentials come from the environment (AWS_ACCESS_KEY_ID and "
               "AWS_SECRET_ACCESS_KEY, AWS_PROFILE, ~/.aws)")
    else:
        why = (f"the storage cannot be reached or failed ({type(exc).__name__}: {text}); check AWS_ENDPOINT_URL "
               "and the network")
    return RemoteError(f"{url}: {what} failed: {why}")


def _call(url: str, what: str, fn: Callable):
    try:
        return fn()
    except Exception as exc:  # noqa: BLE001 (botocore and aiohttp errors are not OSErrors: one line for all)
        raise explain(url, what, exc) from None


def cat(url: str, start: int | None = None, end: int | None = None) -> bytes:
    """The bytes of the object at ``url`` (``[start, end)`` by one ranged read when given)."""
    fs, path = filesystem(url)
    return _call(url, "reading", lambda: fs.cat_file(path, start=start, end=end))


def read_optional(url: str) -> bytes | None:
    """The bytes at ``url``, None when the object does not exist (a missing bucket is an error)."""
    fs, path = filesystem(url)
    try:
        return fs.cat_file(path)
    except FileNotFoundError as exc:
        if "bucket does not exist" in str(exc).lower():
            raise explain(url, "reading", exc) from None
        return None
    except Exception as exc:  # noqa: BLE001
        raise explain(url, "reading", exc) from None


def put(url: str, data: bytes) -> None:
    fs, path = filesystem(url)
    _call(url, "writing", lambda: fs.pipe_file(path, data))


def upload(local: Path, url: str) -> None:
    fs, path = filesystem(url)
    _call(url, "uploading", lambda: fs.put_file(str(local), path))


def remove(url: str) -> None:
    fs, path = filesystem(url)
    try:
        fs.rm_file(path)
    except FileNotFoundError:
        pass
    except Exception as exc:  # noqa: BLE001
        raise explain(url, "removing", exc) from None


# -- the local cache ------------------------------------------------------------------------------------
def cache_root() -> Path:
    return Path(os.environ.get("VTDATA_CACHE") or Path.home() / ".cache" / "vtdata")


def parse_bytes(text: str, where: str) -> int:
    """``"20G"``, ``"512M"``, ``"1000000"`` as bytes (powers of 1024); ValueError naming ``where``."""
    m = _SIZE.match(str(text))
    if not m:
        raise ValueError(f"{where}: {text!r} is not a size (expected bytes, or a number with K, M, G or T)")
    return int(float(m[1]) * 1024 ** " KMGT".index((m[2] or " ").upper()))


def cache_limit() -> int | None:
    text = os.environ.get("VTDATA_CACHE_BYTES")
    return None if not text else parse_bytes(text, "VTDATA_CACHE_BYTES")


def _object_path(sha256: str, name: str) -> Path:
    if not re.fullmatch(r"[0-9a-f]{64}", sha256 or ""):
        raise ValueError(f"{name}: the manifest gives no valid sha256 ({sha256!r:.80}); a remote part is fetched by it")
    return cache_root() / "objects" / sha256[:2] / (sha256 + "".join(Path(name).suffixes[-1:]))


def fetch(url: str, sha256: str, size: int, limit: int | None = None) -> Path:
    """The local cached copy of the object at ``url`` whose manifest entry gives ``sha256`` and ``size``:
    downloaded whole if not cached yet, checked, then made visible by a rename (concurrent readers of
    the same object each see a complete file). ``limit`` (default ``$VTDATA_CACHE_BYTES``) bounds the
    cache afterwards; the object just fetched is kept."""
    dest = _object_path(sha256, url)
    try:
        os.utime(dest)  # recently used (and there: a cache hit)
        return dest
    except FileNotFoundError:
        pass
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")
    fs, path = filesystem(url)
    digest, got = hashlib.sha256(), 0
    try:
        with _call(url, "opening", lambda: fs.open(path, "rb", block_size=_CHUNK)) as src, open(tmp, "wb") as out:
            while True:
                block = _call(url, "reading", lambda: src.read(_CHUNK))
                if not block:
                    break
                got += len(block)
                if got > size:
                    break  # more than the manifest says: no need to read the rest
                digest.update(block)
                out.write(block)
        if got != size or digest.hexdigest() != sha256:
            raise RemoteError(f"{url}: its bytes do not match the manifest ({'more than ' if got > size else ''}{got} bytes, "
                              f"expected {size} with sha256 {sha256[:12]}...): changed or damaged on the storage "
                              "(`vtdata validate` lists the problems)")
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)
    evict(limit if limit is not None else cache_limit(), keep=dest)
    return dest


def evict(limit: int | None, keep: Path | None = None) -> int:
    """Remove least recently used cached shards until the cached shards hold at most ``limit`` bytes
    (never ``keep``); returns the bytes removed. Table parts are not counted and stay (an open dataset
    reads them by path; they are a small share of a store). A removed shard that a loader has
    memory-mapped stays readable; one removed by another process between its fetch and its opening is
    fetched again (:meth:`vtdata.store.reader.ShardSource.open`)."""
    if limit is None:
        return 0
    files = []
    for f in (cache_root() / "objects").glob("*/*.tar"):
        try:
            st = f.stat()
        except FileNotFoundError:
            continue
        if not f.name.startswith("."):
            files.append((st.st_mtime, st.st_size, f))
    total, removed = sum(s for _, s, _ in files), 0
    for _, s, f in sorted(files):
        if total <= limit:
            break
        if keep is not None and f == keep:
            continue
        f.unlink(missing_ok=True)
        total, removed = total - s, removed + s
    return removed


def staging_folder(url: str) -> Path:
    """A new local folder where a writer of ``url`` stages its parts (removed when it closes). Folders
    that writers killed on this host left behind (their process is gone) are removed first: what they
    staged was never published, and a rerun stages it again."""
    tag = hashlib.sha1(url.encode()).hexdigest()[:12]
    host = re.sub(r"[^A-Za-z0-9.]", "_", socket.gethostname())[:40] or "host"
    root = cache_root() / "staging"
    for old in root.glob(f"*-{host}-*-*"):
        pid = old.name.rsplit("-", 2)[-2]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(old, ignore_errors=True)
    path = root / f"{tag}-{host}-{os.getpid()}-{secrets.token_hex(4)}"
    path.mkdir(parents=True)
    return path


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True


def mirror(url: str, manifest_bytes: bytes, doc: dict) -> Path:
    """A local folder with ``url``'s manifest and every part it lists (as stored, unchecked; a part that
    is missing on the storage is missing here too), for ``vtdata validate`` to check as a local store."""
    tag = hashlib.sha1(url.encode()).hexdigest()[:12]
    root = cache_root() / "mirrors" / f"{tag}-{os.getpid()}-{secrets.token_hex(4)}"  # this run's: the caller removes it
    root.mkdir(parents=True)
    from vtdata.store.manifest import MANIFEST  # manifest.py imports this module: the name is read here

    (root / MANIFEST).write_bytes(manifest_bytes)
    fs, base = filesystem(url)
    for entry in [*doc.get("shards", []), *doc.get("tables", [])]:
        name = str(entry.get("name", ""))
        if not name or name.startswith("/") or ".." in Path(name).parts:
            continue  # validate reports the bad name
        local = root / name
        local.parent.mkdir(parents=True, exist_ok=True)
        try:
            fs.get_file(f"{base.rstrip('/')}/{name}", str(local))
        except FileNotFoundError:
            local.unlink(missing_ok=True)
        except Exception as exc:  # noqa: BLE001
            raise explain(join(url, name), "downloading", exc) from None
    return root


# -- writing -----------------------------------------------------------------------------------------------
class Publisher:
    """Uploads what a writer of the remote store ``url`` publishes, from its staging folder ``staging``:
    the parts that the manifest lists and the storage does not hold yet, then the manifest."""

    def __init__(self, url: str, staging: Path, published: dict):
        self.url, self.staging = url, staging
        # by name and content: a part name reused after a failed publishing (counters go back) is uploaded again
        self.uploaded = {(e["name"], e["sha256"]) for e in (*published["shards"], *published["tables"])}

    def upload_parts(self, manifest: dict) -> None:
        """Upload the parts ``manifest`` lists that are not on the storage yet (a transaction's, as it
        writes them: unlisted until its manifest is put), and drop their staged copies."""
        new = [e for e in (*manifest["shards"], *manifest["tables"]) if (e["name"], e["sha256"]) not in self.uploaded]
        for entry in new:
            upload(self.staging / entry["name"], join(self.url, entry["name"]))
            self.uploaded.add((entry["name"], entry["sha256"]))
        if os.environ.get(FAULT_ENV) == "before-manifest":
            os._exit(137)
        for entry in new:
            (self.staging / entry["name"]).unlink(missing_ok=True)  # on the storage now: no second copy here

    def __call__(self, manifest: dict) -> None:
        self.upload_parts(manifest)
        from vtdata.store.manifest import MANIFEST

        put(join(self.url, MANIFEST), json_bytes(manifest))
        if os.environ.get(FAULT_ENV) == "after-manifest-once" and not getattr(self, "_faulted", False):
            self._faulted = True
            raise OSError(errno.EIO, "injected: a failure after the manifest's PUT landed")


class RemoteLock:
    """The lock of the remote store ``url``: ``.vtdata.lock`` created by a conditional PUT; the same
    holder record, staleness rules and messages as :class:`vtdata.store.lock.StoreLock`.

    Storage without conditional writes accepts the PUT even when the object exists; there the lock
    is checked by reading it first, which leaves a window of one request between two runs started
    together: on such storage, start one writer per store at a time (docs/scale.md)."""

    def __init__(self, url: str):
        from vtdata.store.lock import LOCK, RunId

        self.root = str(store_root(url))
        self.url = join(self.root, LOCK)
        self.run = RunId.new()
        self._bytes = self.run.to_bytes()
        self.held = False

    def acquire(self, notice: Callable[[str], None] | None = None) -> RemoteLock:
        from vtdata.store.lock import RunId, StoreLocked, refuse_a_live_holder

        notice = notice or (lambda text: print(text, file=__import__("sys").stderr))
        fs, path = filesystem(self.url)
        for _ in range(10):
            current = read_optional(self.url)
            if current is None:
                try:
                    fs.pipe_file(path, self._bytes, mode="create")
                except FileExistsError:
                    continue  # created meanwhile: look at it
                except Exception as exc:  # noqa: BLE001
                    if any(code in str(exc) for code in ("PreconditionFailed", "ConditionalRequestConflict", "412", "409")):
                        continue  # another create won (S3-compatible servers word it so): look at it
                    raise explain(self.url, "taking the store's lock", exc) from None
                if read_optional(self.url) != self._bytes:  # a takeover racing ours replaced it: look again
                    continue
                self.held = True
                return self
            holder = RunId.from_bytes(current)
            if holder is None:
                raise StoreLocked(f"{self.root}: its lock {self.url} names no holder; if no run is writing this store, "
                                  "remove it")
            refuse_a_live_holder(holder, self.root, self.url)
            if read_optional(self.url) == current:
                remove(self.url)
                notice(f"{self.root}: took over the lock of {holder.describe()}, which is no longer running")
            time.sleep(0.05)
        raise StoreLocked(f"{self.root}: could not take the store's lock {self.url}: it keeps changing hands")

    def release(self) -> None:
        if not self.held:
            return
        self.held = False
        try:
            if read_optional(self.url) == self._bytes:
                remove(self.url)
        except RemoteError:
            pass  # the lock stays; the next run names it (and takes it over once this process is gone)

    def __enter__(self) -> RemoteLock:
        return self.acquire() if not self.held else self

    def __exit__(self, *exc) -> None:
        self.release()
