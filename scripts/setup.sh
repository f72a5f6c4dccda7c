#!/usr/bin/env bash
# Installs what deep_ibvs needs on a fresh Debian (bookworm) machine.
# Idempotent: packages already present are not reinstalled, and apt-get
# update runs only when something is missing.
set -euo pipefail

# Debian packages:
#  - fonts-dejavu-core: the font the plots are labelled with;
#  - python3-numpy: the independent implementation the law is cross-checked
#    against (tests/law_crosscheck.py, run with Debian's /usr/bin/python3).
APT_PACKAGES=(fonts-dejavu-core python3 python3-numpy)

missing=()
for pkg in "${APT_PACKAGES[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$pkg")
  fi
done

if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing ${missing[*]}"
  SUDO=""
  if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
else
  echo "setup: Debian packages present"
fi

if ! command -v cargo >/dev/null; then
  echo "setup: cargo not found; install a Rust toolchain (rustup) first" >&2
  exit 1
fi
for component in clippy rustfmt; do
  if ! cargo "${component/rustfmt/fmt}" --version >/dev/null 2>&1; then
    rustup component add "$component"
  fi
done
