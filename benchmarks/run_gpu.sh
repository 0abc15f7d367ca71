#!/usr/bin/env bash
# The GPU figures of results/bench/*_gpu.md and results/reach/seeds_1000/ on a machine with one GPU:
#   bash benchmarks/run_gpu.sh OUTDIR [PART ...]
#   PART: tests lwpr drive reach seeds pose (the default, in this order), profile gist
# Each part has its own time limit (seconds, LIMIT_<PART> overrides it) so that one slow part
# cannot starve the rest; a part cut by its limit says so in the log and its table. Every table
# gets the commit (git, else $JLEARN_COMMIT) and the device it ran on.
#   tests   the default suite's GPU-only tests (the compiled Pallas kernels: fit in float32, the
#           per-sample update)
#   lwpr    benchmarks/lwpr_throughput.py parts b, f at 8192 and 32768 models
#   drive   benchmarks/drive_frame.py at 1, 64 and 1024 drawn worlds (PCA 32)
#   reach   benchmarks/reach_sweep.py: 10000 runs per cell of lm, naive, integrated
#   seeds   `jlearn -cd sweeps -cn seeds_1000` end to end, empty cache then warm
#           (SEEDS_OUT: the cold run's folder, default OUTDIR/seeds_1000; the warm one writes
#           a folder of its own), timed into OUTDIR/seeds_1000_gpu.md
#   pose    the three pose studies at POSE_RUNS (default 1000) runs per cell on the GPU
#           (OUTDIR/pose_<study>), timed into OUTDIR/reach_pose_studies_gpu.md
set -u
out=${1:-results/bench}; shift || true
parts=${*:-tests lwpr drive reach seeds pose}
mkdir -p "$out"
out=$(cd "$out" && pwd)
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
py=${PYTHON:-python3}
commit=$(git rev-parse --short HEAD 2>/dev/null || echo "${JLEARN_COMMIT:-unknown}")
device=$(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | head -1)
echo "commit $commit, device ${device:-none}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader

# run LIMIT CMD...: the command under its limit; says how it ended and how long it took
run() {
  local limit=$1; shift; local t0=$SECONDS; echo "+ $*"
  timeout "$limit" "$@"; local rc=$?
  last_s=$((SECONDS - t0)); last_rc=$rc
  if [ $rc -ne 0 ]; then echo "exit $rc after ${last_s}s (limit ${limit}s): $*"; fi
  return $rc
}
# stamp FILE PART: the commit and device under the file's title
stamp() {
  [ -f "$1" ] || return 0
  local note="- code: commit $commit, device ${device:-none}; made by \`bash benchmarks/run_gpu.sh OUTDIR $2\`"
  [ "$last_rc" -eq 0 ] || note="$note; exit $last_rc after ${last_s} s (part limit): the table is what it had finished"
  sed -i "1a\\
\\
$note" "$1"
}
lim() { local v="LIMIT_${1^^}"; echo "${!v:-$2}"; }

# app_time LABEL OUTDIR CACHE LIMIT ARGS...: one `jlearn` command, its jobs' times into $table
app_time() {
  local label=$1 dir=$2 cache=$3 limit=$4; shift 4
  run "$limit" $py -m jlearn "$@" "out=$dir" "jax.cache_dir=$cache" progress=false \
    > "$dir.log" 2>&1
  local jobs
  jobs=$(grep -o '^\[jlearn\] [^:]*:.*, [0-9.]* s ->' "$dir.log" |
         sed -E 's/^\[jlearn\] ([^:]*):.*, ([0-9.]+) s ->/\1 \2 s/' | paste -sd ';' | sed 's/;/; /g')
  local state="exit $last_rc"; [ "$last_rc" -eq 0 ] && state="done"
  echo "| $label | ${last_s} | $state | ${jobs:-none finished} |" >> "$table"
  tail -3 "$dir.log"
}

for p in $parts; do case $p in
  tests)
    run "$(lim tests 150)" $py -m pytest -q -p no:xdist -p no:cacheprovider \
      tests/test_lwpr_fused.py -k "compiled_kernel or gpu" -rs 2>&1 | tail -8 ;;
  lwpr)
    run "$(lim lwpr 150)" $py benchmarks/lwpr_throughput.py --old none --parts b,f \
      --batches 8192,32768 --steps 1000 --rounds 1 --out "$out"
    stamp "$out/lwpr_throughput_gpu.md" lwpr ;;
  profile)
    run "$(lim profile 120)" $py benchmarks/lwpr_profile.py --task cross --batches 1,8192,32768 --out "$out"
    run 60 $py benchmarks/lwpr_profile.py --task map3 --batches 8192 --append --out "$out"
    stamp "$out/lwpr_profile_gpu.md" profile ;;
  gist)
    run "$(lim gist 60)" $py benchmarks/gist_speed.py --batches 1 64 1024 --filter-chunks 1 32 \
      --modes vmap --out "$out"
    stamp "$out/gist_speed_gpu.md" gist ;;
  drive)
    run "$(lim drive 150)" $py benchmarks/drive_frame.py --cores 0 --world random --cars 1 64 1024 \
      --pca 32 --out "$out/drive_frame_gpu.md"
    stamp "$out/drive_frame_gpu.md" drive ;;
  reach)
    run "$(lim reach 150)" $py benchmarks/reach_sweep.py --no-sweep --runs 10000 \
      --methods lm,naive,integrated --out "$out/reach_sweep_gpu.md"
    stamp "$out/reach_sweep_gpu.md" reach ;;
  seeds)
    table=$out/seeds_1000_gpu.md; cache=$(mktemp -d)
    { echo "# \`jlearn -cd sweeps -cn seeds_1000\` end to end"; echo
      echo "- command: \`python3 -m jlearn -cd sweeps -cn seeds_1000 out=DIR jax.cache_dir=CACHE progress=false\` (the jobs and their report)"
      echo "- code: commit $commit, device ${device:-none}; $(nproc) CPU cores; made by \`bash benchmarks/run_gpu.sh OUTDIR seeds\`"
      echo "- date: $(date -u '+%Y-%m-%d %H:%M UTC'); empty cache: a fresh jax.cache_dir; warm: the same cache, a fresh out"
      echo; echo "| cache | end to end (s) | state | jobs (the app's own time per job) |"
      echo "|---|---:|---|---|"; } > "$table"
    cold=${SEEDS_OUT:-$out/seeds_1000}; mkdir -p "$(dirname "$cold")"
    app_time empty "$cold" "$cache" "$(lim seeds 200)" -cd sweeps -cn seeds_1000
    app_time warm "$out/seeds_1000_warm" "$cache" "$(lim seeds 200)" -cd sweeps -cn seeds_1000
    rm -rf "$cache"; cat "$table" ;;
  pose)
    table=$out/reach_pose_studies_gpu.md; cache=$(mktemp -d); runs=${POSE_RUNS:-1000}
    { echo "# The pose studies at $runs runs per cell on the GPU"; echo
      echo "- command: \`python3 -m jlearn -cd sweeps -cn STUDY experiment.runs=$runs jax.platforms=null out=DIR jax.cache_dir=CACHE progress=false\`"
      echo "- code: commit $commit, device ${device:-none}; made by \`bash benchmarks/run_gpu.sh OUTDIR pose\`"
      echo "- date: $(date -u '+%Y-%m-%d %H:%M UTC'); one cache shared by the studies, empty at the first"
      echo; echo "| study | end to end (s) | state | jobs (the app's own time per job) |"
      echo "|---|---:|---|---|"; } > "$table"
    for s in pose_precision pose_recalibration pose_singular; do
      app_time "$s" "$out/$s" "$cache" "$(lim pose 200)" -cd sweeps -cn "$s" \
        "experiment.runs=$runs" jax.platforms=null
    done
    rm -rf "$cache"; cat "$table" ;;
  *) echo "unknown part $p" ;;
esac; done
