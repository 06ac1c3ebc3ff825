#!/usr/bin/env bash
# Run (or resume) the published leaderboard's suite and rebuild the page from its results.
#
#   leaderboard/update.sh            # from the repository root, after the README's install line
#
# Runs go to runs/leaderboard/ (not committed: checkpoints, TensorBoard logs); a rerun skips every finished
# run, so an interrupted update resumes where it stopped, also from the runs already published in
# leaderboard/runs/ (on a fresh clone the corpus is rendered again and, when every run of an encoder is
# finished, its pretraining is not redone). When the suite has run to the end, leaderboard/runs/ is made
# to hold exactly its current runs (the ids in runs/leaderboard/paper-cpu/runs.txt: result.json and
# curves.csv of each; runs of an earlier version of the suite or code are dropped) and the report is
# rebuilt over them and leaderboard/submissions/.
set -euo pipefail
cd "$(dirname "$0")/.."
suite=paper-cpu
# Runs already published count as finished even on a fresh clone: seed runs/leaderboard with them.
if [ -d "leaderboard/runs/$suite" ]; then
  mkdir -p runs/leaderboard && cp -rn "leaderboard/runs/$suite" runs/leaderboard/
fi
.venv/bin/offenc-bench run "suites/$suite.yaml" --out runs/leaderboard "$@"
fresh="leaderboard/runs/$suite.new"
rm -rf "$fresh" && mkdir -p "$fresh"
while read -r id; do
  mkdir "$fresh/$id" && cp "runs/leaderboard/$suite/$id/result.json" "runs/leaderboard/$suite/$id/curves.csv" "$fresh/$id/"
done < "runs/leaderboard/$suite/runs.txt"
rm -rf "leaderboard/runs/$suite" && mv "$fresh" "leaderboard/runs/$suite"
places=(leaderboard/runs)
[ -d leaderboard/submissions ] && places+=(leaderboard/submissions)
.venv/bin/offenc-bench report "${places[@]}" --out leaderboard
