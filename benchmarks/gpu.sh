#!/usr/bin/env bash
# Eigensolver benchmark on a GPU machine, once, when one is available (self-contained, < 8 minutes in all).
#
#   bash benchmarks/gpu.sh            # from the repository root; JSON goes to $OUT if set, else benchmarks/results
#
# 1. prints nvidia-smi and the JAX devices; if JAX sees no GPU, tries `pip install "jax[cuda12]"` (bounded to
#    2 minutes; a machine without network access keeps the installed JAX and the run says so);
# 2. bench_eigsh.py on cat subdivided twice (~115k vertices), k = 100 and 200: SciPy shift-invert on the host (the
#    reference) and our LOBPCG with the AMG preconditioner (the host factorisation is CPU-only), cold and
#    warm-started, in float64 and float32;
# 3. the dense solver where it fits (cat, 7207 vertices, k = 100; float64 and float32).
# Every step runs under `timeout` and the benchmark's own --budget-s, so the script ends within ~7.5 minutes even
# if a step hangs; a step that fails or times out is reported and the next one runs.
set -u
cd "$(dirname "$0")/.."
T0=$(date +%s)
PY=python3
[ -x .venv/bin/python ] && PY=.venv/bin/python
RES="${OUT:-benchmarks/results}"
mkdir -p "$RES"
export XLA_PYTHON_CLIENT_PREALLOCATE=false   # honest peak-memory numbers, no 75% pool grabbed at start-up
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"

step() {  # step <seconds> <log name> <command...>
  local limit=$1 name=$2; shift 2
  echo "== [$(( $(date +%s) - T0 )) s] $name (limit ${limit} s): $*"
  timeout --kill-after=10 "$limit" "$@" 2>&1 | tee "$RES/gpu_${name}.log"
  local rc=${PIPESTATUS[0]}
  [ "$rc" -ne 0 ] && echo "== $name: exit status $rc (124: timed out)"
  return 0
}

nvidia-smi || echo "nvidia-smi not available"
has_gpu() { timeout 60 "$PY" -c 'import jax, sys; sys.exit(0 if jax.default_backend() == "gpu" else 1)' 2>/dev/null; }
if ! has_gpu; then
  echo "JAX sees no GPU; trying pip install jax[cuda12] (2 minutes at most)"
  JAXV=$("$PY" -c 'import jax; print(jax.__version__)' 2>/dev/null || echo "")
  timeout 120 "$PY" -m pip install -q "jax[cuda12]${JAXV:+==$JAXV}" || echo "pip install failed (no network?)"
fi
"$PY" -c 'import jax; print("jax", jax.__version__, "backend", jax.default_backend(), jax.devices())'
has_gpu || echo "WARNING: still no GPU backend; the numbers below are CPU numbers"

B="benchmarks/bench_eigsh.py --results-dir $RES --mem-k 0 --single-call-s 1e9 --ref-once --rounds 2 --min-time 2 \
  --x0-cache $RES/x0_cache"
AMG="--methods scipy_si ours_lobpcg_amg ours_lobpcg_amg_warm"
left() { echo $(( 450 - ( $(date +%s) - T0 ) )); }
step "$(( $(left) < 200 ? $(left) : 200 ))" f64_115k $PY $B --sizes sub2 --ks 100 200 $AMG --budget-s 160 --max-call-s 80 \
  --name eigsh_gpu_f64
step "$(( $(left) < 150 ? $(left) : 150 ))" f32_115k $PY $B --sizes sub2 --ks 100 200 $AMG --float32 --budget-s 110 \
  --max-call-s 60 --name eigsh_gpu_f32
L=$(left); [ "$L" -gt 20 ] && step "$L" dense_7k sh -c "$PY $B --sizes cat --ks 100 --methods scipy_si ours_dense \
  --budget-s 40 --name eigsh_gpu_dense_f64 && $PY $B --sizes cat --ks 100 --methods scipy_si ours_dense --float32 \
  --budget-s 40 --name eigsh_gpu_dense_f32"
nvidia-smi --query-gpu=name,memory.used,memory.total --format=csv 2>/dev/null || true
echo "== done in $(( $(date +%s) - T0 )) s; results in $RES"
