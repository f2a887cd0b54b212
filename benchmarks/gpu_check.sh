#!/usr/bin/env bash
# One short pass over everything that needs a GPU, for a lent device machine:
#   bash benchmarks/gpu_check.sh            (from the repository root, torch with CUDA installed)
# CUDA tests, the pipeline benchmark on CUDA against a CPU baseline in the same run, a
# paper-config training smoke and a small evaluation on CUDA. Output: stdout, and the
# figures under ${OUT:-gpu_check_out}/.
set -euo pipefail
out="${OUT:-gpu_check_out}"
mkdir -p "$out"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
python - <<'PY'
import torch
assert torch.cuda.is_available(), f"torch {torch.__version__} sees no CUDA device"
print(f"torch {torch.__version__}, CUDA {torch.version.cuda}, {torch.cuda.get_device_name()}")
PY
python -m pytest -q -p no:cacheprovider tests/test_pipeline.py tests/test_model.py tests/test_train.py 2>&1 | tail -3
python benchmarks/bench_pipeline.py --device cuda --frames 60 --paper-frames 10 | tee "$out/bench_pipeline_cuda.txt"
python benchmarks/bench_batching.py --device cuda --sessions 2 4 8 --wait-ms 2 5 --frames 30 | tee "$out/bench_batching_cuda.txt"
fapc data synth --scenes 2 --frames 12 --width 160 --height 120 --seed 11 --out "$out/synth"
fapc train --preset paper --data "$out/synth" --out "$out/paper_run" --steps 20 --scenes 2 \
    --frames 4 --points 2048 --device cuda --threads 0 --no-progress | tail -2
fapc evaluate --synthetic 2 --frames 20 --ablations --device cuda --json "$out/eval_cuda.json" \
    | tail -8
