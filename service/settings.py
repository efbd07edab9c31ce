"""API settings: the shared worker settings plus the limits the API enforces (env BULLETTIME_*)."""
from __future__ import annotations

from dataclasses import dataclass, field

from worker.settings import Settings, env_value


@dataclass
class ApiSettings:
    worker: Settings = field(default_factory=Settings)
    redis_url: str = ""  # the URL actually used (REDIS_URL or the embedded server's)
    max_upload_bytes: int = 2 * 1024**3
    max_json_bytes: int = 4 * 1024**2  # any other request body: 4 MiB holds a 2000-camera path 10 times over
    body_stall_s: float = 20.0  # a request body from which nothing arrives this long is answered 408
    rate_limit_per_minute: int = 600  # requests per API key per minute (a page polling at 1 Hz uses 60)
    max_active_jobs: int = 4  # scenes + renders queued or running, per tenant
    max_render_frames: int = 2000
    max_render_pixels: int = 3840 * 2160
    allow_private_webhooks: bool = False  # webhooks to private/loopback addresses (a studio's own network)

    @classmethod
    def from_env(cls, redis_url: str, **worker_overrides) -> ApiSettings:
        return cls(worker=Settings.from_env(**worker_overrides), redis_url=redis_url,
                   max_upload_bytes=env_value("BULLETTIME_MAX_UPLOAD_BYTES", cls.max_upload_bytes, int),
                   max_json_bytes=env_value("BULLETTIME_MAX_JSON_BYTES", cls.max_json_bytes, int),
                   body_stall_s=env_value("BULLETTIME_BODY_STALL_S", cls.body_stall_s, float),
                   rate_limit_per_minute=env_value("BULLETTIME_RATE_LIMIT_PER_MINUTE", cls.rate_limit_per_minute, int),
                   max_active_jobs=env_value("BULLETTIME_MAX_ACTIVE_JOBS", cls.max_active_jobs, int),
                   allow_private_webhooks=env_value("BULLETTIME_ALLOW_PRIVATE_WEBHOOKS", "0") in ("1", "true", "yes"))
