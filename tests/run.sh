#!/usr/bin/env bash
# The test command (README): formatting, then every crate's tests in the dev profile on the CPU and,
# where an adapter exists, on wgpu. Prerequisites are installed by .ci/run.
set -euo pipefail
cd "$(dirname "$0")/.."

export CARGO_TERM_COLOR=never
# Pin lavapipe when it is installed, and silence Mesa's WSI warning about XDG_RUNTIME_DIR.
# With lavapipe installed the WGSL tests must really run on it: NINA_REQUIRE_ADAPTER=1 makes a missing
# adapter a failure instead of a skip.
if [ -e /usr/share/vulkan/icd.d/lvp_icd.x86_64.json ]; then
  [ -n "${VK_ICD_FILENAMES:-}" ] || export VK_ICD_FILENAMES=/usr/share/vulkan/icd.d/lvp_icd.x86_64.json
  export NINA_REQUIRE_ADAPTER="${NINA_REQUIRE_ADAPTER:-1}"
fi
if [ -z "${XDG_RUNTIME_DIR:-}" ]; then
  XDG_RUNTIME_DIR=$(mktemp -d); chmod 700 "$XDG_RUNTIME_DIR"; export XDG_RUNTIME_DIR
fi

step() { echo; echo "== $*"; }
t0=$(date +%s)

step "cargo fmt --check"
cargo fmt --all -- --check

step "cargo test --workspace"
cargo test --workspace --locked

echo; echo "all tests passed in $(( $(date +%s) - t0 )) s"
