#!/usr/bin/env bash
# The wheel as a user gets it: build it, install it (not editable) into a fresh virtual environment with the
# pinned constraints, and from an empty folder outside the checkout train a few steps with `mp-train` and
# evaluate the run with `mp-evaluate`.  Fails if the wheel lacks a config, a C/C++ source or a module the apps
# need.  Usage: scripts/check_wheel.sh [WORKDIR]  (default: a temp folder, removed afterwards if all went well).
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
WORK="${1:-$(mktemp -d "${TMPDIR:-/tmp}/mp-wheel.XXXXXX")}"
mkdir -p "$WORK"
PY="${PYTHON:-python3}"
step() { printf '\n== check_wheel: %s\n' "$*"; }

step "build the wheel (from a copy of $ROOT's files)"
# From a copy: setuptools builds in the source tree, and a stale build/lib there would slip removed files in.
rm -rf "$WORK/dist" "$WORK/src" && mkdir -p "$WORK/src"
"$PY" - "$ROOT" "$WORK/src" <<'PY'
import os, shutil, subprocess, sys
root, dst = sys.argv[1:]
try:  # tracked and not-ignored files: what a clone (plus uncommitted work) has
    out = subprocess.run(["git", "-C", root, "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                         capture_output=True, check=True).stdout.decode()
    files = [f for f in out.split("\0") if f and os.path.isfile(os.path.join(root, f))]
except (OSError, subprocess.CalledProcessError):  # no git: the tree without environments and build products
    skip = {".git", ".venv", "build", "dist", "__pycache__", "outputs", "multirun"}
    files = []
    for d, dirs, names in os.walk(root):
        dirs[:] = [x for x in dirs if x not in skip and not x.endswith(".egg-info")]
        files += [os.path.relpath(os.path.join(d, f), root) for f in names]
for f in files:
    os.makedirs(os.path.dirname(os.path.join(dst, f)), exist_ok=True)
    shutil.copy2(os.path.join(root, f), os.path.join(dst, f))
print(f"{len(files)} files")
PY
"$PY" -m pip wheel --quiet --no-deps "$WORK/src" -w "$WORK/dist"
WHEEL="$(ls "$WORK"/dist/motionparallax-*.whl)"
echo "$WHEEL"

step "install it into a fresh venv ($WORK/venv)"
rm -rf "$WORK/venv"
"$PY" -m venv "$WORK/venv"
VPY="$WORK/venv/bin/python"
"$VPY" -m pip install --quiet --upgrade pip
"$VPY" -m pip install --quiet "$WHEEL" -c "$ROOT/constraints.txt"

# From an empty folder, without the checkout on the path: the installed package alone.
rm -rf "$WORK/run" && mkdir "$WORK/run" && cd "$WORK/run"
unset PYTHONPATH
export OMP_NUM_THREADS=1
where="$("$VPY" -c 'import motionparallax, os; print(os.path.dirname(motionparallax.__file__))')"
case "$where" in
    "$ROOT"/*) echo "motionparallax was imported from the checkout ($where), not from the wheel" >&2; exit 1;;
esac
echo "motionparallax from $where"

step "mp-train"
"$WORK/venv/bin/mp-train" train.steps=20 train.log_every=10 train.progress=false data.builtin_count=3 \
    data.builtin_size=200 hydra.run.dir=train
test -f train/checkpoints/last.pt || { echo "mp-train wrote no train/checkpoints/last.pt" >&2; exit 1; }

step "mp-evaluate"
"$WORK/venv/bin/mp-evaluate" checkpoint=train trials=10 tracking.steps_per_disparity=12 hydra.run.dir=evaluate
"$VPY" - <<'PY'
import json, math
m = json.load(open("evaluate/metrics.json"))
assert m["n_trials"] == 10 and math.isfinite(m["ame_px"]), m
print(f"evaluate/metrics.json: {m['n_trials']} trials, AME {m['ame_px']:.2f} px")
PY

step "ok"
if [ $# -eq 0 ]; then rm -rf "$WORK"; fi
