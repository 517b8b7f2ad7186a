# Sourced by scripts/test-aarch64 and scripts/package: installs, if missing, what an aarch64
# cross build needs (the Rust target, Debian's cross gcc and libc, qemu-user; idempotent and
# quiet) and exports the linker, C compiler and test runner for cargo through the
# environment (no committed .cargo/config: nobody else's build changes).
aarch64_triple=aarch64-unknown-linux-gnu
if ! rustup target list --installed | grep -qx "$aarch64_triple"; then
  echo "aarch64: rustup target add $aarch64_triple" >&2
  rustup target add "$aarch64_triple" >&2
fi
aarch64_need=()
command -v aarch64-linux-gnu-gcc >/dev/null 2>&1 || aarch64_need+=(gcc-aarch64-linux-gnu)
dpkg -s libc6-dev-arm64-cross >/dev/null 2>&1 || aarch64_need+=(libc6-dev-arm64-cross)
command -v qemu-aarch64 >/dev/null 2>&1 || aarch64_need+=(qemu-user)
if [ ${#aarch64_need[@]} -gt 0 ]; then
  echo "aarch64: installing ${aarch64_need[*]}" >&2
  aarch64_sudo=""
  [ "$(id -u)" -eq 0 ] || aarch64_sudo="sudo"
  $aarch64_sudo apt-get update -qq >&2
  DEBIAN_FRONTEND=noninteractive $aarch64_sudo apt-get install -y -qq --no-install-recommends \
    "${aarch64_need[@]}" >&2
fi
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="qemu-aarch64 -L /usr/aarch64-linux-gnu"
# C parts of dependencies (ring, SQLite) built by the cc crate.
export CC_aarch64_unknown_linux_gnu=aarch64-linux-gnu-gcc
export AR_aarch64_unknown_linux_gnu=aarch64-linux-gnu-ar
