"""Zenoh authentication and access control for a run.

Each process gets its own user and a random password (handed to children through the
environment, never the command line, which `ps` shows). The world's router authenticates every
session against a dictionary file and enforces, with default deny:
  robot i   may put only on its own outbox and action keys, declare its own liveliness token,
            and subscribe only to its own scan and inbox keys and the control key;
  operator  (the launcher's fault injector) may only subscribe to the control key.
A session without valid credentials is refused at connect; robot i holding its own credentials
can neither publish as robot j nor read robot j's traffic.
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
