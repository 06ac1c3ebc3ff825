"""Video data: sources, clip sampling, augmentations and the rendered corpus (``offenc_bench.data``).

The videos are written here with PyAV at 32-64 px and a few seconds long. Most encode their frame index
as a gray level (``8 + 6 * i`` in green and blue, so at most 41 frames) and the video's id in red, so a
decoded clip says which frames of which video it holds; H.264 with ``crf 0`` keeps those levels within
two or three (the RGB -> limited-range YUV 4:2:0 round trip).
"""

from __future__ import annotations

import json
import os
import re
import warnings
from pathlib import Path

import av
import numpy as np
import pytest
import torch
from offenc_bench_plugins.envs.highway.recorder import GAP_CAP_FRACTION

from offenc_bench.data import AugmentConfig, UnreadableVideoWarning, make_loader, open_source
from offenc_bench.data.augment import ClipAugment, apply_colour, centre_box, crop_boxes, crop_mask, draw
from offenc_bench.data.clips import NoUsableVideoError, worker_error_message
from offenc_bench.data.corpus import CORPUS_VERSION, GAP_CAP, PROBE_LABELS, make_videos
from offenc_bench.data.scan import frame_ranges, good_runs
from offenc_bench.data.sources import Box, FrameReader, Video

FPS = 10
SIZE = (48, 64)  # height, width: not square, so the centred crop matters


def index_frames(count: int, video_id: int, size: tuple[int, int] = SIZE) -> np.ndarray:
    frames = np.empty((count, *size, 3), dtype=np.uint8)
    assert count <= 41, "the gray level 8 + 6 i must fit in a byte"
    frames[..., 1:] = (8 + 6 * np.arange(count))[:, None, None, None].astype(np.uint8)
    frames[..., 0] = 40 + 60 * video_id
    return frames


def write_video(path, frames: np.ndarray, fps: int = FPS, container_options: dict | None = None) -> None:
    with av.open(str(path), "w", options=container_options or {}) as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.height, stream.width = frames.shape[1:3]
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "0"}
        stream.codec_context.gop_size = 5
        for image in frames:
            # One swscale thread: this process forks DataLoader workers later.
            frame = av.VideoFrame.from_ndarray(image, format="rgb24").reformat(format="yuv420p", threads=1)
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def write_frames(folder, frames: np.ndarray) -> None:
    from PIL import Image

    folder.mkdir(parents=True)
    for i, image in enumerate(frames):
        Image.fromarray(image).save(folder / f"frame{i}.png")  # frame10 after frame9: natural order


def frame_index(clip: torch.Tensor) -> list[int]:
    """The frame indices of a clip ``(3, T, H, W)`` of an index video (mean gray level per frame)."""
    gray = clip[1:].mean(dim=(0, 2, 3)) * 255
    return [round(float(g - 8) / 6) for g in gray]


def video_id(clip: torch.Tensor) -> int:
    return round((float(clip[0].mean()) * 255 - 40) / 60)


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    """Two index videos (40 and 36 frames) in a folder tree, one of them in a subfolder."""
    root = tmp_path_factory.mktemp("videos")
    write_video(root / "a.mp4", index_frames(40, 0))
    (root / "more").mkdir()
    write_video(root / "more" / "b.mp4", index_frames(36, 1))
    return root


@pytest.fixture(scope="module")
def frame_folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("frames")
    write_frames(root / "drive0", index_frames(30, 0))
    write_frames(root / "drive1", index_frames(24, 1))
    return root


@pytest.fixture(scope="module")
def bdd(tmp_path_factory):
    root = tmp_path_factory.mktemp("bdd100k")
    (root / "videos" / "train").mkdir(parents=True)
    (root / "videos" / "val").mkdir()
    write_video(root / "videos" / "train" / "t0.mov", index_frames(30, 0))
    write_video(root / "videos" / "train" / "t1.mov", index_frames(30, 1))
    write_video(root / "videos" / "val" / "v0.mp4", index_frames(30, 2))
    return root


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    """A tiny rendered corpus: two 6 s videos at 48 px (one train, one val)."""
    root = tmp_path_factory.mktemp("corpus")
    summary = make_videos(
        root, hours=12 / 3600, image_size=48, fps=FPS, seed=3, video_seconds=6, progress=False
    )
    assert summary.videos == 2 and summary.frames == 120
    return root


NO_AUG = AugmentConfig.none()


def first_batch(source, sampling, **kwargs):
    options = {"image_size": 32, "batch_size": 8, "num_workers": 0, "augment": NO_AUG, **kwargs}
    return next(iter(make_loader(source, sampling, **options)))


# -- sources -----------------------------------------------------------------------------------------------


def test_video_folder_is_searched_recursively(videos):
    source = open_source(videos)
    assert source.kind == "videos" and source.splits == ["train"]
    assert [(v.name, v.frames, v.fps, v.width, v.height) for v in source.videos] == [
        ("a.mp4", 40, 10.0, 64, 48),
        ("more/b.mp4", 36, 10.0, 64, 48),
    ]
    single = open_source(videos / "a.mp4")
    assert single.kind == "videos" and [v.frames for v in single.videos] == [40]


def test_containers_without_a_frame_count(tmp_path):
    write_video(tmp_path / "c.mkv", index_frames(30, 0))  # Matroska stores a duration, not a count
    (video,) = open_source(tmp_path).videos
    assert video.frames == 29  # estimated from the duration, one frame on the safe side
    frames, _ = FrameReader().read(video, [video.frames - 1], Box(0, 0, 1, 1), 16)
    assert round((frames[0, ..., 1].mean() - 8) / 6) == 28


def test_bdd100k_layout_has_its_splits(bdd):
    source = open_source(bdd)
    assert source.kind == "bdd100k" and source.splits == ["train", "val"]
    assert [v.name for v in source.select("train")] == ["videos/train/t0.mov", "videos/train/t1.mov"]
    assert [v.name for v in source.select("val")] == ["videos/val/v0.mp4"]
    assert len(source.select("all")) == 3
    with pytest.raises(ValueError, match=r"no 'test' videos in .*splits are \['train', 'val'\]"):
        source.select("test")


def test_frame_folders_in_natural_order(frame_folders):
    source = open_source(frame_folders)
    assert source.kind == "frames"
    assert [(v.name, v.frames, v.fps, v.width, v.height) for v in source.videos] == [
        ("drive0", 30, None, 64, 48),
        ("drive1", 24, None, 64, 48),
    ]
    assert [f.name for f in source.videos[0].frame_files[9:12]] == [
        "frame9.png",
        "frame10.png",
        "frame11.png",
    ]


def test_corpus_source_has_labels_and_a_val_split(corpus):
    source = open_source(corpus)
    assert source.kind == "corpus" and source.has_labels and source.splits == ["train", "val"]
    assert all(v.labels is not None and v.labels.is_file() for v in source.videos)
    assert [v.frames for v in source.videos] == [60, 60] and source.info["fps"] == FPS


@pytest.mark.parametrize("reader_kind", ["videos", "frame_folders"])
def test_reader_crops_and_resizes(reader_kind, request):
    video = open_source(request.getfixturevalue(reader_kind)).videos[0]
    frames, cut = FrameReader().read(video, [3, 0, 3], centre_box(video.width, video.height), 24)
    assert frames.shape == (3, 24, 24, 3) and frames.dtype == np.uint8
    assert abs(cut.w - 0.75) < 0.02 and cut.h == 1.0  # the centred square of a 64 x 48 frame
    assert [round((f[..., 1].mean() - 8) / 6) for f in frames] == [3, 0, 3]


# -- bad input ---------------------------------------------------------------------------------------------


def test_unreadable_videos_are_skipped_with_warnings(tmp_path):
    write_video(tmp_path / "good.mp4", index_frames(20, 0))
    (tmp_path / "garbage.mp4").write_bytes(os.urandom(3000))
    good = (tmp_path / "good.mp4").read_bytes()
    (tmp_path / "truncated.mov").write_bytes(good[: len(good) // 3])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        source = open_source(tmp_path)
    messages = [str(w.message) for w in caught if issubclass(w.category, UnreadableVideoWarning)]
    assert any("garbage.mp4" in m for m in messages) and any("truncated.mov" in m for m in messages)
    assert messages[-1] == f"skipped 2 of 3 videos in {tmp_path} as unreadable"
    assert [v.name for v in source.videos] == ["good.mp4"]
    assert sorted(p.name for p, _ in source.skipped) == ["garbage.mp4", "truncated.mov"]


def test_no_decodable_video_names_the_folder(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match=f"no videos found in {re.escape(str(empty))}"):
        open_source(empty)
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "x.mp4").write_bytes(b"not a video")
    with (
        pytest.warns(UnreadableVideoWarning),
        pytest.raises(
            ValueError, match=f"no decodable video in {re.escape(str(broken))}: 1 found, all unreadable"
        ),
    ):
        open_source(broken)
    with pytest.raises(FileNotFoundError, match="does-not-exist"):
        open_source(tmp_path / "does-not-exist")


def test_a_video_failing_mid_sampling_is_dropped(tmp_path):
    write_frames(tmp_path / "ok", index_frames(12, 0))
    write_frames(tmp_path / "spoilt", index_frames(12, 1))
    source = open_source(tmp_path)
    for image in (tmp_path / "spoilt").iterdir():
        image.write_bytes(b"spoilt after probing")
    # unscanned (BDD100K-sized sources): found while sampling
    with pytest.warns(UnreadableVideoWarning, match=r"video .*spoilt: frames .* did not decode while sampling"):
        batch = first_batch(source, "clip", frames=2, stride=1, scan=False)
    assert {video_id(clip) for clip in batch["clips"]} == {0}
    # scanned (the default): left out before sampling, by name
    with (
        pytest.warns(UnreadableVideoWarning, match=r"spoilt: 12 of 12 frames did not decode \(0-11\)"),
        pytest.warns(UserWarning, match=r"1 of 2 videos have no run of 2 good frames.*for damaged frames.*spoilt"),
    ):
        batch = first_batch(source, "clip", frames=2, stride=1)
    assert {video_id(clip) for clip in batch["clips"]} == {0}


# -- damaged frames ----------------------------------------------------------------------------------------


def damage(path, start: float, end: float) -> None:
    """Scramble the bytes of ``path``'s media data from fraction ``start`` to ``end`` of it."""
    data = bytearray(path.read_bytes())
    mdat = data.find(b"mdat")
    size = len(data) - mdat
    for k in range(mdat + int(size * start), mdat + int(size * end)):
        data[k] = (data[k] * 7 + 13) % 256
    path.write_bytes(bytes(data))


def frames_before_the_first_error(path) -> int:
    """Frames PyAV's plain decoder gives before it stops at the damage (an oracle independent of ours)."""
    count = 0
    with av.open(str(path)) as container:
        try:
            for _ in container.decode(container.streams.video[0]):
                count += 1
        except av.error.FFmpegError:
            pass
    return count


def sampled_frames(source, batches: int = 4, **kwargs) -> set[tuple[int, int]]:
    """(video id, frame index) of every frame in a few batches of consecutive 4-frame clips; each clip's
    gray levels must be its frames in order (so no clip holds a concealed or missing frame)."""
    options = {"image_size": 16, "batch_size": 32, "num_workers": 0, "augment": NO_AUG, "hflip": False,
               "frames": 4, "stride": 1, **kwargs}
    seen = set()
    loader = iter(make_loader(source, "clip", **options))
    for _ in range(batches):
        for clip in next(loader)["clips"]:
            index = frame_index(clip)
            assert index == list(range(index[0], index[0] + 4)), f"a clip with a hole or a wrong frame: {index}"
            seen |= {(video_id(clip), i) for i in index}
    return seen


def test_a_damaged_stretch_costs_only_its_frames(tmp_path):
    write_video(tmp_path / "a.mp4", index_frames(40, 0))
    damage(tmp_path / "a.mp4", 0.4, 0.5)
    head = frames_before_the_first_error(tmp_path / "a.mp4")
    assert 8 <= head < 30  # the damage is where it was put
    source = open_source(tmp_path)
    assert source.videos[0].frames == 40  # it opens and probes fine: only a full decode finds the damage
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        seen = {i for _, i in sampled_frames(source)}
    (message,) = [str(w.message) for w in caught if issubclass(w.category, UnreadableVideoWarning)]
    match = re.fullmatch(rf"video {re.escape(str(tmp_path / 'a.mp4'))}: (\d+) of 40 frames did not decode "
                         rf"\({head}-(\d+)\); clips avoid them", message)
    assert match, message
    lost, last_bad = int(match[1]), int(match[2])
    assert lost == last_bad - head + 1 and last_bad < 39
    assert set(range(head)) <= seen  # the frames before the stretch ...
    assert seen & set(range(last_bad + 1, 40))  # ... and after it are sampled
    assert not seen & set(range(head, last_bad + 1))  # the damaged ones never


def test_a_truncated_tail_is_left_out(tmp_path):
    # the index before the data, as cameras write it, so the cut file still opens
    write_video(tmp_path / "full.mp4", index_frames(40, 0), container_options={"movflags": "faststart"})
    data = (tmp_path / "full.mp4").read_bytes()
    (tmp_path / "full.mp4").unlink()
    (tmp_path / "cut.mp4").write_bytes(data[: int(len(data) * 0.6)])
    head = frames_before_the_first_error(tmp_path / "cut.mp4")
    source = open_source(tmp_path)
    with pytest.warns(UnreadableVideoWarning, match=rf"{40 - head} of 40 frames did not decode \({head}-39\)"):
        seen = {i for _, i in sampled_frames(source)}
    assert seen == set(range(head))  # every good frame, nothing past the cut


def test_one_corrupt_image_in_a_frame_folder(tmp_path):
    write_frames(tmp_path / "drive", index_frames(20, 0))
    (tmp_path / "drive" / "frame7.png").write_bytes(b"\x89PNG not really")
    source = open_source(tmp_path)
    with pytest.warns(UnreadableVideoWarning) as caught:
        seen = {i for _, i in sampled_frames(source, batches=6)}
    assert [str(w.message) for w in caught] == [
        f"video {tmp_path / 'drive'}: 1 of 20 frames did not decode (7); clips avoid them"
    ]
    assert seen == set(range(20)) - {7}  # both sides of it, every good frame, not the bad one


def test_damage_is_reported_once_per_video(tmp_path):
    write_frames(tmp_path / "drive", index_frames(20, 0))
    (tmp_path / "drive" / "frame3.png").write_bytes(b"")
    source = open_source(tmp_path)
    with pytest.warns(UnreadableVideoWarning):
        first_batch(source, "clip", frames=2, stride=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnreadableVideoWarning)  # a second loader: scanned, nothing new
        first_batch(source, "clip", frames=2, stride=1)


def test_nothing_left_after_the_scan_is_an_error_naming_why(tmp_path):
    write_frames(tmp_path / "drive", index_frames(12, 0))
    for k in range(1, 12, 2):  # every other frame: no run of 2 good frames
        (tmp_path / "drive" / f"frame{k}.png").write_bytes(b"")
    source = open_source(tmp_path)
    with pytest.warns(UnreadableVideoWarning, match=r"6 of 12 frames did not decode \(1, 3, 5, 7, \.\.\.\)"):
        with pytest.raises(NoUsableVideoError, match=r"no video has a run of 2 good frames, too few for 'clip' "
                                                     r"sampling \(1 of 1 have frames that do not decode\)"):
            first_batch(source, "clip", frames=2, stride=1)
    assert issubclass(NoUsableVideoError, ValueError)  # the pretrain and run commands' exit 2


def test_nothing_left_while_sampling_in_a_worker_keeps_our_message(tmp_path):
    write_frames(tmp_path / "drive", index_frames(12, 0))
    source = open_source(tmp_path)
    for image in (tmp_path / "drive").iterdir():
        image.write_bytes(b"spoilt after probing")
    loader = make_loader(source, "clip", image_size=16, batch_size=4, num_workers=1, frames=2, stride=1,
                         scan=False)
    with pytest.raises(NoUsableVideoError) as caught:
        next(iter(loader))
    assert "Original Traceback" in str(caught.value)  # PyTorch's wrapping ...
    assert worker_error_message(caught.value).startswith(  # ... and our sentence out of it
        f"every video failed to decode while sampling (last: {tmp_path / 'drive'}: 2 frame(s) did not decode")


def test_frame_ranges_and_good_runs():
    assert frame_ranges([3, 19, 20, 21, 40]) == "3, 19-21, 40"
    assert frame_ranges([1, 3, 5, 7, 9], limit=2) == "1, 3, ..."
    video = Video("v", Path("v"), 12, None, 8, 8, bad_frames=(0, 4, 5, 11))
    assert good_runs(video) == [(1, 3), (6, 5)]
    assert good_runs(Video("w", Path("w"), 5, None, 8, 8)) == [(0, 5)]


def test_loader_argument_errors(videos, corpus):
    with pytest.raises(
        ValueError, match="sampling must be one of clip, pair, sequence, labelled; got 'pairs'"
    ):
        make_loader(videos, "pairs")
    with pytest.raises(ValueError, match="'labelled' sampling needs per-frame labels"):
        make_loader(videos, "labelled")
    with pytest.raises(ValueError, match="stride must be an integer >= 1, got 0"):
        make_loader(videos, "clip", stride=0)
    with pytest.raises(
        ValueError, match="no video is long enough for 'sequence' sampling: it needs 94 frames"
    ):
        make_loader(videos, "sequence", blocks=4, stride=3, frames=8)
    with pytest.raises(ValueError, match=r"no 'val' videos in .*Pass split='all'"):
        make_loader(videos, "clip", split="val")
    with pytest.raises(ValueError, match="AugmentConfig.hue must be in"):
        AugmentConfig(hue=0.7)


def test_fingerprint_follows_the_files(tmp_path):
    write_video(tmp_path / "a.mp4", index_frames(20, 0))
    write_video(tmp_path / "b.mp4", index_frames(20, 1))
    first = open_source(tmp_path).fingerprint()
    assert re.fullmatch(r"[0-9a-f]{64}", first) and open_source(tmp_path).fingerprint() == first
    write_video(tmp_path / "b.mp4", index_frames(21, 1))  # rewritten: size and mtime change
    second = open_source(tmp_path).fingerprint()
    assert second != first
    stat = (tmp_path / "a.mp4").stat()
    os.utime(tmp_path / "a.mp4", ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))  # touched only
    assert open_source(tmp_path).fingerprint() not in (first, second)


# -- sampling ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("sampling", "fixture", "shapes"),
    [
        ("clip", "videos", {"clips": (8, 3, 4, 32, 32)}),
        (
            "pair",
            "frame_folders",
            {"clips": (8, 3, 4, 32, 32), "positives": (8, 3, 4, 32, 32), "video": (8,)},
        ),
        ("sequence", "bdd", {"blocks": (8, 3, 3, 4, 32, 32)}),
        (
            "labelled",
            "corpus",
            {"clips": (8, 3, 4, 32, 32), "drivable": (8, 32, 32), "lanes": (8, 32, 32), "boxes": (8, 32, 5)},
        ),
    ],
)
def test_batches_have_the_contract_shapes(sampling, fixture, shapes, request):
    source = open_source(request.getfixturevalue(fixture))
    batch = first_batch(source, sampling, augment=AugmentConfig(), split="all")
    assert {k: tuple(v.shape) for k, v in batch.items()} == shapes
    for key, value in batch.items():
        if key in ("drivable", "lanes"):
            assert value.dtype == torch.uint8 and set(value.unique().tolist()) <= {0, 1}
        elif key == "video":
            assert value.dtype == torch.int64 and set(value.tolist()) <= {0, 1}
            continue
        else:
            assert value.dtype == torch.float32
        if key != "boxes":
            assert 0.0 <= float(value.min()) and float(value.max()) <= 1.0
    if sampling == "labelled":
        boxes = batch["boxes"]
        real = boxes[..., 0] >= 0
        assert real.any() and (boxes[~real][:, 0] == -1).all()
        assert ((boxes[real][:, 1:] >= 0) & (boxes[real][:, 1:] <= 1)).all()


@pytest.mark.parametrize("fixture", ["videos", "frame_folders"])
def test_clips_are_frames_stride_apart_oldest_first(fixture, request):
    batch = first_batch(open_source(request.getfixturevalue(fixture)), "clip", stride=3, batch_size=16)
    for clip in batch["clips"]:
        first = frame_index(clip)[0]
        assert frame_index(clip) == [first, first + 3, first + 6, first + 9]


def test_pairs_come_from_one_video_at_different_times(videos):
    batch = first_batch(open_source(videos), "pair", stride=2, batch_size=32, min_gap=12, max_gap=20)
    gaps = []
    for a, b in zip(batch["clips"], batch["positives"], strict=True):
        assert video_id(a) == video_id(b)
        ia, ib = frame_index(a), frame_index(b)
        assert ia == [ia[0] + 2 * k for k in range(4)] and ib == [ib[0] + 2 * k for k in range(4)]
        gaps.append(ib[0] - ia[0])
    assert all(12 <= abs(g) <= 20 for g in gaps)
    assert min(gaps) < 0 < max(gaps)  # either clip may be the earlier one
    assert {video_id(a) for a in batch["clips"]} == {0, 1}


def test_pairs_carry_their_videos_id_unique_across_splits(videos, bdd):
    batch = first_batch(open_source(videos), "pair", batch_size=32)
    assert batch["video"].dtype == torch.int64 and batch["video"].shape == (32,)
    assert batch["video"].tolist() == [video_id(a) for a in batch["clips"]]  # a.mp4 is 0, more/b.mp4 1
    # The id is the video's index among all the source's videos, so val's one video is 2, not 0.
    assert set(first_batch(open_source(bdd), "pair", split="val")["video"].tolist()) == {2}
    train = first_batch(open_source(bdd), "pair", split="train", batch_size=32)
    assert set(train["video"].tolist()) == {0, 1}


def test_default_pairs_share_no_frame(videos):
    batch = first_batch(open_source(videos), "pair", stride=2, batch_size=32)
    for a, b in zip(batch["clips"], batch["positives"], strict=True):
        assert abs(frame_index(a)[0] - frame_index(b)[0]) >= 8


def test_sequence_blocks_are_consecutive(bdd):
    batch = first_batch(open_source(bdd), "sequence", stride=2, blocks=3, split="all")
    for blocks in batch["blocks"]:
        first = frame_index(blocks[0])[0]
        for j, block in enumerate(blocks):  # each block (3, T, H, W) starts one clip span after the last
            assert frame_index(block) == [first + 8 * j + 2 * k for k in range(4)]
        assert len({video_id(b) for b in blocks}) == 1


def test_split_selects_videos(bdd):
    batch = first_batch(open_source(bdd), "clip", split="val")
    assert {video_id(c) for c in batch["clips"]} == {2}


def test_loader_is_deterministic_for_a_seed(videos):
    source = open_source(videos)

    def batches(seed: int, workers: int = 0) -> list[torch.Tensor]:
        loader = make_loader(source, "pair", image_size=24, batch_size=4, num_workers=workers, seed=seed)
        it = iter(loader)
        return [torch.cat([b["clips"], b["positives"]]) for b in (next(it), next(it))]

    a, b, c = batches(0), batches(0), batches(1)
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    assert not torch.equal(a[0], c[0])
    with_workers = batches(0, workers=2)
    assert all(torch.equal(x, y) for x, y in zip(with_workers, batches(0, workers=2), strict=True))
    assert torch.equal(with_workers[0], a[0])  # worker 0 draws the stream the calling process would


# -- augmentation ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def texture_video(tmp_path_factory):
    """A still, textured scene: every frame the same random image."""
    root = tmp_path_factory.mktemp("still")
    image = np.random.default_rng(0).integers(0, 256, (1, 48, 64, 3), dtype=np.uint8)
    image = np.repeat(image, 4, axis=2).reshape(1, 48, 64 * 4, 3)[:, :, :64]  # blocky: survives H.264
    write_video(root / "still.mp4", np.repeat(image, 30, axis=0))
    return root


def test_augmentation_is_the_same_for_every_frame_and_differs_between_pair_members(texture_video):
    batch = first_batch(open_source(texture_video), "pair", augment=AugmentConfig(), batch_size=16)
    for key in ("clips", "positives"):
        clips = batch[key]
        frame_spread = (clips - clips[:, :, :1]).abs().amax(dim=(1, 2, 3, 4))
        assert float(frame_spread.max()) < 2 / 255  # a still scene stays still: same crop, same colours
    member_diff = (batch["clips"] - batch["positives"]).abs().mean(dim=(1, 2, 3, 4))
    assert (member_diff > 0.02).all()  # each member drew its own crop and colours


def test_colour_ops_keep_range_and_frames_alike():
    rng = np.random.default_rng(1)
    frame = torch.rand(3, 1, 16, 16)
    clip = frame.expand(3, 4, 16, 16).contiguous()
    cfg = AugmentConfig(jitter_p=1.0, grayscale_p=0.0)
    for _ in range(20):
        aug = draw(cfg, rng, 16, 16, hflip=True)
        out = apply_colour(clip, aug)
        assert out.shape == clip.shape and 0 <= float(out.min()) and float(out.max()) <= 1
        assert torch.allclose(out, out[:, :1].expand_as(out))
        assert {name for name, _ in aug.jitter} == {"brightness", "contrast", "saturation", "hue"}
    gray = apply_colour(clip, ClipAugment(Box(0, 0, 1, 1), gray=True))
    assert torch.allclose(gray[0], gray[1]) and torch.allclose(gray[1], gray[2])
    plain = draw(AugmentConfig.none(), rng, 64, 48, hflip=True)
    assert plain == ClipAugment(centre_box(64, 48)) and torch.equal(apply_colour(clip, plain), clip)


def test_random_crops_stay_inside_the_frame():
    rng = np.random.default_rng(2)
    cfg = AugmentConfig(crop_scale=(0.2, 1.0))
    for _ in range(200):
        box = draw(cfg, rng, 64, 36, hflip=False).box
        assert 0 <= box.x0 and box.x0 + box.w <= 1 + 1e-9 and 0 <= box.y0 and box.y0 + box.h <= 1 + 1e-9
        area = box.w * 64 * box.h * 36 / 36**2  # as a fraction of the largest centred square
        assert 0.2 - 1e-6 <= area <= 1 + 1e-6 or (box.w * 64, box.h * 36) == (36, 36)


def test_label_crops_and_flips():
    mask = np.zeros((8, 8), dtype=np.uint8)
    mask[:, :2] = 1  # the left quarter
    assert crop_mask(mask, Box(0, 0, 1, 1), 4, flip=False)[:, 0].all()
    assert crop_mask(mask, Box(0, 0, 1, 1), 4, flip=True)[:, 3].all()
    assert not crop_mask(mask, Box(0.5, 0, 0.5, 1), 4, flip=False).any()
    boxes = np.array([[0, 0.25, 0.5, 0.1, 0.2], [1, 0.9, 0.5, 0.1, 0.1], [-1, 0, 0, 0, 0]], np.float32)
    out = crop_boxes(boxes, Box(0, 0, 0.5, 1), flip=False, max_boxes=4)
    assert out[:, 0].tolist() == [0, -1, -1, -1]  # the second box is outside the crop
    np.testing.assert_allclose(out[0, 1:], [0.5, 0.5, 0.2, 0.2], atol=1e-6)
    flipped = crop_boxes(boxes, Box(0, 0, 0.5, 1), flip=True, max_boxes=4)
    np.testing.assert_allclose(flipped[0, 1:], [0.5, 0.5, 0.2, 0.2], atol=1e-6)
    np.testing.assert_allclose(crop_boxes(boxes, Box(0, 0, 1, 1), True, 4)[0, 1], 0.75, atol=1e-6)


def test_hflip_mirrors_frames_and_labels_only_where_allowed(corpus):
    source = open_source(corpus)
    flip_always = AugmentConfig(crop_scale=None, jitter_p=0, grayscale_p=0, flip_p=1.0)
    kwargs = {"batch_size": 8, "seed": 5, "targets": True, "split": "all"}
    plain = first_batch(source, "labelled", augment=NO_AUG, **kwargs)
    flipped = first_batch(source, "labelled", augment=flip_always, hflip=True, **kwargs)
    refused = first_batch(source, "labelled", augment=flip_always, hflip=False, **kwargs)
    assert all(torch.equal(plain[k], refused[k]) for k in plain)
    assert torch.equal(flipped["clips"], plain["clips"].flip(-1))
    assert torch.equal(flipped["drivable"], plain["drivable"].flip(-1))
    assert torch.equal(flipped["lanes"], plain["lanes"].flip(-1))
    real = plain["boxes"][..., 0] >= 0
    assert torch.equal(flipped["boxes"][..., 0], plain["boxes"][..., 0])
    torch.testing.assert_close(flipped["boxes"][real][:, 1], 1 - plain["boxes"][real][:, 1])
    torch.testing.assert_close(flipped["boxes"][real][:, 2:], plain["boxes"][real][:, 2:])
    assert torch.equal(flipped["lateral_offset"], -plain["lateral_offset"])
    assert torch.equal(flipped["heading_error"], -plain["heading_error"])
    assert torch.equal(flipped["gap_ahead"], plain["gap_ahead"])


# -- the rendered corpus -----------------------------------------------------------------------------------


def interior(mask: torch.Tensor) -> torch.Tensor:
    """``mask`` pixels whose 3x3 neighbourhood is all in ``mask``."""
    outside = (~mask).float()[None, None]
    return mask & (torch.nn.functional.max_pool2d(outside, 3, stride=1, padding=1)[0, 0] == 0)


@pytest.mark.parametrize(
    "augment", [NO_AUG, AugmentConfig(jitter_p=0, grayscale_p=0)], ids=["plain", "cropped"]
)
def test_labelled_masks_match_the_frames(corpus, augment):
    batch = first_batch(
        open_source(corpus), "labelled", augment=augment, batch_size=16, split="all", image_size=48
    )
    for clip, drivable, lanes in zip(batch["clips"], batch["drivable"], batch["lanes"], strict=True):
        last = clip[:, -1]  # labels belong to the clip's last frame
        # Pixels whose 3x3 neighbourhood has one label: edges blend colours (anti-aliasing, 4:2:0 chroma).
        road = interior((drivable == 1) & (lanes == 0))
        other = interior(drivable == 0)
        assert road.sum() > 10 and other.sum() > 10
        road_mean = last[:, road].mean(dim=1, keepdim=True)
        other_mean = last[:, other].mean(dim=1, keepdim=True)
        assert float((road_mean - other_mean).norm()) > 0.1
        # Road pixels look like the road, not like the rest of the picture.
        near_road = (last[:, road] - road_mean).norm(dim=0) < (last[:, road] - other_mean).norm(dim=0)
        assert float(near_road.float().mean()) > 0.95
        # Lane paint is brighter than the asphalt around it.
        if (lanes == 1).sum() > 3:
            assert float(last[:, lanes == 1].mean()) > float(road_mean.mean()) + 0.05


def test_make_videos_writes_videos_labels_and_an_index(corpus):
    info = json.loads((corpus / "corpus.json").read_text())
    assert info["format"] == "offenc-bench-video-corpus" and info["version"] == CORPUS_VERSION == 2
    assert info["probe_units"] == {"lateral_offset": "px", "heading_error": "px", "gap_ahead": "px", "road_offset": "px"}
    assert (info["env"], info["seed"], info["image_size"], info["fps"], info["frames"]) == (
        "highway",
        3,
        48,
        10,
        120,
    )
    assert info["labels"]["box_classes"] == ["vehicle", "ego"]
    assert [v["split"] for v in info["videos"]] == ["train", "val"]
    rl = info["rl_appearance"]
    for entry in info["videos"]:
        assert entry["ended"] == "length" and entry["frames"] == 60
        look, options = entry["appearance"], entry["env_options"]
        assert (
            look["ground"] != rl["ground"]
            and look["asphalt"] != rl["asphalt"]
            and look["texture"] != rl["texture"]
        )
        assert (options["view_ahead"], options["view_behind"]) != (28.0, 12.0)
        with av.open(str(corpus / "videos" / entry["file"])) as container:
            stream = container.streams.video[0]
            assert (stream.frames, stream.width, stream.height) == (60, 48, 48)
        labels = np.load(corpus / "labels" / f"{entry['name']}.npz")
        assert labels["drivable"].shape == labels["lanes"].shape == (60, 48, 6)
        assert labels["drivable"].dtype == np.uint8 and labels["mask_size"].tolist() == [48, 48]
        assert labels["boxes"].dtype == np.float32 and labels["boxes"].shape[::2] == (60, 5)
        assert (labels["boxes"][..., 0] == 1).sum(axis=1).tolist() == [1] * 60  # the ego, every frame
        for key in ("lateral_offset", "heading_error", "gap_ahead", "speed", "steering", "s", *PROBE_LABELS):
            assert labels[key].shape == (60,) and labels[key].dtype == np.float32
        # the probe's targets are the ground truth in pixels of this frame
        px = (options["view_ahead"] + options["view_behind"]) / 48
        assert np.allclose(labels["probe_lateral_offset"] * px, labels["lateral_offset"], atol=1e-4)
        assert (labels["probe_gap_ahead"] <= GAP_CAP_FRACTION * 48 + 1e-4).all()
        # The autopilot keeps to the road, and the ground truth is in range.
        half_lane = options["lane_width"] / 2
        assert np.abs(labels["lateral_offset"]).max() <= half_lane + 1e-4
        assert np.abs(labels["heading_error"]).max() < 0.5
        assert ((labels["gap_ahead"] >= 0) & (labels["gap_ahead"] <= GAP_CAP)).all()
        assert np.diff(labels["s"]).min() > 0  # always moving forward


def test_make_videos_is_deterministic_and_refuses_to_overwrite(corpus, tmp_path):
    again = tmp_path / "again"
    make_videos(again, hours=6 / 3600, image_size=48, fps=FPS, seed=3, video_seconds=6, progress=False)
    first = np.load(corpus / "labels" / "highway-00000.npz")
    second = np.load(again / "labels" / "highway-00000.npz")
    assert all(np.array_equal(first[k], second[k]) for k in first.files)
    # the encoder is deterministic too: the same recipe renders the same video bytes
    assert (corpus / "videos" / "highway-00000.mp4").read_bytes() == (again / "videos" / "highway-00000.mp4").read_bytes()
    with pytest.raises(FileExistsError, match="already holds a corpus"):
        make_videos(again, hours=0.001, image_size=32, progress=False)
    with pytest.raises(ValueError, match="env 'carla' offers no corpus recorder for make-videos; envs that do: "
                                         "bullet, highway"):
        make_videos(tmp_path / "x", hours=0.001, env="carla")
    with pytest.raises(ValueError, match="image_size must be an even integer"):
        make_videos(tmp_path / "x", hours=0.001, image_size=33)


def test_a_corpus_is_identified_by_its_recipe_and_labels_not_its_render(corpus, tmp_path):
    again = tmp_path / "again"
    make_videos(again, hours=12 / 3600, image_size=48, fps=FPS, seed=3, video_seconds=6, progress=False)
    first = open_source(corpus).fingerprint()
    # a fresh render of the same recipe (new mtimes; H.264 bytes may differ) is the same data
    assert open_source(again).fingerprint() == first
    video = again / "videos" / "highway-00000.mp4"
    video.write_bytes(video.read_bytes())  # rewritten: a new mtime
    assert open_source(again).fingerprint() == first
    labels = again / "labels" / "highway-00001.npz"
    data = dict(np.load(labels))
    data["speed"] = data["speed"] + 1.0
    np.savez(labels, **data)
    assert open_source(again).fingerprint() != first


def test_labelled_render_draws_the_same_picture():
    from offenc_bench_plugins.envs.highway import HighwayDrivingEnv

    plain = HighwayDrivingEnv(image_size=32, traffic=2.0)
    labelled = HighwayDrivingEnv(image_size=32, traffic=2.0, labels=True)
    a, _ = plain.reset(seed=4)
    b, _ = labelled.reset(seed=4)
    assert np.array_equal(a, b) and labelled.labels.drivable.any() and plain.labels is None
    state = labelled.driving_state()
    assert set(state) >= {"lateral_offset", "heading_error", "gap_ahead", "lane", "speed"}


def test_labels_stay_decoded_within_the_cache_budget(corpus, monkeypatch):
    """Labelled sampling decodes each video's labels once while they fit the byte budget; over it, the
    least recently used are dropped (a cache that misses on every draw cost 21 s of a quick run)."""
    from offenc_bench.data import clips

    loads = []
    real_load = np.load
    monkeypatch.setattr(clips.np, "load", lambda path, *a, **k: loads.append(path) or real_load(path, *a, **k))
    first_batch(open_source(corpus), "labelled", batch_size=32, split="all")
    assert len(loads) == 2  # 32 labelled samples of 2 videos: each labels file read once
    loads.clear()
    monkeypatch.setattr(clips, "LABEL_CACHE_BYTES", 1)  # room for the labels in use only
    batch = first_batch(open_source(corpus), "labelled", batch_size=32, split="all", targets=True)
    switches = 1 + int((batch["video"][1:] != batch["video"][:-1]).sum())
    assert len(loads) == switches  # each change of video reads its labels again
