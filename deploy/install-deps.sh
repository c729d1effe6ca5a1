#!/usr/bin/env bash
# Installs every Debian package that building and testing surgnav needs.
# Idempotent: installs only what is missing, and runs `apt-get update` only
# when something is. Run as root (or with sudo available).
set -euo pipefail

# Keep one package per line, with the reason.
packages=(
  ca-certificates   # crates.io over TLS
  python3           # deploy/module-cycles.py (the invariant check)
  python3-venv      # deploy/python-peers.sh: the venv of independent protocol peers the tests drive
  pkg-config        # -sys crates find their C libraries
  build-essential   # C toolchain for -sys crates
  cmake             # surgnav-hmd: turbojpeg builds its bundled libjpeg-turbo
  nasm              # surgnav-hmd: libjpeg-turbo's SIMD code
  libopencv-dev           # OpenCV 4.6: imgproc, calib3d (PnP), imgcodecs
  libopencv-contrib-dev   # OpenCV's contrib aruco module (ArUco, ChArUco)
  clang                   # the opencv crate generates its bindings with libclang
  libclang-dev
  mesa-vulkan-drivers     # surgnav-render: lavapipe, the software Vulkan driver (headless tests, benchmarks)
  libvulkan1              # surgnav-render: the Vulkan loader wgpu opens at run time
  libopenxr-loader1       # surgnav-render (feature openxr): the OpenXR loader, loaded at run time
  xvfb                    # surgnav-render: a virtual X display for the window smoke test
  chromium                # the operator console's browser tests (headless, driven by playwright-core)
  chromium-driver         # WebDriver for the same Chromium (for clients that drive it by WebDriver)
  nodejs                  # runs the console's browser tests (tests/console/); npm comes with it or below
)

missing=()
for package in "${packages[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$package")
  fi
done

if ((${#missing[@]})); then
  sudo=""
  if [ "$(id -u)" -ne 0 ]; then sudo="sudo"; fi
  echo "install-deps: installing ${missing[*]}"
  $sudo apt-get update -q
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q --no-install-recommends "${missing[@]}"
fi

# npm installs the console tests' pinned playwright-core (tests/console/package-lock.json). It
# ships with NodeSource's nodejs; Debian's nodejs needs Debian's npm (the two npm packages
# conflict, so it is installed only when missing).
if ! command -v npm >/dev/null; then
  sudo=""
  if [ "$(id -u)" -ne 0 ]; then sudo="sudo"; fi
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q --no-install-recommends npm
fi

# The Rust toolchain comes with the machine (rustup); make sure the
# components the test command uses are there.
if ! command -v cargo >/dev/null; then
  echo "install-deps: cargo not found; install Rust with rustup first" >&2
  exit 1
fi
for component in rustfmt clippy; do
  if ! cargo "${component/rustfmt/fmt}" --version >/dev/null 2>&1; then
    rustup component add "$component"
  fi
done
if ! command -v cargo-nextest >/dev/null; then
  cargo install --locked cargo-nextest
fi
