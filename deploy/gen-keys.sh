#!/usr/bin/env bash
# SuperNode authentication key pairs (ECDSA P-384, OpenSSH format, no passphrase).
#
# Usage: deploy/gen-keys.sh OUT_DIR NAME [NAME ...]
#   -> OUT_DIR/NAME (private: stays on that SuperNode) and OUT_DIR/NAME.pub (register it on the SuperLink:
#      `flwr supernode register OUT_DIR/NAME.pub <connection>`). Existing keys are kept, never overwritten.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"
[ $# -ge 2 ] || die "usage: $0 OUT_DIR NAME [NAME ...]"
out="$1"; shift
command -v ssh-keygen >/dev/null || die "ssh-keygen not found (install openssh-client)"
mkdir -p "$out"
for name in "$@"; do
  [[ "$name" =~ ^[A-Za-z0-9_.-]+$ ]] || die "bad key name '$name'"
  if [ -e "$out/$name" ]; then echo "kept existing $out/$name"; continue; fi
  ssh-keygen -q -t ecdsa -b 384 -N "" -C "fltp-$name" -f "$out/$name"
  echo "key pair $out/$name(.pub)"
done
