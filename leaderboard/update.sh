#!/usr/bin/env bash
# Run (or resume) the published CPU boards and rebuild their pages.
#
#   leaderboard/update.sh                      # both boards, the encoder board first (from the repo root,
#                                              # after the README's install line)
#   leaderboard/update.sh head-board           # one board
#   leaderboard/update.sh --partial [BOARD..]  # publish what has finished so far, without running anything
#   leaderboard/update.sh head-board -- --executor ray --num-cpus 2   # arguments after -- go to `offenc-bench
#                                              # run` (here: two runs at once on a 2-core machine)
#
# Board -> leaderboard directory: suites/encoder-board.yaml -> leaderboard/encoders/, suites/head-board.yaml ->
# leaderboard/heads/. Each holds its runs (runs/<suite>/), accepted submissions (submissions/, see
# `offenc-bench submit --leaderboard leaderboard/encoders`) and the report built over both.
# Runs go to runs/leaderboard/ (not committed: corpus, logs, resume states; both boards share its corpus and
# pretrained checkpoints, whose weights are published in leaderboard/checkpoints/ and loaded from there on a
# fresh clone); a rerun skips every finished run, so an interrupted update resumes where it stopped, also
# from the runs already published in leaderboard/*/runs/ (copied back in first). When a board
# has run to the end, its runs/<suite>/ is made to hold exactly its current runs (the ids in
# runs/leaderboard/<suite>/runs.txt: result.json and curves.csv of each) and its page is rebuilt over them.
# --partial copies every finished run of the board and builds its page with --allow-mixed, so a board that
# takes several stretches of background compute can be committed as it lands; the page then says which
# seeds are missing. The boards' corpus (suites/data/corpus-bullet-cpu/) is rendered on a fresh clone and given
# the manifest their checkpoints were trained with, so the published checkpoint and run ids are found again.
set -euo pipefail
cd "$(dirname "$0")/.."
partial=0
if [ "${1:-}" = "--partial" ]; then partial=1; shift; fi
boards=()
while [ $# -gt 0 ] && [ "$1" != "--" ]; do boards+=("$1"); shift; done
[ "${1:-}" = "--" ] && shift
run_args=("$@")
[ ${#boards[@]} -eq 0 ] && boards=(encoder-board head-board)
page() {
  case "$1" in
    encoder-board) echo leaderboard/encoders ;;
    head-board) echo leaderboard/heads ;;
    *) echo "unknown board '$1' (boards: encoder-board, head-board)" >&2; exit 2 ;;
  esac
}
# the boards' finished checkpoints (weights, not resume states) and their pretraining loss curves
publish_checkpoints() {
  mkdir -p leaderboard/pretraining leaderboard/checkpoints
  for curve in runs/leaderboard/checkpoints/*.losses.csv runs/leaderboard/checkpoints/*.losses.png \
               runs/leaderboard/checkpoints/*.probe-curve.csv runs/leaderboard/checkpoints/*.probe-curve.png; do
    [ -f "$curve" ] && cp "$curve" leaderboard/pretraining/
  done
  for weights in runs/leaderboard/checkpoints/*.pt; do
    case "$weights" in *.state.pt|*.step-*.pt) continue ;; esac  # resume states and snapshots stay local
    [ -f "$weights" ] && cp -n "$weights" leaderboard/checkpoints/
  done
  return 0
}
# the in-domain probe against pretraining steps of every finished checkpoint that kept snapshots
# (`snapshot_every`), on the suite's in-domain corpus (`probe.in_domain`), unless its curve is there already
probe_curves() {
  local data
  data=$(.venv/bin/python -c "import sys; from offenc_bench.suite.config import load_suite; s = load_suite(sys.argv[1]); \
p = s.config.probe; print(s.resolve_path(p.in_domain) if p and p.in_domain else '')" "suites/$1.yaml")
  [ -n "$data" ] || return 0
  for weights in runs/leaderboard/checkpoints/*.pt; do
    case "$weights" in *.state.pt|*.step-*.pt) continue ;; esac
    local stem="${weights%.pt}"
    ls "$stem".step-*.pt > /dev/null 2>&1 || continue
    [ -f "$stem.probe-curve.csv" ] && continue
    .venv/bin/offenc-bench probe-curve "$weights" --data "$data" --clips 512 \
      --targets lateral_offset heading_error road_offset
  done
}
for suite in "${boards[@]}"; do
  out=$(page "$suite")
  published="$out/runs/$suite"
  places=("$out/runs")
  [ -d "$out/submissions" ] && places+=("$out/submissions")
  if [ "$partial" = 1 ]; then
    probe_curves "$suite"
    mkdir -p "$published"
    for dir in runs/leaderboard/"$suite"/*/; do
      [ -f "$dir/result.json" ] || continue
      id=$(basename "$dir")
      mkdir -p "$published/$id" && cp "$dir/result.json" "$dir/curves.csv" "$published/$id/"
    done
    publish_checkpoints
    .venv/bin/offenc-bench report "${places[@]}" --out "$out" --allow-mixed
    continue
  fi
  # Runs already published count as finished even on a fresh clone: seed runs/leaderboard with them.
  if [ -d "$published" ]; then
    mkdir -p "runs/leaderboard/$suite" && cp -rn "$published/." "runs/leaderboard/$suite/"
  fi
  # the corpus with the manifest the published checkpoints were trained with (why: leaderboard/corpus/pin.py),
  # and those checkpoints themselves: pretraining again on a fresh render gives other weights under the same
  # ids (its H.264 files can differ from the first render's by a few pixel levels), so the published runs'
  # weights are kept in leaderboard/checkpoints/ and loaded, not retrained
  .venv/bin/python leaderboard/corpus/pin.py "suites/$suite.yaml"
  mkdir -p runs/leaderboard/checkpoints
  for weights in leaderboard/checkpoints/*.pt; do
    [ -f "$weights" ] && cp -n "$weights" runs/leaderboard/checkpoints/
  done
  .venv/bin/offenc-bench run "suites/$suite.yaml" --out runs/leaderboard "${run_args[@]}"
  probe_curves "$suite"
  publish_checkpoints
  fresh="$published.new"
  rm -rf "$fresh" && mkdir -p "$fresh"
  while read -r id; do
    mkdir "$fresh/$id" && cp "runs/leaderboard/$suite/$id/result.json" "runs/leaderboard/$suite/$id/curves.csv" "$fresh/$id/"
  done < "runs/leaderboard/$suite/runs.txt"
  rm -rf "$published" && mv "$fresh" "$published"
  .venv/bin/offenc-bench report "${places[@]}" --out "$out"
done
