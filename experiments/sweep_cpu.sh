#!/usr/bin/env bash
# The paper's runs (issue 12 section 2): 4 variants x 5 seeds at N=5, one vmapped program per
# variant, with the defaults (128 episodes per update, 4 epochs x 8 minibatches) and STEPS env
# steps per seed (default the paper's 2M). Resumable: rerun it to continue every unfinished run
# from its last checkpoint (a finished run is resumed at its end, which trains nothing). Runs go to
# RUNS_DIR/paper_<variant>_n5_s5 (keep RUNS_DIR outside the checkout for long runs).
# On a GPU: JAX_PLATFORMS=cuda experiments/sweep_cpu.sh.
# A seed that turns NaN would stop its run, and every rerun would stop at the same point (resumes
# are bit-identical), so the sweep goes on with the other seeds (--on-nonfinite continue); the
# diverged seed shows in metrics.jsonl as rows with "nonfinite": true.
set -euo pipefail
STEPS=${STEPS:-2000000}
ENVS=${ENVS:-128}
MINIBATCHES=${MINIBATCHES:-8}
RUNS_DIR=${RUNS_DIR:-runs}
PY=${PY:-.venv/bin/python}
for v in ${VARIANTS:-mad_gnn no_stability mlp_critic centralized_actor}; do
  name=paper_${v}_n5_s5
  resume=$([ -d "$RUNS_DIR/$name/checkpoints" ] && echo --resume || true)
  JAX_PLATFORMS=${JAX_PLATFORMS:-cpu} $PY -m experiments.train --n 5 --seeds 5 --variant $v --name $name --runs-dir "$RUNS_DIR" \
    --num-envs $ENVS --num-minibatches $MINIBATCHES --total-env-steps $STEPS --checkpoint-every 5 --no-progress --on-nonfinite continue $resume
done
