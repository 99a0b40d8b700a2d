"""TLS for the headset page: WebXR's immersive-ar session and the camera exist only in a secure
context, so the page must come over https (or from http://localhost, e.g. through ``adb reverse``).

Without a certificate of its own the edge makes a self-signed one with the ``openssl`` command (on
Raspberry Pi OS by default), for the host name, ``HOST.local``, localhost and every IPv4 address the
Pi has, and keeps it in the state directory so the headset's one-time "proceed anyway" stays valid
across restarts. Its SHA-256 fingerprint is logged, to compare with what the browser shows.
"""

from __future__ import annotations

import fcntl
import hashlib
import ipaddress
import logging
import os
import shutil
import socket
import ssl
import struct
import subprocess
import tempfile
from pathlib import Path

log = logging.getLogger(__name__)

CERT_NAME = "edge-cert.pem"
KEY_NAME = "edge-key.pem"
VALID_DAYS = 825  # the longest validity browsers accept for a TLS server certificate
RENEW_BEFORE_S = 30 * 86400
_SIOCGIFADDR = 0x8915


class TlsError(OSError):
    """The certificate could not be made or loaded (an OSError, so the service reports it at start)."""


def local_ipv4() -> list[str]:
    """IPv4 addresses of this machine's interfaces (ioctl SIOCGIFADDR; sends nothing anywhere)."""
    out: list[str] = []
    try:
        names = [n for _, n in socket.if_nameindex()]
    except OSError:
        return out
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for name in names:
            try:
                res = fcntl.ioctl(s.fileno(), _SIOCGIFADDR, struct.pack("256s", name.encode()[:15]))
            except OSError:
                continue  # no IPv4 address on this interface
            ip = socket.inet_ntoa(res[20:24])
            if ip not in out:
                out.append(ip)
    return out


def page_addresses(bind_host: str) -> list[str]:
    """Hosts a headset could reach the page at: the bound address, or every non-loopback IPv4 (then
    loopback) when bound to all interfaces."""
    if bind_host not in ("", "0.0.0.0"):
        return [bind_host]
    ips = local_ipv4()
    lan = [ip for ip in ips if not ipaddress.ip_address(ip).is_loopback]
    return lan + [ip for ip in ips if ip not in lan] or ["127.0.0.1"]


def subject_alt_names(extra: list[str] | None = None) -> list[str]:
    host = socket.gethostname()
    names = ["localhost", host, f"{host}.local", *(extra or [])]
    ips = ["127.0.0.1", *local_ipv4()]
    out: list[str] = []
    for n in names + ips:
        n = n.strip()
        if not n:
            continue
        try:
            entry = f"IP:{ipaddress.ip_address(n)}"
        except ValueError:
            entry = f"DNS:{n}"
        if entry not in out:
            out.append(entry)
    return out


def fingerprint(cert_file: str | os.PathLike[str]) -> str:
    """SHA-256 of the certificate's DER bytes, as browsers show it (AA:BB:...)."""
    der = ssl.PEM_cert_to_DER_cert(Path(cert_file).read_text())
    d = hashlib.sha256(der).hexdigest().upper()
    return ":".join(d[i:i + 2] for i in range(0, len(d), 2))


def _still_good(cert: Path, key: Path) -> bool:
    if not (cert.is_file() and key.is_file()):
        return False
    try:
        ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        ctx.load_cert_chain(cert, key)
        openssl = shutil.which("openssl")
        if openssl is None:
            return True  # cannot check the date without it; the browser will say if it expired
        r = subprocess.run([openssl, "x509", "-checkend", str(RENEW_BEFORE_S), "-noout", "-in", str(cert)],
                           capture_output=True, timeout=10)
        return r.returncode == 0
    except (ssl.SSLError, OSError, subprocess.SubprocessError):
        return False


def ensure_self_signed(state_dir: str | os.PathLike[str], extra_names: list[str] | None = None) -> tuple[Path, Path]:
    """The edge's self-signed certificate and key in ``state_dir``, made (or renewed) if needed."""
    d = Path(state_dir)
    cert, key = d / CERT_NAME, d / KEY_NAME
    if _still_good(cert, key):
        return cert, key
    openssl = shutil.which("openssl")
    if openssl is None:
        raise TlsError("the headset page needs https, and making a certificate needs the `openssl` command "
                       "(sudo apt install openssl), or set web.cert_file/web.key_file, or web.tls = \"off\" "
                       "with `adb reverse` (docs/headset-quest.md)")
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise TlsError(f"cannot create {d} for the web certificate: {e.strerror or e}") from None
    sans = subject_alt_names(extra_names)
    with tempfile.TemporaryDirectory(dir=d) as tmp:
        tcert, tkey = Path(tmp) / CERT_NAME, Path(tmp) / KEY_NAME
        cmd = [openssl, "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
               "-keyout", str(tkey), "-out", str(tcert), "-days", str(VALID_DAYS),
               "-subj", f"/CN=EgoGuide edge {socket.gethostname()}"[:64],
               "-addext", "subjectAltName=" + ",".join(sans),
               "-addext", "basicConstraints=critical,CA:FALSE",
               "-addext", "keyUsage=critical,digitalSignature",
               "-addext", "extendedKeyUsage=serverAuth"]
        try:
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
        except (OSError, subprocess.SubprocessError) as e:
            raise TlsError(f"openssl failed to make the web certificate: {e}") from None
        if r.returncode != 0:
            raise TlsError(f"openssl failed to make the web certificate: {r.stderr.strip()[-300:]}")
        os.chmod(tkey, 0o600)
        os.replace(tkey, key)
        os.replace(tcert, cert)
    log.info("made a self-signed certificate for the headset page (%s), SHA-256 %s", ", ".join(sans),
             fingerprint(cert))
    return cert, key


def server_context(cert: str | os.PathLike[str], key: str | os.PathLike[str]) -> ssl.SSLContext:
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        ctx.load_cert_chain(cert, key)
    except (ssl.SSLError, OSError) as e:
        raise TlsError(f"cannot load the web certificate {cert} / {key}: {e}") from None
    return ctx
