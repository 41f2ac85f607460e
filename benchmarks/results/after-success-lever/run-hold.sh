#!/bin/bash
# Issue 14 lever: the 25-step tail recorded as the hand held still (--after-success hold) instead of the scripted
# expert's own actions; drift-4 first (the tasks whose expert loses the success by the horizon), then MT10, 2 seeds.
cd /work/main
export MUJOCO_GL=egl MESA_SHADER_CACHE_DIR=$PWD/.cache/mesa HF_HUB_OFFLINE=1
run() {
  local set=$1 tasks=$2 tail=$3 seed=$4 W=/work/runs/$1
  local wd=$W/t$tail-hold-s$seed
  mkdir -p $wd
  if [ "$seed" != 0 ]; then for d in $W/t$tail-hold-s0/data-*; do ln -sfn $d $wd/$(basename $d); done; fi
  echo "t$tail-hold s$seed start $(date -u +%FT%TZ) load $(cat /proc/loadavg) commit $(git rev-parse --short HEAD)" >> $W/meta
  flock /tmp/baku-heavy.lock .venv/bin/python benchmarks/metaworld.py --variant cpu-pixels --tasks $tasks --steps 3000 \
    --tail $tail --after-success hold --success last --workers 2 --render lowpoly \
    --name cpu-pixels-$5-3k-tail$tail-hold-seed$seed-epyc-zen3 \
    --out $W/out-t$tail-hold-s$seed --work $wd model.encoder_width=32 model.trunk=mlp train.seed=$seed train.progress=false \
    > $W/t$tail-hold-s$seed.log 2>&1
  echo "t$tail-hold s$seed end $(date -u +%FT%TZ) rc $? load $(cat /proc/loadavg)" >> $W/meta
}
run taildrift handle-press-v3,coffee-button-v3,plate-slide-side-v3,plate-slide-back-v3 25 0 drift4
run tailmw mt10 25 0 mt10
run tailmw mt10 25 1 mt10
