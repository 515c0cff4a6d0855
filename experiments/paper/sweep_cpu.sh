#!/usr/bin/env bash
# The paper's runs: 4 variants x 5 seeds at N=5, one vmapped program per
# variant, with the schedule of the runs shipped in experiments/checkpoints/ (128 episodes per
# update, EPOCHS=4 epochs x MINIBATCHES=8 minibatches; EPOCHS=2 MINIBATCHES=16 trains with the
# library's default schedule) and STEPS env steps per seed (default the paper's 2M). Resumable:
# rerun it to continue every unfinished run from its last checkpoint. Runs go to
# RUNS_DIR/paper_<variant>_n5_s5 (keep RUNS_DIR outside the checkout for long runs).
# On a GPU: JAX_PLATFORMS=cuda experiments/paper/sweep_cpu.sh.
#
# Runs that have their STEPS already are left alone (`python -m experiments.paper.runs todo`), and so
# are variants whose finished run is shipped in experiments/checkpoints/ (RETRAIN=1 trains them).
# First, every run parked in .runs-in-flight/ (`make paper-park`, committed so that it outlives
# the machine) that is ahead of its copy in RUNS_DIR is put back there, and resumed
# (`python -m experiments.paper.runs unpark`; PARKED= another folder).
# LANES=k trains k runs at once, each lane pinned to its own nproc/k cores (taskset); never more
# lanes than runs left, so the last run gets every core. Each lane goes through the variants in
# order and takes every one that no other process holds: a run directory is trained by one
# process at a time (flock on RUNS_DIR/.paper_<variant>_n5_s5.lock), so the lanes share the work,
# and a second sweep started by mistake skips what the first is training.
# On the 2-core CPU two one-core lanes train 1.67x as many updates per hour as one lane on both
# cores (42.5 s per update each, against 35.6 s alone; the update scales poorly to two threads).
#
# A seed that turns NaN would stop its run, and every rerun would stop at the same point (resumes
# are bit-identical), so the sweep goes on with the other seeds (--on-nonfinite continue); the
# diverged seed shows in metrics.jsonl as rows with "nonfinite": true.
set -euo pipefail

train() {  # one variant's run: started, resumed, or skipped if another process holds it
  local name=paper_${1}_n5_s5
  if ! flock -n 9; then
    echo "$name: another process is training it; skipped"
    return 0
  fi
  # a lane reaches a variant that another lane finished since the sweep's start: not resumed for nothing
  if [ -z "$($PY -m experiments.paper.runs todo --runs-dir "$RUNS_DIR" --total-env-steps "$STEPS" --variants "$1" --shipped "")" ]; then
    echo "$name: has its $STEPS env steps already; skipped"
    return 0
  fi
  local resume
  resume=$([ -d "$RUNS_DIR/$name/checkpoints" ] && echo --resume || true)
  JAX_PLATFORMS=${JAX_PLATFORMS:-cpu} $PY -m mad_gnn.cli.train --n 5 --seeds 5 --variant "$1" --name "$name" --runs-dir "$RUNS_DIR" \
    --num-envs "$ENVS" --update-epochs "$EPOCHS" --num-minibatches "$MINIBATCHES" --total-env-steps "$STEPS" --checkpoint-every 5 --no-progress --on-nonfinite continue $resume
}

# Everything runs inside main, which bash parses whole before it starts: a running sweep is not
# thrown off when this file is edited (bash reads a script as it goes).
main() {
  STEPS=${STEPS:-2000000}
  ENVS=${ENVS:-128}
  EPOCHS=${EPOCHS:-4}
  MINIBATCHES=${MINIBATCHES:-8}
  RUNS_DIR=${RUNS_DIR:-runs}
  PY=${PY:-.venv/bin/python}
  LANES=${LANES:-1}
  VARIANTS=${VARIANTS:-mad_gnn no_stability mlp_critic centralized_actor}
  mkdir -p "$RUNS_DIR"

  if ! [[ "$LANES" =~ ^[1-9][0-9]*$ ]]; then
    echo "LANES must be a positive integer, got '$LANES'" >&2
    exit 2
  fi
  if [ -z "${SWEEP_LANE:-}" ]; then  # the top-level call: only what is unfinished, at most one lane per run
    $PY -m experiments.paper.runs unpark --runs-dir "$RUNS_DIR" --variants $VARIANTS ${PARKED:+--parked "$PARKED"}
    shipped=$([ -n "${RETRAIN:-}" ] && echo "" || echo "${SHIPPED:-$(cd "$(dirname "$0")/.." && pwd)/checkpoints}")
    VARIANTS=$($PY -m experiments.paper.runs todo --runs-dir "$RUNS_DIR" --total-env-steps "$STEPS" --variants $VARIANTS \
      --shipped "$shipped")
    if [ -z "$VARIANTS" ]; then
      echo "every paper run has its $STEPS env steps (in $RUNS_DIR, or shipped)"
      exit 0
    fi
    left=$(wc -w <<< "$VARIANTS")
    [ "$LANES" -gt "$left" ] && LANES=$left
    echo "to train: $VARIANTS ($LANES lane(s))"
    export VARIANTS SWEEP_LANE=1
  fi
  if [ "$LANES" -gt 1 ]; then
    cores=$(nproc)
    per=$((cores / LANES))
    if [ "$per" -lt 1 ]; then
      echo "LANES=$LANES is more than the $cores cores of this machine" >&2
      exit 2
    fi
    pids=()
    for ((i = 0; i < LANES; i++)); do
      LANES=1 taskset -c "$((i * per))-$((i * per + per - 1))" "$0" &
      pids+=($!)
      sleep "${LANE_STAGGER:-1}"  # lane i takes its first variant before lane i+1 looks
    done
    status=0
    for p in "${pids[@]}"; do wait "$p" || status=$?; done
    exit $status
  fi

  for v in $VARIANTS; do
    train "$v" 9>"$RUNS_DIR/.paper_${v}_n5_s5.lock"
  done
}

main "$@"
exit
