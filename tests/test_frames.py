"""Frame extraction: exact frames, source indices and timestamps, selection options."""
import numpy as np
import pytest

from nsff_core.images import write_mp4, write_rgb
from nsff_core.prepare.errors import PrepareError
from nsff_core.prepare.frames import read_image_folder, read_video, working_size
from nsff_core.prepare.options import TARGET_FRAMES, FrameSelection


@pytest.fixture(scope="module")
def counter_clip(tmp_path_factory):
    """40 frames at 10 fps whose brightness encodes the frame number (survives H.264)."""
    path = tmp_path_factory.mktemp("clip") / "counter.mp4"
    frames = [np.full((64, 96, 3), 5 * i + 20, np.uint8) for i in range(40)]
    write_mp4(path, frames, fps=10)
    return path


def _ids(frames):
    return [int(round((f.image.mean() - 20) / 5)) for f in frames]


def test_every_frame_in_order(counter_clip):
    frames, info = read_video(counter_clip, FrameSelection(height=None))
    assert [f.source_index for f in frames] == list(range(40)) == _ids(frames)
    np.testing.assert_allclose([f.timestamp for f in frames], np.arange(40) / 10, atol=1e-3)
    assert info["fps"] == pytest.approx(10) and info["decoded_frames"] == 40


def test_fps_start_end(counter_clip):
    frames, _ = read_video(counter_clip, FrameSelection(fps=5, start=1.0, end=2.95, height=None))
    assert [f.source_index for f in frames] == [10, 12, 14, 16, 18, 20, 22, 24, 26, 28] == _ids(frames)


def test_max_frames_spreads_over_the_clip(counter_clip):
    frames, info = read_video(counter_clip, FrameSelection(max_frames=10, height=None))
    assert [f.source_index for f in frames] == list(range(0, 40, 4)) and info["stride"] == 4
    frames, _ = read_video(counter_clip, FrameSelection(fps=10, max_frames=5, height=None))
    assert [f.source_index for f in frames] == [0, 1, 2, 3, 4]  # with --fps: consecutive at that rate


def test_a_long_clip_is_thinned_to_about_the_target_by_an_even_stride(counter_clip, tmp_path):
    """Without --fps or --max-frames every k-th frame is kept, k = round(frames / target_frames): the time step
    stays even and the count near the target (NSFF's ~30)."""
    frames, info = read_video(counter_clip, FrameSelection(target_frames=12, height=None))
    # 40 / 12 = 3.3 -> every 3rd: 14 frames
    assert [f.source_index for f in frames] == list(range(0, 40, 3)) == _ids(frames)
    assert (info["stride"], info["in_range"]) == (3, 40)
    frames, _ = read_video(counter_clip, FrameSelection(target_frames=None, height=None))
    assert len(frames) == 40  # None: every frame
    frames, _ = read_video(counter_clip, FrameSelection(fps=10, target_frames=12, height=None))
    assert len(frames) == 40  # an explicit rate wins
    # a 7 s phone clip's 141 frames (issue 20): every 5th, 29 frames
    for i in range(141):
        write_rgb(tmp_path / f"{i:05d}.png", np.full((8, 8, 3), i, np.uint8))
    frames, info = read_image_folder(tmp_path, FrameSelection(height=None))
    assert TARGET_FRAMES == 30 and info["stride"] == 5 and len(frames) == 29
    assert [f.source_index for f in frames] == list(range(0, 141, 5))


def test_resize_to_height(counter_clip):
    frames, info = read_video(counter_clip, FrameSelection(height=32, max_frames=2))
    assert frames[0].image.shape == (32, 48, 3) and info["working_size"] == [48, 32]
    assert working_size(640, 360, 288) == (512, 288)
    assert working_size(368, 480, 288) == (220, 288)
    assert working_size(100, 50, 288) == (100, 50)  # never upscaled


def test_image_folder_natural_order(tmp_path):
    for i in (1, 2, 10):
        write_rgb(tmp_path / f"frame{i}.png", np.full((8, 8, 3), i, np.uint8))
    frames, info = read_image_folder(tmp_path, FrameSelection(height=None))
    assert [f.source_name for f in frames] == ["frame1.png", "frame2.png", "frame10.png"]
    assert info["timestamps_assumed"]


def test_bad_options_are_named():
    with pytest.raises(PrepareError, match="--end"):
        FrameSelection(start=3, end=2).validate()
    with pytest.raises(PrepareError, match="--max-frames"):
        FrameSelection(max_frames=0).validate()
    with pytest.raises(PrepareError, match="--target-frames"):
        FrameSelection(target_frames=0).validate()
