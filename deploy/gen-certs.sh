#!/usr/bin/env bash
# Self-signed CA + SuperLink server certificate for TLS.
#
# Usage: deploy/gen-certs.sh OUT_DIR [SAN ...]
#   The server certificate always names DNS:localhost, IP:127.0.0.1 and IP:::1; add the names the
#   SuperNodes and the `flwr` CLI will dial, e.g.
#     deploy/gen-certs.sh certs DNS:superlink.example.org IP:10.0.0.5
#   (every address in `--superlink HOST:PORT` / `address = "HOST:PORT"` must be one of the SANs).
# Writes OUT_DIR/ca.crt (give it to every SuperNode and CLI user), ca.key (keep it secret, offline),
# server.pem + server.key (only on the SuperLink machine). Refuses to overwrite an existing CA.
# Env: FLTP_CERT_DAYS (default 365), FLTP_CERT_BITS (RSA bits, default 3072).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"
[ $# -ge 1 ] || die "usage: $0 OUT_DIR [DNS:name|IP:addr ...]"
out="$1"; shift
days="${FLTP_CERT_DAYS:-365}"; bits="${FLTP_CERT_BITS:-3072}"
sans="DNS:localhost,IP:127.0.0.1,IP:::1"
for san in "$@"; do
  [[ "$san" =~ ^(DNS:[A-Za-z0-9*.-]+|IP:[0-9A-Fa-f.:]+)$ ]] || die "bad SAN '$san' (use DNS:<name> or IP:<address>)"
  sans="$sans,$san"
done
command -v openssl >/dev/null || die "openssl not found"
mkdir -p "$out"
[ -e "$out/ca.crt" ] && die "$out/ca.crt exists; remove $out first to make a new CA"
umask 077
openssl genrsa -out "$out/ca.key" "$bits" 2>/dev/null
openssl req -new -x509 -key "$out/ca.key" -sha256 -days "$days" -subj "/CN=fltp-flower CA" -out "$out/ca.crt"
openssl genrsa -out "$out/server.key" "$bits" 2>/dev/null
openssl req -new -key "$out/server.key" -subj "/CN=fltp-flower SuperLink" -out "$out/server.csr"
printf 'subjectAltName = %s\nbasicConstraints = CA:FALSE\nkeyUsage = digitalSignature, keyEncipherment\nextendedKeyUsage = serverAuth\n' \
  "$sans" > "$out/server.ext"
openssl x509 -req -in "$out/server.csr" -CA "$out/ca.crt" -CAkey "$out/ca.key" -CAcreateserial -days "$days" \
  -sha256 -extfile "$out/server.ext" -out "$out/server.pem" 2>/dev/null
chmod 644 "$out/ca.crt" "$out/server.pem"
echo "CA $out/ca.crt; server certificate $out/server.pem for $sans"
