"""CURVE encryption and authentication for the cluster's ZeroMQ sockets.

CURVE (CurveZMQ, RFC 26) encrypts every frame and authenticates both ends with long-term Curve25519
key pairs. The replay and the learner *bind* (they are CURVE servers and share one server pair); the
actors and the learner-as-client-of-the-replay *connect* (each role has its own client pair). A
server accepts only the client public keys found in ``authorized_clients/``: without a ZAP handler
libzmq would let any client key in, so every server process runs a :class:`ThreadAuthenticator`.

Layout of a keys directory made by ``dvc-cluster keys DIR`` (:func:`generate_keys`)::

    DIR/server.key, DIR/server.key_secret          replay and learner hosts
    DIR/actor.key,  DIR/actor.key_secret           actor hosts (with server.key)
    DIR/learner.key, DIR/learner.key_secret        the learner host
    DIR/authorized_clients/actor.key, learner.key  the allow-list the servers read

Secret files are mode 0600 and refused when group- or world-accessible; public files are 0644; an
allow-list folder writable by group or others is refused. An actor host needs only ``server.key`` and
the actor pair, never the server's secret.

Roles: each server socket names its ZAP domain, and a client key is let in only where its role may
talk (:data:`SOCKET_ROLES`): an actor's key reaches the trajectories and the weights, never the
batches (the learner's). A key's role is its allow-list file name up to the first ``-`` (``actor.key``
and ``actor-east.key`` are actors). The allow-list is read again whenever the folder changes, so
deleting a key refuses its next connection (connections already made stay until they drop).

Weights are signed (HMAC-SHA256, :class:`~disastervc.common.wire.protocol.Signer`) when
``[cluster] weights_key_file`` names a key file (mode 0600): the learner signs every weights message and
an actor loads only those that verify, so a process that cannot read the file (another user's, on a
shared host) cannot have its weights loaded, even on loopback without CURVE. ``dvc-cluster up`` makes
one per run (``RUN_DIR/weights.key``) unless the config names one.

When CURVE is used (``[cluster] curve``): "on" always; "auto" (the default) whenever any of the
three endpoints is not loopback (127.0.0.0/8, ::1, localhost, ipc://, inproc://); "off" never, which
with a non-loopback endpoint is a config error unless ``insecure_allow_plaintext = true``.
"""

from __future__ import annotations

import ipaddress
import logging
import os
import re
import secrets
import shutil
import stat
import tempfile
import threading
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator

from disastervc.common.wire.protocol import Signer

log = logging.getLogger(__name__)

CURVE_MODES = ("auto", "on", "off")
SERVER_KEY_NAME = "server"
CLIENT_KEY_NAMES = ("actor", "learner")
"""Client roles: ``actor`` (PUSH to the replay, SUB to the learner), ``learner`` (DEALER to the replay)."""
AUTHORIZED_DIR_NAME = "authorized_clients"
SOCKET_ROLES: dict[str, frozenset[str]] = {
    "trajectories": frozenset({"actor"}),  # the replay's PULL
    "batches": frozenset({"learner"}),  # the replay's ROUTER
    "weights": frozenset({"actor"}),  # the learner's PUB
}
"""ZAP domain of a server socket -> the client roles it admits. A socket without a domain (a test's
own) admits every allow-listed key."""
ENDPOINT_FIELDS = ("trajectories", "batches", "weights")
_KEY_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_Z85_KEY_LENGTH = 40
KEYS_HINT = "run `dvc-cluster keys DIR` and set [cluster] keys_dir = \"DIR\""


class CurveKeysError(ValueError):
    """A key file is missing, unreadable, malformed or insecure; the message names the file."""


class _CurveSettings(Protocol):
    """The [cluster] fields this module reads (ClusterConfig has them), read-only as in the frozen
    ClusterConfig."""

    @property
    def curve(self) -> str: ...
    @property
    def keys_dir(self) -> str | None: ...
    @property
    def insecure_allow_plaintext(self) -> bool: ...
    @property
    def trajectories(self) -> str: ...
    @property
    def batches(self) -> str: ...
    @property
    def weights(self) -> str: ...


@dataclass(frozen=True)
class CurveKeys:
    """The keys one process needs: the server's public key always, its secret on servers, and the
    client pair of its role on clients (Z85-encoded, 40 bytes each). Secrets never appear in repr."""

    keys_dir: Path
    server_public: bytes
    server_secret: bytes | None = field(default=None, repr=False)
    client_public: bytes | None = None
    client_secret: bytes | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        for name in ("server_public", "server_secret", "client_public", "client_secret"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, bytes) or len(value) != _Z85_KEY_LENGTH):
                raise CurveKeysError(f"CurveKeys.{name} must be a 40-byte Z85 key")
        if (self.client_public is None) != (self.client_secret is None):
            raise CurveKeysError("CurveKeys needs both halves of the client pair, or neither")

    @property
    def authorized_dir(self) -> Path:
        """The allow-list of client public keys (``*.key``) a server accepts."""
        return self.keys_dir / AUTHORIZED_DIR_NAME

    @classmethod
    def load(cls, keys_dir: str | Path, *, server: bool = False, client: str | None = None) -> CurveKeys:
        """Read what a process needs: ``server=True`` for a binding process (server secret and the
        allow-list), ``client=ROLE`` for a connecting one (that role's pair)."""
        directory = Path(keys_dir)
        if not directory.is_dir():
            raise CurveKeysError(f"CURVE keys directory {directory} does not exist: {KEYS_HINT}")
        server_public = _read_public(directory / f"{SERVER_KEY_NAME}.key")
        server_secret = None
        if server:
            server_secret = _read_secret(directory / f"{SERVER_KEY_NAME}.key_secret")
            _check_allow_list(directory / AUTHORIZED_DIR_NAME)
        client_public = client_secret = None
        if client is not None:
            _check_key_name(client)
            client_public = _read_public(directory / f"{client}.key")
            client_secret = _read_secret(directory / f"{client}.key_secret")
        return cls(directory, server_public, server_secret, client_public, client_secret)


def _read_public(path: Path) -> bytes:
    if not path.is_file():
        raise CurveKeysError(f"missing CURVE key file {path}: {KEYS_HINT}")
    return _load_certificate(path)[0]


def _check_private_file(path: Path, what: str, missing: str) -> None:
    """CurveKeysError unless ``path`` (a ``what``) exists and only its owner may read it (0600)."""
    if not path.is_file():
        raise CurveKeysError(f"missing {what} {path}{missing}")
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise CurveKeysError(f"{what} {path} is accessible by group or others (mode {mode:04o}); "
                             f"it must be 0600: chmod 600 {path}")


def _read_secret(path: Path) -> bytes:
    _check_private_file(path, "CURVE secret key file", f": {KEYS_HINT}")
    secret = _load_certificate(path)[1]
    if secret is None:
        raise CurveKeysError(f"CURVE secret key file {path} holds no secret-key line")
    return secret


def _load_certificate(path: Path) -> tuple[bytes, bytes | None]:
    try:
        public, secret = zmq.auth.load_certificate(path)
    except PermissionError as exc:
        raise CurveKeysError(f"cannot read CURVE key file {path}: {exc.strerror}") from None
    except (OSError, ValueError) as exc:
        raise CurveKeysError(f"bad CURVE key file {path}: {exc}") from None
    for key in (public, secret):
        if key is not None and len(key) != _Z85_KEY_LENGTH:
            raise CurveKeysError(f"bad CURVE key file {path}: a key is not 40 Z85 characters")
    return public, secret


def _check_allow_list(directory: Path) -> None:
    if not directory.is_dir():
        raise CurveKeysError(f"missing allow-list folder {directory} (client public keys): {KEYS_HINT}")
    mode = stat.S_IMODE(directory.stat().st_mode)
    if mode & 0o022:
        raise CurveKeysError(f"the allow-list folder {directory} is writable by group or others (mode {mode:04o}): "
                             f"anyone could add a key; chmod go-w {directory}")
    keys = sorted(directory.glob("*.key"))
    if not keys:
        raise CurveKeysError(f"the allow-list folder {directory} holds no client *.key file: no client "
                             "could connect")
    for path in keys:
        _load_certificate(path)  # a malformed entry would otherwise be skipped silently by pyzmq


def _check_key_name(name: str) -> None:
    if not isinstance(name, str) or not _KEY_NAME.match(name) or name == SERVER_KEY_NAME:
        raise CurveKeysError(f"client key name {name!r} must be letters, digits, '-' or '_' and not "
                             f"{SERVER_KEY_NAME!r}")


# -- making keys ----------------------------------------------------------------------------------------
def generate_keys(keys_dir: str | Path, clients: Iterable[str] = CLIENT_KEY_NAMES, *,
                  force: bool = False) -> list[Path]:
    """Make the server pair, one pair per client role and the allow-list; returns the files written.

    Refuses (CurveKeysError naming them) to overwrite existing key files unless ``force``. Keys are
    made in a private (0700) temporary folder and moved into place, so a secret is never readable
    by others, not even for an instant.
    """
    directory = Path(keys_dir)
    names = list(dict.fromkeys(clients))
    if not names:
        raise CurveKeysError("need at least one client key name")
    for name in names:
        _check_key_name(name)
    targets = _key_targets(directory, names)
    existing = [str(path) for path in targets if path.exists()]
    if existing and not force:
        raise CurveKeysError(f"refusing to overwrite existing CURVE keys ({', '.join(existing)}); "
                             "use --force to replace them (every host then needs the new files)")
    (directory / AUTHORIZED_DIR_NAME).mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".keys-", dir=directory))
    try:
        for name in (SERVER_KEY_NAME, *names):
            public, secret = zmq.auth.create_certificates(staging, name)
            os.chmod(secret, 0o600)
            os.chmod(public, 0o644)
            if name != SERVER_KEY_NAME:
                allowed = staging / f"{name}.allowed"
                shutil.copyfile(public, allowed)
                os.chmod(allowed, 0o644)
                os.replace(allowed, directory / AUTHORIZED_DIR_NAME / f"{name}.key")
            os.replace(secret, directory / f"{name}.key_secret")
            os.replace(public, directory / f"{name}.key")
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return targets


def _key_targets(directory: Path, clients: list[str]) -> list[Path]:
    targets = [directory / f"{SERVER_KEY_NAME}.key", directory / f"{SERVER_KEY_NAME}.key_secret"]
    for name in clients:
        targets += [directory / f"{name}.key", directory / f"{name}.key_secret",
                    directory / AUTHORIZED_DIR_NAME / f"{name}.key"]
    return targets


# -- sockets --------------------------------------------------------------------------------------------
def apply_server(sock: zmq.Socket, keys: CurveKeys, role: str | None = None) -> None:
    """Make ``sock`` a CURVE server (before bind): it encrypts, and ZAP checks every client's key, against
    the roles :data:`SOCKET_ROLES` gives ``role`` (the socket's ZAP domain)."""
    if keys.server_secret is None:
        raise CurveKeysError(f"keys from {keys.keys_dir} were loaded without the server secret "
                             "(CurveKeys.load(..., server=True))")
    if role is not None:
        if role not in SOCKET_ROLES:
            raise ValueError(f"unknown server socket role {role!r}; known: {sorted(SOCKET_ROLES)}")
        sock.setsockopt(zmq.ZAP_DOMAIN, role.encode())
    sock.setsockopt(zmq.CURVE_SECRETKEY, keys.server_secret)
    sock.setsockopt(zmq.CURVE_PUBLICKEY, keys.server_public)
    sock.setsockopt(zmq.CURVE_SERVER, 1)


def apply_client(sock: zmq.Socket, keys: CurveKeys) -> None:
    """Make ``sock`` a CURVE client (before connect) that trusts only the server's public key."""
    if keys.client_public is None or keys.client_secret is None:
        raise CurveKeysError(f"keys from {keys.keys_dir} were loaded without a client pair "
                             "(CurveKeys.load(..., client=ROLE))")
    sock.setsockopt(zmq.CURVE_SERVERKEY, keys.server_public)
    sock.setsockopt(zmq.CURVE_PUBLICKEY, keys.client_public)
    sock.setsockopt(zmq.CURVE_SECRETKEY, keys.client_secret)


@dataclass
class _Shared:
    authenticator: ThreadAuthenticator
    authorized_dir: Path
    users: int


_authenticators: dict[int, _Shared] = {}
_authenticators_lock = threading.Lock()


def key_role(path: Path) -> str:
    """The role of an allow-list file: its name up to the first ``-`` (``actor-east.key`` -> ``actor``)."""
    return path.stem.split("-", 1)[0]


class AllowList:
    """The ZAP handler's CURVE check: a client may connect when its public key is one of the ``*.key``
    files of ``directory`` and its role may talk to the socket's domain (:data:`SOCKET_ROLES`). The
    folder is read again when its modification time changes (a key deleted or added). A refused key is
    logged as a warning naming the key, the socket and the folder, once per key and socket: libzmq
    retries a refused client at every reconnect interval."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self.roles: dict[bytes, str] = {}
        self._read_at: float | None = None
        self.refused: set[tuple[str, bytes]] = set()
        self._reload()

    def _reload(self) -> None:
        try:
            changed = self.directory.stat().st_mtime_ns
        except OSError:
            changed = None
        if changed is not None and changed == self._read_at:
            return
        roles = {}
        for path in sorted(self.directory.glob("*.key")) if changed is not None else ():
            try:
                roles[zmq.auth.load_certificate(path)[0]] = key_role(path)
            except (OSError, ValueError) as exc:  # a half-written file: skipped until it is whole
                log.warning("skipped allow-list file %s: %s", path, exc)
        self.roles, self._read_at = roles, changed

    def callback(self, domain: str, client_key: bytes) -> bool:
        """pyzmq's credentials-provider hook: ``domain`` the socket's ZAP domain ("*" if it set none),
        ``client_key`` the client's public key in Z85."""
        self._reload()
        role = self.roles.get(client_key)
        admitted = SOCKET_ROLES.get(domain)
        if role is not None and (admitted is None or role in admitted):
            return True
        if (domain, client_key) not in self.refused:
            self.refused.add((domain, client_key))
            why = "is not in the allow-list" if role is None else f"is a {role}'s, which may not reach {domain}"
            log.warning("refused a CURVE client on %s: its public key %s %s %s", domain,
                        client_key.decode("ascii", "replace"), why, self.directory)
        return False


def start_authenticator(ctx: zmq.Context, keys: CurveKeys) -> ThreadAuthenticator:
    """The ZAP handler of ``ctx`` allowing only the keys in ``keys.authorized_dir``; start it before
    binding. One per context (ZAP has one inproc endpoint per context), shared and reference-counted
    when several services of one process use the same context: pair each call with
    :func:`stop_authenticator`."""
    _check_allow_list(keys.authorized_dir)
    with _authenticators_lock:
        shared = _authenticators.get(id(ctx))
        if shared is not None:
            if shared.authorized_dir.resolve() != keys.authorized_dir.resolve():
                raise CurveKeysError(f"this process already authenticates against {shared.authorized_dir}, "
                                     f"not {keys.authorized_dir}")
            shared.users += 1
            return shared.authenticator
        authenticator = ThreadAuthenticator(ctx, log=logging.getLogger(f"{__name__}.zap"))
        authenticator.start()
        allow_list = AllowList(keys.authorized_dir)
        for domain in ("*", *SOCKET_ROLES):
            authenticator.configure_curve_callback(domain=domain, credentials_provider=allow_list)
        _authenticators[id(ctx)] = _Shared(authenticator, keys.authorized_dir, 1)
        return authenticator


def stop_authenticator(authenticator: ThreadAuthenticator | None) -> None:
    """Release one :func:`start_authenticator`; the last release stops the ZAP thread. Close the
    server sockets first: without a ZAP handler libzmq would admit any client key."""
    if authenticator is None:
        return
    with _authenticators_lock:
        for key, shared in list(_authenticators.items()):
            if shared.authenticator is authenticator:
                shared.users -= 1
                if shared.users > 0:
                    return
                del _authenticators[key]
                break
    authenticator.stop()


# -- when CURVE is on -----------------------------------------------------------------------------------
def endpoint_is_loopback(address: str) -> bool:
    """Whether traffic to ``address`` stays on this host: ipc://, inproc://, or tcp:// to 127.0.0.0/8,
    ::1 or localhost (every part of a ``source;destination`` address). Anything else, including
    ``tcp://*:PORT``, an interface name or another transport, counts as exposed."""
    transport, separator, rest = address.partition("://")
    if not separator:
        return False
    transport = transport.lower()
    if transport in ("ipc", "inproc"):
        return True
    return transport == "tcp" and all(_host_is_loopback(part) for part in rest.split(";"))


def _host_is_loopback(host_port: str) -> bool:
    host_port = host_port.strip()
    if host_port.startswith("["):
        host = host_port[1:].partition("]")[0]
    else:
        host = host_port.rpartition(":")[0] if ":" in host_port else host_port
    return host_is_loopback(host)


def host_is_loopback(host: str) -> bool:
    """``localhost`` or an address in 127.0.0.0/8 or ::1 (a name other than localhost is not)."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def exposed_endpoints(cluster: _CurveSettings) -> list[str]:
    """``name = address`` of each endpoint that is not loopback."""
    return [f"cluster.{name} = {getattr(cluster, name)}" for name in ENDPOINT_FIELDS
            if not endpoint_is_loopback(getattr(cluster, name))]


def needs_curve(cluster: _CurveSettings) -> bool:
    """CURVE on every socket: curve "on", or "auto" with any endpoint off loopback."""
    return cluster.curve == "on" or (cluster.curve == "auto" and bool(exposed_endpoints(cluster)))


def check_curve_settings(cluster: _CurveSettings) -> None:
    """ValueError naming the field when the curve settings cannot work or would send plaintext
    across the network without the explicit ``insecure_allow_plaintext``."""
    if cluster.curve not in CURVE_MODES:
        raise ValueError(f"cluster.curve must be one of {', '.join(map(repr, CURVE_MODES))}, got {cluster.curve!r}")
    if not isinstance(cluster.insecure_allow_plaintext, bool):
        raise ValueError(f"cluster.insecure_allow_plaintext must be true or false, "
                         f"got {cluster.insecure_allow_plaintext!r}")
    if cluster.keys_dir is not None and (not isinstance(cluster.keys_dir, str) or not cluster.keys_dir):
        raise ValueError(f"cluster.keys_dir must be a folder path, got {cluster.keys_dir!r}")
    exposed = exposed_endpoints(cluster)
    if cluster.curve == "off" and exposed and not cluster.insecure_allow_plaintext:
        raise ValueError(f"cluster.curve = \"off\" but {', '.join(exposed)} is not loopback: the run's data "
                         "would cross the network unencrypted and unauthenticated. Use curve = \"auto\" with "
                         "keys_dir, or set cluster.insecure_allow_plaintext = true to accept that")
    if not needs_curve(cluster):
        return
    why = "cluster.curve = \"on\"" if cluster.curve == "on" else f"{', '.join(exposed)} is not loopback"
    if cluster.keys_dir is None:
        raise ValueError(f"CURVE encryption is required ({why}) but cluster.keys_dir is not set: {KEYS_HINT}")
    if not Path(cluster.keys_dir).is_dir():
        raise ValueError(f"CURVE encryption is required ({why}) but cluster.keys_dir = {cluster.keys_dir} "
                         f"is not a folder: run `dvc-cluster keys {cluster.keys_dir}`")
    server_public = Path(cluster.keys_dir) / f"{SERVER_KEY_NAME}.key"
    if not server_public.is_file():  # every role needs it; the rest is checked by the role that reads it
        raise ValueError(f"CURVE encryption is required ({why}) but {server_public} is missing: "
                         f"run `dvc-cluster keys {cluster.keys_dir}`")


def load_service_keys(cluster: _CurveSettings, *, server: bool = False, client: str | None = None
                      ) -> CurveKeys | None:
    """The keys a service process needs, or None when the cluster runs without CURVE."""
    if not needs_curve(cluster):
        return None
    if cluster.keys_dir is None:
        raise CurveKeysError(f"CURVE encryption is required but cluster.keys_dir is not set: {KEYS_HINT}")
    return CurveKeys.load(cluster.keys_dir, server=server, client=client)


SIGNING_KEY_BYTES = 32


def write_signing_key(path: str | Path) -> Path:
    """A new random weights-signing key at ``path``, created with mode 0600 (never readable by others, not
    even for an instant); an existing file is kept (a resumed run signs with the same key)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        return path
    with os.fdopen(descriptor, "wb") as out:
        out.write(secrets.token_bytes(SIGNING_KEY_BYTES))
    return path


def read_signing_key(path: str | Path) -> Signer:
    """The Signer of the key file ``path``; CurveKeysError naming the file if it is missing, readable by
    group or others, or shorter than 16 bytes."""
    path = Path(path)
    _check_private_file(path, "weights signing key file", " (cluster.weights_key_file)")
    try:
        return Signer(path.read_bytes())
    except ValueError as exc:
        raise CurveKeysError(f"weights signing key file {path}: {exc}") from None


def load_weights_signer(cluster: object) -> Signer | None:
    """The Signer of ``cluster.weights_key_file``, or None where weights go unsigned."""
    path = getattr(cluster, "weights_key_file", None)
    return None if path is None else read_signing_key(path)


__all__ = [
    "AUTHORIZED_DIR_NAME", "CLIENT_KEY_NAMES", "CURVE_MODES", "SERVER_KEY_NAME", "CurveKeys", "CurveKeysError",
    "apply_client", "apply_server", "check_curve_settings", "endpoint_is_loopback", "exposed_endpoints",
    "generate_keys", "load_service_keys", "load_weights_signer", "needs_curve", "read_signing_key",
    "start_authenticator", "stop_authenticator", "write_signing_key",
]
