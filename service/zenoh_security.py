"""zenoh security as configuration: user/password, TLS, access control, and the start check.

Turns the service's settings into zenoh's own settings (``transport/auth/usrpwd``,
``transport/link/tls``, ``access_control``) and the same for a client's options
(:func:`client_config`, used by the simulator, the benchmarks and the smoke test).
zenoh authenticates and filters; this module only builds its configuration and, at
start, refuses the unsafe combination: an HTTP token set while zenoh takes peers that
nobody authenticated (:func:`check`). Secrets come from files named by the settings,
never from the command line. Imports nothing of the simulator.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import zenoh

ENCRYPTED = ("tls", "quic")  # link protocols whose traffic zenoh encrypts (and can mTLS)


class ZenohSecurityError(ValueError):
    """A zenoh security setting that cannot work or is refused; the message names the fix."""


def _readable(path: Path | str, setting: str) -> str:
    p = Path(path)
    if not p.is_file() or not os.access(p, os.R_OK):
        raise ZenohSecurityError(f"{setting} {p}: no such readable file")
    return str(p)


def read_credentials(path: Path | str, setting: str = "--zenoh-credentials") -> tuple[str, str]:
    """``(user, password)`` from a file holding ``user:password`` on its first line."""
    line = Path(_readable(path, setting)).read_text().splitlines()
    user, sep, password = (line[0].strip() if line else "").partition(":")
    if not sep or not user or not password:
        raise ZenohSecurityError(f"{setting} {path}: the first line must be 'user:password'")
    return user, password


def protocol(endpoint: str) -> str:
    return endpoint.split("/", 1)[0].lower()


def _insert(conf: zenoh.Config, key: str, value, setting: str) -> None:
    try:
        conf.insert_json5(key, json.dumps(value))
    except Exception as e:  # zenoh.ZError: zenoh's own check of the value
        raise ZenohSecurityError(f"{setting}: zenoh refuses it: {e}") from None


def _tls_files(ca, cert, key, names: tuple[str, str, str]) -> dict:
    """The ``transport/link/tls`` fields of a CA and a certificate with its key."""
    if (cert is None) != (key is None):
        raise ZenohSecurityError(f"{names[1]} and {names[2]} go together: set both or neither")
    out = {}
    if ca is not None:
        out["root_ca_certificate"] = _readable(ca, names[0])
    if cert is not None:
        out["cert"] = _readable(cert, names[1])
        out["key"] = _readable(key, names[2])
    return out


def client_config(connect: list[str], mode: str = "client", *, credentials=None, ca=None,
                  cert=None, key=None, config=None) -> zenoh.Config:
    """A zenoh config that reaches ``connect`` only (multicast scouting off), presenting
    ``credentials`` (a ``user:password`` file), checking the service's certificate
    against ``ca`` and presenting ``cert``/``key`` for mutual TLS. ``config``: a zenoh
    JSON5 file applied first. With no ``connect`` the session is a peer of its own."""
    conf = zenoh.Config.from_file(_readable(config, "--zenoh-config")) if config \
        else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode if connect else "peer"))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    tls = _tls_files(ca, cert, key, ("--zenoh-ca", "--zenoh-cert", "--zenoh-key"))
    if tls:
        plain = [e for e in connect or () if protocol(e) not in ENCRYPTED]
        if plain:
            raise ZenohSecurityError(f"--zenoh-ca/--zenoh-cert are for tls/ endpoints, not "
                                     f"{plain[0]}: connect to tls/HOST:PORT")
        fields = {"root_ca_certificate": tls.get("root_ca_certificate")}
        if "cert" in tls:
            fields.update(connect_certificate=tls["cert"], connect_private_key=tls["key"],
                          enable_mtls=True)
        for k, v in fields.items():
            if v is not None:
                conf.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
    if credentials is not None:
        user, password = read_credentials(credentials)
        _insert(conf, "transport/auth/usrpwd", {"user": user, "password": password},
                "--zenoh-credentials")
    return conf


def service_config(settings) -> tuple[zenoh.Config, list[str]]:
    """The zenoh config of the service's front and the warnings of :func:`check`
    (``settings``: :class:`service.config.Settings`). Raises :class:`ZenohSecurityError`
    for a setting that cannot work and for the refused combination."""
    s = settings.zenoh
    conf = zenoh.Config.from_file(_readable(s.config, "WNCS_ZENOH__CONFIG")) \
        if s.config is not None else zenoh.Config()
    conf.insert_json5("mode", json.dumps(s.mode))
    if s.listen:
        conf.insert_json5("listen/endpoints", json.dumps(s.listen))
    if s.connect:
        conf.insert_json5("connect/endpoints", json.dumps(s.connect))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(s.multicast_scouting))
    if s.users is not None:
        _insert(conf, "transport/auth/usrpwd/dictionary_file",
                _readable(s.users, "WNCS_ZENOH__USERS"), "WNCS_ZENOH__USERS")
    if s.credentials is not None:
        user, password = read_credentials(s.credentials, "WNCS_ZENOH__CREDENTIALS")
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    tls = _tls_files(s.tls_ca, s.tls_cert, s.tls_key,
                     ("WNCS_ZENOH__TLS_CA", "WNCS_ZENOH__TLS_CERT", "WNCS_ZENOH__TLS_KEY"))
    if "root_ca_certificate" in tls:
        conf.insert_json5("transport/link/tls/root_ca_certificate",
                          json.dumps(tls["root_ca_certificate"]))
    if "cert" in tls:  # one certificate for both sides of this service's links
        for k, v in (("listen_certificate", tls["cert"]), ("listen_private_key", tls["key"]),
                     ("connect_certificate", tls["cert"]), ("connect_private_key", tls["key"])):
            conf.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
    if s.mtls:
        if _get(conf, "transport/link/tls/root_ca_certificate") is None:
            raise ZenohSecurityError("WNCS_ZENOH__MTLS needs WNCS_ZENOH__TLS_CA (--zenoh-ca): "
                                     "the CA that signed the peers' certificates")
        conf.insert_json5("transport/link/tls/enable_mtls", "true")
    if s.acl is not None:
        path = _readable(s.acl, "WNCS_ZENOH__ACL")
        try:
            block = zenoh.Config.from_file(path).get_json("access_control")
        except Exception as e:  # zenoh's parse of the file
            raise ZenohSecurityError(f"WNCS_ZENOH__ACL {path}: {e}") from None
        _insert(conf, "access_control", json.loads(block), f"WNCS_ZENOH__ACL {path}")
    for ep in _endpoints(conf, "listen"):
        if protocol(ep) in ENCRYPTED and _get(conf, "transport/link/tls/listen_certificate") \
                is None:
            raise ZenohSecurityError(f"zenoh listens on {ep} without a certificate: set "
                                     "WNCS_ZENOH__TLS_CERT and WNCS_ZENOH__TLS_KEY "
                                     "(--zenoh-cert, --zenoh-key)")
    return conf, check(conf, settings)


def _get(conf: zenoh.Config, key: str):
    return json.loads(conf.get_json(key))


def _mode(conf: zenoh.Config) -> str:
    return _get(conf, "mode") or "peer"


def _endpoints(conf: zenoh.Config, which: str) -> list[str]:
    """The endpoints zenoh will use, its mode's defaults included (a peer with no listen
    endpoint still listens, on tcp/[::]:0)."""
    eps = _get(conf, f"{which}/endpoints")
    if isinstance(eps, dict):
        eps = eps.get(_mode(conf)) or []
    return list(eps or [])


def posture(conf: zenoh.Config) -> dict:
    """What a zenoh config lets in: the endpoints that take peers nobody authenticated,
    whether peers authenticate, whether their traffic is encrypted, whether an ACL filters."""
    usrpwd = _get(conf, "transport/auth/usrpwd") or {}
    tls = _get(conf, "transport/link/tls") or {}
    acl = _get(conf, "access_control") or {}
    users = usrpwd.get("dictionary_file") is not None
    mtls = bool(tls.get("enable_mtls"))
    listen, connect = _endpoints(conf, "listen"), _endpoints(conf, "connect")
    open_listen = [] if users else [e for e in listen
                                    if not (mtls and protocol(e) in ENCRYPTED)]
    # going out, what proves the far side authenticates: this node's user/password (zenoh
    # refuses them to a node without authentication) or its certificate on a TLS link
    own = usrpwd.get("user") is not None and usrpwd.get("password") is not None
    open_connect = [] if own else [e for e in connect
                                   if not (tls.get("connect_certificate")
                                           and protocol(e) in ENCRYPTED)]
    return {"listen": listen, "connect": connect, "open": open_listen + open_connect,
            "open_listen": open_listen, "open_connect": open_connect,
            "authenticated": bool(listen or connect) and not (open_listen or open_connect),
            "clear": [e for e in listen + connect if protocol(e) not in ENCRYPTED],
            "acl": bool(acl.get("enabled"))}


def check(conf: zenoh.Config, settings) -> list[str]:
    """The start check (SPEC §5 Security). Refuses, with one line naming the fix, an HTTP
    token beside a zenoh that takes peers nobody authenticated, unless ``insecure`` asks
    for it; returns the warnings to log."""
    p = posture(conf)
    token = settings.security.token is not None
    warn = []
    if p["open"]:
        ep = p["open"][0]
        what = (f"zenoh accepts peers without authentication on {ep}"
                if ep in p["open_listen"] else
                f"zenoh connects to {ep} without credentials of its own")
        if token and not settings.zenoh.insecure:
            fix = ("set WNCS_ZENOH__USERS (a file of user:password lines, --zenoh-users) or "
                   "mutual TLS on tls/ endpoints (WNCS_ZENOH__MTLS, --zenoh-mtls)"
                   if ep in p["open_listen"] else
                   "set WNCS_ZENOH__CREDENTIALS (--zenoh-credentials) or a certificate "
                   "on a tls/ endpoint (WNCS_ZENOH__TLS_CERT, WNCS_ZENOH__TLS_KEY)")
            raise ZenohSecurityError(f"{what} while the HTTP token is set: {fix}, or allow it "
                                     "with --zenoh-insecure (WNCS_ZENOH__INSECURE=true)")
        if token:
            warn.append(f"{what} (WNCS_ZENOH__INSECURE): whoever reaches it can step the "
                        "plants, inject packets and read the actuator commands")
        return warn
    if p["authenticated"]:
        if not p["acl"]:
            warn.append("zenoh peers authenticate but no access control is set "
                        "(WNCS_ZENOH__ACL): each of them may step any plant, inject packets "
                        "and read every command")
        if p["clear"]:
            warn.append(f"zenoh on {p['clear'][0]} is not encrypted: the commands can be read "
                        "on the wire; use tls/ endpoints (WNCS_ZENOH__TLS_CERT, "
                        "WNCS_ZENOH__TLS_KEY)")
        if not token:
            warn.append("zenoh is authenticated but HTTP has no token "
                        "(WNCS_SECURITY__TOKEN): whoever reaches the HTTP port can step "
                        "the plants")
        elif settings.security.read_token is None:
            warn.append("GET /v1/plants/{id}/state answers the last reply, commands "
                        "included, to anyone who reaches the HTTP port: set "
                        "WNCS_SECURITY__READ_TOKEN")
    return warn
