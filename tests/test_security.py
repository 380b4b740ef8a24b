"""Zenoh security from the topology: TLS, mutual TLS and the router's access control, over real
sessions (and a real stage process) on loopback, with certificates the tests make themselves with
the script the docs give (docs/examples/make-certs.sh, openssl)."""

import json
import re
import shutil
import signal
import subprocess
import time

import numpy as np
import pytest
import zenoh
from conftest import ROOT, client_config, free_port, launch, start_stage, wait_for

from harvestnet import topology
from harvestnet.bus import schemas
from harvestnet.bus.codec import decode_all, encode
from harvestnet.bus.session import (
    BusMisconfigured,
    BusUnreachable,
    Publisher,
    open_router,
    open_session,
    subscribe,
)

SECURE = ROOT / "docs" / "examples" / "secure.yaml"
MAKE_CERTS = ROOT / "docs" / "examples" / "make-certs.sh"
TLS = "transport/link/tls"

pytestmark = pytest.mark.skipif(
    shutil.which("openssl") is None, reason="needs openssl to make certificates"
)


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """A folder holding secure.yaml and certs/ (CA, router, robot-1, cloud, and an intruder whose
    certificate says CN=cloud but is self-signed): relative paths in the copy resolve against it."""
    root = tmp_path_factory.mktemp("pki")
    made = subprocess.run(
        ["bash", str(MAKE_CERTS), str(root / "certs"), "localhost", "robot-1", "cloud"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert made.returncode == 0, made.stderr
    subprocess.run(
        [
            "openssl",
            "req",
            "-x509",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:prime256v1",
            "-nodes",
            "-days",
            "2",
            "-keyout",
            "certs/intruder.key",
            "-out",
            "certs/intruder.pem",
            "-subj",
            "/CN=cloud",
            "-addext",
            "subjectAltName=DNS:cloud",
        ],
        cwd=root,
        check=True,
        capture_output=True,
        timeout=60,
    )
    shutil.copy(SECURE, root / "secure.yaml")
    return root


def secure_topology(pki, tmp_path, *overrides, port=None):
    """The example, on a free port, storing under tmp_path."""
    port = port or free_port()
    return topology.load(
        pki / "secure.yaml",
        [f"zenoh.router.listen=[tls/localhost:{port}]", f"storage.root={tmp_path}", *overrides],
    )


# TLS without client certificates or access control: the router proves who it is, links are encrypted.
TLS_ONLY = (
    f"zenoh.config={{{TLS}/root_ca_certificate: certs/ca.pem}}",
    f"zenoh.router.config={{{TLS}/listen_certificate: certs/router.pem, "
    f"{TLS}/listen_private_key: certs/router.key}}",
    "hosts.robot-1.config={}",
    "hosts.cloud.config={}",
)


def prediction(seq: int) -> bytes:
    conf = np.array([0.05, 0.05, 0.1, 0.8], dtype=np.float32).tobytes()
    return encode(
        schemas.PREDICTION,
        robot="robot-1",
        round=0,
        seq=seq,
        frame_id=f"f{seq}",
        label=3,
        conf=conf,
        embedding=b"",
        model_version=0,
        truth=None,
    )


def test_a_stage_talks_over_tls_and_plain_tcp_gets_nothing(pki, tmp_path):
    port = free_port()
    topo = secure_topology(pki, tmp_path, *TLS_ONLY, port=port)
    router = open_router(topo)
    cloud = open_session(topo, "cloud")
    proc = None
    try:
        sampler = topo.stages[
            "sampler"
        ]  # on robot-1: a real stage process, its session from the topology
        decisions = []
        sub = subscribe(
            cloud,
            sampler.outputs["decisions"],
            "stream",
            lambda k, p: decisions.extend(decode_all(p, schemas.DECISION)[0]),
        )
        proc = start_stage(
            "sampler",
            [f"zenoh.router.listen=[tls/localhost:{port}]", f"storage.root={tmp_path}", *TLS_ONLY],
            topology_file=pki / "secure.yaml",
        )
        robot = open_session(topo, "robot-1")
        pub = Publisher(robot, sampler.inputs["predictions"][0], "stream")
        # the sampler subscribes once it is up: offer predictions until one comes back decided
        assert wait_for(lambda: pub.put(prediction(len(decisions))) or decisions, timeout=60), (
            proc.out
        )
        assert decisions[0]["cached"] and decisions[0]["frame_id"].startswith("f")
        links = [str(link) for link in router.info.links()]
        assert len(links) >= 3 and all(
            "src: tls/" in link and "dst: tls/" in link for link in links
        ), links
        pub.undeclare()
        robot.close()

        # plain TCP to the TLS port: no session at all; nor TLS to a router we do not trust
        with pytest.raises(zenoh.ZError):
            zenoh.open(client_config(f"tcp/127.0.0.1:{port}"))
        with pytest.raises(zenoh.ZError):
            zenoh.open(
                client_config(
                    f"tls/localhost:{port}",
                    {f"{TLS}/root_ca_certificate": str(pki / "certs" / "intruder.pem")},
                )
            )
        sub.undeclare()
    finally:
        if proc is not None:
            assert proc.stop(timeout=30, sig=signal.SIGTERM) == 0, proc.out[-3000:]
        cloud.close()
        router.close()


def test_mutual_tls_refuses_a_client_without_a_certificate_of_our_ca(pki, tmp_path):
    intruder = (
        f"hosts.intruder={{config: {{{TLS}/connect_certificate: certs/intruder.pem, "
        f"{TLS}/connect_private_key: certs/intruder.key}}}}"
    )
    topo = secure_topology(pki, tmp_path, intruder, "hosts.anonymous={}")
    router = open_router(topo)
    try:
        with pytest.raises(BusUnreachable, match="refused handshake"):
            open_session(topo, "intruder", wait_s=2)  # self-signed, though its CN is "cloud"
        with pytest.raises(BusUnreachable):
            open_session(topo, "anonymous", wait_s=2)  # no certificate at all
        robot = open_session(topo, "robot-1")
        # the router knows the client by its certificate's common name: what access control keys on
        assert [link.auth_identifier for link in router.info.links()] == ["robot-1"]
        robot.close()
    finally:
        router.close()


def test_only_the_cloud_may_publish_models_and_parameters(pki, tmp_path):
    topo = secure_topology(pki, tmp_path)
    model_key = topo.stages["trainer"].outputs["model"]
    params_key = topo.stages["tuner"].outputs["params"]
    frames_key = topo.stages["source"].outputs["frames"]
    router = open_router(topo)
    cloud, robot = open_session(topo, "cloud"), open_session(topo, "robot-1")
    # another stage of the robot: within one session nothing passes the router (a session hears its own puts)
    inference = open_session(topo, "robot-1")
    got: dict[str, list[bytes]] = {model_key: [], params_key: [], frames_key: []}
    subs = [
        subscribe(
            cloud,
            key,
            "frames" if key == frames_key else "state",
            lambda k, p: got[k].append(p.payload),
        )
        for key in got
    ]
    robot_models: list[bytes] = []
    subs.append(
        subscribe(inference, model_key, "state", lambda k, p: robot_models.append(p.payload))
    )
    pubs = []
    try:
        forged_model, forged_params = (
            Publisher(robot, model_key, "state"),
            Publisher(robot, params_key, "state"),
        )
        frames = Publisher(robot, frames_key, "frames")
        pubs += [forged_model, forged_params, frames]
        time.sleep(0.5)  # let the declarations reach the router
        forged_model.put(b"forged model")
        forged_params.put(b"forged params")
        frames.put(
            b"a frame"
        )  # after the forgeries, on the same link: once it is in, they would be too
        assert wait_for(lambda: got[frames_key], timeout=10), (
            "the robot's own frames did not arrive"
        )
        time.sleep(0.5)
        assert got[model_key] == [] and got[params_key] == [] and robot_models == [], (
            "a robot published feedback"
        )

        real = Publisher(cloud, model_key, "state")
        pubs.append(real)
        real.put(b"real model")
        assert wait_for(lambda: robot_models == [b"real model"], timeout=10), robot_models
        assert got[model_key] == [b"real model"]

        # a late joiner asks every publisher's cache: the robot's answer with its forgery is refused too
        late: list[bytes] = []
        subs.append(subscribe(cloud, model_key, "state", lambda k, p: late.append(p.payload)))
        assert wait_for(lambda: late, timeout=10)
        time.sleep(0.5)
        assert late == [b"real model"]
    finally:
        for p in pubs:
            p.undeclare()
        for s in subs:
            s.undeclare()
        inference.close()
        robot.close()
        cloud.close()
        router.close()


def test_the_secure_example_validates_and_says_what_is_wrong(pki, tmp_path):
    check = launch(str(SECURE), "--check", timeout=60)
    assert check.returncode == 0, check.stderr
    assert (
        "embedded router on tls/localhost:7447" in check.stdout
        and "- trainer (trainer) on cloud" in check.stdout
    )

    text = (pki / "secure.yaml").read_text()
    cases = [  # (what to change in the file, into what, the line the error names, the error)
        (
            "      transport/link/tls/connect_certificate: certs/robot-1.pem",
            "      transport/link/tls/connect_certificat: certs/robot-1.pem",
            "connect_certificat:",
            "hosts.robot-1.config.transport/link/tls/connect_certificat: Zenoh refuses it: unknown key",
        ),
        (
            "messages: [put, delete, declare_subscriber, query, declare_queryable, reply,",
            "messages: [publish, delete, declare_subscriber, query, declare_queryable, reply,",
            "access_control:",
            "zenoh.router.config.access_control: Zenoh refuses it: unknown variant `publish`",
        ),
        (
            "  mode: client ",
            "  mode: peer ",
            "  mode: peer ",
            "zenoh.mode: the router's access_control only sees links through the router",
        ),
        (
            "    transport/link/tls/enable_mtls: true",
            "    mode: client",
            "    mode: client",
            "zenoh.config.mode: set by the topology's own fields",
        ),
    ]
    for old, new, locate, message in cases:
        assert old in text
        bad = pki / "bad.yaml"
        bad.write_text(text.replace(old, new, 1))
        line = next(i for i, row in enumerate(bad.read_text().splitlines(), 1) if locate in row)
        with pytest.raises(topology.TopologyError) as err:
            topology.load(bad)
        assert str(err.value).startswith(f"{bad}:{line}: {message}"), str(err.value)

    # TLS in peer mode: the peers' default listener is plain TCP, so say so rather than run unencrypted
    with pytest.raises(
        topology.TopologyError, match=r"hosts.robot-1: with tls/ endpoints, peers would still link"
    ):
        topology.load(SECURE, ["zenoh.mode=peer", "zenoh.router.config={}"])
    assert topology.load(
        SECURE,
        [
            "zenoh.mode=peer",
            "zenoh.router.config={}",
            "hosts.robot-1.listen=[tls/localhost:0]",
            "hosts.cloud.listen=[tls/localhost:0]",
        ],
    )

    # a missing certificate is named with its field and where it was looked for
    topo = secure_topology(
        pki, tmp_path, f"hosts.robot-1.config.{TLS}/connect_certificate=certs/robot-9.pem"
    )
    missing = re.escape(
        f"hosts.robot-1.config: {TLS}/connect_certificate: "
        f"no such file {pki / 'certs' / 'robot-9.pem'}"
    )
    with pytest.raises(BusMisconfigured, match=missing):
        open_session(topo, "robot-1")

    # a file that is there but is not what the key needs is named too: Zenoh itself would only
    # refuse the handshake, which reads like a router that is down
    (pki / "certs" / "garbage.pem").write_text("not a certificate\n")
    (pki / "certs" / "der.crt").write_bytes(
        bytes([0x30, 0x82, 0xFF, 0xFE, 0x80])
    )  # binary, as DER is
    (pki / "certs" / "torn.pem").write_text(
        "-----BEGIN CERTIFICATE-----\nMII*not base64*\n-----END CERTIFICATE-----\n"
    )
    for key, file, problem in [
        (
            "connect_certificate",
            "garbage.pem",
            "holds no PEM certificate (found nothing in PEM form)",
        ),
        ("connect_certificate", "der.crt", "holds no PEM certificate (found nothing in PEM form)"),
        ("connect_certificate", "robot-1.key", "holds no PEM certificate (found PRIVATE KEY)"),
        ("connect_private_key", "robot-1.pem", "holds no PEM private key (found CERTIFICATE)"),
        ("connect_certificate", "torn.pem", "has a damaged CERTIFICATE block (not base64)"),
    ]:
        topo = secure_topology(pki, tmp_path, f"hosts.robot-1.config.{TLS}/{key}=certs/{file}")
        with pytest.raises(
            BusMisconfigured, match=re.escape(f"{TLS}/{key}: {pki / 'certs' / file} {problem}")
        ):
            open_session(topo, "robot-1")


def test_a_stage_whose_certificate_is_missing_says_why_once_and_is_not_restarted(pki, tmp_path):
    """The stage's own session configuration is wrong (bus/session.py's BusMisconfigured): a restart
    would fail the same way, so the stage exits with the cannot-start code and the launcher stops."""
    run = launch(
        str(pki / "secure.yaml"),
        "--set",
        f"zenoh.router.listen=[tls/localhost:{free_port()}]",
        "--set",
        f"storage.root={tmp_path}",
        "--set",
        f"hosts.robot-1.config.{TLS}/connect_certificate=certs/robot-9.pem",
        timeout=180,
    )
    out = run.stdout + run.stderr
    assert run.returncode == 1, out[-3000:]
    # the five on robot-1: any may be the first
    robot_stage = "(source|inference|sampler|cache|uploader)"
    missing = re.escape(
        f"hosts.robot-1.config: {TLS}/connect_certificate: no such file {pki / 'certs' / 'robot-9.pem'}"
    )
    assert re.search(rf"{robot_stage} +ERROR cannot start: {missing}", out), out[-3000:]
    assert re.search(rf"stage {robot_stage} failed for good \(exit 2, 0 restarts\)", out), out[
        -3000:
    ]
    assert "restart 1/" not in out and "Traceback" not in out, out[-3000:]


@pytest.mark.integration
def test_the_secure_example_closes_the_loop(pki, tmp_path):
    """All eight stages, on two hosts, over mTLS with the example's access control: one round."""
    run = launch(
        str(pki / "secure.yaml"),
        "--set",
        f"zenoh.router.listen=[tls/localhost:{free_port()}]",
        "--set",
        f"storage.root={tmp_path}",
        "--set",
        "rounds.count=1",
        "--set",
        "rounds.frames_per_round=300",
        "--set",
        "stages.trainer.params.epochs_bootstrap=2",
        "--set",
        "stages.trainer.params.epochs=1",
        timeout=300,
    )
    out = run.stdout + run.stderr
    assert run.returncode == 0, out[-4000:]
    assert "[launch] all 8 stages up" in out and "[launch] all rounds complete" in out
    assert (
        tmp_path / "robots" / "robot-1" / "caches" / "sampler" / "round-00000.mcap.uploaded"
    ).exists()
    report = json.loads((tmp_path / "report.json").read_text())
    assert sorted(report["rows"]) == ["-1", "0"]
