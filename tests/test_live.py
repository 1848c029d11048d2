"""`nfrtool live`: the Live Link Face packet (round trip, the receivers' layout, malformed packets), a
loopback run (UDP in, WebSocket out, the recording read back as weights) and headless Chromium: the
page's morph weights follow the packets."""
from __future__ import annotations

import base64
import csv
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import threading
import time

import numpy as np
import pytest
from click.testing import CliRunner

from nfrtool.cli import cli
from nfrtool.exchange.gltf import write_glb
from nfrtool.exchange.livelink import (
    CSV_FROM_PACKET,
    PACKET_NAMES,
    LiveLinkError,
    csv_row_to_packet,
    encode_packet,
    parse_packet,
    swap_mouth_lr,
)
from nfrtool.exchange.mesh import Mesh
from nfrtool.exchange.names import ARKIT_NAMES, ARKIT_SHAPE_NAMES, N_AU, arkit_matrix
from nfrtool.exchange.weights import read_weights
from nfrtool.faces.procedural import IDENTITIES, expression_offsets, grid_face
from nfrtool.jobs.live import LiveParams, LiveServer, latency_stats

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
UUID = "0a1b2c3d-4e5f-6071-8293-a4b5c6d7e8f9"
QUICK = dict(port=0, udp_host="127.0.0.1", ws_port=0, http_port=0)


def _wait(cond, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.01)


# --------------------------------------------------------------------------- the packet
def test_packet_round_trip_and_layout():
    vals = [round(0.01 * i, 2) for i in range(61)]
    data = encode_packet(vals, device_id=UUID, subject="iPhone", frame=2856751, sub_frame=0.652, fps_num=60)
    fr = parse_packet(data)
    assert (fr.version, fr.device_id, fr.subject, fr.frame, fr.fps_num, fr.fps_den) == (6, UUID, "iPhone", 2856751, 60, 1)
    assert fr.sub_frame == pytest.approx(0.652, abs=1e-6)
    np.testing.assert_allclose(fr.values, vals, atol=1e-6)
    assert len(fr.blendshapes) == 52 and len(fr.angles) == 9
    # the layout as PyLiveLinkFace.decode reads it: '<i' version over bytes 0..3, '$' (36) at 4, the id,
    # the name's '!i' length at 41, then '!if2ib' (frame time, count) and '!61f'
    assert struct.unpack("<i", data[0:4])[0] == 6 and data[4:5] == b"$" and data[5:41].decode() == UUID
    n = struct.unpack("!i", data[41:45])[0]
    assert data[45:45 + n] == b"iPhone"
    frame, sub, fps, den, count = struct.unpack("!if2ib", data[45 + n:45 + n + 17])
    assert (frame, fps, den, count) == (2856751, 60, 1, 61)
    np.testing.assert_allclose(struct.unpack("!61f", data[45 + n + 17:]), vals, atol=1e-6)
    assert fr.timecode() == "13:13:32:31.652"


def test_packet_order_is_arkits():
    # PyLiveLinkFace's FaceBlendShape / Unreal's EARFaceBlendShape: JawLeft 15, JawRight 16, MouthLeft 21,
    # MouthRight 22; the app's CSV header (ARKIT_NAMES) has those pairs the other way round
    assert sorted(PACKET_NAMES) == sorted(ARKIT_NAMES)
    assert [PACKET_NAMES.index(n) for n in ("JawLeft", "JawRight", "MouthLeft", "MouthRight")] == [15, 16, 21, 22]
    assert [ARKIT_NAMES.index(n) for n in ("JawRight", "JawLeft", "MouthRight", "MouthLeft")] == [15, 16, 21, 22]
    row = list(range(61))
    pkt = csv_row_to_packet(row)
    assert [pkt[PACKET_NAMES.index(n)] for n in ARKIT_NAMES] == row[:52] and pkt[52:] == row[52:]
    assert [pkt[i] for i in CSV_FROM_PACKET] == row[:52]
    sw = swap_mouth_lr(pkt)
    assert sw[21] == pkt[22] and sw[22] == pkt[21] and sw[:21] == tuple(pkt[:21])


@pytest.mark.parametrize("mutate, match", [
    (lambda d: b"", "empty"),
    (lambda d: d[:3], "truncated before the device id"),
    (lambda d: d[:1] + struct.pack(">i", 9999) + d[5:], "bad device id length"),
    (lambda d: d[:60], "no frame time"),
    (lambda d: d[:-1], "bytes, expected"),
    (lambda d: d + b"\0\0\0\0", "bytes, expected"),
    (lambda d: d[:-61 * 4 - 1] + bytes([52]) + d[-61 * 4:], "52 values, expected 61"),
])
def test_malformed_packets(mutate, match):
    good = encode_packet([0.5] * 61, device_id=UUID, subject="s")
    with pytest.raises(LiveLinkError, match=match):
        parse_packet(mutate(good))
    assert str(LiveLinkError("x")) == "x"
    with pytest.raises(ValueError):
        encode_packet([0.0] * 7)


# --------------------------------------------------------------------------- loopback
def _csv_rows(path, n):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], [r for r in rows[1:] if r][:n]


def _packet_of_row(row) -> bytes:
    hh, mm, ss, ff = row[0].split(":")
    frame = ((int(hh) * 60 + int(mm)) * 60 + int(ss)) * 60 + int(float(ff))
    return encode_packet(csv_row_to_packet(row[2:63]), device_id=UUID, subject="replay", frame=frame,
                         sub_frame=float(ff) % 1, fps_num=60)


class _WsClient:
    """A minimal test WebSocket client (masked client frames), every read bounded by a timeout."""

    def __init__(self, port: int, origin: str | None = None):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=10)
        key = base64.b64encode(os.urandom(16)).decode()
        hdr = f"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n" \
              f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
        self.sock.sendall((hdr + (f"Origin: {origin}\r\n" if origin else "") + "\r\n").encode())
        self.buf = b""
        while b"\r\n\r\n" not in self.buf:
            chunk = self.sock.recv(4096)
            if not chunk:
                break
            self.buf += chunk
        self.status, _, self.buf = self.buf.partition(b"\r\n\r\n")

    def _read(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("closed")
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def message(self) -> tuple[int, bytes]:
        b0, b1 = self._read(2)
        n = b1 & 0x7F
        if n == 126:
            n = struct.unpack(">H", self._read(2))[0]
        elif n == 127:
            n = struct.unpack(">Q", self._read(8))[0]
        return b0 & 0x0F, self._read(n)

    def close(self) -> None:
        mask = os.urandom(4)
        payload = bytes(c ^ mask[i % 4] for i, c in enumerate(struct.pack(">H", 1000)))
        self.sock.sendall(bytes([0x88, 0x80 | 2]) + mask + payload)
        self.sock.close()


def _serve(tmp_path, **kw):
    glb = _rig(tmp_path)
    server = LiveServer(glb, LiveParams(**{**QUICK, **kw}))
    box: dict = {}
    th = threading.Thread(target=lambda: box.setdefault("summary", server.run()), daemon=True)
    th.start()
    assert server.ready.wait(10), "the live server did not start"
    return server, th, box


def _rig(tmp_path):
    path = tmp_path / "rig.glb"
    if not path.exists():
        v, f = grid_face(IDENTITIES["ada"], n=30)
        ict = np.stack([expression_offsets(v, np.eye(N_AU)[i]) for i in range(N_AU)])
        write_glb(path, Mesh(v, f), np.einsum("ak,kvc->avc", arkit_matrix(), ict), list(ARKIT_SHAPE_NAMES))
    return path


def test_loopback_run_records_a_take(arkit_csv, tmp_path):
    header, rows = _csv_rows(arkit_csv, 12)
    server, th, box = _serve(tmp_path, frames=len(rows), record=str(tmp_path / "take.csv"))
    assert _WsClient(server.ports.ws, origin="http://evil.example").status.startswith(b"HTTP/1.1 403")
    ws = _WsClient(server.ports.ws, origin=f"http://127.0.0.1:{server.ports.http}")
    assert ws.status.startswith(b"HTTP/1.1 101")
    hello = json.loads(ws.message()[1])
    assert hello["names"][15:17] == ["jawLeft", "jawRight"] and hello["ict"]["eyeBlink_L"] == 0
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.settimeout(5)
    got = []
    try:
        udp.sendto(b"\x06garbage", ("127.0.0.1", server.ports.udp))
        for row in rows:
            udp.sendto(_packet_of_row(row), ("127.0.0.1", server.ports.udp))
            op, data = ws.message()
            assert op == 1
            got.append(json.loads(data))
        ws.close()
    finally:
        udp.close()
    th.join(30)
    assert not th.is_alive(), "the live server did not stop after --frames"
    s = box["summary"]
    assert (s.frames, s.malformed, s.sent, s.clients) == (len(rows), 1, len(rows), 1)
    assert s.send_ms["n"] == len(rows) and s.send_ms["median"] < 50, s.send_ms
    for msg, row in zip(got, rows):
        pkt = csv_row_to_packet(row[2:63])
        np.testing.assert_allclose(msg["w"], pkt[:52], atol=1e-6)
    # the recording reads back as the take it replays, timecodes and weights
    w, frames = read_weights(tmp_path / "take.csv")
    sub = tmp_path / "source.csv"
    sub.write_text("\n".join(",".join(r) for r in [header, *rows]) + "\n")
    w0, frames0 = read_weights(sub)
    assert frames == frames0
    np.testing.assert_allclose(w, w0, atol=1e-6)
    assert any("latency UDP receive -> WebSocket send" in ln for ln in s.lines())


def test_swap_mouth_lr_and_stop(tmp_path):
    server, th, box = _serve(tmp_path, swap_mouth_lr=True, record=str(tmp_path / "t.csv"))
    vals = [0.0] * 61
    vals[PACKET_NAMES.index("MouthLeft")] = 0.75
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        udp.sendto(encode_packet(vals), ("127.0.0.1", server.ports.udp))
        _wait(lambda: server.summary.frames == 1, 10, "the packet")
    finally:
        udp.close()
    server.stop()
    th.join(30)
    assert not th.is_alive()
    fr = server.frames[0]
    assert fr.values[PACKET_NAMES.index("MouthRight")] == 0.75 and fr.values[PACKET_NAMES.index("MouthLeft")] == 0


def test_cli(tmp_path):
    runner = CliRunner()
    r = runner.invoke(cli, ["live", "--help"])
    assert r.exit_code == 0 and "--swap-mouth-lr" in r.output and "--record" in r.output
    r = runner.invoke(cli, ["live", str(tmp_path / "missing.glb")])
    assert r.exit_code == 1 and "no such file" in r.output, r.output
    (tmp_path / "bad.glb").write_bytes(b"not a glb")
    r = runner.invoke(cli, ["live", str(tmp_path / "bad.glb")])
    assert r.exit_code == 1 and "not a binary glTF" in r.output, r.output
    r = runner.invoke(cli, ["live", str(_rig(tmp_path)), "--port", "0", "--udp-host", "127.0.0.1", "--ws-port", "0",
                            "--http-port", "0", "--seconds", "0.2"])
    assert r.exit_code == 0 and "0 frames received" in r.output, r.output


def test_page_answers_are_counted(tmp_path):
    # what the page sends back: an ack per packet (applied), a message per draw (the packets it first showed)
    server = LiveServer(_rig(tmp_path), LiveParams(**QUICK))
    server._recv_at[0] = time.perf_counter()
    for data in (b'{"ack": 0, "lat": 12.5, "w": [0.1]}', b'{"ack": 1, "lat": 3}',
                 b'{"drawn": [0, 1], "lat": [20.0, 9.0], "next": [30.0, 19.0], "render": 0.4}',
                 b'not json', b'{"ack": 2}', b'{"ack": [3], "lat": 1}', b'{"drawn": [2], "lat": [1.0, 2.0], "next": [1.0], "render": 1}',
                 b'{"drawn": [2], "lat": ["x"], "next": [1.0], "render": 1}', b'[1, 2]'):
        server._on_ack(data)
    assert server.summary.acks == 3 and server._page_ms == [12.5, 3.0, 1.0] and len(server._ack_ms) == 1
    assert server.summary.draws == 1 and server._drawn_ms == [20.0, 9.0] and server._frame_ms == [30.0, 19.0]
    assert server._render_ms == [0.4] and not server._recv_at
    assert latency_stats([5.0, 1.0, 3.0]) == {"median": 3.0, "p95": 5.0, "max": 5.0, "n": 3}


# --------------------------------------------------------------------------- headless Chromium
@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="Chromium not installed (apt-get install chromium)")
def test_page_follows_the_packets(tmp_path):
    rng = np.random.default_rng(0)
    sent = rng.uniform(0, 1, (30, 52)).round(4)
    server, th, box = _serve(tmp_path)
    proc = subprocess.Popen([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
                             "--enable-unsafe-swiftshader", "--window-size=640,480", "--no-first-run",
                             f"--user-data-dir={tmp_path / 'profile'}", server.ports.url],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert server.connected.wait(30), "the page did not connect"
        for i, w in enumerate(sent):
            udp.sendto(encode_packet(list(w), frame=i), ("127.0.0.1", server.ports.udp))
            time.sleep(1 / 30)
        _wait(lambda: server.summary.acks >= len(sent) and sum(len(d["drawn"]) for d in server.drawn) >= len(sent),
              20, "the page's answers and draws")
    finally:
        udp.close()
        server.stop()
        th.join(30)
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
    assert not th.is_alive()
    acks = {a["ack"]: a for a in server.acks}
    assert sorted(acks) == list(range(len(sent)))
    for i, w in enumerate(sent):
        applied = acks[i]["w"]
        tongue = PACKET_NAMES.index("TongueOut")
        np.testing.assert_allclose([a for j, a in enumerate(applied) if j != tongue],
                                   [x for j, x in enumerate(w) if j != tongue], atol=1e-6)
    # every packet reached a draw (its own or a newer one's: the page coalesces to one draw per frame)
    drawn = sorted(q for d in server.drawn for q in d["drawn"])
    assert drawn == list(range(len(sent))), drawn
    assert all(len(d["lat"]) == len(d["next"]) == len(d["drawn"]) for d in server.drawn)
    s = box["summary"]
    print("\n".join(s.lines()))  # the latencies: figures for the README (benchmarks/live_latency.py), no bound here
    assert s.page_ms["n"] == s.drawn_ms["n"] == s.frame_ms["n"] == s.ack_ms["n"] == len(sent), s
    assert 0 < s.draws <= len(sent) and s.render_ms["n"] == s.draws
