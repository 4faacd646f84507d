#!/usr/bin/env bash
# The MJX backend on an accelerator (GPU), prepared for when one is available; nothing depends on it.
#
# The same benchmarks as on the CPU (benchmarks/rollouts_per_second.py's MJX rows: physics alone and the closed
# loop; benchmarks/power_iteration.py: one compiled PoWER iteration), at the batch sizes an accelerator is for,
# into one run folder per device: OUT/rollouts_per_second.{json,md,png}, OUT/power_iteration.{json,md}, each with
# the machine and versions. On a fresh GPU machine:
#
#   python3 -m venv .venv && . .venv/bin/activate && pip install -e . "jax[cuda12]" && bash benchmarks/gpu.sh
#
# Usage: bash benchmarks/gpu.sh [OUT]   (default benchmarks/results/gpu_<device kind>)
set -euo pipefail
cd "$(dirname "$0")/.."
kind=$(python -c "import jax; d = jax.devices()[0]; print(d.platform if d.platform == 'cpu' else d.device_kind)")
if [ "$kind" = cpu ]; then
  echo "error: jax sees no accelerator (jax.devices() is the CPU); install jax with its CUDA plugin" >&2
  exit 2
fi
out=${1:-benchmarks/results/gpu_$(echo "$kind" | tr -c 'A-Za-z0-9\n' '_')}
mkdir -p "$out"
echo "device: $kind -> $out"
python benchmarks/rollouts_per_second.py --out "$out" --only-mjx --host-devices 1 --repeats 3 \
  --batch-sizes 256 1024 4096 8192 --physics-batch-sizes 1024 4096 16384 65536 --horizons --defaults-batch 0
python benchmarks/power_iteration.py --out "$out" --backends mjx --host-devices 1 --iterations 3 \
  --samples 15 63 255 --conditions 16
