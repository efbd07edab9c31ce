"""What a client is told of a failed job: a code and sentences of the project's own, never a server path nor a
raw exception's text. The full text goes to the worker's log (worker/jobs.py logs it) for the operator."""
from __future__ import annotations

import re

# an absolute path of two or more parts (/tmp/x, /srv/renders/rnd_1/work/.video.mp4), not inside a URL (after
# "//" or a host), nor a ratio ("1/2"), nor one of the API's own routes (/v1/...)
_PATH = re.compile(r"(?<![\w.:/~-])(?!/v1/)(?:/[^\s'\"/:,;()\[\]{}<>]+){2,}/?")


def without_paths(text: str) -> str:
    """`text` with every absolute path replaced by its last part (the file or folder it names)."""
    return _PATH.sub(lambda m: m.group(0).rstrip("/").rsplit("/", 1)[-1], text)


def internal(stage: str) -> str:
    """The sentence for a failure the client can do nothing about."""
    return (f"{stage} failed on an internal error (the worker's log has it); retry, and if it fails again "
            "report the id")

