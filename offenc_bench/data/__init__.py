"""Driving-video data for offline pretraining: sources, clip sampling, augmentations, a rendered corpus.

::

    from offenc_bench.data import open_source, make_loader, AugmentConfig

    source = open_source("data/bdd100k")            # or any video folder, frame folders, a corpus
    loader = make_loader(source, "pair", image_size=64, batch_size=32, num_workers=2, seed=0)
    batch = next(iter(loader))                      # {"clips": (32,3,4,64,64), "positives": ...}

* :mod:`~offenc_bench.data.sources`: find and probe videos (PyAV, Pillow), read chosen frames;
* :mod:`~offenc_bench.data.scan`: which frames of each video decode (a damaged stretch costs only its
  clips), found once before sampling;
* :mod:`~offenc_bench.data.clips`: the samplings of :data:`offenc_bench.contracts.SAMPLINGS` as an
  endless DataLoader with worker processes;
* :mod:`~offenc_bench.data.augment`: clip-consistent augmentations in plain torch;
* :mod:`~offenc_bench.data.corpus`: ``make_videos``, the labelled corpus rendered from our simulators
  (imported on use: it loads the simulators).
"""

from offenc_bench.data.augment import AugmentConfig
from offenc_bench.data.clips import NoUsableVideoError, make_loader
from offenc_bench.data.sources import UnreadableVideoWarning, Video, VideoSource, open_source

__all__ = ["AugmentConfig", "NoUsableVideoError", "UnreadableVideoWarning", "Video", "VideoSource", "make_loader",
           "open_source"]
