#!/usr/bin/env bash
# The GPU checks of issue 16 in one run, under 10 minutes of GPU time:
#   1. the CUDA tests (device noise equals the CPU reference, CUDA graphs, bf16 on CUDA);
#   2. the relay-step sweep: B = 1, 32, 256, 1024 x module / TorchScript graph / CUDA graphs x fp32 / bf16;
#   3. the server bench's scale part (1-1024 closed-loop sessions, fp32 / bf16 / auto servers);
#   4. how many 20 Hz sessions one GPU holds with p99 under 50 ms (bench/gpu_capacity.py).
# Needs a CUDA build of torch and the server's packages (pip install -e '.[server]').
#     bash bench/gpu_check.sh [OUTDIR]       # figures as JSON in OUTDIR (default: $OUT or ./gpu-check)
# Each step has its own time limit (520 s in all), so one that hangs does not eat the others' time.
set -u
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] && PY=${PYTHON:-.venv/bin/python}
OUTDIR=${1:-${OUT:-gpu-check}}
mkdir -p "$OUTDIR"
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
export OMP_NUM_THREADS=1

echo "# $(date -u +%FT%TZ) $(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null | head -1)"
$PY -c "import torch; assert torch.cuda.is_available(), 'no CUDA'; print('# torch', torch.__version__, torch.cuda.get_device_name())" || exit 1
echo "# cores $(nproc), load $(cut -d' ' -f1-3 /proc/loadavg)"

step() {  # step NAME SECONDS CMD...
    local name=$1 limit=$2
    shift 2
    echo
    echo "## $name (limit ${limit}s)"
    local t0=$SECONDS
    timeout -k 10 "$limit" "$@" 2>&1 | tee "$OUTDIR/$name.log"
    echo "## $name: exit ${PIPESTATUS[0]} after $((SECONDS - t0)) s"
}

step cuda-tests 60 $PY -m pytest -q -p no:cacheprovider tests/rnrdp/test_noise.py tests/rnrdp/test_cuda_graphs.py
step relay-sweep 100 $PY bench/bench_relay_step.py --sweep --device cuda --threads 1 --batches 1,32,256,1024 \
    --budget-s 3 --json "$OUTDIR/relay_sweep.json"
step server-scale 200 $PY bench/bench_server.py --skip latency,batching,memory --scale-loads 1,32,256,1024 \
    --scale-acts 2048 --loadgen-procs 8 --json "$OUTDIR/server_scale.json"
step capacity-20hz 160 $PY bench/gpu_capacity.py --device cuda --loads 64,256,512,1024,1536,2048 --procs 12 \
    --json "$OUTDIR/capacity.json"
echo
echo "# done $(date -u +%FT%TZ)"
