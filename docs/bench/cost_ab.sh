#!/bin/bash
# Issue 12's cost, two trees interleaved (A, B, A, B) with the same interpreter: the cost part of `scarf bench runtime`
# (bench.runtime --cost-only: 7-Scenes redkitchen, 31 frames, 6 submaps of 6 frames at 504 px, uploaded depth, one
# thread), OUT/cost_{a,b}_{1,2}.json; then `python docs/bench/cost_ab_table.py OUT` prints the table.
#   docs/bench/cost_ab.sh TREE_A TREE_B OUT [PYTHON]
set -e
A=$1; B=$2; OUT=$3; PY=${4:-$(pwd)/.venv/bin/python}
mkdir -p "$OUT"
ENV="OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 NUMPY_MADVISE_HUGEPAGE=0 MALLOC_ARENA_MAX=2"
for i in 1 2; do
  for t in a b; do
    if [ $t = a ]; then T=$A; else T=$B; fi
    (cd "$T" && env $ENV PYTHONPATH="$T" nice -n 19 "$PY" -m scarf_service.bench.runtime --cost-only "$OUT/cost_${t}_$i.json" --quiet)
  done
done
