#!/usr/bin/env bash
# The whole test suite: installs what it needs (Debian 12, as root), then formatting, lints,
# every cargo test, and the system-level suites. Exit status 0 only if all of it passed.
set -euo pipefail
cd "$(dirname "$0")/.."
started=$SECONDS
trap 'echo "run-all: $((SECONDS - started)) s (exit $?)"' EXIT
# One build for clippy, the tests, the vcan prebuild: the `ci` profile (release optimisation, no
# LTO; Cargo.toml says why). The shipped binaries keep the release profile.
export EXO_PROFILE=ci

need_apt=()
# libfuzzer-sys (the fuzz targets) compiles libFuzzer's C++.
command -v c++ >/dev/null 2>&1 || need_apt+=(g++)
# exo-hmi's browser test drives Debian's headless Chromium through its chromedriver.
command -v chromium >/dev/null 2>&1 || need_apt+=(chromium)
command -v chromedriver >/dev/null 2>&1 || need_apt+=(chromium-driver)
if [ ${#need_apt[@]} -gt 0 ] && [ "$(id -u)" = 0 ]; then
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need_apt[@]}"
fi
rustup component list --installed 2>/dev/null | grep -q '^clippy' || rustup component add clippy rustfmt
# The logger's files are checked with an MCAP reader and a JSON-Schema validator that are not ours.
python3 -c 'import mcap, jsonschema' 2>/dev/null || python3 -m pip install --quiet mcap jsonschema || python3 -m pip install --quiet --break-system-packages mcap jsonschema

echo "== cargo fmt --check"
cargo fmt --all --check
echo "== cargo clippy -D warnings"
cargo clippy --workspace --all-targets --profile "$EXO_PROFILE" -- -D warnings
echo "== cargo test"
cargo test --workspace --profile "$EXO_PROFILE"
echo "== the logger's root-only tests (they mount: a power cut on a loop device, a full tmpfs)"
if [ "$(id -u)" = 0 ]; then
  cargo test --profile "$EXO_PROFILE" -p exo-logger --test logger -- --ignored
else
  echo "SKIP  the logger's root-only tests: not root (cargo test lists them as ignored)"
fi
echo "== exo-hmi in a real browser (headless Chromium; screenshots in target/hmi-screenshots)"
if command -v chromium >/dev/null 2>&1 && command -v chromedriver >/dev/null 2>&1; then
  cargo test --profile "$EXO_PROFILE" -p exo-hmi --test browser -- --ignored
else
  echo "SKIP  exo-hmi's browser test: chromium or chromium-driver is not installed (run as root to install them)"
fi
echo "== systemd units"
bash tests/systemd/verify.sh
echo "== skipped checks are counted as skipped"
bash tests/skip-accounting.sh
echo "== vcan loopback suite"
bash tests/vcan/run.sh
echo "== fuzz (${FUZZ_SECONDS:-10} s per target)"
rustfmt --edition 2021 --config-path rustfmt.toml --check tests/fuzz/fuzz_targets/*.rs
bash tests/fuzz/run.sh
