"""``nfrtool live``: the Live Link Face app's UDP stream drives the viewer page over a local WebSocket.

Three sockets, one asyncio loop (and one thread for the page): UDP on ``udp_host:port`` (every
interface by default, so the phone reaches it), a WebSocket on ``127.0.0.1:ws_port`` (only local
pages: the ``Origin`` must be this server's page, a ``file://`` page or none), and an HTTP server
(stdlib ``http.server``) on ``127.0.0.1:http_port`` with the page (``/``) and the rig (``/target.glb``).
Each packet's 52 blendshapes go to every page as one JSON text frame (RFC 6455, server frames
unmasked); the page answers with the influences it applied and its latency, and after each draw
with the latency to that draw (see :mod:`nfrtool.exchange.viewer`); the round trip to the page's
answer is timed here on one clock. ``record`` writes the frames as a Live Link Face CSV
(``nfrtool animate`` reads it). Stdlib only.
"""
from __future__ import annotations

import asyncio
import base64
import hashlib
import json
import socket
import struct
import threading
import time
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from nfrtool.core.errors import MeshError, UsageError
from nfrtool.core.fs import write_text
from nfrtool.exchange.livelink import (
    PACKET_SHAPE_NAMES,
    LiveLinkError,
    LiveLinkFrame,
    livelink_csv,
    parse_packet,
    swap_mouth_lr,
)
from nfrtool.exchange.names import arkit_to_ict_names
from nfrtool.exchange.viewer import viewer_page

_WS_GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"


@dataclass(frozen=True)
class LiveParams:
    """The live server's settings (ports 0: any free port)."""

    port: int = 11111               # UDP, the Live Link Face app's default target port
    udp_host: str = "0.0.0.0"       # where the phone's packets arrive
    ws_port: int = 11112            # WebSocket, 127.0.0.1 only
    http_port: int = 11113          # the page, 127.0.0.1 only
    frames: int | None = None       # stop after this many frames
    seconds: float | None = None    # ... or after this many seconds
    record: str | None = None       # Live Link Face CSV of the received frames
    swap_mouth_lr: bool = False     # exchange mouthLeft / mouthRight (some app versions swap them)
    handshake_timeout_s: float = 5.0
    drain_s: float = 0.5            # after the last frame: wait this long for the pages' answers
    max_client_buffer: int = 1 << 20  # a page this far behind is dropped


@dataclass(frozen=True)
class LivePorts:
    """The bound ports, and the page's URL."""

    udp: int
    ws: int
    http: int

    @property
    def url(self) -> str:
        """The page, live from this server."""
        return f"http://127.0.0.1:{self.http}/#live=ws://127.0.0.1:{self.ws}"


@dataclass
class LiveSummary:
    """What a run received, sent and measured (latencies in ms)."""

    frames: int = 0
    malformed: int = 0
    sent: int = 0
    clients: int = 0
    acks: int = 0
    send_ms: dict = field(default_factory=dict)     # UDP receive -> WebSocket frame written
    page_ms: dict = field(default_factory=dict)     # UDP receive -> the page applied the weights
    ack_ms: dict = field(default_factory=dict)      # UDP receive -> the page's ack back here (round trip)
    drawn_ms: dict = field(default_factory=dict)    # UDP receive -> the page's next draw returned
    frame_ms: dict = field(default_factory=dict)    # UDP receive -> the animation frame after that draw began
    render_ms: dict = field(default_factory=dict)   # the page's renderer.render() per draw
    draws: int = 0                                  # the page's draws that showed new weights
    seconds: float = 0.0
    record: str | None = None
    last_error: str | None = None

    def lines(self) -> list[str]:
        """The summary as printable lines."""
        out = [f"{self.frames} frames received ({self.malformed} malformed), {self.sent} WebSocket messages "
               f"to {self.clients} page(s), {self.seconds:.1f} s"]
        for what, st in (("UDP receive -> WebSocket send", self.send_ms), ("UDP receive -> page applied", self.page_ms),
                         ("UDP receive -> page drawn", self.drawn_ms), ("UDP receive -> next page frame", self.frame_ms),
                         ("UDP receive -> page's ack back", self.ack_ms)):
            if st:
                out.append(f"latency {what}: median {st['median']:.2f} ms, p95 {st['p95']:.2f} ms, "
                           f"max {st['max']:.2f} ms ({st['n']} frames)")
        if self.render_ms:
            st = self.render_ms
            out.append(f"page draws: {self.draws} for {self.acks} applied frames, render median {st['median']:.2f} ms, "
                       f"p95 {st['p95']:.2f} ms, max {st['max']:.2f} ms")
        if self.record:
            out.append(f"recorded {self.frames} frames to {self.record}")
        if self.last_error:
            out.append(f"last malformed packet: {self.last_error}")
        return out


def latency_stats(ms: list[float]) -> dict:
    """median, p95, max and count of ``ms`` (empty: {})."""
    if not ms:
        return {}
    s = sorted(ms)
    pick = lambda q: s[min(len(s) - 1, int(q * (len(s) - 1) + 0.5))]  # noqa: E731
    return {"median": pick(0.5), "p95": pick(0.95), "max": s[-1], "n": len(s)}


def ws_accept(key: str) -> str:
    """The ``Sec-WebSocket-Accept`` answer to a client's key (RFC 6455 4.2.2)."""
    return base64.b64encode(hashlib.sha1((key + _WS_GUID).encode("ascii")).digest()).decode("ascii")


def ws_frame(payload: bytes, opcode: int = 1) -> bytes:
    """One unmasked, final server frame (text: opcode 1; close: 8; pong: 10)."""
    n = len(payload)
    if n < 126:
        head = struct.pack(">BB", 0x80 | opcode, n)
    elif n < 1 << 16:
        head = struct.pack(">BBH", 0x80 | opcode, 126, n)
    else:
        head = struct.pack(">BBQ", 0x80 | opcode, 127, n)
    return head + payload


async def ws_read_frame(reader: asyncio.StreamReader) -> tuple[int, bytes]:
    """One client frame: (opcode, unmasked payload). Fragments are not reassembled (the page sends none)."""
    b0, b1 = await reader.readexactly(2)
    n = b1 & 0x7F
    if n == 126:
        (n,) = struct.unpack(">H", await reader.readexactly(2))
    elif n == 127:
        (n,) = struct.unpack(">Q", await reader.readexactly(8))
    if n > 1 << 20:
        raise ConnectionError("WebSocket frame too large")
    mask = await reader.readexactly(4) if b1 & 0x80 else b"\0\0\0\0"
    data = await reader.readexactly(n)
    return b0 & 0x0F, bytes(c ^ mask[i % 4] for i, c in enumerate(data))


def _hello() -> bytes:
    """The first message: the values' names (packet order) and the ICT names each feeds."""
    ict = {t: j for j, n in enumerate(PACKET_SHAPE_NAMES) for t in arkit_to_ict_names(n)}
    return json.dumps({"names": list(PACKET_SHAPE_NAMES), "ict": ict}).encode("utf-8")


class _Page(BaseHTTPRequestHandler):
    """``/``: the viewer page; ``/target.glb``: the rig; anything else 404."""

    timeout = 10
    files: dict = {}

    def do_GET(self) -> None:  # noqa: N802 (http.server API)
        path = self.path.split("?")[0].split("#")[0]
        body, kind = self.files.get("/index.html" if path == "/" else path, (None, None))
        if body is None:
            self.send_error(404)
            return
        self.send_response(200)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args) -> None:  # quiet
        pass


class _Udp(asyncio.DatagramProtocol):
    """Hands each datagram to the server with its arrival time."""

    def __init__(self, server: LiveServer):
        self.server = server

    def datagram_received(self, data: bytes, addr) -> None:  # noqa: ARG002 (asyncio API)
        self.server.on_packet(data, time.perf_counter(), time.time() * 1000.0)


class LiveServer:
    """One live session: :meth:`run` blocks until ``frames``/``seconds``, :meth:`stop` or Ctrl-C.

    ``ready`` is set once the sockets are bound (then ``ports`` holds them); ``connected`` once a
    page has connected; ``acks`` holds the pages' answers (``ack``: seq, ``lat``: ms, ``w``: applied),
    ``drawn`` their draws' messages (``drawn``: seqs, ``lat`` / ``next``: ms each, ``render``: ms).
    """

    def __init__(self, target: str | Path, params: LiveParams = LiveParams(), on_ready=None):
        self.target, self.params, self.on_ready = Path(target), params, on_ready
        if self.target.suffix.lower() != ".glb":
            raise MeshError("nfrtool live drives a .glb rig (write one with blendshapes, rig or retarget)", self.target)
        page = viewer_page(self.target).encode("utf-8")  # MeshError when missing or not a GLB
        self._files = {"/index.html": (page, "text/html; charset=utf-8"),
                       "/target.glb": (self.target.read_bytes(), "model/gltf-binary")}
        self.ready, self.connected = threading.Event(), threading.Event()
        self.ports: LivePorts | None = None
        self.summary = LiveSummary(record=params.record)
        self.acks: list[dict] = []
        self.frames: list[LiveLinkFrame] = []
        self._send_ms: list[float] = []
        self._page_ms: list[float] = []
        self._drawn_ms: list[float] = []
        self._frame_ms: list[float] = []
        self._ack_ms: list[float] = []
        self._recv_at: dict[int, float] = {}  # seq -> perf_counter at the UDP receive, until the page's ack
        self._render_ms: list[float] = []
        self.drawn: list[dict] = []
        self._clients: set[asyncio.StreamWriter] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._stopping = False

    # ------------------------------------------------------------------ the run
    def run(self) -> LiveSummary:
        """Serve until done; write the recording; return the summary (Ctrl-C stops cleanly)."""
        t0 = time.perf_counter()
        http = self._start_http()
        try:
            asyncio.run(self._main(http.server_address[1]))
        except KeyboardInterrupt:
            pass
        finally:
            http.shutdown()
            http.server_close()
        self.summary.seconds = time.perf_counter() - t0
        self.summary.send_ms = latency_stats(self._send_ms)
        self.summary.page_ms = latency_stats(self._page_ms)
        self.summary.drawn_ms = latency_stats(self._drawn_ms)
        self.summary.frame_ms = latency_stats(self._frame_ms)
        self.summary.ack_ms = latency_stats(self._ack_ms)
        self.summary.render_ms = latency_stats(self._render_ms)
        if self.params.record and self.frames:
            write_text(self.params.record, livelink_csv(self.frames))
        elif self.params.record:
            self.summary.record = None
        return self.summary

    def stop(self) -> None:
        """Ask a running :meth:`run` (in another thread) to finish."""
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)

    def _start_http(self) -> ThreadingHTTPServer:
        handler = type("Page", (_Page,), {"files": self._files})
        try:
            http = ThreadingHTTPServer(("127.0.0.1", self.params.http_port), handler)
        except OSError as exc:
            raise UsageError(f"HTTP port {self.params.http_port}: {exc.strerror} (choose another HTTP port)") from None
        http.daemon_threads = True
        threading.Thread(target=http.serve_forever, kwargs={"poll_interval": 0.1}, daemon=True).start()
        return http

    async def _bind(self):
        loop, p = asyncio.get_running_loop(), self.params
        try:
            udp, _ = await loop.create_datagram_endpoint(lambda: _Udp(self), local_addr=(p.udp_host, p.port),
                                                         family=socket.AF_INET)
        except OSError as exc:
            raise UsageError(f"UDP port {p.port}: {exc.strerror} (choose another UDP port)") from None
        try:
            ws = await asyncio.start_server(self._client, "127.0.0.1", p.ws_port)
        except OSError as exc:
            udp.close()
            raise UsageError(f"WebSocket port {p.ws_port}: {exc.strerror} (choose another WebSocket port)") from None
        return udp, ws

    async def _main(self, http_port: int) -> None:
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        udp, ws = await self._bind()
        try:
            self.ports = LivePorts(udp.get_extra_info("sockname")[1], ws.sockets[0].getsockname()[1], http_port)
            self.ready.set()
            if self.on_ready is not None:
                self.on_ready(self.ports)
            try:
                await asyncio.wait_for(self._stop.wait(), self.params.seconds)
            except TimeoutError:
                pass
            self._stopping = True
            if self._clients and self.params.drain_s > 0:
                await asyncio.sleep(self.params.drain_s)  # the pages' answers to the last frames
        finally:
            self._stopping = True
            udp.close()
            ws.close()
            for w in list(self._clients):
                w.write(ws_frame(struct.pack(">H", 1001), 8))  # going away
                w.close()

    # ------------------------------------------------------------------ packets
    def on_packet(self, data: bytes, t_recv: float, wall_ms: float) -> None:
        """One datagram: parse, push to the pages, keep for the recording, stop when enough."""
        if self._stopping:
            return
        s, p = self.summary, self.params
        try:
            fr = parse_packet(data)
        except LiveLinkError as exc:
            s.malformed += 1
            s.last_error = str(exc)
            return
        if p.swap_mouth_lr:
            fr = LiveLinkFrame(fr.device_id, fr.subject, fr.frame, fr.sub_frame, fr.fps_num, fr.fps_den,
                               swap_mouth_lr(fr.values), fr.version)
        if p.record:
            self.frames.append(fr)
        msg = {"seq": s.frames, "t": wall_ms, "frame": fr.frame, "w": [round(x, 6) for x in fr.blendshapes]}
        if self._clients:
            self._recv_at[s.frames] = t_recv
            if len(self._recv_at) > 10_000:  # never answered (a page gone)
                self._recv_at.pop(next(iter(self._recv_at)))
        s.frames += 1
        frame = ws_frame(json.dumps(msg, separators=(",", ":")).encode("utf-8"))
        for w in list(self._clients):
            if w.transport.get_write_buffer_size() > p.max_client_buffer:
                self._clients.discard(w)  # a page that stopped reading
                w.close()
                continue
            w.write(frame)
            s.sent += 1
        if self._clients and len(self._send_ms) < 1_000_000:
            self._send_ms.append((time.perf_counter() - t_recv) * 1000.0)
        if p.frames is not None and s.frames >= p.frames:
            self._stopping = True
            self._stop.set()

    def _on_ack(self, data: bytes) -> None:
        try:
            msg = json.loads(data)
            if "drawn" in msg:  # one per draw: the packets it first showed, their latencies, render() ms
                seqs, lats, render = list(msg["drawn"]), [float(x) for x in msg["lat"]], float(msg["render"])
                nexts = [float(x) for x in msg["next"]]
                if not len(seqs) == len(lats) == len(nexts):
                    raise ValueError
            else:
                lat = float(msg["lat"])
        except (ValueError, KeyError, TypeError, AttributeError):
            return
        if "drawn" in msg:
            self.summary.draws += 1
            if len(self.drawn) < 100_000:
                self.drawn.append(msg)
                self._drawn_ms.extend(lats)
                self._frame_ms.extend(nexts)
                self._render_ms.append(render)
            return
        self.summary.acks += 1
        seq = msg.get("ack")
        t_recv = self._recv_at.pop(seq, None) if isinstance(seq, int) else None
        if len(self.acks) < 100_000:
            self.acks.append(msg)
            self._page_ms.append(lat)
            if t_recv is not None:  # the round trip, on this process's clock alone
                self._ack_ms.append((time.perf_counter() - t_recv) * 1000.0)

    # ------------------------------------------------------------------ WebSocket
    def _origin_ok(self, origin: str | None) -> bool:
        if origin in (None, "null"):
            return True
        port = self.ports.http if self.ports else None
        return origin in (f"http://127.0.0.1:{port}", f"http://localhost:{port}")

    async def _handshake(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> bool:
        head = (await reader.readuntil(b"\r\n\r\n")).decode("latin-1").split("\r\n")
        method = head[0].split(" ")[0]
        headers = {k.strip().lower(): v.strip() for k, v in (ln.split(":", 1) for ln in head[1:] if ":" in ln)}
        key = headers.get("sec-websocket-key")
        if (method != "GET" or "websocket" not in headers.get("upgrade", "").lower() or not key
                or not self._origin_ok(headers.get("origin"))):
            writer.write(b"HTTP/1.1 403 Forbidden\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
            return False
        writer.write(("HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                      f"Sec-WebSocket-Accept: {ws_accept(key)}\r\n\r\n").encode("ascii"))
        writer.write(ws_frame(_hello()))
        await writer.drain()
        return True

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            ok = await asyncio.wait_for(self._handshake(reader, writer), self.params.handshake_timeout_s)
        except (TimeoutError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, ConnectionError):
            ok = False
        if not ok or self._stopping:
            writer.close()
            return
        self._clients.add(writer)
        self.summary.clients += 1
        self.connected.set()
        try:
            while True:
                op, data = await ws_read_frame(reader)
                if op == 8:  # close: answer it, then drop the page
                    writer.write(ws_frame(data[:2], 8))
                    break
                if op == 9:
                    writer.write(ws_frame(data, 10))
                elif op == 1:
                    self._on_ack(data)
        except (asyncio.IncompleteReadError, ConnectionError, asyncio.CancelledError):
            pass  # the page went away, or the run ended
        finally:
            self._clients.discard(writer)
            writer.close()


def run_live(target: str | Path, params: LiveParams = LiveParams(), on_ready=None) -> LiveSummary:
    """Receive the Live Link Face stream and drive the viewer page of ``target`` (a .glb) until
    ``params.frames`` / ``params.seconds`` or Ctrl-C; ``on_ready(ports)`` once listening."""
    return LiveServer(target, params, on_ready).run()
