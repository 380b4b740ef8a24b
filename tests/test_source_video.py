"""The video and camera kinds (harvestnet/sources/video.py, camera.py, capture.py) on clips
written with cv2.VideoWriter, and on the dashcam clips where they are present."""

from pathlib import Path

import pytest
from source_files import FPS, level, needs, thirty_frame_clip, write_video

from harvestnet.sources import SourceError, capture
from harvestnet.sources.camera import CameraSource
from harvestnet.sources.capture import FrameSubsampler, stretch_start
from harvestnet.sources.video import VideoSource


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> Path:
    return thirty_frame_clip(tmp_path_factory.mktemp("video"))


def test_subsampler_by_count_and_by_media_time():
    by_n = FrameSubsampler(every_n=3)
    assert [i for i in range(10) if by_n.keep(i, None)] == [0, 3, 6, 9]
    by_t = FrameSubsampler(every_s=0.2)
    # 10 fps with float-millisecond noise: exactly 0.2 s apart counts as 0.2 s
    stamps = [
        i * 100_000_000 - (1 if i % 4 == 2 else 0) for i in range(10)
    ]  # 0.2 s less a nanosecond
    assert [i for i, t in enumerate(stamps) if by_t.keep(i, t)] == [0, 2, 4, 6, 8]
    assert FrameSubsampler(every_s=0.25).kept_rate(10.0) == pytest.approx(10 / 3)
    assert (
        FrameSubsampler(every_n=5).kept_rate(25.0) == 5.0
        and FrameSubsampler().kept_rate(None) is None
    )
    with pytest.raises(ValueError, match="not both"):
        FrameSubsampler(every_n=2, every_s=1.0)
    with pytest.raises(SourceError, match="media time"):
        FrameSubsampler(every_s=1.0).keep(0, None)


def test_video_file_is_one_round_with_media_time(clip):
    source = VideoSource(clip, size=16)
    assert source.rounds() == 1 and source.fps == FPS and source.classes is None
    frames = list(source.round_frames(0))
    assert [level(f) for f in frames] == list(range(30))
    assert [f.t_ns for f in frames] == [pytest.approx(i * 100_000_000, abs=1000) for i in range(30)]
    assert (
        frames[7].ref == f"{clip}#7" and frames[7].track == f"{clip}@0s" and frames[7].truth is None
    )
    assert frames[0].image.shape == (16, 16, 3)
    assert next(VideoSource(clip, size=(20, 10)).round_frames(0)).image.shape == (10, 20, 3)


def test_a_video_s_tracks_are_stretches_of_media_time(clip, monkeypatch):
    # the 3 s clip at 10 fps: three 1 s stretches
    monkeypatch.setattr(capture, "VIDEO_TRACK_S", 1)
    tracks = [f.track for f in VideoSource(clip).round_frames(0)]
    assert tracks == [f"{clip}@0s"] * 10 + [f"{clip}@1s"] * 10 + [f"{clip}@2s"] * 10


def test_video_file_cut_into_rounds(clip):
    source = VideoSource(clip, frames_per_round=8)
    assert source.rounds() == 4
    sequential = [[level(f) for f in source.round_frames(r)] for r in range(4)]
    assert sequential == [
        list(range(0, 8)),
        list(range(8, 16)),
        list(range(16, 24)),
        list(range(24, 30)),
    ]
    assert [level(f) for f in VideoSource(clip, frames_per_round=8).round_frames(2)] == sequential[
        2
    ]
    assert [level(f) for f in source.round_frames(1)] == sequential[1]  # going back reads it again


def test_video_subsampling_by_count_and_by_time(clip):
    by_n = VideoSource(clip, every_n=4, frames_per_round=3)
    assert by_n.fps == FPS / 4 and by_n.rounds() == 3  # 8 kept frames: 0 4 8 ... 28
    assert [level(f) for r in range(3) for f in by_n.round_frames(r)] == list(range(0, 30, 4))
    by_t = VideoSource(clip, every_s=0.2)
    frames = list(by_t.round_frames(0))
    assert [level(f) for f in frames] == list(range(0, 30, 2))
    assert [f.ref.rsplit("#", 1)[1] for f in frames[:3]] == ["0", "2", "4"]
    assert [level(f) for f in VideoSource(clip, every_s=0.25).round_frames(0)] == list(
        range(0, 30, 3)
    )


def test_video_folder_of_rounds_and_truth_from_parent(tmp_path):
    days = tmp_path / "days"
    write_video(days / "day1" / "a.avi", 4, first=0)
    write_video(days / "day1" / "b.avi", 3, first=10)
    write_video(days / "day2" / "c.avi", 5, first=20)
    (days / "day2" / "notes.txt").write_text("ignored")
    source = VideoSource(days)
    assert source.rounds() == 2
    assert [level(f) for f in source.round_frames(0)] == [0, 1, 2, 3, 10, 11, 12]
    assert [Path(f.track).name for f in source.round_frames(0)] == ["a.avi@0s"] * 4 + [
        "b.avi@0s"
    ] * 3
    assert [level(f) for f in source.round_frames(1)] == [20, 21, 22, 23, 24]
    assert [f.t_ns for f in source.round_frames(0)][4] == 0  # media time within its own clip

    clips = tmp_path / "dashcam" / "positive"
    write_video(clips / "000001.avi", 3)
    write_video(clips / "000002.avi", 2)
    labelled = VideoSource(clips, classes=["negative", "positive"], truth_from="parent")
    assert labelled.rounds() == 2 and labelled.classes == ("negative", "positive")
    assert [f.truth for f in labelled.round_frames(1)] == [1, 1]
    with pytest.raises(SourceError, match="its folder 'positive' is none of the classes"):
        VideoSource(clips, classes=["a", "b"], truth_from="parent")
    with pytest.raises(ValueError, match="needs classes"):
        VideoSource(clips, truth_from="parent")


def test_bad_videos_are_named(tmp_path, clip):
    broken = tmp_path / "broken" / "x.mp4"
    broken.parent.mkdir()
    broken.write_bytes(b"\x00garbage" * 200)
    with pytest.raises(SourceError, match=f"cannot open video {broken}"):
        VideoSource(broken)
    with pytest.raises(SourceError, match=f"cannot open video {broken}"):
        VideoSource(broken.parent)
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="holds no video files"):
        VideoSource(tmp_path / "empty")
    (tmp_path / "empty" / "day1").mkdir()
    with pytest.raises(SourceError, match=r"round folder .*day1 holds no video files"):
        VideoSource(tmp_path / "empty")
    with pytest.raises(SourceError, match="no video file or folder"):
        VideoSource(tmp_path / "nowhere.mp4")
    write_video(tmp_path / "mixed" / "a.avi", 2)
    (tmp_path / "mixed" / "day1").mkdir()
    with pytest.raises(SourceError, match="both clips and sub-folders"):
        VideoSource(tmp_path / "mixed")
    with pytest.raises(ValueError, match="single file"):
        VideoSource(clip.parent, frames_per_round=5)


def test_camera_rounds_run_until_the_device_stops(clip):
    with CameraSource(str(clip), frames_per_round=10, size=8, every_n=2) as camera:
        assert camera.rounds() is None and camera.fps == FPS / 2
        first = list(camera.round_frames(0))
        assert [level(f) for f in first] == list(range(0, 20, 2))
        assert first[0].image.shape == (8, 8, 3) and first[0].truth is None
        rest = camera.round_frames(1)
        assert [level(next(rest)) for _ in range(5)] == [20, 22, 24, 26, 28]
        with pytest.raises(SourceError, match="stopped delivering frames after 30"):
            next(rest)
    with pytest.raises(SourceError, match="cannot open camera '/no/such/camera'"):
        CameraSource("/no/such/camera", frames_per_round=10)


def test_a_camera_s_track_is_the_wall_clock_stretch_a_frame_was_grabbed_in(clip):
    # a frame every half second of wall time
    grabs = iter(1_000_000.0 + 0.5 * i for i in range(100))
    with CameraSource(str(clip), frames_per_round=30, clock=lambda: next(grabs)) as camera:
        frames = list(camera.round_frames(0))
    tracks = [f.track for f in frames]
    # each frame timestamped when it was grabbed, not when it is sent
    assert [f.captured_ns for f in frames[:3]] == [
        1_000_000_000_000_000,
        1_000_000_500_000_000,
        1_000_001_000_000_000,
    ]
    start, stretch = stretch_start(1_000_000.0), capture.VIDEO_TRACK_S
    assert tracks == [f"camera:{clip}@{start + stretch * (i // (2 * stretch))}s" for i in range(30)]


def test_dashcam_clips_decode_whole_with_truth_from_their_folder():
    positive = needs("dashcam", "testing", "positive")
    clips = sorted(positive.glob("*.mp4"))
    one = VideoSource(clips[0], size=64)
    assert one.fps == 25.0
    frames = list(one.round_frames(0))
    assert len(frames) == 100 and frames[0].image.shape == (64, 64, 3)
    assert frames[-1].t_ns == pytest.approx(99 * 40_000_000, abs=1_000_000)
    native = next(VideoSource(clips[0]).round_frames(0))
    assert native.image.shape == (720, 1280, 3)
    labelled = VideoSource(
        positive, every_s=0.2, size=32, classes=("negative", "positive"), truth_from="parent"
    )
    assert labelled.rounds() == len(clips) and labelled.fps == 5.0
    kept = list(labelled.round_frames(0))
    assert len(kept) == 20 and {f.truth for f in kept} == {1}
