"""`python -m worker.make_bucket`: create the bucket BULLETTIME_STORAGE names once the object store answers
(docker/compose.yaml's one-shot `bucket` service); an existing bucket is kept as it is."""
from __future__ import annotations

import sys
import time

from worker.settings import Settings
from worker.storage import S3Storage

WAIT_S = 120


def main() -> int:
    settings = Settings.from_env()
    storage = settings.open_storage()
    if not isinstance(storage, S3Storage):
        print(f"BULLETTIME_STORAGE is {settings.storage}, not an s3:// bucket: nothing to make")
        return 0
    deadline, last = time.monotonic() + WAIT_S, None
    while time.monotonic() < deadline:
        try:
            made = storage.make_bucket()
            print(f"bucket {storage.bucket} {'made' if made else 'already there'}")
            return 0
        except Exception as e:  # the store not up yet: connection refused, or its filer still starting
            last = e
            time.sleep(1)
    print(f"error: no object store answered at {storage.client.meta.endpoint_url} in {WAIT_S} s ({last}): "
          "check AWS_ENDPOINT_URL and that the store is running", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
