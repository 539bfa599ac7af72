"""The operator's node-ids file (run-config `node-ids`, strategies/identity.py): parsing, its errors, and the
rule that a node may claim only the client id its SuperNode key is listed with."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec, rsa
from flwr.cli.supernode.register import try_load_public_key

from fltp_flower.strategies.identity import NodeIdsError, key_claim_problem, load_node_ids


def _pub(path: Path, key: object | None = None) -> Path:
    """An OpenSSH public key file as deploy/gen-keys.sh writes (ECDSA P-384 unless `key` is given)."""
    key = key or ec.generate_private_key(ec.SECP384R1())
    path.write_bytes(key.public_key().public_bytes(serialization.Encoding.OpenSSH,  # type: ignore[attr-defined]
                                                   serialization.PublicFormat.OpenSSH) + b" fltp-test\n")
    return path


def _registered(path: Path) -> str:
    """sha256 of the bytes `flwr supernode register` sends the SuperLink for this key file."""
    return hashlib.sha256(try_load_public_key(path)).hexdigest()


def test_keys_by_path_or_fingerprint_map_to_their_client_ids(tmp_path: Path) -> None:
    keys = tmp_path / "keys"
    keys.mkdir()
    a, b, c = (_pub(keys / f"sn{i}.pub") for i in range(3))
    c_sha = _registered(c)
    elsewhere = tmp_path / "conf"
    elsewhere.mkdir()
    (elsewhere / "node-ids.csv").write_text(
        f"# client_id,key\n\n7,../keys/sn0.pub\n  3 , {b}  # absolute path\n12,sha256:{c_sha.upper()}\n")
    ids = load_node_ids(elsewhere / "node-ids.csv")  # relative paths are relative to the file's folder
    assert ids == {_registered(a): 7, _registered(b): 3, c_sha: 12}


@pytest.mark.parametrize(("text", "words"), [
    ("0,sn0.pub,extra\n", "line 1: expected 'client_id,key'"),
    ("0\n", "line 1: expected 'client_id,key'"),
    ("# header\n,sn0.pub\n", "line 2: expected 'client_id,key'"),
    ("-1,sn0.pub\n", "line 1: client id '-1' is not a whole number"),
    ("1.5,sn0.pub\n", "line 1: client id '1.5' is not a whole number"),
    (f"{2**63},sn0.pub\n", "is not a whole number in [0, 2^63)"),
    ("0,sha256:abc\n", "line 1: fingerprint 'sha256:abc' is not sha256: and 64 hex digits"),
    ("0,missing.pub\n", "missing.pub does not exist"),
    ("0,rsa.pub\n", "not an EC public key (RSAPublicKey)"),
    ("0,garbage.pub\n", "is not an OpenSSH EC public key"),
    ("0,sn0.pub\n1,sn1.pub\n0,sn2.pub\n", "line 3: client id 0 is listed twice (also line 1)"),
    ("0,sn0.pub\n\n1,sha256:{sn0}\n", "line 3: key sha256 {sn0_16}… is listed twice (also line 1)"),
    ("# nobody\n\n", "lists no client"),
])
def test_bad_files_name_the_file_the_line_and_the_problem(tmp_path: Path, text: str, words: str) -> None:
    for i in range(3):
        _pub(tmp_path / f"sn{i}.pub")
    _pub(tmp_path / "rsa.pub", rsa.generate_private_key(public_exponent=65537, key_size=2048))
    (tmp_path / "garbage.pub").write_text("not a key\n")
    file = tmp_path / "node-ids.csv"
    sn0 = _registered(tmp_path / "sn0.pub")
    file.write_text(text.replace("{sn0}", sn0))
    with pytest.raises(NodeIdsError) as err:
        load_node_ids(file)
    assert f"node-ids file {file}" in str(err.value), str(err.value)
    assert words.replace("{sn0_16}", sn0[:16]) in str(err.value), str(err.value)


def test_a_missing_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(NodeIdsError, match=r"node-ids file .*nope\.csv does not exist"):
        load_node_ids(tmp_path / "nope.csv")


def test_only_the_listed_id_may_be_claimed_with_a_key() -> None:
    ids = {"a" * 64: 0, "b" * 64: 1}
    assert key_claim_problem(ids, "a" * 64, 0) is None and key_claim_problem(ids, "b" * 64, 1) is None
    assert "is client 1's in the node-ids file" in str(key_claim_problem(ids, "b" * 64, 0))
    assert "is not in the node-ids file" in str(key_claim_problem(ids, "c" * 64, 2))
    assert "shows no SuperNode key" in str(key_claim_problem(ids, "", 0))
