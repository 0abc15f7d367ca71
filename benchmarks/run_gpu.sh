#!/usr/bin/env bash
# The GPU benchmarks of results/bench/*_gpu.md on a machine with one GPU:
#   bash benchmarks/run_gpu.sh OUTDIR [PART ...]     PART: lwpr profile gist drive reach pose (default: all)
# Each part has its own time limit so that one slow part cannot starve the rest.
set -u
out=${1:-results/bench}; shift || true
parts=${*:-lwpr profile gist drive reach pose}
mkdir -p "$out"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
run() { local limit=$1; shift; echo "+ $*"; timeout "$limit" "$@" || echo "exit $? (limit ${limit}s): $*"; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
for p in $parts; do case $p in
  lwpr)  run 400 python benchmarks/lwpr_throughput.py --old none --parts b,f --batches 1,64,1024,8192,32768 --steps 1000 --out "$out" ;;
  profile) run 120 python benchmarks/lwpr_profile.py --task cross --batches 1,8192,32768 --out "$out"
           run 60 python benchmarks/lwpr_profile.py --task map3 --batches 8192 --append --out "$out" ;;
  gist)  run 60 python benchmarks/gist_speed.py --batches 1 64 1024 --filter-chunks 1 32 --modes vmap --out "$out" ;;
  drive) run 150 python benchmarks/drive_frame.py --cores 0 --cars 1 64 1024 --pca 256 32 --out "$out/drive_frame_gpu.md" ;;
  reach) run 540 python benchmarks/reach_sweep.py --runs 10,100,1000,10000 --big-methods lm,naive,integrated --out "$out/reach_sweep_gpu.md" ;;
  pose)  run 540 python benchmarks/reach_pose_sweep.py --runs 100,1000 --targets 15 --emitters on --out "$out/reach_pose_sweep_gpu.md" ;;
  *) echo "unknown part $p" ;;
esac; done
