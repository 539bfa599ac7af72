"""The deploy/ scripts without a Flower process: certificates with the right SANs, key pairs, argument checks,
and down.sh stopping exactly the processes named by its pid files."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest
from conftest import DEPLOY, flower_env

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None or shutil.which("ssh-keygen") is None,
                                reason="openssl / ssh-keygen not installed")


def _run(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([str(a) for a in args], check=False, capture_output=True, text=True, timeout=120,
                          env=env or {**os.environ, "FLTP_CERT_BITS": "2048"})


def test_gen_certs_names_loopback_and_extra_hosts(tmp_path: Path) -> None:
    out = tmp_path / "certs"
    proc = _run(DEPLOY / "gen-certs.sh", out, "DNS:link.example.org", "IP:10.1.2.3")
    assert proc.returncode == 0, proc.stderr
    san = _run("openssl", "x509", "-in", out / "server.pem", "-noout", "-ext", "subjectAltName").stdout
    for name in ("DNS:localhost", "IP Address:127.0.0.1", "IP Address:0:0:0:0:0:0:0:1", "DNS:link.example.org",
                 "IP Address:10.1.2.3"):
        assert name in san, san
    assert _run("openssl", "verify", "-CAfile", out / "ca.crt", out / "server.pem").returncode == 0
    ext = _run("openssl", "x509", "-in", out / "server.pem", "-noout", "-ext", "extendedKeyUsage").stdout
    assert "TLS Web Server Authentication" in ext
    assert (out / "ca.key").stat().st_mode & 0o077 == 0 and (out / "server.key").stat().st_mode & 0o077 == 0
    again = _run(DEPLOY / "gen-certs.sh", out)  # never replaces an existing CA
    assert again.returncode != 0 and "exists" in again.stderr


@pytest.mark.parametrize("san", ["localhost", "DNS:", "URI:http://x", "IP:10.0.0.1;rm"])
def test_gen_certs_refuses_bad_sans(tmp_path: Path, san: str) -> None:
    proc = _run(DEPLOY / "gen-certs.sh", tmp_path / "c", san)
    assert proc.returncode != 0 and "bad SAN" in proc.stderr
    assert not (tmp_path / "c" / "ca.key").exists()


def test_gen_keys_makes_ecdsa_pairs_and_keeps_existing(tmp_path: Path) -> None:
    assert _run(DEPLOY / "gen-keys.sh", tmp_path, "sn0", "sn1").returncode == 0
    pub = (tmp_path / "sn0.pub").read_text()
    assert pub.startswith("ecdsa-sha2-nistp384 ") and (tmp_path / "sn1").exists()
    assert _run(DEPLOY / "gen-keys.sh", tmp_path, "sn0").returncode == 0
    assert (tmp_path / "sn0.pub").read_text() == pub
    assert _run(DEPLOY / "gen-keys.sh", tmp_path, "../evil").returncode != 0


@pytest.mark.parametrize("script,args", [
    ("up.sh", ["--bogus"]), ("down.sh", ["--bogus"]), ("superlink.sh", ["--home"]), ("superlink.sh", ["--port", "1"]),
    ("supernode.sh", ["--home", "x"]),
])
def test_scripts_refuse_bad_arguments(tmp_path: Path, script: str, args: list[str]) -> None:
    proc = _run(DEPLOY / script, *args, env=flower_env(tmp_path, tmp_path))
    assert proc.returncode != 0


def test_superlink_requires_certs_unless_insecure(tmp_path: Path) -> None:
    proc = _run(DEPLOY / "superlink.sh", "--home", tmp_path / "h", env=flower_env(tmp_path, tmp_path))
    assert proc.returncode != 0 and "--certs" in proc.stderr


def test_down_stops_flower_processes_by_pid_and_spares_others(tmp_path: Path) -> None:
    work = tmp_path / "lb"
    (work / "pids").mkdir(parents=True)
    # a stand-in for a SuperNode: its command line names flower-supernode; it leads its own process group
    node = subprocess.Popen(["bash", "-c", "exec -a flower-supernode-standin sleep 300"], start_new_session=True)
    other = subprocess.Popen(["sleep", "300"], start_new_session=True)  # a process that is not ours to stop
    try:
        time.sleep(0.3)
        (work / "pids" / "sn0.pid").write_text(f"{node.pid}\n")
        (work / "pids" / "sn1.pid").write_text(f"{other.pid}\n")  # stale file, PID reused by someone else
        proc = _run(DEPLOY / "down.sh", "-w", work, "--timeout", "5", env=flower_env(tmp_path, tmp_path))
        assert proc.returncode == 0, proc.stderr
        assert node.wait(timeout=10) in (-signal.SIGTERM, -signal.SIGKILL)  # ended by a signal from down.sh
        assert other.poll() is None  # untouched
        assert not list((work / "pids").glob("*.pid"))
        assert "skip" in proc.stdout
    finally:
        for p in (node, other):
            if p.poll() is None:
                p.kill()
                p.wait()
