"""UDP and serial (pty) transports: URL parsing, and 1 kHz HIGHRES_IMU streams without loss.

Known answers: 1000 frames sent at 1 kHz for 1 s over UDP loopback and over a pseudo-terminal
pair (pyserial on the slave end) arrive complete and in order (stamps 0..999 ms, no sequence
gap, no bad byte); a UDP server drops what it would send before it has heard a peer, and
answers the latest sender.
"""

import select
import time

from flapping_flight.config import load_params
import numpy as np
import pytest
from sim_node.link import protocol as p
from sim_node.link.params import load_emulator_params
from sim_node.link.transport import (LinkUrl, LinkUrlError, open_transport, parse_url,
                                     PtyTransport, SerialTransport, Transport, UdpTransport)

SIM = load_params('sim')['sim']['command']
SCALE = p.CommandScale.from_bounds(SIM['lower'], SIM['upper'])
LINK = load_emulator_params().link
RATE = 1000.0
N = 1000


@pytest.mark.parametrize('url, want', [
    ('udp://127.0.0.1:14560', LinkUrl('udp', host='127.0.0.1', port=14560)),
    ('udp://localhost:14560?local=14561', LinkUrl('udp', 'localhost', 14560, local_port=14561)),
    ('udpin://0.0.0.0:14560', LinkUrl('udpin', host='0.0.0.0', port=14560)),
    ('udpin://127.0.0.1:0', LinkUrl('udpin', host='127.0.0.1', port=0)),
    ('serial:///dev/ttyUSB0?baud=921600', LinkUrl('serial', path='/dev/ttyUSB0', baud=921600)),
    ('serial:///dev/ttyACM1?baud=2000000', LinkUrl('serial', path='/dev/ttyACM1', baud=2000000)),
    ('serial:///dev/ttyS0', LinkUrl('serial', path='/dev/ttyS0', baud=921600)),
    ('pty://', LinkUrl('pty')),
])
def test_urls_parse(url, want):
    assert parse_url(url) == want


@pytest.mark.parametrize('url, why', [
    ('/dev/ttyUSB0', 'expected scheme'), ('tcp://1.2.3.4:5', 'unknown scheme'),
    ('udp://127.0.0.1', 'HOST:PORT'), ('udp://127.0.0.1:0', 'peer port'),
    ('udp://127.0.0.1:99999', 'bad port'), ('serial:///dev/ttyUSB0?baud=fast', 'positive'),
    ('serial:///dev/ttyUSB0?speed=9600', 'unknown option'), ('serial://dev/ttyUSB0', 'serial:///'),
    ('pty:///dev/x', 'no host or path'), ('udpin://0.0.0.0:1?local=2', 'unknown option'),
])
def test_bad_urls_are_explained(url, why):
    with pytest.raises(LinkUrlError, match=why):
        parse_url(url)


def test_opening_a_missing_serial_port_names_it():
    with pytest.raises(OSError, match='serial:///dev/nonexistent_tty'):
        open_transport('serial:///dev/nonexistent_tty?baud=115200')


def _stream(tx: Transport, rx: Transport) -> tuple[list[p.Packet], p.StreamParser, float]:
    """Send N IMU frames at RATE from tx while receiving on rx; return packets, parser, span."""
    enc = p.Encoder.for_robot(LINK, SCALE)
    rng = np.random.default_rng(6)
    frames = [enc.encode(p.ImuReport(1000 * k, rng.normal(size=3),
                                     np.array([0.0, 0.0, 9.81]) + rng.normal(size=3),
                                     rng.normal(0, 5e-5, 3))) for k in range(N)]
    parser = p.StreamParser(SCALE)
    packets: list[p.Packet] = []
    t0 = time.monotonic()
    sent = 0
    deadline = t0 + N / RATE + 2.0
    while len(packets) < N and time.monotonic() < deadline:
        # One frame per pass, reading in between: a stall of this process on a loaded machine
        # never turns into a burst bigger than the pty's buffer.
        if sent < N and time.monotonic() - t0 >= sent / RATE:
            assert tx.send(frames[sent])
            sent += 1
        wait = max(0.0, t0 + sent / RATE - time.monotonic()) if sent < N else 0.05
        if select.select([rx.fileno()], [], [], wait)[0]:
            packets += parser.feed(rx.recv())
    return packets, parser, time.monotonic() - t0


def _check_complete(packets: list[p.Packet], parser: p.StreamParser, span: float) -> None:
    assert [k.record.time_usec for k in packets] == [1000 * k for k in range(N)]
    st = parser.stats
    assert st.frames == N and st.bad_frames == 0 and st.junk_bytes == 0 and st.seq_lost == 0
    assert 0.95 * N / RATE < span < N / RATE + 1.0    # it really ran at ~1 kHz


def test_udp_loopback_carries_1khz_imu_without_loss():
    with UdpTransport('127.0.0.1', 0, listen=True) as server:
        port = server.local_address[1]
        assert not server.send(b'early')                 # no peer heard yet: dropped
        assert server.stats.tx_dropped == 1
        with open_transport(f'udp://127.0.0.1:{port}') as client:
            assert client.send(p.Encoder.for_bridge(LINK, SCALE).encode(p.bridge_heartbeat()))
            assert select.select([server.fileno()], [], [], 1.0)[0]
            assert len(server.recv()) > 0
            assert server.peer == client._sock.getsockname()
            packets, parser, span = _stream(server, client)
            _check_complete(packets, parser, span)
            assert server.stats.tx_dropped == 1 and client.stats.rx_errors == 0
            # A second client takes over the server's answers (a restarted bridge).
            with open_transport(f'udp://127.0.0.1:{port}') as other:
                other.send(b'x')
                assert select.select([server.fileno()], [], [], 1.0)[0]
                server.recv()
                server.send(b'to-other')
                assert select.select([other.fileno()], [], [], 1.0)[0]
                assert other.recv() == b'to-other'


def test_pty_pair_carries_1khz_imu_without_loss_both_ways():
    with PtyTransport(baud=921600) as robot:
        url = robot.peer_url
        assert url.startswith('serial:///dev/pts/') and url.endswith('?baud=921600')
        with open_transport(url) as bridge:
            assert isinstance(bridge, SerialTransport)
            packets, parser, span = _stream(robot, bridge)
            _check_complete(packets, parser, span)
            assert robot.stats.tx_dropped == 0
            # And the other way (commands go down the same line).
            enc = p.Encoder.for_bridge(LINK, SCALE)
            down = [enc.encode(p.ActuatorCommand(k, np.array([9.0, 0, 0, 0]))) for k in range(200)]
            for frame in down:
                assert bridge.send(frame)
            parser = p.StreamParser(SCALE)
            got: list[p.Packet] = []
            deadline = time.monotonic() + 2.0
            while len(got) < len(down) and time.monotonic() < deadline:
                if select.select([robot.fileno()], [], [], 0.1)[0]:
                    got += parser.feed(robot.recv())
            assert [k.record.time_usec for k in got] == list(range(200))
