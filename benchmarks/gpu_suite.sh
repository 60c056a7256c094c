#!/bin/bash
# The GPU measurements that issue 11's targets need, in order of importance, within one time
# budget; each script writes its JSON to OUT as it goes, so a run cut short keeps what it measured.
#
#     bash benchmarks/gpu_suite.sh OUT [SECONDS]     # default 300 s
#
# 1. benchmarks/workflows.py: mc.run (wind and gusts, default arguments) and crazyflow in the same
#    process, 1,048,576 worlds x 2,500 steps (the >= 1e10 steps/s and >= 20x targets);
# 2. benchmarks/mc_split.py: where mc.run's time goes (the calm and windy kernel: the 1.5x target;
#    the rollout as mc.run calls it; mc.run under cProfile) and a block/warp sweep;
# 3. benchmarks/gradients.py: the backward kernel against the fused loop's gradient, 16,384 worlds
#    x 1,000 steps (the >= 2e9 steps/s target).
# WORLDS, STEPS, GRAD_WORLDS, GRAD_STEPS override the sizes (e.g. a smoke test on a CPU). The
# compilation cache (JAX_COMPILATION_CACHE_DIR, default a temporary folder) lets the second
# script reuse the first one's programs.
set -u
out=${1:?usage: gpu_suite.sh OUT [SECONDS]}
budget=${2:-300}
mkdir -p "$out"
here=$(cd "$(dirname "$0")" && pwd)
export PYTHONUNBUFFERED=1 SCIPY_ARRAY_API=1
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$(mktemp -d)}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0 JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES=0
left() { echo $(( budget - SECONDS - 5 )); }
cap() { local l; l=$(left); echo $(( l < $1 ? l : $1 )); }
W=${WORLDS:-1048576} S=${STEPS:-2500} GW=${GRAD_WORLDS:-16384} GS=${GRAD_STEPS:-1000}
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv > "$out/gpu.txt" 2>&1 || true
cd "$here"
echo "== workflows $(date +%T), $(left) s left"
timeout "$(cap 130)" python workflows.py --worlds "$W" --steps "$S" --repeats 2 --cases mc crazyflow \
    --json "$out/workflows_gpu.json"
echo "== mc_split $(date +%T), $(left) s left"
[ "$(left)" -gt 30 ] && timeout "$(cap 150)" python mc_split.py --worlds "$W" --steps "$S" --repeats 2 \
    --sweep 64x1 128x4 --json "$out/mc_split_gpu.json"
echo "== gradients $(date +%T), $(left) s left"
[ "$(left)" -gt 30 ] && timeout "$(left)" python gradients.py --engines rigid-kernel rigid-fused --checkpoint pinned \
    --batch "$GW" --steps "$GS" --repeats 2 --output "$out/gradients_gpu.json" | tail -8
echo "== end $(date +%T)"
