"""A NatNet 3.0 server on 127.0.0.1 (unicast) for tests of the bridge's OptiTrack path.

It speaks the wire protocol the ``natnet`` client reads: it answers NAT_CONNECT with
NAT_SERVERINFO and NAT_REQUEST_MODELDEF with NAT_MODELDEF (rigid-body names), and sends
NAT_FRAMEOFDATA at 100 Hz to every client that has talked to it.  Positions are in Motive's Y-up
frame, quaternions in NatNet's (x, y, z, w) order.
"""

from __future__ import annotations

import socket
import struct
import threading
import time

NAT_CONNECT, NAT_SERVERINFO, NAT_REQUEST_MODELDEF, NAT_MODELDEF, NAT_FRAMEOFDATA = 0, 1, 4, 5, 7


class FakeNatNet:
    """``bodies``: streaming id -> (name, position Y-up (3,), quaternion x, y, z, w)."""

    def __init__(self, bodies):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.sock.settimeout(0.01)
        self.bodies = bodies
        self.clients = set()
        self.frame = 0
        self._stop = threading.Event()
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    @staticmethod
    def _packet(msg_id, payload):
        return struct.pack("<HH", msg_id, len(payload)) + payload

    def _server_info(self):
        return self._packet(
            NAT_SERVERINFO,
            b"wary-fake".ljust(256, b"\0") + bytes([3, 0, 0, 0]) + bytes([3, 0, 0, 0]),
        )

    def _modeldef(self):
        out = struct.pack("<I", len(self.bodies))
        for bid, (name, _p, _q) in self.bodies.items():
            # type 1 (rigid body): name, id, parent id (none), offset, 0 markers (3.0 layout)
            out += (
                struct.pack("<I", 1)
                + name.encode()
                + b"\0"
                + struct.pack("<II3fI", bid, 0xFFFFFFFF, 0, 0, 0, 0)
            )
        return self._packet(NAT_MODELDEF, out)

    def _frame_packet(self):
        out = struct.pack("<III", self.frame, 0, 0)  # frame number, 0 marker sets, 0 unlabeled
        out += struct.pack("<I", len(self.bodies))
        # per body (3.0): id, position, quaternion, mean marker error, params (bit 0: tracked)
        for bid, (_n, p, q) in self.bodies.items():
            out += struct.pack("<I3f4ffH", bid, *p, *q, 0.0, 1)
        out += struct.pack("<IIII", 0, 0, 0, 0)  # skeletons, labeled markers, force plates, devices
        # suffix: timecode, subframe, timestamp (s), 3 high-res stamps, params
        out += struct.pack("<IId3QH", 0, 0, self.frame / 100.0, 0, 0, 0, 0)
        self.frame += 1
        return self._packet(NAT_FRAMEOFDATA, out)

    def _run(self):
        next_s = time.monotonic()
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
                (mid,) = struct.unpack_from("<H", data)
                self.clients.add(addr)
                if mid == NAT_CONNECT:
                    self.sock.sendto(self._server_info(), addr)
                elif mid == NAT_REQUEST_MODELDEF:
                    self.sock.sendto(self._modeldef(), addr)
            except TimeoutError:
                pass
            if time.monotonic() >= next_s and self.clients:
                pkt = self._frame_packet()
                for a in self.clients:
                    self.sock.sendto(pkt, a)
                next_s = max(next_s + 0.01, time.monotonic())  # 100 Hz, no catch-up bursts

    def close(self):
        self._stop.set()
        self.t.join()
        self.sock.close()
