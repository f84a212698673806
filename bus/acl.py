"""Who may join the car's Zenoh network and what each may publish: authentication (Zenoh's
user/password) and access control (Zenoh's ACL), both derived from the key table (bus/keys.py).

Two trust zones, each with its own credential dictionary:

- **the mesh** (the services' low-latency peers and the router's relay, bus/router.py): only the
  mesh identities (`MESH`) have an entry in `mesh.users`, so nobody else can open a link to a
  service at all. On every link each member accepts, from each other member, `put`s only of the
  keys the key table gives that member (`keys.published_by`): the controller's `control/command`
  reaches the gateway from the controller and from nobody else; the operator's keys enter from
  the relay (the operator tool on the car) or from `up --sim`'s supervisor (identity "operator").
- **the router** (bus/router.py's router session: the monitor, the operator tool, a trackside
  laptop, python-can tools): the identities of `ROUTER` in `router.users`. Every one of them may
  subscribe; only "operator" may publish, and only `operator/arm` and its own heartbeat; the
  monitor only its own heartbeat; "trackside" and "recorder" nothing. A refused put stops at the router, and the
  relay lets only the operator's keys into the mesh anyway (keys.INBOUND_PUBLISHERS).

Identity on a link. Zenoh's user/password authentication is one-way: the side that accepts the
link checks the opener's credentials and knows its user name, the opener does not learn the
acceptor's (measured with zenoh 1.10: an ACL subject by user name matches on the accepting side
only). The mesh is a full mesh (each member opens links to the members started before it), so
each member must recognise a peer on links it opened as well as on links it accepted: the mesh's
ACL subjects are therefore Zenoh ids (`zid`), which every member has fixed and which both sides
of a link learn. On links a member opened, the peer is whoever listens on the endpoint its config
names; on links it accepted, the peer proved a mesh password. What this does not stop is one
mesh member, with its own valid password, claiming another member's zid: the mesh's credentials
are one trust domain (one machine, one service user); the boundary against the outside is the
password check and the router. The router's subjects are user names (it accepts every client
link, so it authenticates every client).

`Secrets` writes and reads the credentials: one password file per identity (`<identity>.key`,
mode 0600) and the two dictionaries (`mesh.users`, `router.users`, Zenoh's `user:password` lines).
`driftgate secrets DIR` creates them for the car; `up --sim --secure` creates a fresh set per run.
"""

from __future__ import annotations

import hashlib
import os
import secrets as _secrets
from pathlib import Path
from typing import Any

from driftgate.bus import keys

# the mesh: services (and the `up --sim` supervisor as the operator) and the router's relay
RELAY = "relay"
MESH: tuple[str, ...] = ("gateway", "estimator", "controller", "simulator", "operator", RELAY)
# clients of the router
ROUTER: tuple[str, ...] = ("operator", "monitor", "trackside", "recorder")
IDENTITIES: tuple[str, ...] = tuple(dict.fromkeys(MESH + ROUTER))

MESH_USERS = "mesh.users"
ROUTER_USERS = "router.users"

# what a subscriber, a liveliness watcher or a queryable's peer declares (the data flows from
# the declaring side's peer): allowed to every admitted identity
_OBSERVE = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
# everything a member may send on its links (the receivers apply their own ingress rules)
_EGRESS = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
           "declare_liveliness_subscriber", "liveliness_query"]


class SecretsError(ValueError):
    """Missing, unreadable or unsafe credentials (one line: the file and what is wrong)."""


def zid(identity: str) -> str:
    """The fixed Zenoh id of a mesh identity (128 bits of hex, derived from the name): both ends
    of a mesh link recognise each other by it (the module docstring says why)."""
    if identity not in IDENTITIES:
        raise ValueError(f"identity {identity!r}: expected one of {IDENTITIES}")
    h = hashlib.sha256(f"driftgate/{identity}".encode()).hexdigest()[:32]
    return ("1" + h[1:]) if h[0] == "0" else h  # a zid's leading hex digit must not be 0


def published_keys(identity: str, vehicle: str) -> list[str]:
    """The key expressions `identity` may put, from the key table: its keys, its own instance of
    the families every service has (`health/<it>`, `sim/ack/<it>`), every bus of `can/*` for the
    CAN nodes; for the relay, the keys of the publishers off the mesh that it carries in."""
    out: list[str] = []
    for owner in _owners(identity):
        for s in keys.published_by(owner):
            name = s.name
            if s.is_family and name != "can/*":
                name = s.name.replace("/*", f"/{owner}")
            out.append(f"{keys.PREFIX}/{vehicle}/{name}")
    return list(dict.fromkeys(out))


def _owners(identity: str) -> list[str]:
    """Whose keys `identity` puts: its own; the relay carries in the off-mesh publishers'."""
    return list(keys.INBOUND_PUBLISHERS) if identity == RELAY else [identity]


def _token_keys(identity: str, vehicle: str) -> list[str]:
    # a service's liveliness token sits on its heartbeat key (bus/health.py)
    return [keys.health_key(vehicle, o) for o in _owners(identity)]


def mesh_access_control(identity: str, vehicle: str) -> dict[str, Any]:
    """Zenoh `access_control` of the mesh member `identity`: deny by default; send anything;
    accept declarations from every mesh member; accept from each member only the puts (and the
    liveliness token) of its own keys. Subjects are zids (see the module docstring)."""
    if identity not in MESH:
        raise ValueError(f"{identity!r} is not a mesh identity {MESH}")
    others = [o for o in MESH if o != identity]
    rules: list[dict[str, Any]] = [
        {"id": "send", "permission": "allow", "flows": ["egress"], "messages": _EGRESS, "key_exprs": ["**"]},
        {"id": "observe", "permission": "allow", "flows": ["ingress"], "messages": _OBSERVE,
         "key_exprs": [f"{keys.PREFIX}/**"]},
    ]
    subjects = [{"id": "mesh", "zids": [zid(o) for o in others]}]
    policies = [{"id": "mesh", "rules": ["send", "observe"], "subjects": ["mesh"]}]
    for o in others:
        rules.append({"id": f"own-{o}", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
                      "key_exprs": published_keys(o, vehicle)})
        rules.append({"id": f"token-{o}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["liveliness_token"], "key_exprs": _token_keys(o, vehicle)})
        subjects.append({"id": o, "zids": [zid(o)]})
        policies.append({"id": o, "rules": [f"own-{o}", f"token-{o}"], "subjects": [o]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def router_access_control(vehicle: str) -> dict[str, Any]:
    """Zenoh `access_control` of the router session: deny by default; every router identity may
    subscribe and receives everything; "operator" may put `operator/arm` and its heartbeat, the
    monitor its heartbeat, "trackside" nothing. Subjects are user names (the router accepts every
    client link, so it authenticated each)."""
    rules: list[dict[str, Any]] = [
        {"id": "send", "permission": "allow", "flows": ["egress"], "messages": _EGRESS, "key_exprs": ["**"]},
        {"id": "observe", "permission": "allow", "flows": ["ingress"], "messages": _OBSERVE,
         "key_exprs": [f"{keys.PREFIX}/**"]},
    ]
    subjects = [{"id": "clients", "usernames": list(ROUTER)}]
    policies = [{"id": "clients", "rules": ["send", "observe"], "subjects": ["clients"]}]
    for who, names in (("operator", ["operator/arm", "health/operator"]), ("monitor", ["health/monitor"])):
        ks = [keys.key(vehicle, n) for n in names]
        rules.append({"id": f"own-{who}", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
                      "key_exprs": ks})
        rules.append({"id": f"token-{who}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["liveliness_token"], "key_exprs": [keys.health_key(vehicle, who)]})
        subjects.append({"id": who, "usernames": [who]})
        policies.append({"id": who, "rules": [f"own-{who}", f"token-{who}"], "subjects": [who]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


class Secrets:
    """The credentials directory: `<identity>.key` (the password, one line) per identity,
    `mesh.users` and `router.users` (Zenoh's dictionaries). Files are written 0600 in a 0700
    directory; reading refuses files others can read (a password anyone can read is none)."""

    def __init__(self, directory: str | Path):
        self.dir = Path(directory)

    @classmethod
    def create(cls, directory: str | Path, *, overwrite: bool = False) -> Secrets:
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        os.chmod(d, 0o700)
        s = cls(d)
        if not overwrite and any((d / f"{i}.key").exists() for i in IDENTITIES):
            raise SecretsError(f"secrets {d}: credentials exist already (`driftgate secrets --force` replaces them)")
        pw = {i: _secrets.token_urlsafe(24) for i in IDENTITIES}
        for i, p in pw.items():
            s._write(d / f"{i}.key", p + "\n")
        s._write(d / MESH_USERS, "".join(f"{i}:{pw[i]}\n" for i in MESH))
        s._write(d / ROUTER_USERS, "".join(f"{i}:{pw[i]}\n" for i in ROUTER))
        return s

    @staticmethod
    def _write(path: Path, text: str) -> None:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.chmod(path, 0o600)

    def _checked(self, name: str) -> Path:
        p = self.dir / name
        try:
            st = p.stat()
        except OSError as exc:
            raise SecretsError(f"secrets {p}: {exc.strerror or exc}") from None
        if st.st_mode & 0o077:
            raise SecretsError(f"secrets {p}: readable by others (mode {st.st_mode & 0o777:o}); chmod 600 it")
        return p

    def password(self, identity: str) -> str:
        if identity not in IDENTITIES:
            raise SecretsError(f"identity {identity!r}: expected one of {IDENTITIES}")
        p = self._checked(f"{identity}.key")
        pw = p.read_text().strip()
        if not pw or ":" in pw or any(c.isspace() for c in pw):
            raise SecretsError(f"secrets {p}: expected one password on one line (no ':' or spaces)")
        return pw

    def dictionary(self, zone: str) -> str:
        """Path of the dictionary of `zone` ("mesh" or "router"), checked."""
        name = {"mesh": MESH_USERS, "router": ROUTER_USERS}.get(zone)
        if name is None:
            raise ValueError(f"zone {zone!r}: expected mesh or router")
        return str(self._checked(name))


def auth_section(secrets: Secrets, identity: str, zone: str | None) -> dict[str, Any]:
    """Zenoh `transport/auth/usrpwd` for `identity`: its user and password, and the dictionary of
    `zone` when the session accepts links (None: a client, which only opens links)."""
    u: dict[str, Any] = {"user": identity, "password": secrets.password(identity)}
    if zone is not None:
        u["dictionary_file"] = secrets.dictionary(zone)
    return {"usrpwd": u}


def client_security(secrets: str, identity: str) -> dict[str, Any]:
    """`session.open_session` keywords for a client of the router proving `identity` with
    `secrets/<identity>.key` ({} without a credentials directory); SecretsError if unusable."""
    if not secrets:
        return {}
    return {"auth": auth_section(Secrets(secrets), identity, None)}
