"""The VMC output: a python-osc server on loopback receives the performer from a daemon.

Every bundle is rebuilt into world positions with the conversion of docs/outputs.md
(Unity's left-handed frame back to mocapd's: x negated, quaternion (x, -y, -z, w)) and
matched against the joints the daemon publishes; one bundle per posture (a count); a
receiver that goes away costs the loop nothing (UDP: postures go on, errors counted).
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_server import BlockingOSCUDPServer
from support import wait_until
from support.moving_clip import moving_clip_config

from mocapd.daemon.config import parse_config
from mocapd.daemon.service import Service
from mocapd.io.retarget import Retargeter, load_rig_map
from mocapd.protocol import ControlClient, Subscriber
from mocapd.rotations import quat_to_matrix
from mocapd.tomlsource import TomlError

OUTPUT = """
[[outputs]]
kind = "vmc"
agent = "alice"
host = "127.0.0.1"
port = {port}
"""


def _config_text(port: int) -> str:
    """The moving clip with a VMC output of alice to ``port`` (the last table)."""
    return moving_clip_config(after=OUTPUT.format(port=port))


class Receiver:
    """A python-osc UDP server in a thread that keeps every datagram (one bundle each)
    and every message its dispatcher routes."""

    def __init__(self) -> None:
        self.bundles: list[list[tuple[str, list]]] = []
        self.messages = 0
        self.lock = threading.Lock()
        dispatcher = Dispatcher()
        dispatcher.set_default_handler(self._count)
        self.server = BlockingOSCUDPServer(("127.0.0.1", 0), dispatcher)
        original = dispatcher.call_handlers_for_packet

        def keep(data: bytes, client_address):
            bundle = OscBundle(data)  # each datagram is one bundle
            with self.lock:
                self.bundles.append([(m.address, list(m.params)) for m in bundle])
            return original(data, client_address)

        dispatcher.call_handlers_for_packet = keep
        self.port = self.server.server_address[1]
        self.thread = threading.Thread(target=self.server.serve_forever, args=(0.05,),
                                       daemon=True)
        self.thread.start()

    def _count(self, address: str, *args) -> None:
        self.messages += 1

    def count(self) -> int:
        with self.lock:
            return len(self.bundles)

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
        self.thread.join(5)


def rebuild(bundle: list[tuple[str, list]], rig) -> dict[str, np.ndarray]:
    """World positions (mocapd frame) of every bone of one bundle (docs/outputs.md)."""
    bones = {args[0]: args[1:] for address, args in bundle if address == "/VMC/Ext/Bone/Pos"}
    root = next(args for address, args in bundle if address == "/VMC/Ext/Root/Pos")
    assert root[0] == "root"
    mirror = np.array([-1.0, 1.0, 1.0])
    world: dict[str, np.ndarray] = {}
    root_m = np.eye(4)
    root_m[:3, :3] = quat_to_matrix(np.array([root[7], root[4], -root[5], -root[6]]))
    root_m[:3, 3] = np.array(root[1:4]) * mirror
    for bone in rig.bones:
        px, py, pz, qx, qy, qz, qw = bones[bone.name]
        local = np.eye(4)
        local[:3, :3] = quat_to_matrix(np.array([qw, qx, -qy, -qz]))
        local[:3, 3] = np.array([px, py, pz]) * mirror
        parent = root_m if bone.parent is None else world[bone.parent]
        world[bone.name] = parent @ local
    return {name: m[:3, 3] for name, m in world.items()}


@pytest.fixture
def receiver():
    r = Receiver()
    yield r
    r.close()


def test_the_receiver_gets_the_performer_one_bundle_per_posture(receiver):
    rig = load_rig_map("unity")
    config = parse_config(_config_text(receiver.port))
    with Service(config) as svc, Subscriber(svc.endpoints["publish"], agents=["alice"],
                                            keep_all=True) as sub:
        postures = []

        def enough() -> bool:
            msg = sub.recv(timeout=0.2)
            if msg is not None and msg.kind == "posture":
                postures.append(msg.joints.astype(np.float64))
            return len(postures) >= 60 and receiver.count() >= 60
        assert wait_until(enough, timeout=60)
        output = svc.loop.outputs.by_agent["alice"][0]
        svc.stop()
        published = svc.loop.publisher.published["posture"]
        assert wait_until(lambda: receiver.count() >= output.sent, timeout=10)
    # one bundle per posture: as many bundles sent as postures published, all received
    assert output.sent == published and output.errors == 0
    assert receiver.count() == output.sent
    first = receiver.bundles[0]
    assert [a for a, _ in first[:3]] == ["/VMC/Ext/OK", "/VMC/Ext/T", "/VMC/Ext/Root/Pos"]
    assert first[0][1] == [1, 3, 0, 1]
    assert len(first) == 3 + len(rig.bones)
    assert receiver.messages == sum(len(b) for b in receiver.bundles)
    times = [next(args[0] for a, args in b if a == "/VMC/Ext/T") for b in receiver.bundles]
    assert np.all(np.diff(times) > 0)
    # every bundle rebuilds a published posture's joints to 1e-4 m
    skeleton = svc.agent("alice").skeleton
    rt = Retargeter(skeleton, rig)
    nodes = rt.layout.nodes[rt.sources]
    joints = np.array(postures)[:, nodes]  # (P, T, 3)
    moved = np.ptp(joints, axis=0).max()
    assert moved > 0.1
    matched = 0
    for bundle in receiver.bundles:
        world = rebuild(bundle, rig)
        got = np.array([world[b.name] for b in rig.bones])
        error = np.abs(joints - got).max(axis=(1, 2)).min()
        if error < 1e-4:
            matched += 1
    # each posture the subscriber got has its bundle (the first bundles may predate it)
    assert matched >= len(postures)


def test_a_receiver_that_goes_away_costs_nothing(receiver):
    config = parse_config(_config_text(receiver.port))
    with Service(config) as svc, Subscriber(svc.endpoints["publish"], agents=["alice"]) as sub:
        assert wait_until(lambda: receiver.count() >= 10, timeout=60)
        receiver.close()  # the port is closed: the kernel answers "port unreachable"
        output = svc.loop.outputs.by_agent["alice"][0]
        before = svc.loop.publisher.published["posture"]
        assert wait_until(lambda: output.errors >= 5, timeout=60), "failed sends not counted"

        def postures_go_on() -> bool:  # 30 more postures reach the subscriber
            msg = sub.recv(timeout=0.2)
            return msg is not None and msg.kind == "posture" and msg.seq >= before + 30
        assert wait_until(postures_go_on, timeout=60)
        assert svc.loop.stats.agent_errors == 0 and svc.loop.outputs.failures == 0
        # the status tells: failed sends of the vmc output of alice
        with ControlClient(svc.endpoints["control"]) as ctl:
            agents = {a["name"]: a for a in ctl.request("status")["agents"]}
        status = agents["alice"]["outputs"][0]
        assert status["kind"] == "vmc" and status["errors"] >= 5
        assert status["port"] == receiver.port and status["sent"] >= 10
        # every posture was handed to the output: sent or counted as failed
        assert output.sent + output.errors >= svc.loop.publisher.published["posture"] - 1


@pytest.mark.parametrize("extra,message", [
    ('host = "192.0.2.7"', "host.*not a loopback address.*allow_remote = true"),
    ('colour = "red"', "colour.*unknown vmc output key"),
    ('map = "nope"', "map.*no rig map 'nope'"),
    ('port = 70000', "port.*UDP port"),
])
def test_bad_output_settings_are_located_errors(extra, message):
    text = _config_text(39539).replace('host = "127.0.0.1"\nport = 39539\n', "")
    with pytest.raises(TomlError, match=message):
        parse_config(text + extra + "\n")


def test_a_remote_host_named_explicitly_and_unknown_kinds():
    text = _config_text(39539).replace('host = "127.0.0.1"', 'host = "192.0.2.7"')
    config = parse_config(text + "allow_remote = true\n")
    assert config.outputs[0].settings["host"] == "192.0.2.7"
    with pytest.raises(TomlError, match=r"unknown output kind 'osc'.*vmc"):
        parse_config(_config_text(1).replace('kind = "vmc"', 'kind = "osc"'))
    with pytest.raises(TomlError, match=r"agent.*no agent 'bob'"):
        parse_config(_config_text(1).replace('agent = "alice"', 'agent = "bob"'))


def test_the_spliced_bundle_is_the_one_python_osc_builds():
    """The per-posture fast path equals python-osc's builder, message for message."""
    from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
    from pythonosc.osc_message_builder import OscMessageBuilder

    from mocapd.animation.kinematics import forward_kinematics
    from mocapd.models.humanoid import build_humanoid
    from mocapd.outputs.vmc import VmcOutput

    skeleton = build_humanoid()
    output = VmcOutput("alice", VmcOutput.check_settings({}, skeleton), skeleton)
    dof = skeleton.rest_dof + np.linspace(-0.3, 0.3, skeleton.n_dof)
    world = forward_kinematics(skeleton, dof, skeleton.rest_gm)
    positions, quats = output.frame(world)
    builder = OscBundleBuilder(IMMEDIATELY)

    def add(address, *args):
        m = OscMessageBuilder(address=address)
        for a in args:
            m.add_arg(a)
        builder.add_content(m.build())
    add("/VMC/Ext/OK", 1, 3, 0, 1)
    add("/VMC/Ext/T", 2.5)
    add("/VMC/Ext/Root/Pos", "root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    for bone, p, q in zip(output.retargeter.names, positions.tolist(), quats.tolist(),
                          strict=True):
        add("/VMC/Ext/Bone/Pos", bone, *p, *q)
    assert output.bundle(world, 2.5) == builder.build().dgram
