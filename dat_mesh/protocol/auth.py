"""Message authentication: every sample is bound to its run and to its sender.

Each run draws a 32-byte master secret and a 16-byte run nonce. The key a sender ``a`` uses
towards a recipient ``b`` is ``K(a>b) = HMAC-SHA256(master, "a>b")``: a pairwise key, so a
process holds only the keys of the pairs it is one end of, and holding agent 3's keys lets
nobody speak for agent 5 (agent 5's keys towards its neighbours are not in agent 3's file).
The supervisor keeps the master and can check every message; each child gets a ``keys.json``
in its identity directory with its own pairs and the nonce.

A sealed sample is an envelope around the msgpack payload::

    b"\\xdaM"  u8 n  n x (u32-le recipient, 16-byte tag)  payload

one tag per recipient, ``tag = BLAKE2b-128 keyed with K(sender>recipient), of nonce | key |
payload`` (keyed BLAKE2 is a MAC by design, RFC 7693; Python's own, 0.7 us a tag here, where
an HMAC-SHA256 through OpenSSL measured 1.6 us in a loop and ~16 us a call inside an agent).
The sender is the one the key expression names (``est/3`` -> ``agent-3``, ``ctrl/*`` ->
``injector``, ``cmd/*`` and ``meta/*`` -> ``supervisor``), so a tag also binds the message to
its channel, and the nonce binds it to this run: a message replayed from another run (even
one reusing the run id) carries tags made with another master and nonce and fails.

:meth:`Keyring.open` checks the recipient's own tag in constant time *before* the payload is
decoded; a failure raises :class:`~dat_mesh.errors.WireError` with reason ``auth``. Costs
are in :func:`auth_microbench`.

``--insecure`` runs use :data:`INSECURE`, which seals nothing and accepts anything.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
import struct
import time
from collections.abc import Callable, Collection, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

from dat_mesh.errors import DatMeshError, WireError
from dat_mesh.protocol import identity as ident
from dat_mesh.protocol.channels import RunChannels, sender_of
from dat_mesh.protocol.identity import INJECTOR, SUPERVISOR, code_of
from dat_mesh.protocol.keyexpr import parse_key

MAGIC: Final = b"\xdaM"
TAG_LEN: Final = 16
_REC: Final = struct.Struct("<I16s")
MAX_TAGS: Final = 255
KEYS_FILE: Final = "keys.json"

def _tag(key: bytes, msg: bytes) -> bytes:
    """The 16-byte tag of ``msg`` under a 32-byte pair key."""
    return hashlib.blake2b(msg, key=key, digest_size=TAG_LEN).digest()


def pair_key(master: bytes, sender: str, recipient: str) -> bytes:
    """K(sender>recipient), derived from the run's master secret."""
    return hmac.digest(master, f"{sender}>{recipient}".encode(), "sha256")


@dataclass
class Keyring:
    """One identity's keys for one run: seals what it sends, opens what it receives."""

    run: str
    me: str
    nonce: bytes
    pairs: dict[tuple[str, str], bytes] = field(default_factory=dict)  # (sender, recipient)
    master: bytes | None = None  # the supervisor's: derives any pair
    secure: bool = True
    _recipients: dict[str, list[tuple[int, bytes]]] = field(default_factory=dict, repr=False)
    _senders: dict[str, bytes | None] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self.code = code_of(self.me)

    def key(self, sender: str, recipient: str) -> bytes | None:
        k = self.pairs.get((sender, recipient))
        if k is None and self.master is not None:
            k = self.pairs[(sender, recipient)] = pair_key(self.master, sender, recipient)
        return k

    # ------------------------------------------------------------------ sending
    def set_recipients(self, key: str, recipients: Iterable[str]) -> None:
        """Declare who must be able to check samples this identity puts on ``key``."""
        out: list[tuple[int, bytes]] = []
        for r in dict.fromkeys(recipients):  # ordered, unique
            k = self.key(self.me, r)
            if k is None:
                raise DatMeshError(f"{self.me} holds no key towards {r} (for {key})")
            out.append((code_of(r), k))
        if len(out) > MAX_TAGS:
            raise DatMeshError(f"{key}: {len(out)} recipients, at most {MAX_TAGS}")
        self._recipients[key] = out

    def declare_puts(self, channels: RunChannels, only: Collection[str] | None = None) -> None:
        """Declare the recipients of every key this identity puts, from the run's table
        (``only``: of those keys, e.g. ``ctrl/2`` for `dat-mesh inject` into agent 2)."""
        for f in channels.flows:
            if not f.token and ident.on_wire(f.sender) == self.me \
                    and (only is None or f.key in only):
                self.set_recipients(f"dat/{self.run}/{f.key}", channels.recipients(f.key))

    def seal(self, key: str, payload: bytes) -> bytes:
        """The envelope of ``payload`` for the recipients declared for ``key``."""
        recs = self._recipients.get(key)
        if recs is None:
            raise DatMeshError(f"{self.me}: no recipients declared for {key}")
        msg = self.nonce + key.encode() + payload
        parts = [MAGIC, bytes((len(recs),))]
        for code, k in recs:
            parts.append(_REC.pack(code, _tag(k, msg)))
        parts.append(payload)
        return b"".join(parts)

    # ------------------------------------------------------------------ receiving
    def _sender_key(self, key: str) -> bytes | None:
        try:
            return self._senders[key]
        except KeyError:
            pass
        parts = parse_key(key)
        sender = sender_of(parts) if parts is not None and parts.run == self.run else None
        k = self.key(sender, self.me) if sender is not None else None
        if len(self._senders) < 4096:  # keys of this run are few; a flood of others is not cached
            self._senders[key] = k
        return k

    def open(self, key: str, data: bytes) -> bytes:
        """The payload of a sealed sample on ``key``, after checking this identity's tag.

        Raises ``WireError("auth")`` for anything not sealed for us by the key's sender in
        this run. Costs one keyed BLAKE2b; nothing of the payload is parsed before it passes.
        """
        if len(data) < 3 or data[:2] != MAGIC:
            raise WireError("auth", "not sealed (no envelope)")
        n = data[2]
        body = 3 + n * _REC.size
        if len(data) < body:
            raise WireError("auth", "truncated envelope")
        k = self._sender_key(key)
        if k is None:
            raise WireError("auth", "no key for the sender this key names")
        me = self.code
        for off in range(3, body, _REC.size):
            code, tag = _REC.unpack_from(data, off)
            if code == me:
                payload = data[body:]
                want = _tag(k, self.nonce + key.encode() + payload)
                if hmac.compare_digest(tag, want):
                    return payload
                raise WireError("auth", "bad tag (forged, altered, or from another run)")
        raise WireError("auth", f"no tag for {self.me}")


class _Insecure(Keyring):
    """``--insecure``: samples go out bare and anything is accepted (the drills' contrast)."""

    def set_recipients(self, key: str, recipients: Iterable[str]) -> None:
        pass

    def declare_puts(self, channels: RunChannels, only: Collection[str] | None = None) -> None:
        pass

    def seal(self, key: str, payload: bytes) -> bytes:
        return payload

    def open(self, key: str, data: bytes) -> bytes:
        return data


INSECURE: Final[Keyring] = _Insecure(run="-", me=SUPERVISOR, nonce=b"", secure=False)


class _Unchecked(_Insecure):
    """Reads sealed samples without checking them: a run's record read after its secret is
    gone (a supervisor that was killed). Nothing it opens is evidence of a sender."""

    def open(self, key: str, data: bytes) -> bytes:
        if len(data) >= 3 and data[:2] == MAGIC:
            body = 3 + data[2] * _REC.size
            if len(data) >= body:
                return data[body:]
        return data


UNCHECKED: Final[Keyring] = _Unchecked(run="-", me=SUPERVISOR, nonce=b"", secure=False)


# ---------------------------------------------------------------------- run keys
@dataclass(frozen=True)
class RunSecrets:
    """The master secret and nonce of one run (held by the supervisor only)."""

    run: str
    master: bytes
    nonce: bytes

    @classmethod
    def new(cls, run: str) -> RunSecrets:
        return cls(run, secrets.token_bytes(32), secrets.token_bytes(16))

    def keyring(self, me: str) -> Keyring:
        return Keyring(self.run, me, self.nonce, master=self.master)


def write_run_keys(creds: Path, run: str, channels: RunChannels) -> RunSecrets:
    """Fresh secrets for run ``run``, written by :func:`write_keys` for its table of channels."""
    sec = RunSecrets.new(run)
    write_keys(creds, sec, channels)
    return sec


def write_keys(creds: Path, sec: RunSecrets, channels: RunChannels) -> dict[str, Path]:
    """Write ``<creds>/<identity>/keys.json`` for every identity of the run that seals or
    opens messages (mode 0600): the pairs of each one's :meth:`RunChannels.wire_peers`, both
    ways. Only the supervisor's file holds the master."""
    paths: dict[str, Path] = {}
    for name in channels.identities():
        if name == ident.ROUTER:
            continue  # the router forwards; it seals and opens nothing
        me = ident.on_wire(name)
        d = creds / name
        d.mkdir(parents=True, exist_ok=True)
        pairs = {}
        for other in sorted(channels.wire_peers(name)):
            pairs[f"{me}>{other}"] = pair_key(sec.master, me, other).hex()
            pairs[f"{other}>{me}"] = pair_key(sec.master, other, me).hex()
        doc: dict[str, object] = {"run": sec.run, "identity": me, "nonce": sec.nonce.hex(),
                                  "pairs": pairs}
        if me == SUPERVISOR:
            doc["master"] = sec.master.hex()
        p = d / KEYS_FILE
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            json.dump(doc, f)
        paths[name] = p
    return paths


def load_keyring(identity_dir: Path, run: str | None = None) -> Keyring:
    """The keyring in ``<identity_dir>/keys.json``; a clear error if it is missing or wrong."""
    p = Path(identity_dir) / KEYS_FILE
    try:
        doc = json.loads(p.read_text())
        pairs = {}
        for name, hx in doc["pairs"].items():
            s, r = name.split(">", 1)
            pairs[(s, r)] = bytes.fromhex(hx)
        kr = Keyring(doc["run"], doc["identity"], bytes.fromhex(doc["nonce"]), pairs,
                     master=bytes.fromhex(doc["master"]) if "master" in doc else None)
    except FileNotFoundError:
        raise DatMeshError(f"{p}: no message keys (make them with `dat-mesh creds`, or run "
                           "with --insecure)") from None
    except (ValueError, KeyError, TypeError) as e:
        raise DatMeshError(f"{p}: not a dat-mesh keys file ({type(e).__name__}: {e})") from e
    if run is not None and kr.run != run:
        raise DatMeshError(f"{p}: keys are for run {kr.run!r}, not {run!r}")
    return kr


def keyring_for(identity: str | Path | None, insecure: bool, run: str) -> Keyring:
    """What a process's ``--identity`` / ``--insecure`` options mean: secure by default."""
    if insecure:
        return INSECURE
    if identity is None:
        raise DatMeshError("secure by default: give --identity DIR (made by `dat-mesh run` or "
                           "`dat-mesh creds`), or --insecure to run without authentication")
    return load_keyring(Path(identity), run)


# ---------------------------------------------------------------------- cost
def auth_microbench(n: int = 20_000, recipients: int = 4) -> dict[str, float]:
    """Microseconds to seal an estimate-sized payload for ``recipients`` and to open it."""
    sec = RunSecrets.new("bench")
    tx = sec.keyring(ident.agent(1))
    rx = sec.keyring(ident.agent(2))
    key = "dat/bench/est/1"
    tx.set_recipients(key, [ident.agent(a) for a in range(2, 2 + recipients)])
    payload = bytes(70)
    sealed = tx.seal(key, payload)

    def per_call(fn: Callable[[], object]) -> float:
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            for _ in range(n):
                fn()
            best = min(best, (time.perf_counter() - t0) / n * 1e6)
        return round(best, 3)

    return {"recipients": float(recipients), "overhead_bytes": float(len(sealed) - len(payload)),
            "seal_us": per_call(lambda: tx.seal(key, payload)),
            "open_us": per_call(lambda: rx.open(key, sealed))}


__all__ = ["INSECURE", "INJECTOR", "SUPERVISOR", "Keyring", "RunSecrets", "auth_microbench",
           "keyring_for", "load_keyring", "pair_key", "sender_of", "write_keys", "write_run_keys"]
