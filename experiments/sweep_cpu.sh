#!/usr/bin/env bash
# The reduced-budget sweep behind experiments/RESULTS.md on a 2-core CPU: the paper's 4 variants x
# 5 seeds at N=5 (one vmapped program per variant), 32 episodes per update in 8 minibatches of 4
# (32 gradient steps per update: at this budget, the number of steps is what limits learning).
# Resumable: rerun it with a larger STEPS to continue every run from its last checkpoint.
# The paper's budget on a GPU: JAX_PLATFORMS=cuda STEPS=2000000 ENVS=128 MINIBATCHES=8 (fresh run directories).
set -euo pipefail
STEPS=${STEPS:-32000}
ENVS=${ENVS:-32}
MINIBATCHES=${MINIBATCHES:-8}
PY=${PY:-.venv/bin/python}
for v in ${VARIANTS:-mad_gnn no_stability mlp_critic centralized_actor}; do
  name=paper_${v}_n5_s5
  resume=$([ -d runs/$name/checkpoints ] && echo --resume || true)
  JAX_PLATFORMS=${JAX_PLATFORMS:-cpu} $PY -m experiments.train --n 5 --seeds 5 --variant $v --name $name --num-envs $ENVS --num-minibatches $MINIBATCHES \
    --total-env-steps $STEPS --checkpoint-every 10 --no-progress $resume
done
