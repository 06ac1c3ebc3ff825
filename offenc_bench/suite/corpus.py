"""A suite's ``corpus:`` block: the video corpus ``offenc-bench run`` renders before pretraining needs it.

A suite whose encoders pretrain on our own rendered videos can say how to render them instead of asking
the user to run ``offenc-bench make-videos`` first::

    corpus: {dir: data/corpus-quick, hours: 0.02, image_size: 64}
    encoders:
      - {name: vae, options: {width: 16}, pretrain: {data: data/corpus-quick, steps: 150}}
    probe: {data: data/corpus-quick}

``run`` renders the corpus when its folder holds none (or only the remains of an interrupted render) and
reuses it when ``corpus.json`` records the same settings and make-videos version; a corpus rendered with
other settings or by another version is an error rather than silently reused, because every checkpoint's
cache key depends on the data.
"""

from __future__ import annotations

import json
from pathlib import Path

from rich.console import Console

from offenc_bench.suite.config import Suite

#: The ``corpus:`` fields compared with what ``corpus.json`` records (suite field -> corpus.json key).
RECORDED_FIELDS = {"env": "env", "seed": "seed", "hours": "hours_requested", "image_size": "image_size",
                   "fps": "fps", "video_seconds": "video_seconds"}


def corpus_dir(suite: Suite) -> Path | None:
    """The folder the suite's ``corpus:`` block renders into, or None without such a block."""
    block = suite.config.corpus
    return None if block is None else suite.resolve_path(block.dir)


def corpus_is_rendered(suite: Suite) -> bool:
    """True when the suite has no ``corpus:`` block or its folder holds a corpus with matching settings.

    Raises:
        SuiteError: the folder holds a corpus rendered with other settings, or an unreadable corpus.json.
    """
    folder = corpus_dir(suite)
    if folder is None:
        return True
    record = folder / "corpus.json"
    if not record.is_file():
        return False
    try:
        rendered = json.loads(record.read_text())
    except (OSError, ValueError) as err:
        raise suite.error(("corpus", "dir"), f"{record} is unreadable ({err}); delete {folder} to re-render it") from None
    from offenc_bench.data.corpus import CORPUS_VERSION

    if rendered.get("version") != CORPUS_VERSION:  # an older autopilot and labels: not the data this code means
        raise suite.error(
            ("corpus", "dir"),
            f"{folder} holds a corpus of make-videos version {rendered.get('version')!r} ({record.name}), not "
            f"{CORPUS_VERSION}; delete the folder to re-render it, or point corpus.dir at another folder",
        )
    block = suite.config.corpus.model_dump()
    for field, key in RECORDED_FIELDS.items():
        if rendered.get(key) != block[field]:
            raise suite.error(
                ("corpus", field),
                f"{folder} holds a corpus rendered with {field} {rendered.get(key)!r} ({record.name}), not "
                f"{block[field]!r}; delete the folder to re-render it, or point corpus.dir at another folder",
            )
    return True


def is_pending_data(suite: Suite, data: str | Path) -> bool:
    """True when ``data`` (a path as the suite resolves it) is the suite's corpus, not rendered yet."""
    folder = corpus_dir(suite)
    return folder is not None and Path(data).resolve() == folder.resolve() and not corpus_is_rendered(suite)


def ensure_corpus(suite: Suite, console: Console | None = None, progress: bool = True) -> Path | None:
    """Render the suite's corpus unless it is there already; returns its folder (None without a block).

    An interrupted render (``videos/`` or ``labels/`` without ``corpus.json``, which ``make-videos``
    writes last) is redone from the start.
    """
    from offenc_bench.data.corpus import make_videos

    folder = corpus_dir(suite)
    if folder is None or corpus_is_rendered(suite):
        return folder
    console = console or Console(stderr=True)
    block = suite.config.corpus
    partial = any((folder / name).exists() for name in ("videos", "labels"))
    what = "re-rendering an interrupted corpus" if partial else "rendering the suite's corpus"
    console.print(f"corpus: {what}: {block.hours:g} h at {block.image_size} px from {block.env} into {folder}",
                  highlight=False)
    try:
        summary = make_videos(folder, block.hours, image_size=block.image_size, fps=block.fps, seed=block.seed,
                              env=block.env, video_seconds=block.video_seconds, overwrite=partial,
                              progress=progress)
    except (ValueError, FileExistsError) as err:
        raise suite.error(("corpus",), str(err)) from None
    console.print(f"corpus: {summary.videos} videos, {summary.frames} frames in {summary.out}", highlight=False)
    return folder

