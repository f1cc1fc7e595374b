"""``teleassist certs``: a CA, per-subject certificates and passwords, and the router's configuration file.

Existing passwords and certificates are kept unless ``rotate`` is set; the router's files are always rewritten.
The output folder's layout and how to deploy and rotate it are in docs/security.md.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

from teleassist.keys import Keys
from teleassist.security import (
    OPERATOR_ROUTER,
    ROBOT_ROUTER,
    ROBOT_ROUTER_ZID,
    SUBJECTS,
    acl_config,
    router_config,
    site_tables,
)
from teleassist.transport import ZenohOptions, read_credentials

__all__ = [
    "CREDENTIALS", "ROUTER", "ROUTER_CONFIG", "client_options", "ensure_credentials", "subject_dir",
    "write_security",
]

ROUTER = "router"
ROUTER_CONFIG = "router.json5"
CREDENTIALS = "credentials"
DAYS = 825  # validity of the issued certificates, in days
CA_DAYS = 3650


def subject_dir(out: str | os.PathLike[str], subject: str) -> Path:
    """The folder of ``subject`` (a service, ``launcher``, ``demo-recorder`` or ``router``) under ``out``."""
    return Path(out) / subject


def _private_dir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    path.chmod(0o700)
    return path


def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` with mode 600 from the start (atomically: a temporary file, then rename)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.chmod(tmp, 0o600)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _openssl(*args: str) -> None:
    if shutil.which("openssl") is None:
        raise RuntimeError("openssl is needed to make certificates: install it (apt-get install openssl)")
    result = subprocess.run(["openssl", *args], capture_output=True, text=True, check=False,
                            preexec_fn=lambda: os.umask(0o077))  # keys are never readable by others
    if result.returncode != 0:
        raise RuntimeError(f"openssl {args[0]} failed: {result.stderr.strip()}")


def _make_ca(ca: Path) -> None:
    _private_dir(ca)
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", str(ca / "ca-key.pem"), "-out", str(ca / "ca.pem"), "-days", str(CA_DAYS),
             "-subj", "/CN=teleassist CA", "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign")


def _issue(ca: Path, folder: Path, common_name: str, names: Sequence[str]) -> None:
    """A certificate for ``common_name`` (also valid for ``names``: DNS names or IP addresses) signed by ``ca``."""
    alt = ",".join(f"IP:{n}" if n.replace(".", "").isdigit() or ":" in n else f"DNS:{n}"
                   for n in dict.fromkeys([common_name, *names]))
    with tempfile.TemporaryDirectory() as tmp:
        csr, ext = Path(tmp) / "req.csr", Path(tmp) / "ext.cnf"
        ext.write_text(f"basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n"
                       f"extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName={alt}\n")
        _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
                 "-keyout", str(folder / "key.pem"), "-out", str(csr), "-subj", f"/CN={common_name}")
        _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca / "ca.pem"), "-CAkey", str(ca / "ca-key.pem"),
                 "-set_serial", str(secrets.randbits(63)), "-days", str(DAYS), "-extfile", str(ext),
                 "-out", str(folder / "cert.pem"))
    shutil.copyfile(ca / "ca.pem", folder / "ca.pem")
    for name in ("key.pem", "cert.pem", "ca.pem"):
        (folder / name).chmod(0o600)


def write_security(
    out: str | os.PathLike[str], keys: Keys, listen: Sequence[str], hosts: Sequence[str] = (),
    mount_dir: str | None = None, mtls: bool = False, certificates: bool = True, rotate: bool = False,
    operator_site: Sequence[str] = (), peer_router: str | None = None,
) -> Path:
    """Make (or complete) the credentials of every subject and write the router's configuration.

    With ``operator_site``, the robot's router (``router/``) also admits the operator's router, and with
    ``peer_router`` too, the configuration written is instead the operator's router's (``operator-router/``).

    Parameters
    ----------
    out : path
        The output folder (created mode 700).
    keys : Keys
        The namespace the access-control list grants.
    listen : sequence of str
        The router's listen endpoints; non-loopback ones must be ``tls/``.
    hosts : sequence of str, default=()
        Extra DNS names or IP addresses the router's certificate is valid for (besides localhost, 127.0.0.1
        and ``zenoh``, compose's service name).
    mount_dir : str, optional
        Where the router sees its folder (``/config`` in docker-compose); default its absolute path here.
    mtls : bool, default=False
        Identify subjects by their certificate's common name (mutual TLS) instead of user/password.
    certificates : bool, default=True
        Make the CA and the certificates (needs ``openssl``); loopback-only routers need none.
    rotate : bool, default=False
        New passwords and new certificates for every subject and the router (the CA is kept).
    operator_site : sequence of str, default=()
        The services at the operator's site (services/stack.py ``SITES``), whose grants its router gets.
    peer_router : str, optional
        The robot's router as the operator's router connects to it, e.g. ``tls/robot.example:7447``.

    Returns
    -------
    config : Path
        The router's configuration file.
    """
    out = _private_dir(Path(out))
    router = _private_dir(subject_dir(out, ROUTER))
    ca = out / "ca"
    if certificates and not (ca / "ca.pem").exists():
        _make_ca(ca)
    lines = {}
    for subject in (*SUBJECTS, OPERATOR_ROUTER) if operator_site else SUBJECTS:
        folder = _private_dir(subject_dir(out, subject))
        cred = folder / CREDENTIALS
        if rotate or not cred.exists():
            _write_private(cred, f"{subject}:{secrets.token_urlsafe(24)}\n")
        lines[subject] = ":".join(read_credentials(cred))
        if certificates and (rotate or not (folder / "cert.pem").exists()):
            names = ["localhost", "127.0.0.1", "zenoh-operator", *hosts] if subject == OPERATOR_ROUTER else ()
            _issue(ca, folder, subject, names)  # the operator's router listens with its own certificate
    if certificates and (rotate or not (router / "cert.pem").exists()):
        _issue(ca, router, "localhost", ["127.0.0.1", "zenoh", *hosts])
    kind = "cert_common_names" if mtls else "usernames"
    robot_table, operator_table = site_tables(keys, operator_site) if operator_site else (None, {})
    if peer_router is not None:
        router = subject_dir(out, OPERATOR_ROUTER)
        admitted = [s for s in operator_table if s != ROBOT_ROUTER]
        acl = acl_config(keys, kind, table=operator_table, zids={ROBOT_ROUTER: ROBOT_ROUTER_ZID})
        login = None if mtls else read_credentials(router / CREDENTIALS)
    else:
        admitted = list(lines)
        acl = acl_config(keys, kind, table=robot_table)
        login = None
    _write_private(router / "users.txt", "\n".join(lines[s] for s in admitted) + "\n")
    seen = Path(mount_dir) if mount_dir is not None else router.resolve()
    tls: dict[str, str | bool] | None = None
    if (router / "cert.pem").exists():
        tls = {"listen_certificate": str(seen / "cert.pem"), "listen_private_key": str(seen / "key.pem"),
               "root_ca_certificate": str(seen / "ca.pem"), "enable_mtls": bool(mtls)}
        if peer_router is not None and mtls:  # the robot's router knows this one by its certificate
            tls.update(connect_certificate=str(seen / "cert.pem"), connect_private_key=str(seen / "key.pem"))
    config = router_config(listen, acl, None if mtls else str(seen / "users.txt"), tls,
                           connect=[peer_router] if peer_router else (),
                           zid=None if peer_router else ROBOT_ROUTER_ZID if operator_site else None, login=login)
    path = router / ROUTER_CONFIG
    _write_private(path, "// Made by `teleassist certs`: the router's endpoints, logins and access-control list.\n"
                   + json.dumps(config, indent=2) + "\n")
    return path


def ensure_credentials(out: str | os.PathLike[str], keys: Keys, listen: Sequence[str], **kwargs: object) -> Path:
    """What ``teleassist up`` needs on loopback: passwords (kept if present) and a router configuration.

    ``kwargs`` (``operator_site``, ``peer_router``) go to :func:`write_security`.
    """
    return write_security(out, keys, listen, certificates=(Path(out) / "ca" / "ca.pem").exists(),
                          **kwargs)  # type: ignore[arg-type]


def client_options(out: str | os.PathLike[str], subject: str, endpoint: str, **kwargs: object) -> ZenohOptions:
    """A client of the router at ``endpoint`` logged in as ``subject`` (``launcher``, ``demo-recorder``, ...).

    ``kwargs`` go to :class:`~teleassist.transport.ZenohOptions` (e.g. ``ingress_limits``).
    """
    folder = subject_dir(out, subject)
    user, password = read_credentials(folder / CREDENTIALS)
    root_ca = str(folder / "ca.pem") if endpoint.startswith(("tls/", "quic/")) else None
    return ZenohOptions(mode="client", connect=(endpoint,), multicast_scouting=False, user=user, password=password,
                        tls_root_ca=root_ca, **kwargs)  # type: ignore[arg-type]
