"""Render a CPU board's corpora if missing and give the head board's corpus the manifest its checkpoints were
trained with (a board whose first corpus has no pinned manifest here is rendered as it is).

    .venv/bin/python leaderboard/corpus/pin.py suites/encoder-board.yaml   (leaderboard/update.sh runs it)

Why: a pretrained checkpoint's id hashes its corpus' fingerprint, which covers the bytes of
``corpus.json`` and of every labels file, and every run id of a pretrained entry contains its checkpoint's
id. The boards' corpus was rendered with the recorder of commit 2302702 (or earlier). Rendered again on
2026-12-22, by that commit and by today's code, the two renders agree in every decoded frame of all 91
videos and every labels file; their ``corpus.json`` files differ in two descriptive fields only,
``appearance_note`` and ``rl_appearance``, which say what the RL env looks like (a look the corpus must
avoid). At 2302702 the bullet recorder filled them with the highway env's colours; since 0719c8a they name
bullet's own look. No pretraining or probe reads either field, but the fingerprint changes with them, so a
fresh clone would pretrain under new ids and rerun every published pretrained run instead of resuming the
board. With the old manifest back, the fingerprint is the one behind the published checkpoint ids.

The ids are then found again, but pretraining on a fresh render need not give the published weights
(the fingerprint leaves out the H.264 files, whose decoded pixels can differ between renders): the
published weights are in ``leaderboard/checkpoints/``, which ``update.sh`` loads instead of pretraining.

This script puts back the boards' manifest (``corpus-bullet-cpu.json`` beside it). It refuses when any
other field differs, because then the corpus itself has changed and is not the boards' corpus. It then
checks the fingerprint that the published checkpoint ids were made from.
"""
from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

from offenc_bench.data.sources import open_source
from offenc_bench.plugins import get_registry
from offenc_bench.suite.errors import SuiteError
from offenc_bench.suite.load import load_suite
from offenc_bench.suite.corpus import corpus_dir, ensure_corpus

PINNED = Path(__file__).with_name("corpus-bullet-cpu.json")
# the fingerprint behind the published checkpoints (moco-9f092eb1fbdc, byol-11b9601c4b6c, ...)
FINGERPRINT = "7d36872b4e7e65395f1efabe93d2a95f76666b1480df9d1c8fceb6c2fee2aea5"
DESCRIPTIVE = ("appearance_note", "rl_appearance")  # the fields no pretraining or probe reads


def pin(suite_file: str) -> Path:
    """Render the suite's corpus unless it exists and give it the pinned manifest; returns its folder."""
    try:
        suite = load_suite(suite_file, registry=get_registry())
        folder = corpus_dir(suite)
        if folder is None:
            raise SystemExit(f"{suite_file}: the suite has no corpus block, so there is nothing to pin")
        ensure_corpus(suite)
    except SuiteError as err:  # a corpus folder rendered with other settings, a bad suite: one line
        raise SystemExit(str(err)) from None
    if folder.name != PINNED.stem:  # a board whose corpus has no pinned manifest (the encoder board since 2026-12-24)
        print(f"corpus: {folder} has no pinned manifest in {PINNED.parent}; rendered as it is")
        return folder
    manifest = folder / "corpus.json"
    rendered, pinned = json.loads(manifest.read_text()), json.loads(PINNED.read_text())
    changed = sorted(k for k in set(rendered) | set(pinned)
                     if k not in DESCRIPTIVE and rendered.get(k) != pinned.get(k))
    if changed:
        raise SystemExit(
            f"{manifest}: differs from the boards' corpus ({PINNED}) in {', '.join(changed)}, not only in "
            f"the descriptive {' and '.join(DESCRIPTIVE)}: this render is another corpus, so the published "
            "checkpoints were not trained on it; a board on it is a new board (new checkpoint and run ids)")
    if manifest.read_bytes() != PINNED.read_bytes():
        shutil.copyfile(PINNED, manifest)
        print(f"corpus: {manifest} given the boards' manifest ({PINNED.name}; differs in "
              f"{' and '.join(DESCRIPTIVE)} only)")
    found = open_source(folder).fingerprint()
    if found != FINGERPRINT:
        raise SystemExit(f"{folder}: fingerprint {found}, not the boards' {FINGERPRINT}: its labels files differ "
                         "from the render the published checkpoints were trained on (delete the folder to "
                         "render it again)")
    return folder


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit("usage: python leaderboard/corpus/pin.py SUITE.yaml")
    pin(sys.argv[1])
