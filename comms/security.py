"""Zenoh authentication and access control for a run.

Each process gets its own user and a random password (handed to children through the
environment, never the command line, which `ps` shows). The world's router authenticates every
session against a dictionary file and enforces, with default deny:
  robot i   may put only on its own outbox and action keys, declare its own liveliness token,
            and subscribe only to its own scan and inbox keys and the control key;
  operator  (the launcher's fault injector) may only subscribe to the control key.
A session without valid credentials is refused at connect; robot i holding its own credentials
can neither publish as robot j nor read robot j's traffic.

Across hosts (`bwexplore world --users FILE`, `bwexplore robot --connect ...`), a robot process
reads its credentials from the environment variables ENV_USER / ENV_PASSWORD below.
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path

import zenoh

from comms import zenoh_io as Z

ENV_USER = "BWEXPLORE_ZENOH_USER"
ENV_PASSWORD = "BWEXPLORE_ZENOH_PASSWORD"


def robot_user(i: int) -> str:
    return f"robot{i}"


OPERATOR = "operator"


def make_credentials(n: int, folder: Path) -> tuple[Path, dict[str, str]]:
    """A fresh user:password dictionary for n robots and the operator; the file is mode 0600."""
    creds = {robot_user(i): secrets.token_hex(16) for i in range(n)} | {OPERATOR: secrets.token_hex(16)}
    path = Path(folder) / "zenoh-users.txt"
    path.write_text("".join(f"{u}:{p}\n" for u, p in creds.items()))
    os.chmod(path, 0o600)
    return path, creds


USERS_FORMAT = "one line per user, robotI:PASSWORD for each robot I and operator:PASSWORD"


def check_users_file(path: Path, n: int) -> dict[str, str]:
    """The users of a world's ``--users`` dictionary for n robots, checked before the router reads
    it (the router's own error names no line): one ``USER:PASSWORD`` a line (blank lines allowed,
    no comments), users robot0..robot{n-1}, each once, and optionally operator. ValueError (one
    line, naming the bad line, never echoing a password) otherwise."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ValueError(f"{path}: users file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read the users file: {exc}") from None
    robots = {robot_user(i) for i in range(n)}
    users: dict[str, str] = {}
    for k, line in enumerate(text.splitlines(), 1):
        if not line:
            continue
        user, sep, password = line.partition(":")
        where = f"{path} line {k}"
        if not sep:
            raise ValueError(f"{where}: expected USER:PASSWORD, found no ':' ({USERS_FORMAT})")
        if user not in robots | {OPERATOR}:
            hint = (f"but --robots is {n}, so robots are robot0..robot{n - 1}" if user.startswith("robot")
                    else f"users are robot0..robot{n - 1} and {OPERATOR}")
            raise ValueError(f"{where}: unknown user {user!r} ({hint})")
        if not password:
            raise ValueError(f"{where}: empty password for {user}")
        if user in users:
            raise ValueError(f"{where}: {user} is listed twice")
        users[user] = password
    missing = sorted(robots - users.keys(), key=lambda u: int(u[len("robot"):]))
    if missing:
        raise ValueError(f"{path}: no line for {', '.join(missing)} (such a robot could never connect; "
                         f"{USERS_FORMAT})")
    return users


def _acl(n: int) -> dict:
    rules, subjects, policies = [], [], []
    for i in range(n):
        rid = f"r{i}"
        rules += [
            {"id": f"{rid}-pub", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
             "key_exprs": [Z.key_outbox(i), Z.key_action(i)]},
            {"id": f"{rid}-live", "permission": "allow", "flows": ["ingress"], "messages": ["liveliness_token"],
             "key_exprs": [Z.key_alive(i)]},
            {"id": f"{rid}-sub", "permission": "allow", "flows": ["ingress"], "messages": ["declare_subscriber"],
             "key_exprs": [Z.key_scan(i), Z.key_inbox(i), Z.KEY_CONTROL]},
            {"id": f"{rid}-recv", "permission": "allow", "flows": ["egress"], "messages": ["put"],
             "key_exprs": [Z.key_scan(i), Z.key_inbox(i), Z.KEY_CONTROL]},
        ]
        subjects.append({"id": f"s-{rid}", "usernames": [robot_user(i)]})
        policies.append({"id": f"p-{rid}", "rules": [f"{rid}-pub", f"{rid}-live", f"{rid}-sub", f"{rid}-recv"],
                         "subjects": [f"s-{rid}"]})
    rules += [
        {"id": "op-sub", "permission": "allow", "flows": ["ingress"], "messages": ["declare_subscriber"],
         "key_exprs": [Z.KEY_CONTROL]},
        {"id": "op-recv", "permission": "allow", "flows": ["egress"], "messages": ["put"], "key_exprs": [Z.KEY_CONTROL]},
    ]
    subjects.append({"id": "s-op", "usernames": [OPERATOR]})
    policies.append({"id": "p-op", "rules": ["op-sub", "op-recv"], "subjects": ["s-op"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def secure_router(conf: zenoh.Config, n: int, dictionary_file: Path) -> zenoh.Config:
    conf.insert_json5("transport/auth/usrpwd", json.dumps(
        {"user": "world", "password": secrets.token_hex(16), "dictionary_file": str(dictionary_file)}))
    conf.insert_json5("access_control", json.dumps(_acl(n)))
    return conf


def client_auth(conf: zenoh.Config, user: str | None = None, password: str | None = None) -> zenoh.Config:
    """Add credentials (explicit, or from the environment when set) to a client config."""
    user = user or os.environ.get(ENV_USER)
    password = password or os.environ.get(ENV_PASSWORD)
    if user and password:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return conf
