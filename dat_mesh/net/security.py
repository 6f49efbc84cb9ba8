"""Per-run credentials and access control: who may put and receive what on a run's keys.

Every run gets its own certificate authority and one X.509 certificate per process identity
(``agent-<i>``, ``injector``, ``supervisor``, ``router``, and ``inject`` for ``dat-mesh
inject``), EC P-256, common name = the identity. Zenoh links are mutual TLS, so both ends of
every link - peer to peer included - learn the other's common name, and each node's access
control (default deny, subjects matched by ``cert_common_names``) decides per remote identity
what it accepts (ingress) and what it forwards (egress). usrpwd cannot do this in peer mode:
the connecting side of a usrpwd link never learns the other side's user.

Layout written by :func:`create_credentials` (private keys mode 0600, directories 0700)::

    <dir>/<identity>/ca.pem     the run's CA certificate (the CA key is never written)
    <dir>/<identity>/cert.pem   the identity's certificate, SANs = the hosts
    <dir>/<identity>/key.pem    its private key (PKCS#8)
    <dir>/<identity>/acl.json   the access control this identity's node enforces

A process gets only its own directory (``--identity DIR``). Each ``acl.json`` names only the
identities that node exchanges data with (and the router), so its size follows the node's
degree, not the run's size; other links carry nothing.

What each identity may put, receive and declare is read from the run's one table of
channels, :class:`dat_mesh.protocol.channels.RunChannels` (its docstring has the table); the
message keys of :mod:`dat_mesh.protocol.auth` are read from the same table.

Everyone may see every liveliness token and declare subscribers and liveliness watches under
``dat/<run>/**``: a declaration only steers routing, the puts themselves are filtered.
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import json
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dat_mesh.errors import ScenarioError
from dat_mesh.protocol.channels import EVERYTHING, RunChannels
from dat_mesh.protocol.identity import ROUTER

CA_FILE = "ca.pem"
CERT_FILE = "cert.pem"
KEY_FILE = "key.pem"
ACL_FILE = "acl.json"
IDENTITY_FILES = (CA_FILE, CERT_FILE, KEY_FILE, ACL_FILE)
#: what must not outlive a run: an identity's private key, its message keys (and a router's
#: zenohd configuration, which holds its key inline)
SECRET_FILES = (KEY_FILE, "keys.json")
RUN_FILE = "run.json"  # beside the identity directories: run id, identities, hosts
DEFAULT_HOSTS: tuple[str, ...] = ("127.0.0.1", "localhost")
VALID_DAYS = 30  # a run's credentials outlive no run worth keeping them for



# ------------------------------------------------------------------ access control
def _meet(a: tuple[str, ...], b: tuple[str, ...]) -> list[str]:
    """The keys in both lists (``**``: every key)."""
    if EVERYTHING in a:
        return list(b)
    if EVERYTHING in b:
        return list(a)
    keep = set(b)
    return [k for k in a if k in keep]


def acl_for(name: str, run: str, channels: RunChannels) -> dict[str, Any]:
    """The ``access_control`` section node ``name`` enforces on its links: default deny; from
    a remote R it accepts what R may put and this node may take (the router and the supervisor
    take everything) and R's own tokens; to R it forwards what R may take and this node may put
    (the router forwards everything) and every token; declarations of subscribers and
    liveliness watches under the run pass."""
    p = f"dat/{run}"
    common = {"id": "declarations", "permission": "allow", "flows": ["ingress", "egress"],
              "messages": ["declare_subscriber", "declare_liveliness_subscriber",
                           "liveliness_query"], "key_exprs": [f"{p}/**"]}
    see_tokens = {"id": "see_tokens", "permission": "allow", "flows": ["egress"],
                  "messages": ["liveliness_token"], "key_exprs": [f"{p}/alive/**"]}
    rules: list[dict[str, Any]] = [common, see_tokens]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    me = channels.role(name)
    for peer in channels.acl_peers(name):
        role = channels.role(peer)
        takes = _meet(role.puts, me.receives)
        sends = _meet(role.receives, (EVERYTHING,) if name == ROUTER else me.puts)
        own = []
        for rid, flow, keys in ((f"{name}-{peer}-put", "ingress", takes),
                                (f"{name}-{peer}-recv", "egress", sends)):
            if keys:
                own.append(rid)
                rules.append({"id": rid, "permission": "allow", "flows": [flow],
                              "messages": ["put"], "key_exprs": [f"{p}/{k}" for k in keys]})
        if role.tokens:
            own.append(f"{name}-{peer}-token")
            rules.append({"id": own[-1], "permission": "allow", "flows": ["ingress"],
                          "messages": ["liveliness_token"],
                          "key_exprs": [f"{p}/{k}" for k in role.tokens]})
        subjects.append({"id": peer, "cert_common_names": [peer]})
        policies.append({"rules": ["declarations", "see_tokens", *own], "subjects": [peer]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


# ------------------------------------------------------------------ certificates
class _Issuer:
    """The run's CA in memory: issues identity certificates, and is then forgotten."""

    def __init__(self, run: str, hosts: Iterable[str]) -> None:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

        self._x509, self._hashes, self._ser, self._ec = x509, hashes, serialization, ec
        self._oid, self._eku = NameOID, ExtendedKeyUsageOID
        self.key = ec.generate_private_key(ec.SECP256R1())
        now = _dt.datetime.now(_dt.UTC)
        self.not_before = now - _dt.timedelta(minutes=5)  # clocks of several hosts differ
        self.not_after = now + _dt.timedelta(days=VALID_DAYS)
        self.name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"dat-mesh run {run} CA")])
        self.sans = x509.SubjectAlternativeName([_san(h) for h in hosts])
        self.ca = (self._builder(self.name, self.key.public_key())
                   .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
                   .add_extension(x509.KeyUsage(False, False, False, False, False, True, True,
                                                False, False), critical=True)
                   .sign(self.key, hashes.SHA256()))
        self.ca_pem = self.ca.public_bytes(serialization.Encoding.PEM)

    def _builder(self, subject: Any, public_key: Any) -> Any:
        x509 = self._x509
        return (x509.CertificateBuilder().subject_name(subject).issuer_name(self.name)
                .public_key(public_key).serial_number(x509.random_serial_number())
                .not_valid_before(self.not_before).not_valid_after(self.not_after))

    def issue(self, cn: str) -> tuple[bytes, bytes]:
        """(certificate PEM, PKCS#8 key PEM) of identity ``cn``, for both TLS roles."""
        x509, ser = self._x509, self._ser
        key = self._ec.generate_private_key(self._ec.SECP256R1())
        subject = x509.Name([x509.NameAttribute(self._oid.COMMON_NAME, cn)])
        cert = (self._builder(subject, key.public_key())
                .add_extension(self.sans, critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([self._eku.SERVER_AUTH,
                                                      self._eku.CLIENT_AUTH]), critical=False)
                .sign(self.key, self._hashes.SHA256()))
        key_pem = key.private_bytes(ser.Encoding.PEM, ser.PrivateFormat.PKCS8,
                                    ser.NoEncryption())
        return cert.public_bytes(ser.Encoding.PEM), key_pem


def _san(host: str) -> Any:
    from cryptography import x509

    try:
        return x509.IPAddress(ipaddress.ip_address(host.strip("[]")))
    except ValueError:
        return x509.DNSName(host)


def _write(path: Path, data: bytes, mode: int) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, mode)  # O_CREAT's mode does not apply to a file that already existed


@dataclass(frozen=True)
class RunCredentials:
    """The credentials of one run on disk: ``root/<identity>/`` per identity."""

    root: Path
    run: str
    identities: tuple[str, ...]

    def identity(self, name: str) -> Identity:
        """The directory of ``name`` (what a process gets as ``--identity``)."""
        if name not in self.identities:
            raise ScenarioError("identity", name, f"one of {list(self.identities)}")
        return Identity(self.root / name)

    @classmethod
    def load(cls, root: Path) -> RunCredentials:
        """Credentials written earlier by :meth:`create` (``dat-mesh creds``)."""
        try:
            info = json.loads((root / RUN_FILE).read_text())
            return cls(root, str(info["run"]), tuple(info["identities"]))
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ScenarioError("--creds", str(root), f"a directory from `dat-mesh creds` ({e})") from e

    def forget_private_keys(self) -> None:
        """Delete every identity's private key (at the end of the run that created them)."""
        for name in self.identities:
            (self.root / name / KEY_FILE).unlink(missing_ok=True)

    def take_secrets(self) -> dict[str, dict[str, bytes]]:
        """Every identity's secrets (its private key, its message keys), read into memory and
        deleted from disk: a run's supervisor holds them and writes one identity's back only
        for the process about to use it (:meth:`restore`), which deletes them once it has
        read them (``--consume-identity``)."""
        out: dict[str, dict[str, bytes]] = {}
        for name in self.identities:
            got = {}
            for f in SECRET_FILES:
                path = self.root / name / f
                if path.exists():
                    got[f] = path.read_bytes()
                    path.unlink()
            out[name] = got
        return out

    def restore(self, name: str, secrets: dict[str, dict[str, bytes]]) -> None:
        """Write identity ``name``'s secrets back for the process about to start with it."""
        for f, data in secrets.get(name, {}).items():
            _write(self.root / name / f, data, 0o600)

    def copy_identity(self, name: str, dest: Path, secrets: dict[str, dict[str, bytes]]) -> Path:
        """A copy of identity ``name`` (certificates, ACL and its secrets) in ``dest``, for a
        drill's companion that holds it beside the genuine process (which deletes its own
        files once read)."""
        dest.mkdir(parents=True, exist_ok=True, mode=0o700)
        for f in (CA_FILE, CERT_FILE, ACL_FILE):
            _write(dest / f, (self.root / name / f).read_bytes(), 0o644)
        for f, data in secrets.get(name, {}).items():
            _write(dest / f, data, 0o600)
        return dest

    def forget_secrets(self) -> None:
        """Delete every identity's secrets still on disk (the end of the run that made them,
        and ``dat-mesh recover`` after a supervisor that was killed)."""
        forget_secrets(self.root)

    @classmethod
    def create(cls, root: Path, run: str, channels: RunChannels,
               hosts: Iterable[str] = DEFAULT_HOSTS) -> RunCredentials:
        """A fresh CA and one certificate, key and ACL per identity of the run's table of
        ``channels`` under ``root``; the CA key lives in memory only, so nobody can issue more."""
        from dat_mesh.protocol.keyexpr import validate_run_id

        validate_run_id(run)
        names = channels.identities()
        hosts = tuple(hosts)
        issuer = _Issuer(run, hosts)
        root.mkdir(parents=True, exist_ok=True)
        os.chmod(root, 0o700)
        for name in names:
            d = root / name
            d.mkdir(exist_ok=True)
            os.chmod(d, 0o700)
            cert, key = issuer.issue(name)
            _write(d / CA_FILE, issuer.ca_pem, 0o644)
            _write(d / CERT_FILE, cert, 0o644)
            _write(d / KEY_FILE, key, 0o600)
            acl = acl_for(name, run, channels)
            _write(d / ACL_FILE, json.dumps(acl, separators=(",", ":")).encode(), 0o644)
        info = {"run": run, "identities": names, "hosts": list(hosts)}
        _write(root / RUN_FILE, json.dumps(info, indent=1).encode(), 0o644)
        return cls(root, run, tuple(names))

    @classmethod
    def for_scenario(cls, root: Path, run: str, sc: Any,
                     hosts: Iterable[str] = DEFAULT_HOSTS) -> RunCredentials:
        """:meth:`create` and the message keys for scenario ``sc``'s table of channels."""
        from dat_mesh.protocol.auth import write_run_keys

        channels = RunChannels.of_scenario(sc)
        creds = cls.create(root, run, channels, hosts)
        write_run_keys(root, run, channels)  # the message keys, in the same identity directories
        return creds


def forget_secrets(root: Path) -> list[Path]:
    """Delete the secrets of every identity directory under ``root`` (copies made for a
    drill's companions included); the files deleted."""
    gone: list[Path] = []
    if not root.is_dir():
        return gone
    for name in (*SECRET_FILES, "zenohd.json5"):
        for path in sorted(root.rglob(name)):
            if path.is_file():
                path.unlink()
                gone.append(path)
    return gone


def consume(identity: Identity | str | Path | None) -> None:
    """A process that has read its identity (its session open, its keyring in memory) deletes
    its secrets from disk: the supervisor that made them writes them back for the next
    process of that identity."""
    if identity is None:
        return
    d = identity.dir if isinstance(identity, Identity) else Path(identity)
    for f in SECRET_FILES:
        (d / f).unlink(missing_ok=True)


# ------------------------------------------------------------------ zenoh settings
@dataclass(frozen=True)
class Identity:
    """One identity directory, as a process uses it: paths only (no crypto import)."""

    dir: Path

    @property
    def name(self) -> str:
        return self.dir.name

    def check(self) -> Identity:
        """Raise :class:`ScenarioError` naming the first missing file."""
        for f in IDENTITY_FILES:
            if not (self.dir / f).is_file():
                raise ScenarioError("--identity", str(self.dir),
                                    f"a directory with {', '.join(IDENTITY_FILES)} "
                                    f"(from `dat-mesh creds`); {f} is missing")
        return self

    def zenoh_settings(self) -> dict[str, Any]:
        """mTLS with this identity on every link, and its access control, as leaf paths. The
        certificates and the key are inline (base64), read now: once the session is open the
        files are not needed (a process started by the supervisor then deletes its key)."""
        import base64

        self.check()
        tls = "transport/link/tls/"

        def inline(name: str) -> str:
            try:
                return base64.b64encode((self.dir / name).read_bytes()).decode("ascii")
            except OSError as e:
                raise ScenarioError("--identity", str(self.dir / name),
                                    f"a readable file ({e.strerror})") from e

        try:
            acl = json.loads((self.dir / ACL_FILE).read_text())
        except (OSError, ValueError) as e:
            raise ScenarioError("--identity", str(self.dir / ACL_FILE), f"readable JSON ({e})") from e
        key, cert = inline(KEY_FILE), inline(CERT_FILE)
        return {tls + "root_ca_certificate_base64": inline(CA_FILE),
                tls + "listen_private_key_base64": key, tls + "listen_certificate_base64": cert,
                tls + "connect_private_key_base64": key, tls + "connect_certificate_base64": cert,
                tls + "enable_mtls": True, tls + "verify_name_on_connect": True,
                "access_control": acl}


def identity_arg(value: str | Path | None, insecure: bool) -> Identity | None:
    """The ``--identity`` / ``--insecure`` pair of a command line: an Identity, or None for
    an explicit insecure run; neither is an error (secure by default, never silently not)."""
    if insecure and value:
        raise ScenarioError("--insecure", True, "not together with --identity")
    if insecure:
        return None
    if not value:
        raise ScenarioError("--identity", None,
                            "an identity directory (from `dat-mesh creds`), or --insecure")
    return Identity(Path(value)).check()


def add_security_args(p: Any, listen: bool = True) -> None:
    """``--identity``, ``--insecure``, ``--zenoh-config`` and ``--listen``: the same options
    on every program that opens a zenoh session (agents, injector, router, run, inject)."""
    p.add_argument("--identity", metavar="DIR",
                   help="this process's identity directory (ca.pem, cert.pem, key.pem, acl.json, "
                        "keys.json, from `dat-mesh creds`): mutual TLS, access control and "
                        "message authentication")
    p.add_argument("--insecure", action="store_true",
                   help="opt out of security: plain TCP, no certificates, no access control, "
                        "no message authentication")
    p.add_argument("--zenoh-config", help="a zenoh JSON5 file applied under our settings")
    p.add_argument("--consume-identity", action="store_true",
                   help="delete the identity's private key and message keys once read (a "
                        "process the supervisor started: it writes them back for the next)")
    if listen:
        p.add_argument("--listen", metavar="ENDPOINT",
                       help="peer listen endpoint (default <tls|tcp>/127.0.0.1:0; several "
                            "hosts: e.g. tls/0.0.0.0:0)")
