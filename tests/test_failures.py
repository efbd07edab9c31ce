"""What a client is told of a failed job (worker/failures.py): the server's paths replaced by the names they end in."""
from worker.failures import internal, without_paths


def test_paths_become_the_names_they_end_in():
    raw = ("[Errno 2] No such file or directory: '/srv/bt/renders/rnd_1a/work-77/.video.partial.mp4' -> "
           "'/srv/bt/renders/rnd_1a/work-77/video.mp4'")
    assert without_paths(raw) == ("[Errno 2] No such file or directory: '.video.partial.mp4' -> 'video.mp4'")
    assert without_paths("/tmp/x/run has no source frames; see /var/log/") == "run has no source frames; see log"
    # what is not a server path stays: a URL, a ratio, a relative name, the API's routes
    kept = "see https://example.com/docs/a/b, 3/4 of the frames, frames/00001.png, /healthz, GET /v1/scenes/ID/paths"
    assert without_paths(kept) == kept


def test_the_internal_error_sentence_names_the_stage():
    assert internal("render").startswith("render failed on an internal error") and "/" not in internal("render")
