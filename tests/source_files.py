"""The inputs the source tests write (class-per-folder image trees, video clips) and the shared
data sets they read where ../shared holds them."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from harvestnet.sources.tree import ImageTree

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
FPS = 10.0  # the rate of the clips write_video writes


def needs(*parts: str) -> Path:
    """A path under the shared data; the test is skipped where it is absent."""
    path = DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"{path} is absent")
    return path


def pixel(label: int, track: int, frame: int) -> np.ndarray:
    """An 8x8 RGB image whose colour says which (class, track, frame) it is."""
    return np.full((8, 8, 3), (label * 40, track * 10, frame * 8), dtype=np.uint8)


def whose(image: np.ndarray) -> tuple[int, int, int]:
    r, g, b = (int(v) for v in image[0, 0])
    return r // 40, g // 10, b // 8


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def gtsrb_like(root: Path, tracks: list[int], frames: int = 5) -> Path:
    """Class folders 00000.. with tracks[c] tracks each, GTSRB names TTTTT_FFFFF.png, plus the
    files a real tree has that are no images."""
    for label, n_tracks in enumerate(tracks):
        folder = root / f"{label:05d}"
        for t in range(n_tracks):
            for f in range(frames):
                write_rgb(folder / f"{t:05d}_{f:05d}.png", pixel(label, t, f))
        (folder / f"GT-{label:05d}.csv").write_text("Filename;Width;Height;ClassId\n")
    (root / "README").write_text("not an image\n")
    return root


def signs_tree(folder: Path) -> ImageTree:
    """The tree the tests share, at folder/signs: class 2 is the rare target: 10 tracks; classes 0
    and 1 have 10 each as well."""
    return ImageTree(gtsrb_like(folder / "signs", [10, 10, 10]))


def write_video(path: Path, n: int, first: int = 0) -> Path:
    """An MJPG clip at 10 fps whose frame i is grey level 8 * (first + i)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (32, 24))
    assert writer.isOpened(), "this OpenCV build cannot write MJPG"
    for i in range(n):
        writer.write(np.full((24, 32, 3), 8 * (first + i), dtype=np.uint8))
    writer.release()
    return path


def write_clip(path: Path, value: int, n: int, size=(1280, 720), fps: float = 25) -> Path:
    """An mp4 clip of n frames of grey `value` (several values apart survive compression), each
    frame with a small white square at its own place, so no two frames are the same bytes."""
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    assert writer.isOpened(), "this OpenCV build cannot write mp4v"
    side = max(2, size[1] // 9)  # still a pixel or two at a model's 32x32
    cols = size[0] // side
    for i in range(n):
        frame = np.full((size[1], size[0], 3), value, dtype=np.uint8)
        x, y = (i % cols) * side, (i // cols % 9) * side
        frame[y : y + side, x : x + side] = 255
        writer.write(frame)
    writer.release()
    return path


def clip_tree(root: Path, clips: int, n: int, size=(1280, 720), first: int = 0) -> dict[str, int]:
    """root/c{0,1}/clip{k}.mp4, each clip its own grey level; returns each clip's track -> level."""
    levels = {}
    for c in range(2):
        for k in range(clips):
            value = 20 + 16 * (first + 2 * k + c)
            write_clip(root / f"c{c}" / f"clip{k}.mp4", value, n, size)
            levels[f"c{c}/clip{k}.mp4@0s"] = value
    return levels


def level(frame) -> int:
    return round(float(frame.image.mean()) / 8)


def thirty_frame_clip(folder: Path) -> Path:
    """folder/clip.avi: 30 frames at 10 fps (3 s), grey levels 0..29."""
    return write_video(folder / "clip.avi", 30)
