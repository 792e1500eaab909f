#!/usr/bin/env bash
# The GPU check: the CUDA tests and a model round's cost on the CPU and the GPU, on a machine whose Python has a CUDA
# build of torch (and pytest, pytest-xdist, scikit-learn, tensorboard, matplotlib, pyyaml) but not this project's other
# dependencies. Those come as wheels in .whl/ (Python 3.12, x86-64), downloaded beforehand where pip can reach PyPI:
#
#   python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
#       --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 -d .whl stable_baselines3==2.9.2 \
#       sb3_contrib==2.9.2 gymnasium==1.4.0 farama_notifications==0.0.6 gymnasium_robotics==1.4.2 mujoco==3.11.0 \
#       pettingzoo==1.28.0 glfw==2.11.1 PyOpenGL==4.0.0
#
# Then, on the GPU machine, from the repository root:  bash benchmarks/cuda_check.sh   (output in $OUT, else ./cuda_check)
set -uo pipefail
OUT=${OUT:-cuda_check}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
SITE=/tmp/sb3_cai_site
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$SITE" .whl/*.whl || exit 1
python3 -m pip install -q --no-index --no-deps --no-build-isolation --no-compile --no-cache-dir --target "$SITE" . || exit 1
export PYTHONPATH="$SITE" PATH="$SITE/bin:$PATH" PYTHONUNBUFFERED=1
python3 -c "import torch, sb3_cai, cai_envs; assert torch.cuda.is_available(), 'torch sees no GPU'; print('torch', torch.__version__)" || exit 1
# The modules with CUDA tests, whole (-rs lists every skip: on a GPU none of the CUDA tests may be among them).
python3 -m pytest -q -p no:cacheprovider -n 8 -rs tests/test_influence_kl.py tests/test_influence_scorer.py \
    tests/test_influence_trainer.py tests/test_pipeline.py tests/test_config_schema.py tests/test_compiled_actions.py 2>&1 | tee "$OUT/cuda_tests.log"
tests_status=${PIPESTATUS[0]}
python3 benchmarks/bench_round_devices.py --json "$OUT/round_devices.json" 2>&1 | tee "$OUT/round_devices.log"
bench_status=${PIPESTATUS[0]}
echo "tests exit $tests_status, benchmark exit $bench_status"
exit $((tests_status || bench_status))
