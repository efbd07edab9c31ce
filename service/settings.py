"""API settings: the shared worker settings plus the limits the API enforces (env BULLETTIME_*)."""
from __future__ import annotations

from dataclasses import dataclass, field

from worker.settings import Settings, read_env, setting


@dataclass
class ApiSettings:
    worker: Settings = field(default_factory=Settings)
    redis_url: str = ""  # the URL actually used (REDIS_URL or the embedded server's)
    max_upload_bytes: int = setting(2 * 1024**3, "BULLETTIME_MAX_UPLOAD_BYTES")
    # any other request body: 4 MiB holds a 2000-camera path 10 times over
    max_json_bytes: int = setting(4 * 1024**2, "BULLETTIME_MAX_JSON_BYTES")
    # a request body from which nothing arrives this long is answered 408
    body_stall_s: float = setting(20.0, "BULLETTIME_BODY_STALL_S")
    # a JSON body (4 MiB at most) not whole this long after its head is answered 408, however it trickles
    body_deadline_s: float = setting(60.0, "BULLETTIME_BODY_DEADLINE_S")
    # an upload averaging under this many bytes a second, once past its first minute (the grace), is cut (408) and gives
    # its job slot back: 2 GiB at this rate is a day and a half
    upload_min_bytes_per_s: int = setting(16 * 1024, "BULLETTIME_UPLOAD_MIN_BYTES_PER_S")
    upload_grace_s: float = setting(60.0, "BULLETTIME_UPLOAD_GRACE_S")
    # open connections, in all and per client address (service/connections.py); the first is also kept under
    # the process's fd limit
    max_connections: int = setting(4096, "BULLETTIME_MAX_CONNECTIONS")
    max_connections_per_client: int = setting(256, "BULLETTIME_MAX_CONNECTIONS_PER_CLIENT")
    # a request head (line and headers) not whole this long after the connection opened or its previous response
    # ended is answered 408 and the connection closed
    head_timeout_s: float = setting(10.0, "BULLETTIME_HEAD_TIMEOUT_S")
    keep_alive_s: float = setting(5.0, "BULLETTIME_KEEP_ALIVE_S")
    # the addresses of reverse proxies whose X-Forwarded-For / -Proto the API believes (comma-separated IPs or
    # networks, "*" for any): the client address the failed-auth throttle counts by. None by default: a client
    # could otherwise name any address it likes (behind a proxy on this host, set 127.0.0.1)
    trusted_proxies: str = setting("", "BULLETTIME_TRUSTED_PROXIES")
    # the longest header line and request head (line and headers) accepted; past either, 431 and the connection
    # closed, counted before the head is parsed
    max_header_line_bytes: int = setting(16 * 1024, "BULLETTIME_MAX_HEADER_LINE_BYTES")
    max_head_bytes: int = setting(64 * 1024, "BULLETTIME_MAX_HEAD_BYTES")
    # API processes sharing the listening socket (`bullettime serve`): one event loop is one core, so a host with
    # more cores answers more by running more; the connection limits above are split between them
    http_processes: int = setting(1, "BULLETTIME_HTTP_PROCESSES")
    # requests per API key per minute (a page polling at 1 Hz uses 60)
    rate_limit_per_minute: int = setting(600, "BULLETTIME_RATE_LIMIT_PER_MINUTE")
    # requests with an unknown key (or an ended session) per client address per minute; past it, 429 unchecked
    auth_failures_per_minute: int = setting(30, "BULLETTIME_AUTH_FAILURES_PER_MINUTE")
    max_active_jobs: int = setting(4, "BULLETTIME_MAX_ACTIVE_JOBS")  # scenes + renders queued or running, per tenant
    # the bytes a tenant's scenes and renders may keep in storage (uploads, prepared scenes, runs, shots); a new
    # upload past it is refused (413) until the tenant deletes some; 0: no quota
    storage_quota_bytes: int = setting(50 * 1024**3, "BULLETTIME_STORAGE_QUOTA_BYTES")
    max_render_frames: int = 2000
    max_render_pixels: int = 3840 * 2160
    # webhooks to private/loopback addresses (a studio's own network)
    allow_private_webhooks: bool = setting(False, "BULLETTIME_ALLOW_PRIVATE_WEBHOOKS")

    @classmethod
    def from_env(cls, redis_url: str, **worker_overrides) -> ApiSettings:
        return cls(worker=Settings.from_env(**worker_overrides), redis_url=redis_url, **read_env(cls))
