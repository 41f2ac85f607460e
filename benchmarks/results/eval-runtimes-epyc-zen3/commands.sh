#!/bin/bash
# usage: eval_cmp.sh RUN  (RUN = a demo folder under /work/runs)
cd /work/main
export MUJOCO_GL=egl MESA_SHADER_CACHE_DIR=$PWD/.cache/mesa HF_HUB_OFFLINE=1
R=/work/runs/$1/train; O=/work/runs/$1-evalcmp; mkdir -p $O
while :; do l=$(cut -d' ' -f1 /proc/loadavg); awk "BEGIN{exit !($l<1.0)}" && break; sleep 10; done
{
echo "start $(date -u +%FT%TZ) load $(cat /proc/loadavg)"
/usr/bin/time -f "export wall %e s" .venv/bin/baku export $R --format onnx --out $O/export
for rt in onnx torch onnx torch; do
  n=$((${n:-0}+1))
  echo "== $rt #$n $(date -u +%T) load $(cat /proc/loadavg)"
  if [ $rt = onnx ]; then extra="--runtime onnx --export-dir $O/export"; else extra="--runtime torch"; fi
  /usr/bin/time -f "eval wall %e s" .venv/bin/baku eval $R $extra --workers 2 --videos 0 --no-progress --out $O/eval-$rt-$n --json > $O/eval-$rt-$n.json
done
echo "end $(date -u +%FT%TZ) load $(cat /proc/loadavg)"
} > $O/log.txt 2>&1
