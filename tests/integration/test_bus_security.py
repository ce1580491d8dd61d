"""Transport security of the bus (issue 9, part 1): TLS, user/password and access control, over real
Zenoh on 127.0.0.1 (free ports, scouting off), with certificates and passwords generated at test
time in a tmp folder (the ``openssl`` CLI; the tests skip without it).

Proved here:

1. mutual TLS: a session without a client certificate signed by the CA (none, or a self-signed one
   with an allowed common name) cannot connect to a mutual-TLS router (client mode: ``open``
   fails) nor to a mutual-TLS listening peer (peer mode: it opens, retrying, and no sample
   crosses); one with a CA-signed certificate can;
2. user/password: a wrong password, an unknown user and no credentials cannot connect to the
   router; the right password can;
3. access control (``groundstation router``'s ACL, by certificate common name and by user name):
   an authenticated agent ``a1`` cannot put ``cmd`` for ``a2`` nor declare the service's
   liveliness token (nor a wildcard token), while its own odometry and token cross; the service's
   identity can do both;

and the config side: listening beyond loopback without authentication is refused unless
``zenoh.allow_insecure_network``, the Zenoh config file is applied first with our keys on top
(``ZENOH_CONFIG`` too), password files that others can read are refused, and
``groundstation router`` prints what it listens on and stops cleanly on Ctrl-C.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh

from groundstation.app.router import run_router
from groundstation.bus import Bus, acl_config, free_loopback_port, zenoh_config
from groundstation.config import Config, ConfigError, ZenohSettings, from_dict
from groundstation.wire.protocol import Keys

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI to make certificates")

REPO = Path(__file__).resolve().parents[2]
KEYS = Keys("gs")
CROSS_S = 3.0
"""How long a sample that should cross is given to cross (it takes milliseconds)."""
NOT_CROSS_S = 0.6
"""How long, after the allowed samples crossed, a denied one is given to show up anyway."""


def _odom(t: float) -> dict[str, Any]:
    return {"v": 1, "t": t, "seq": int(t * 10), "x": 0.0, "y": 0.0, "z": 1.0, "yaw": 0.0,
            "vx": 0.0, "vy": 0.0, "vz": 0.0}


def _cmd(t: float) -> dict[str, Any]:
    return {"v": 1, "t": t, "seq": int(t * 10), "mode": "velocity", "vx": 0.0, "vy": 0.0, "vz": 0.0,
            "yaw": None, "ttl_s": 0.25}


def wait_until(pred: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return bool(pred())


# --------------------------------------------------------------------------- credentials


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=30)


@dataclass(frozen=True)
class Pki:
    dir: Path

    def ca(self) -> str:
        return str(self.dir / "ca.pem")

    def tls(self, who: str, ca: str | None = None) -> dict[str, Any]:
        """The ``[zenoh.tls]`` table of ``who`` (a certificate signed by the CA, CN ``who``)."""
        return {"root_ca_certificate": ca or self.ca(), "certificate": str(self.dir / f"{who}.pem"),
                "private_key": str(self.dir / f"{who}.key")}


NAMES = ("router", "service", "a1", "a2", "obs", "mocap")


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    """A test CA, certificates signed by it (CN = the name; SAN 127.0.0.1 and localhost), and a
    rogue: a self-signed certificate whose CN is ``a1``."""
    d = tmp_path_factory.mktemp("pki")
    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes")
    san = "subjectAltName=DNS:localhost,IP:127.0.0.1"
    _openssl("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "1", "-subj", "/CN=gs-test-ca",
             cwd=d)
    (d / "san.ext").write_text(san + "\n", encoding="ascii")
    for n in NAMES:
        _openssl("req", *ec, "-keyout", f"{n}.key", "-out", f"{n}.csr", "-subj", f"/CN={n}", cwd=d)
        _openssl("x509", "-req", "-in", f"{n}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
                 "-out", f"{n}.pem", "-days", "1", "-extfile", "san.ext", cwd=d)
    _openssl("req", "-x509", *ec, "-keyout", "rogue.key", "-out", "rogue.pem", "-days", "1", "-subj", "/CN=a1",
             "-addext", san, cwd=d)
    for f in d.glob("*.key"):
        f.chmod(0o600)
    return Pki(d)


@pytest.fixture(scope="module")
def passwords(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A users dictionary (``user:password``, random passwords) and one password file per user."""
    import secrets

    d = tmp_path_factory.mktemp("pw")
    lines = []
    for n in NAMES[1:]:
        pw = secrets.token_urlsafe(18)
        lines.append(f"{n}:{pw}")
        (d / f"{n}.pw").write_text(pw + "\n", encoding="utf-8")
        (d / f"{n}.pw").chmod(0o600)
    (d / "wrong.pw").write_text(secrets.token_urlsafe(18) + "\n", encoding="utf-8")
    (d / "wrong.pw").chmod(0o600)
    (d / "users.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
    (d / "users.txt").chmod(0o600)
    return d


def settings(**zenoh_table: Any) -> ZenohSettings:
    """``[zenoh]`` as a config file would give it (validated by the loader)."""
    return from_dict({"zenoh": zenoh_table}).zenoh


def client(ep: str, **more: Any) -> ZenohSettings:
    return settings(mode="client", listen=[], connect=[ep], **more)


@pytest.fixture
def router() -> Iterator[Callable[..., str]]:
    """``start(**zenoh_table)``: run ``groundstation router``'s :func:`run_router` in a thread on a free
    port of 127.0.0.1; returns the endpoint once it listens. Stopped at the end of the test."""
    stops: list[tuple[threading.Event, threading.Thread]] = []

    def start(scheme: str = "tcp", **table: Any) -> str:
        ep = f"{scheme}/127.0.0.1:{free_loopback_port()}"
        cfg: Config = from_dict({"zenoh": {"listen": [ep], **table}})
        stop = threading.Event()
        out: list[str] = []

        class Out:
            def write(self, s: str) -> None:
                out.append(s)

            def flush(self) -> None:
                pass

        th = threading.Thread(target=run_router, args=(cfg, Out(), stop), daemon=True)
        th.start()
        stops.append((stop, th))
        assert wait_until(lambda: "router: listening" in "".join(out), 10.0), "the router did not start"
        return ep

    yield start
    for stop, th in stops:
        stop.set()
        th.join(5.0)


class Sessions:
    """Buses opened by a test, all closed at its end."""

    def __init__(self) -> None:
        self.buses: list[Bus] = []

    def open(self, s: ZenohSettings, name: str) -> Bus:
        bus = Bus(s, KEYS, name=name)
        self.buses.append(bus)
        return bus.open()

    def close(self) -> None:
        for b in self.buses:
            b.close()


@pytest.fixture
def sessions() -> Iterator[Sessions]:
    s = Sessions()
    yield s
    s.close()


def crosses(sender: Bus, receiver: Bus, agent: str, timeout_s: float) -> bool:
    """Does odometry ``sender`` puts reach ``receiver``? (puts every 50 ms until it does)."""
    got = threading.Event()
    receiver.subscribe(KEYS.odom(agent), lambda kind, ids, msg: got.set())
    deadline = time.monotonic() + timeout_s
    t = 1.0
    while time.monotonic() < deadline:
        sender.publish("odom", KEYS.odom(agent), _odom(t))
        t += 0.1
        if got.wait(0.05):
            return True
    return False


# --------------------------------------------------------------------------- 1. mutual TLS


def test_mutual_tls_router_admits_only_ca_signed_clients(pki: Pki, router: Callable[..., str],
                                                          sessions: Sessions) -> None:
    ep = router("tls", tls=pki.tls("router"))
    rx = sessions.open(client(ep, tls=pki.tls("service")), "service")
    good = sessions.open(client(ep, tls=pki.tls("a1")), "a1")
    assert crosses(good, rx, "a1", CROSS_S)
    rogue = {"root_ca_certificate": pki.ca(), "certificate": str(pki.dir / "rogue.pem"),
             "private_key": str(pki.dir / "rogue.key")}
    for name, tls in (("self-signed CN=a1", rogue), ("no certificate", {"root_ca_certificate": pki.ca(),
                                                                          "mutual": False})):
        with pytest.raises(zenoh.ZError):
            Bus(client(ep, tls=tls), KEYS, name=name).open()


def test_mutual_tls_peer_lets_no_sample_of_an_uncertified_peer_cross(pki: Pki, sessions: Sessions) -> None:
    ep = f"tls/127.0.0.1:{free_loopback_port()}"
    rx = sessions.open(settings(listen=[ep], tls=pki.tls("service")), "service")  # a listening peer
    rogue = {"root_ca_certificate": pki.ca(), "certificate": str(pki.dir / "rogue.pem"),
             "private_key": str(pki.dir / "rogue.key")}
    bad = sessions.open(settings(listen=[], connect=[ep], tls=rogue), "rogue")  # a peer opens and keeps retrying
    assert not crosses(bad, rx, "a1", 1.0)
    good = sessions.open(settings(listen=[], connect=[ep], tls=pki.tls("a1")), "a1")
    assert crosses(good, rx, "a1", CROSS_S)


# --------------------------------------------------------------------------- 2. user/password


def test_router_admits_only_the_right_password(passwords: Path, router: Callable[..., str],
                                               sessions: Sessions) -> None:
    ep = router(users_file=str(passwords / "users.txt"))
    rx = sessions.open(client(ep, user="service", password_file=str(passwords / "service.pw")), "service")
    for name, creds in (("wrong password", {"user": "a1", "password_file": str(passwords / "wrong.pw")}),
                        ("another user's password", {"user": "a1", "password_file": str(passwords / "a2.pw")}),
                        ("unknown user", {"user": "zz", "password_file": str(passwords / "a1.pw")}),
                        ("no credentials", {})):
        with pytest.raises(zenoh.ZError):
            Bus(client(ep, **creds), KEYS, name=name).open()
    good = sessions.open(client(ep, user="a1", password_file=str(passwords / "a1.pw")), "a1")
    assert crosses(good, rx, "a1", CROSS_S)


# --------------------------------------------------------------------------- 3. access control

ACL = {"enabled": True, "service": ["service"], "agents": {"a1": "a1", "a2": "a2"}, "observers": ["obs"]}


@pytest.mark.parametrize("auth", ["tls", "password"])
def test_acl_an_agent_cannot_command_another_nor_pose_as_the_service(
        auth: str, pki: Pki, passwords: Path, router: Callable[..., str], sessions: Sessions) -> None:
    if auth == "tls":
        ep = router("tls", tls=pki.tls("router"), access_control=ACL)

        def who(name: str) -> dict[str, Any]:
            return {"tls": pki.tls(name)}
    else:
        ep = router(users_file=str(passwords / "users.txt"), access_control=ACL)

        def who(name: str) -> dict[str, Any]:
            return {"user": name, "password_file": str(passwords / f"{name}.pw")}

    a2 = sessions.open(client(ep, **who("a2")), "a2")  # a2's driver host: its commands, and every token
    cmds: list[float] = []
    a2.subscribe(KEYS.cmd("a2"), lambda kind, ids, msg: cmds.append(msg["t"]))
    tokens: list[tuple[str, bool]] = []
    a2.watch_presence(f"{KEYS.prefix}/alive/**", lambda key, alive: tokens.append((key, alive)))
    obs = sessions.open(client(ep, **who("obs")), "obs")
    odoms: list[str] = []
    obs.subscribe(KEYS.all_agents(), lambda kind, ids, msg: odoms.append(ids["agent"]), kinds=frozenset({"odom"}))

    a1 = sessions.open(client(ep, **who("a1")), "a1")
    a1.declare_token(KEYS.alive_service())
    a1.declare_token(f"{KEYS.prefix}/alive/*")
    a1.declare_token(KEYS.alive_agent("a2"))
    a1.declare_token(KEYS.alive_agent("a1"))
    deadline = time.monotonic() + CROSS_S
    t = 1.0
    while time.monotonic() < deadline and not ("a1" in odoms and (KEYS.alive_agent("a1"), True) in tokens):
        a1.publish("cmd", KEYS.cmd("a2"), _cmd(t))
        a1.publish("odom", KEYS.odom("a1"), _odom(t))
        a1.publish("odom", KEYS.odom("a2"), _odom(t))  # another agent's odometry
        t += 0.1
        time.sleep(0.05)
    assert "a1" in odoms, "a1's own odometry should cross (the path works)"
    assert (KEYS.alive_agent("a1"), True) in tokens, "a1's own token should cross"
    time.sleep(NOT_CROSS_S)
    assert cmds == [], "a1 commanded a2"
    assert "a2" not in odoms, "a1 published a2's odometry"
    assert [k for k, _ in tokens] == [KEYS.alive_agent("a1")], f"a1 declared more than its own token: {tokens}"

    svc = sessions.open(client(ep, **who("service")), "service")
    svc.declare_token(KEYS.alive_service())
    assert wait_until(lambda: (KEYS.alive_service(), True) in tokens, CROSS_S), "the service's token should cross"
    t = 100.0
    while not cmds and t < 100.0 + CROSS_S / 0.05:
        svc.publish("cmd", KEYS.cmd("a2"), _cmd(t))
        t += 1.0
        time.sleep(0.05)
    assert cmds and min(cmds) >= 100.0, "the service's command to a2 should cross, and only it"


def test_acl_observers_and_unlisted_identities_publish_nothing(pki: Pki, router: Callable[..., str],
                                                              sessions: Sessions) -> None:
    """An observer (listed, read only) and a CA-signed identity in no role ("router") put nothing that crosses;
    the observer still reads, the unlisted one reads nothing."""
    ep = router("tls", tls=pki.tls("router"), access_control=ACL)
    a2 = sessions.open(client(ep, tls=pki.tls("a2")), "a2")
    got: list[str] = []  # a2 also gets its own odometry (local delivery): only the others' count
    a2.subscribe(f"{KEYS.prefix}/**", lambda kind, ids, msg: got.append(f"{kind} {ids.get('agent')}"))
    obs = sessions.open(client(ep, tls=pki.tls("obs")), "obs")
    unlisted = sessions.open(client(ep, tls=pki.tls("router")), "unlisted")
    unlisted_rx = sessions.open(client(ep, tls=pki.tls("router")), "unlisted-reader")  # (not its own puts)
    unlisted_got: list[str] = []
    unlisted_rx.subscribe(f"{KEYS.prefix}/**", lambda kind, ids, msg: unlisted_got.append(kind))
    assert crosses(a2, obs, "a2", CROSS_S), "the observer reads"
    for bus in (obs, unlisted):
        for i in range(5):
            bus.publish("cmd", KEYS.cmd("a2"), _cmd(1.0 + i))
            bus.publish("odom", KEYS.odom("a1"), _odom(1.0 + i))
    assert crosses(a2, obs, "a2", CROSS_S)  # after the denied puts: the path still works
    time.sleep(NOT_CROSS_S)
    assert [g for g in got if g != "odom a2"] == [], got
    assert unlisted_got == [], "an identity in no role reads nothing"


def test_acl_only_the_mocap_identity_puts_external_poses(pki: Pki, router: Callable[..., str],
                                                        sessions: Sessions) -> None:
    """``<p>/mocap/<agent>/odom`` (a Tello's external pose) crosses from the ``mocap`` identity, not from an
    agent's host nor an observer."""
    ep = router("tls", tls=pki.tls("router"), access_control={**ACL, "mocap": ["mocap"]})
    key = f"{KEYS.prefix}/mocap/a1/odom"
    a1 = sessions.open(client(ep, tls=pki.tls("a1")), "a1")  # the Tello host that flies on the poses
    got: list[float] = []
    a1.session.declare_subscriber(key, lambda sample: got.append(json.loads(sample.payload.to_bytes())["t"]))
    others = [sessions.open(client(ep, tls=pki.tls(n)), n) for n in ("a2", "obs")]
    mocap = sessions.open(client(ep, tls=pki.tls("mocap")), "mocap")
    deadline, t = time.monotonic() + CROSS_S, 100.0
    while time.monotonic() < deadline and not got:
        for i, bus in enumerate(others):
            bus.put_raw(key, json.dumps(_odom(1.0 + i)).encode())
        mocap.put_raw(key, json.dumps(_odom(t)).encode())
        t += 1.0
        time.sleep(0.05)
    assert got, "the mocap bridge's pose should cross"
    time.sleep(NOT_CROSS_S)
    assert min(got) >= 100.0, f"a pose from an agent's host or an observer crossed: {got}"


def test_acl_refuses_batches_at_load_time() -> None:
    with pytest.raises(ConfigError, match=r"zenoh\.batch: .*allow no batches"):
        settings(users_file="/nonexistent/users.txt", access_control=ACL, batch=True)


def test_acl_config_shape() -> None:
    """Default deny; subjects by common name with mutual TLS, by user name with a users file, both with both."""
    z = settings(users_file="/nonexistent/users.txt", access_control=ACL)
    acl = acl_config(z)
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert all(set(s) == {"id", "usernames"} for s in acl["subjects"])
    puts = {r["id"]: r["key_exprs"] for r in acl["rules"] if r["messages"] == ["put"]}
    assert "gs/agent/*/cmd" in puts["service/put"]
    assert not any("cmd" in k for rid, ks in puts.items() if rid != "service/put" for k in ks)
    assert not any("batch" in k for ks in puts.values() for k in ks), "no role may put a batch"
    acl = acl_config(settings(users_file="/nonexistent/users.txt", access_control={**ACL, "mocap": ["mc"]}))
    puts = {r["id"]: r["key_exprs"] for r in acl["rules"] if r["messages"] == ["put"]}
    assert puts["mocap/put"] == ["gs/mocap/*/odom"]
    assert not any("mocap" in k for rid, ks in puts.items() if rid != "mocap/put" for k in ks)


# --------------------------------------------------------------------------- config and CLI


@pytest.mark.parametrize("table, key", [
    ({"listen": ["tcp/0.0.0.0:7447"]}, "zenoh.listen[0]"),
    ({"listen": ["tls/192.168.1.10:7447"], "tls": {"root_ca_certificate": "c", "certificate": "c", "private_key": "k",
                                                    "mutual": False}},
     "zenoh.listen[0]"),  # TLS without client certificates authenticates nobody
    ({"listen": ["tls/127.0.0.1:7447"]}, "zenoh.listen[0]"),
    ({"listen": ["tcp/127.0.0.1:7447"], "tls": {"root_ca_certificate": "c", "certificate": "c", "private_key": "k"}},
     "zenoh.listen[0]"),
    ({"user": "a1"}, "zenoh.password_file"),
    ({"password": "x"}, "zenoh.password"),  # no such key: a password never sits in the TOML
    ({"users_file": "u", "gossip_scouting": True}, "zenoh.gossip_scouting"),
    ({"users_file": "u", "multicast_scouting": True}, "zenoh.multicast_scouting"),
    ({"access_control": {"enabled": True, "service": ["s"]}}, "zenoh.access_control.enabled"),
    ({"users_file": "u", "access_control": {"enabled": True}}, "zenoh.access_control.service"),
    ({"users_file": "u", "access_control": {"enabled": True, "service": ["s"], "agents": {"a b": "x"}}},
     'zenoh.access_control.agents."a b"'),
])
def test_insecure_or_broken_security_configs_are_refused(table: dict[str, Any], key: str) -> None:
    with pytest.raises(ConfigError) as exc:
        from_dict({"zenoh": table})
    assert str(exc.value).startswith(key + ":"), str(exc.value)


def test_beyond_loopback_takes_explicit_config() -> None:
    assert settings(listen=["tcp/0.0.0.0:7447"], allow_insecure_network=True).listen == ("tcp/0.0.0.0:7447",)
    assert settings(listen=["tcp/0.0.0.0:7447"], users_file="u").users_file == "u"
    assert settings(listen=["tls/0.0.0.0:7447"], tls={"root_ca_certificate": "c", "certificate": "c",
                                                     "private_key": "k"}).tls.mutual
    assert ZenohSettings() == settings() and ZenohSettings().listen == ("tcp/127.0.0.1:7447",)
    assert not ZenohSettings().multicast_scouting and not ZenohSettings().gossip_scouting


def test_zenoh_config_file_first_our_keys_on_top(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    f = tmp_path / "zenoh.json5"
    f.write_text('{ mode: "router", scouting: { multicast: { enabled: true } }, '
                 'transport: { unicast: { max_sessions: 7 } } }', encoding="utf-8")
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    cfg = zenoh_config(settings(config_file=str(f)))
    assert cfg.get_json("transport/unicast/max_sessions") == "7"  # the file's
    assert cfg.get_json("mode") == '"peer"' and cfg.get_json("scouting/multicast/enabled") == "false"  # ours
    assert zenoh_config(settings()).get_json("transport/unicast/max_sessions") != "7"
    monkeypatch.setenv("ZENOH_CONFIG", str(f))
    assert zenoh_config(settings()).get_json("transport/unicast/max_sessions") == "7"
    monkeypatch.setenv("ZENOH_CONFIG", str(tmp_path / "missing.json5"))
    with pytest.raises(ConfigError, match=r"^\$ZENOH_CONFIG: no such"):
        zenoh_config(settings())
    f.write_text("{ nonsense", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"^zenoh\.config_file:"):
        zenoh_config(settings(config_file=str(f)))


def test_password_and_users_files_others_can_read_are_refused(passwords: Path, tmp_path: Path) -> None:
    pw = tmp_path / "open.pw"
    pw.write_text("secret\n", encoding="utf-8")
    pw.chmod(0o644)
    with pytest.raises(ConfigError, match=r"^zenoh\.password_file: .*chmod 600"):
        zenoh_config(settings(user="a1", password_file=str(pw)))
    with pytest.raises(ConfigError, match=r"^zenoh\.users_file: .*chmod 600"):
        zenoh_config(settings(users_file=str(pw)))
    with pytest.raises(ConfigError, match=r"^zenoh\.password_file: cannot read"):
        zenoh_config(settings(user="a1", password_file=str(tmp_path / "none.pw")))
    assert zenoh_config(settings(user="a1", password_file=str(passwords / "a1.pw"))).get_json(
        "transport/auth/usrpwd/user") == '"a1"'


def test_groundstation_router_cli_prints_its_endpoints_and_stops_on_ctrl_c(
        passwords: Path, tmp_path: Path, sessions: Sessions) -> None:
    ep = f"tcp/127.0.0.1:{free_loopback_port()}"
    toml = tmp_path / "router.toml"
    toml.write_text(f'[zenoh]\nlisten = ["{ep}"]\nusers_file = "{passwords / "users.txt"}"\n', encoding="utf-8")
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_CONFIG"}
    proc = subprocess.Popen([sys.executable, "-m", "groundstation", "router", "--config", str(toml)], cwd=REPO,
                            stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stderr is not None
        line = proc.stderr.readline()
        assert line.startswith(f"router: listening on {ep}; user/password; scouting off"), line
        a1 = sessions.open(client(ep, user="a1", password_file=str(passwords / "a1.pw")), "a1")
        a2 = sessions.open(client(ep, user="a2", password_file=str(passwords / "a2.pw")), "a2")
        assert crosses(a1, a2, "a1", CROSS_S)
        proc.send_signal(signal.SIGINT)
        rest = proc.communicate(timeout=10)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, rest
    assert "router: stopped" in rest


# --------------------------------------------------------------------------- the documented set-up

SECURITY_MD = REPO / "docs" / "security.md"


def _doc_blocks(lang: str) -> list[str]:
    """The ``lang`` fenced blocks of docs/security.md, dedented (they sit in a numbered list)."""
    import re
    import textwrap

    text = SECURITY_MD.read_text(encoding="utf-8")
    return [textwrap.dedent(m.group(2)) for m in re.finditer(rf"(?m)^( *)```{lang}\n(.*?)^\1```", text, re.S)]


def test_the_lab_set_up_of_docs_security_md_flies(tmp_path: Path) -> None:
    """The certificate script and router/service/drivers TOML of docs/security.md, on 127.0.0.1 and a
    free port instead of 192.168.1.10:7447: the router, the service and the SITL drivers (each its own
    ``groundstation`` process, mutual TLS, the access control, the bus key) fly the default scenario."""
    script = next(b for b in _doc_blocks("console") if b.startswith("#!/bin/sh"))
    tomls = {b.splitlines()[0][2:]: b for b in _doc_blocks("toml") if b.startswith("# ")}
    assert set(tomls) >= {"router.toml", "service.toml", "drivers.toml"}
    ep_doc = "192.168.1.10:7447"
    ep = f"127.0.0.1:{free_loopback_port()}"
    (tmp_path / "mkcerts.sh").write_text(script, encoding="utf-8")
    subprocess.run(["sh", "mkcerts.sh", "127.0.0.1", "router", "service", "drivers"], cwd=tmp_path, check=True,
                   capture_output=True, timeout=30)
    for name in ("router.toml", "service.toml", "drivers.toml"):
        assert ep_doc in tomls[name]
        (tmp_path / name).write_text(tomls[name].replace(ep_doc, ep), encoding="utf-8")
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_CONFIG"}
    gs = [sys.executable, "-m", "groundstation"]
    subprocess.run([*gs, "keygen", "lab.key"], cwd=tmp_path, check=True, capture_output=True, timeout=30, env=env)
    procs: list[subprocess.Popen[str]] = []
    try:
        router_p = subprocess.Popen([*gs, "router", "--config", "router.toml"], cwd=tmp_path, env=env, text=True,
                                    stderr=subprocess.PIPE)
        procs.append(router_p)
        assert router_p.stderr is not None
        line = router_p.stderr.readline()
        assert line.startswith(f"router: listening on tls/{ep}; mutual TLS, access control"), line
        svc = subprocess.Popen([*gs, "service", "--config", "service.toml"], cwd=tmp_path, env=env, text=True,
                               stderr=subprocess.DEVNULL)
        procs.append(svc)
        sim = subprocess.run([*gs, "sim", "--config", "drivers.toml", "--steps", "50", "--speed", "max"],
                             cwd=tmp_path, env=env, text=True, capture_output=True, timeout=60)
        assert sim.returncode == 0, sim.stderr
        assert "sim: done: 50 ticks" in sim.stderr and "a1 landed, a2 landed" in sim.stderr, sim.stderr
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
