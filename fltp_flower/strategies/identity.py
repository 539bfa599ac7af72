"""Which client id each SuperNode key is, as the operator says (run-config `node-ids`; docs/threat-model.md).

The node-ids file has one entry per line, `client_id,key`; blank lines and `#` comments are ignored. `key` is
either the path of the vehicle's OpenSSH public key (the `.pub` registered with `flwr supernode register`;
a relative path is relative to the file's folder) or `sha256:<64 hex digits>`, the fingerprint of the key as
the SuperLink holds it (`reports.key_fingerprint`, recorded as `public_key` in checkpoint.pt). Example:

    # client_id,key
    0,sn0.pub
    1,sha256:9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path

from cryptography.exceptions import UnsupportedAlgorithm

from fltp_flower.strategies.reports import MAX_CLIENT_ID, key_fingerprint

FINGERPRINT = re.compile(r"sha256:([0-9a-fA-F]{64})")


class NodeIdsError(ValueError):
    """A node-ids file that cannot be used; the message names the file (and line) and the problem."""


def public_key_fingerprint(path: Path) -> str:
    """sha256 of an OpenSSH EC public key file in the form the SuperLink stores it (PEM SubjectPublicKeyInfo,
    as `flwr supernode register` sends it); ValueError (unreadable) or TypeError (not EC) when it is no such key."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from flwr.supercore.primitives.asymmetric import public_key_to_bytes

    key = serialization.load_ssh_public_key(path.read_bytes())
    if not isinstance(key, ec.EllipticCurvePublicKey):
        raise TypeError(f"not an EC public key ({type(key).__name__})")
    return key_fingerprint(public_key_to_bytes(key))


def _entry_key(value: str, folder: Path) -> str:
    """The fingerprint an entry's key column names (ValueError with the reason)."""
    if match := FINGERPRINT.fullmatch(value):
        return match.group(1).lower()
    if value.startswith("sha256:"):
        raise ValueError(f"fingerprint {value!r} is not sha256: and 64 hex digits")
    path = Path(value).expanduser()
    path = path if path.is_absolute() else folder / path
    if not path.is_file():
        raise ValueError(f"public key file {path} does not exist")
    try:
        return public_key_fingerprint(path)
    except (ValueError, TypeError, UnsupportedAlgorithm, OSError) as exc:
        raise ValueError(f"public key file {path} is not an OpenSSH EC public key: {exc}") from None


def load_node_ids(path: str | Path) -> dict[str, int]:
    """The node-ids file as {key fingerprint: client id}; `NodeIdsError` naming the file and the problem for a
    missing or empty file, a malformed line, a client id or key listed twice."""
    file = Path(path).expanduser()
    if not file.is_file():
        raise NodeIdsError(f"node-ids file {file} does not exist")
    ids: dict[str, int] = {}
    lines: dict[int, int] = {}  # client id -> line it is on
    by_key: dict[str, int] = {}  # fingerprint -> line
    for number, raw in enumerate(file.read_text().splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        where = f"node-ids file {file} line {number}"
        parts = [p.strip() for p in line.split(",")]
        if len(parts) != 2 or not all(parts):
            raise NodeIdsError(f"{where}: expected 'client_id,key', got {raw.strip()!r}")
        if not re.fullmatch(r"\d+", parts[0]) or int(parts[0]) > MAX_CLIENT_ID:
            raise NodeIdsError(f"{where}: client id {parts[0]!r} is not a whole number in [0, 2^63)")
        cid = int(parts[0])
        try:
            key = _entry_key(parts[1], file.parent)
        except ValueError as exc:
            raise NodeIdsError(f"{where}: {exc}") from None
        if cid in lines:
            raise NodeIdsError(f"{where}: client id {cid} is listed twice (also line {lines[cid]})")
        if key in by_key:
            raise NodeIdsError(f"{where}: key sha256 {key[:16]}… is listed twice (also line {by_key[key]})")
        ids[key], lines[cid], by_key[key] = cid, number, number
    if not ids:
        raise NodeIdsError(f"node-ids file {file} lists no client (lines 'client_id,key')")
    return ids


def key_claim_problem(node_ids: Mapping[str, int], key: str, claimed: int) -> str | None:
    """Why a node whose SuperNode key has fingerprint `key` may not be client `claimed` under the operator's
    `node_ids` (None when it may)."""
    if not key:
        return f"claims client id {claimed}, but the grid shows no SuperNode key for it (node-ids needs one)"
    if key not in node_ids:
        return (f"claims client id {claimed}, its SuperNode key (sha256 {key[:16]}…) "
                f"is not in the node-ids file")
    if node_ids[key] != claimed:
        return (f"claims client id {claimed}, but its SuperNode key (sha256 {key[:16]}…) is client "
                f"{node_ids[key]}'s in the node-ids file")
    return None
