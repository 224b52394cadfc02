"""Authentication and access control on the world's router, with real sessions."""


import pytest
from waiting import wait_for

from comms import zenoh_io as Z
from comms.security import client_auth, make_credentials, secure_router


def test_robot_can_only_use_its_own_keys(tmp_path):
    users, creds = make_credentials(2, tmp_path)
    assert oct(users.stat().st_mode & 0o777) == "0o600"
    ep = f"tcp/127.0.0.1:{Z.free_port()}"
    got: dict[str, list[bytes]] = {}
    with Z.open_session(secure_router(Z.make_config("router", listen=[ep]), 2, users)) as router:
        router.declare_subscriber(f"{Z.PREFIX}/robot/*/outbox",
                                  lambda s: got.setdefault(str(s.key_expr), []).append(s.payload.to_bytes()))

        def client(user, password):
            return Z.open_session(client_auth(Z.make_config("client", connect=[ep]), user, password), retry_s=0)

        with client("robot0", creds["robot0"]) as r0, client("robot1", creds["robot1"]) as r1:
            heard = {"own": 0, "spy": 0}
            r0.declare_subscriber(Z.key_inbox(0), lambda s: heard.__setitem__("own", heard["own"] + 1))
            r1.declare_subscriber(Z.key_inbox(0), lambda s: heard.__setitem__("spy", heard["spy"] + 1))
            r1_inbox: list[bytes] = []
            r1.declare_subscriber(Z.key_inbox(1), lambda s: r1_inbox.append(s.payload.to_bytes()))

            def routed() -> bool:  # both robots' subscriptions reached the router
                router.put(Z.key_inbox(1), b"probe")
                return bool(r1_inbox)
            wait_for(routed, 10, "robot 1's subscription")
            wait_for(lambda: (r0.put(Z.key_outbox(0), b"probe"), Z.key_outbox(0) in got)[1], 10, "robot 0's outbox route")
            got.clear()
            heard.update(own=0, spy=0)
            router.put(Z.key_inbox(0), b"delivery")
            router.put(Z.key_inbox(1), b"after")  # same sender, later: once it arrives, the first would have too
            r0.put(Z.key_outbox(0), b"genuine")
            r1.put(Z.key_outbox(0), b"forged")  # robot 1 tries to speak as robot 0
            r1.put(Z.key_outbox(1), b"own")  # ... after its forgery, from the same session
            wait_for(lambda: heard["own"] == 1 and b"after" in r1_inbox and Z.key_outbox(1) in got
                     and Z.key_outbox(0) in got, 10, "the messages")
        got = {k: [m for m in v if m != b"probe"] for k, v in got.items()}  # late probes from the route check
        assert got[Z.key_outbox(0)] == [b"genuine"]
        assert got[Z.key_outbox(1)] == [b"own"]
        assert heard["own"] == 1 and heard["spy"] == 0  # robot 1 cannot read robot 0's inbox
        for user, password in (("robot0", "wrong"), (None, None), ("intruder", "x")):
            with pytest.raises(Z.ConnectError, match="refused the session"):
                with client(user, password):
                    pass
