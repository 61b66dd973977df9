#!/usr/bin/env bash
# One check of the project on a machine with a CUDA GPU, within 8 minutes: a fresh venv with the
# project and JAX's CUDA wheels, then the renderer, planner and view-utility benchmarks and a 60-s
# (simulated) `rtguide explore`, everything written under one results folder.
#
#   experiments/gpu_check.sh [RESULTS]        RESULTS defaults to $OUT, else experiments/results/gpu_check
#
# Each step runs under its own time limit (and none past the 8-minute deadline), its output in
# RESULTS/<step>.log, so a step that fails or runs out of time loses nothing of the others;
# RESULTS/summary.json says, per step, its exit status (124: out of time) and its seconds, with
# the machine, the date and the commit.  RESULTS/gpu_check.tar.gz holds the whole folder.
#
# Needs only the package registries (pip); the venv goes to $GPU_CHECK_VENV (default
# /tmp/rtguide_gpu_venv).  GPU_CHECK_CPU=1: no CUDA install (the venv at $GPU_CHECK_VENV, default
# the repository's .venv, must exist) and tiny sizes: the script's own check on a CPU.
set -u

cd "$(dirname "$0")/.."
ROOT=$(pwd)
RES=${1:-${OUT:-$ROOT/experiments/results/gpu_check}}
mkdir -p "$RES"
RES=$(cd "$RES" && pwd)
CPU=${GPU_CHECK_CPU:-0}
DEADLINE=$(( $(date +%s) + ${GPU_CHECK_SECONDS:-470} ))
STEPS=()

# step NAME LIMIT_S CMD...: runs CMD with at most LIMIT_S seconds (less if the deadline is nearer).
step() {
    local name=$1 limit=$2
    shift 2
    local left=$(( DEADLINE - $(date +%s) ))
    (( left < limit )) && limit=$left
    local t0 rc
    t0=$(date +%s.%N)
    if (( limit <= 0 )); then
        echo "no time left before the deadline" >"$RES/$name.log"
        rc=124
    else
        echo "\$ $*" >"$RES/$name.log"
        timeout --kill-after=10 "$limit" "$@" >>"$RES/$name.log" 2>&1
        rc=$?
    fi
    local secs
    secs=$(python3 -c "import time; print(round(time.time() - $t0, 1))")
    echo "$name: exit $rc, ${secs} s (limit ${limit} s)"
    STEPS+=("{\"step\": \"$name\", \"exit\": $rc, \"seconds\": $secs, \"limit_s\": $limit}")
}

if [[ $CPU == 1 ]]; then
    VENV=${GPU_CHECK_VENV:-$ROOT/.venv}
    [[ -x $VENV/bin/python ]] || { echo "GPU_CHECK_CPU=1 needs a venv at $VENV" >&2; exit 2; }
else
    VENV=${GPU_CHECK_VENV:-/tmp/rtguide_gpu_venv}
    step venv 60 python3 -m venv "$VENV"
    step install 150 "$VENV/bin/pip" install --quiet --disable-pip-version-check -e ".[dev,mesh]" "jax[cuda12]"
fi
PY=$VENV/bin/python
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # each step its own process: no step holds the GPU's memory for the next

{
    echo "date: $(date -u '+%Y-%m-%d %H:%M UTC')"
    echo "commit: $(git rev-parse --short HEAD 2>/dev/null)$(git status --porcelain --untracked-files=no 2>/dev/null | grep -q . && echo +dirty)"
    echo "host: $(uname -a)"
    echo "cpus: $(nproc)"
    command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
    "$PY" -c "import jax, jaxlib; print('jax', jax.__version__, 'jaxlib', jaxlib.__version__); print('backend', jax.default_backend(), jax.devices())"
} >"$RES/machine.txt" 2>&1
cat "$RES/machine.txt"
BACKEND=$("$PY" -c "import jax; print(jax.default_backend())" 2>/dev/null || echo none)
[[ $CPU != 1 && $BACKEND != gpu ]] && echo "warning: JAX's backend is '$BACKEND', not the GPU" | tee -a "$RES/machine.txt"

if [[ $CPU == 1 ]]; then
    # Tiny sizes; on a 2-core CPU the renderer's and the utility's benchmarks still outlast
    # their limits (which is how a step's time-out is checked).
    step bench_render 60 "$PY" experiments/bench_render.py --quick --reps 1 --out "$RES/render" --tag _check
    step planner_scaling 120 "$PY" experiments/planner_scaling.py --mixes uniform huge --sizes 1e4 3e4 --reps 1 \
        --note "gpu_check.sh GPU_CHECK_CPU=1" --out "$RES/planner"
    step info_timing 60 "$PY" experiments/info_timing.py --scenes room0 --steps 2 --iterations 5 --reps 1 \
        --width 48 --height 36 --out "$RES/info" --tag _check
    step explore 150 "$VENV/bin/rtguide" explore --budget 3 --seed 0 --out "$RES/explore"
else
    # Limits that add up to the 8 minutes with the install's 150 s; the NumPy loop (the ratios'
    # baseline, on the CPU) dominates planner_scaling, once per size and mix with --reps 1.
    step bench_render 55 "$PY" experiments/bench_render.py --quick --reps 3 --out "$RES/render" --tag _gpu
    step planner_scaling 90 "$PY" experiments/planner_scaling.py --mixes uniform lognormal huge \
        --sizes 1e4 1e5 1e6 3e6 --reps 1 --note "gpu_check.sh" --out "$RES/planner"
    step info_timing 55 "$PY" experiments/info_timing.py --scenes room0 --steps 10 --iterations 20 --reps 3 \
        --out "$RES/info" --tag _gpu
    step explore 115 "$VENV/bin/rtguide" explore --budget 60 --seed 0 --out "$RES/explore"
fi

{
    echo "{"
    echo "  \"cpu_mode\": $([[ $CPU == 1 ]] && echo true || echo false),"
    echo "  \"backend\": \"$BACKEND\","
    echo "  \"machine\": $(python3 -c 'import json, sys; print(json.dumps(open(sys.argv[1]).read()))' "$RES/machine.txt"),"
    echo "  \"steps\": ["
    for i in "${!STEPS[@]}"; do
        sep=","; (( i == ${#STEPS[@]} - 1 )) && sep=""
        echo "    ${STEPS[$i]}$sep"
    done
    echo "  ]"
    echo "}"
} >"$RES/summary.json"
tar czf "$RES/gpu_check.tar.gz" --exclude=gpu_check.tar.gz --exclude=map.ply --exclude=checkpoint -C "$RES" . 2>/dev/null
cat "$RES/summary.json"
