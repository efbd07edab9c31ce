"""What a synthetic capture is made of (its size, camera arc, blur): light, so the command line's parser and the
API's image (no OpenCV, no torch) can read its defaults."""
from __future__ import annotations

from dataclasses import dataclass

# the sets a capture can film (synthetic.scene.scene_set): "room", movers in front of and behind the point the
# cameras look at; "studio", a subject near that point standing on the floor, which it leaves for a jump
SETS = ("room", "studio")


@dataclass(frozen=True)
class SyntheticConfig:
    width: int = 256
    height: int = 144
    frames: int = 36
    fps: float = 12.0
    hfov_degrees: float = 55.0
    radius: float = 5.0  # camera distance from the look-at point (0, 0, -5)
    arc_degrees: float = 40.0  # total horizontal sweep of the capture
    orbit_extra_degrees: float = 10.0  # the frozen-time orbit sweeps this much past each end
    orbit_frames: int = 24  # 0: no frozen-time orbit
    held_out_every: int = 6  # 0: no held-out views (nor their static set): a capture for prepare's checks alone
    blur_subframes: int = 7  # 0: no motion-blurred variant (no train_blur/, no clip_blur.mp4)
    clip: bool = True  # write clip.mp4 (and clip_blur.mp4), the footage a studio uploads; False needs no ffmpeg
    exposure: float = 0.8  # fraction of the frame interval the shutter is open
    shake_degrees: float = 0.6  # camera rotation over one exposure in the blurred variant
    texture_detail: float = 1.0  # texture frequency scale (below 1: smoother, for quick tests)
    seed: int = 0
    set: str = "room"  # one of SETS

    def __post_init__(self):
        if self.set not in SETS:
            raise ValueError(f"unknown synthetic set {self.set!r}; choose one of {', '.join(SETS)}")
        if self.orbit_frames < 0 or self.held_out_every < 0:
            raise ValueError(f"orbit_frames and held_out_every count views: {self.orbit_frames} and "
                             f"{self.held_out_every} given; 0 for none")


# a capture as a studio films one: a 100-degree arc around a subject at the point the cameras look at
STUDIO = SyntheticConfig(set="studio", arc_degrees=100.0)
