#!/usr/bin/env bash
# Install the Debian packages the tests use, only those missing; safe to run again.
set -euo pipefail
want=()
command -v chromium >/dev/null 2>&1 || want+=(chromium)
command -v nft >/dev/null 2>&1 || want+=(nftables)
command -v ip >/dev/null 2>&1 || want+=(iproute2)
command -v openssl >/dev/null 2>&1 || want+=(openssl)
command -v rsync >/dev/null 2>&1 || want+=(rsync)
[ ${#want[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -ne 0 ]; then
  echo "install-system-deps: missing ${want[*]}; not root, the tests that need them will skip" >&2
  exit 0
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends "${want[@]}" >/dev/null
