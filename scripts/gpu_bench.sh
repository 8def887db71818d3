#!/usr/bin/env bash
# The CUDA bench in one call that fits a few minutes of device time (docs/speed.md, "On a GPU").
#
#   scripts/gpu_bench.sh prepare     # here, with the package registries: the wheels the GPU machine lacks → .whl/
#   scripts/gpu_bench.sh run         # there (the device tool: carry .whl): install them, time B = 1 … 64k
#
# The GPU machine has Python 3.12 and torch but not TorchRL, tensordict, Hydra, pyserial or small dependencies, and
# reaches no registry, so `prepare` downloads them (CPython 3.12, manylinux x86-64) into .whl/ (git-ignored),
# and `run` installs them into /tmp/site and runs scripts/bench.py on the GPU: agent-steps/s at B = 1, 1024,
# 16384, 65536 (vergence; every step on the GPU, no host sync but at the log steps), then parallax at 1024 and
# 16384.  JSON and the printed tables go to $OUT (the device tool brings that folder back) or outputs/bench.
# The time limit per bench run is BENCH_TIMEOUT seconds (default 200): a slow step cannot eat the lease.
set -euo pipefail
cd "$(dirname "$0")/.."
WHEELS=.whl
PKGS=(torchrl==0.14.1 tensordict==0.14.3 hydra-core==1.3.2 omegaconf==2.3.0 pyvers==0.2.3 hoptorch orjson pyserial==3.5)

case "${1:-}" in
prepare)
    mkdir -p "$WHEELS"
    grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo '/.whl/' >>.git/info/exclude
    python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
        --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
        -d "$WHEELS" "${PKGS[@]}"
    python3 -m pip wheel -q --no-deps -w "$WHEELS" antlr4-python3-runtime==4.9.3  # an sdist only: a pure wheel
    du -sh "$WHEELS"
    ;;
run)
    out="${OUT:-outputs/bench}"
    mkdir -p "$out"
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$out/gpu.txt"
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site \
        "$WHEELS"/*.whl
    export PYTHONPATH="$PWD:/tmp/site" PYTHONUNBUFFERED=1
    python3 -c "import torch, torchrl; print('torch', torch.__version__, 'torchrl', torchrl.__version__, torch.cuda.get_device_name())"
    t="${BENCH_TIMEOUT:-200}"
    timeout "$t" python3 scripts/bench.py --device cuda --B 1 1024 16384 65536 --numpy-steps 0 --torchrl-B \
        --agent-steps 2000000 --min-steps 20 --max-steps 300 --out "$out/bench-cuda-vergence.json" \
        2>&1 | tee "$out/bench-cuda-vergence.txt"
    timeout "$t" python3 scripts/bench.py --device cuda --task parallax --B 1024 16384 --numpy-steps 0 --torchrl-B \
        --agent-steps 2000000 --min-steps 20 --max-steps 200 --out "$out/bench-cuda-parallax.json" \
        2>&1 | tee "$out/bench-cuda-parallax.txt"
    ;;
*)
    echo "usage: scripts/gpu_bench.sh prepare|run" >&2
    exit 2
    ;;
esac
