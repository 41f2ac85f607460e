#!/bin/bash
# Issue 14 lever: a moderate collection tail (25 steps after the expert's first success) against the default 5,
# MT10 from pixels, 3k steps, the 36-task run's model (width 32, MLP trunk), two training seeds, arms interleaved.
cd /work/main
export MUJOCO_GL=egl MESA_SHADER_CACHE_DIR=$PWD/.cache/mesa HF_HUB_OFFLINE=1
W=/work/runs/tailmw
run() {
  local tail=$1 seed=$2 wd=$W/t$1-s$2
  mkdir -p $wd
  if [ "$seed" != 0 ]; then for d in $W/t$tail-s0/data-*; do ln -sfn $d $wd/$(basename $d); done; fi
  echo "t$tail s$seed start $(date -u +%FT%TZ) load $(cat /proc/loadavg) commit $(git rev-parse --short HEAD)" >> $W/meta
  flock /tmp/baku-heavy.lock .venv/bin/python benchmarks/metaworld.py --variant cpu-pixels --tasks mt10 --steps 3000 \
    --tail $tail --success last --workers 2 --render lowpoly --name cpu-pixels-mt10-3k-tail$tail-seed$seed-epyc-zen3 \
    --out $W/out-t$tail-s$seed --work $wd model.encoder_width=32 model.trunk=mlp train.seed=$seed train.progress=false \
    > $W/t$tail-s$seed.log 2>&1
  echo "t$tail s$seed end $(date -u +%FT%TZ) rc $? load $(cat /proc/loadavg)" >> $W/meta
}
run 5 0; run 25 0; run 25 1; run 5 1
