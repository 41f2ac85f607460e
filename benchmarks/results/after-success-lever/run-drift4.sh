#!/bin/bash
# Issue 14 diagnostic: does a 25-step tail stop the drift after success on the four tasks that lost most
# under the last-step rule in the 36-task run? Same model and budget as the MT10 tail rows.
cd /work/main
export MUJOCO_GL=egl MESA_SHADER_CACHE_DIR=$PWD/.cache/mesa HF_HUB_OFFLINE=1
W=/work/runs/taildrift
T=handle-press-v3,coffee-button-v3,plate-slide-side-v3,plate-slide-back-v3
mkdir -p $W
run() {
  local tail=$1 seed=$2 wd=$W/t$1-s$2
  mkdir -p $wd
  echo "t$tail s$seed start $(date -u +%FT%TZ) load $(cat /proc/loadavg) commit $(git rev-parse --short HEAD)" >> $W/meta
  flock /tmp/baku-heavy.lock .venv/bin/python benchmarks/metaworld.py --variant cpu-pixels --tasks $T --steps 3000 \
    --tail $tail --success last --workers 2 --render lowpoly --name cpu-pixels-drift4-3k-tail$tail-seed$seed-epyc-zen3 \
    --out $W/out-t$tail-s$seed --work $wd model.encoder_width=32 model.trunk=mlp train.seed=$seed train.progress=false \
    > $W/t$tail-s$seed.log 2>&1
  echo "t$tail s$seed end $(date -u +%FT%TZ) rc $? load $(cat /proc/loadavg)" >> $W/meta
}
run 5 0; run 25 0
