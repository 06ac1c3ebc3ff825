"""A suite's ``corpus:`` blocks: the video corpora ``offenc-bench run`` renders before pretraining needs them.

A suite whose encoders pretrain on our own rendered videos can say how to render them instead of asking
the user to run ``offenc-bench make-videos`` first::

    corpus: {dir: data/corpus-quick, hours: 0.02, image_size: 64}
    encoders:
      - {name: vae, options: {width: 16}, pretrain: {data: data/corpus-quick, steps: 150}}
    probe: {data: data/corpus-quick}

``corpus`` may also be a list of blocks, for example a transfer corpus (every video in a look of its
own) beside an in-domain one (``in_domain: true``: recorded by the suite's own RL env, with its env
options, look and routes) for the in-domain probe and the oracle control.

``run`` renders each corpus when its folder holds none (or only the remains of an interrupted render) and
reuses it when ``corpus.json`` records the same settings and make-videos version; a corpus rendered with
other settings or by another version is an error rather than silently reused, because every checkpoint's
cache key depends on the data.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console

from offenc_bench.console import log_console
from offenc_bench.locking import exclusive
from offenc_bench.suite.runs import Suite
from offenc_bench.suite.schema import CorpusConfig

if TYPE_CHECKING:
    from offenc_bench.data.corpus import VideoRenderer

#: The ``corpus:`` fields compared with what ``corpus.json`` records (suite field -> corpus.json key).
RECORDED_FIELDS = {"env": "env", "seed": "seed", "hours": "hours_requested", "image_size": "image_size",
                   "fps": "fps", "video_seconds": "video_seconds", "looks": "looks"}


def corpus_loc(suite: Suite, index: int, *field: str) -> tuple[str | int, ...]:
    """The suite key path of block ``index``'s ``field`` (no index when ``corpus`` is a single block)."""
    return ("corpus", index, *field) if isinstance(suite.config.corpus, list) else ("corpus", *field)


def corpus_dirs(suite: Suite) -> list[Path]:
    """The folders the suite's ``corpus:`` blocks render into, in block order (empty without a block)."""
    return [suite.resolve_path(block.dir) for block in suite.config.corpora]


def corpus_dir(suite: Suite) -> Path | None:
    """The folder of the suite's first ``corpus:`` block, or None without one."""
    dirs = corpus_dirs(suite)
    return dirs[0] if dirs else None


def in_domain_setting(suite: Suite):
    """The :class:`~offenc_bench.data.recording.InDomain` setting of the suite's own RL env: its env
    options as the suite writes them, its route file and route ids."""
    from offenc_bench.data.recording import InDomain

    return InDomain(dict(suite.config.env.options), str(suite.route_file), tuple(suite.config.routes.ids))


def block_is_rendered(suite: Suite, index: int) -> bool:
    """True when block ``index``'s folder holds a corpus rendered with its settings (False: none yet).

    Raises:
        SuiteError: the folder holds a corpus rendered with other settings, or an unreadable corpus.json.
    """
    block: CorpusConfig = suite.config.corpora[index]
    folder = suite.resolve_path(block.dir)
    record = folder / "corpus.json"
    if not record.is_file():
        return False
    try:
        rendered = json.loads(record.read_text())
    except (OSError, ValueError) as err:
        raise suite.error(corpus_loc(suite, index, "dir"),
                          f"{record} is unreadable ({err}); delete {folder} to re-render it") from None
    from offenc_bench.data.corpus import CORPUS_VERSION

    if rendered.get("version") != CORPUS_VERSION:  # an older autopilot and labels: not the data this code means
        raise suite.error(
            corpus_loc(suite, index, "dir"),
            f"{folder} holds a corpus of make-videos version {rendered.get('version')!r} ({record.name}), not "
            f"{CORPUS_VERSION}; delete the folder to re-render it, or point corpus.dir at another folder",
        )
    fields = block.model_dump()
    for field, key in RECORDED_FIELDS.items():
        if rendered.get(key) != fields[field]:
            raise suite.error(
                corpus_loc(suite, index, field),
                f"{folder} holds a corpus rendered with {field} {rendered.get(key)!r} ({record.name}), not "
                f"{fields[field]!r}; delete the folder to re-render it, or point corpus.dir at another folder",
            )
    wanted = in_domain_setting(suite).as_dict() if block.in_domain else None
    if rendered.get("in_domain") != wanted:
        what = ("in the suite's own env with its current env options and routes" if block.in_domain
                else "in looks of its own (a transfer corpus)")
        raise suite.error(
            corpus_loc(suite, index, "in_domain"),
            f"{folder} holds a corpus recorded with in_domain {rendered.get('in_domain')!r} ({record.name}), but "
            f"this block asks for one {what}; delete the folder to re-render it, or point dir at another folder",
        )
    return True


def corpus_is_rendered(suite: Suite) -> bool:
    """True when every ``corpus:`` block's folder holds a corpus with matching settings (or none is asked
    for); raises :class:`SuiteError` like :func:`block_is_rendered`."""
    return all(block_is_rendered(suite, i) for i in range(len(suite.config.corpora)))


def is_pending_data(suite: Suite, data: str | Path) -> bool:
    """True when ``data`` (a path as the suite resolves it) is one of the suite's corpora, not rendered yet."""
    target = Path(data).resolve()
    return any(folder.resolve() == target and not block_is_rendered(suite, i)
               for i, folder in enumerate(corpus_dirs(suite)))


def ensure_corpus(suite: Suite, console: Console | None = None, progress: bool = True,
                  render_many: VideoRenderer | None = None, render_parallel: int = 1) -> Path | None:
    """Render each of the suite's corpora unless it is there already; returns the first one's folder
    (None without a block). ``render_many`` renders videos elsewhere, ``render_parallel`` at a time (the Ray
    executor's tasks; see :func:`~offenc_bench.data.corpus.make_videos`): the same corpus, byte for byte.

    A render holds the folder's lock (:func:`offenc_bench.locking.exclusive`): another process that needs
    the corpus meanwhile (a shard started at the same moment) waits for it and then finds it rendered. An
    interrupted render (``videos/`` or ``labels/`` without ``corpus.json``, which ``make-videos`` writes
    last, and no process holding the lock) is redone from the start.
    """
    console = console or log_console()
    for index, block in enumerate(suite.config.corpora):
        if block_is_rendered(suite, index):
            continue
        folder = suite.resolve_path(block.dir)
        with exclusive(folder, f"corpus {folder}", lambda line: console.print(line, highlight=False)):
            if not block_is_rendered(suite, index):  # not rendered by the process we may have waited for
                _render_block(suite, index, folder, console, progress, render_many, render_parallel)
    return corpus_dir(suite)


def _render_block(suite: Suite, index: int, folder: Path, console: Console, progress: bool,
                  render_many: VideoRenderer | None, render_parallel: int) -> None:
    """Render block ``index`` into ``folder`` (its lock held), redoing an interrupted render."""
    from offenc_bench.data.corpus import make_videos

    block = suite.config.corpora[index]
    partial = any((folder / name).exists() for name in ("videos", "labels"))
    what = "re-rendering an interrupted corpus" if partial else "rendering the suite's corpus"
    kind = ("in-domain (the suite's own env)" if block.in_domain else
            f"transfer ({block.looks} shared looks)" if block.looks else "transfer (a look per video)")
    where = f", {render_parallel} videos at a time" if render_many is not None else ""
    console.print(f"corpus: {what}: {block.hours:g} h at {block.image_size} px from {block.env}, {kind}, "
                  f"into {folder}{where}", highlight=False)
    try:
        summary = make_videos(folder, block.hours, image_size=block.image_size, fps=block.fps,
                              seed=block.seed, env=block.env, video_seconds=block.video_seconds,
                              overwrite=partial, progress=progress, looks=block.looks,
                              in_domain=in_domain_setting(suite) if block.in_domain else None,
                              render_many=render_many, render_parallel=render_parallel)
    except (ValueError, FileExistsError) as err:
        raise suite.error(corpus_loc(suite, index), str(err)) from None
    console.print(f"corpus: {summary.videos} videos, {summary.frames} frames in {summary.out}",
                  highlight=False)
