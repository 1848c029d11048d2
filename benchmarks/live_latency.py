"""``nfrtool live`` latency on loopback, through headless Chromium (software WebGL unless --mode gpu).

Sends ``--packets`` Live Link Face packets at ``--hz`` to a live server whose page runs in headless
Chromium, then prints median / p95 / max (ms) of: UDP receive -> WebSocket send (server), UDP
receive -> page applied the weights (the page's ack), UDP receive -> the page's next draw returned
(``renderer.render``; each packet counts the first draw that showed it or a newer packet), -> the
animation frame after that draw, -> the page's ack back at the server (the round trip, one clock),
and the page's ``renderer.render`` time per draw. Figures for every packet, and for those after
``--warmup`` (the page's first frames compile shaders).

    python benchmarks/live_latency.py [--packets 600] [--hz 60] [--grid 30 | --glb rig.glb] [--mode software|swiftshader|gpu]
"""
from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

MODES = {"software": ["--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"],
         "swiftshader": ["--use-angle=swiftshader", "--enable-unsafe-swiftshader"],
         "gpu": []}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--packets", type=int, default=600)
    ap.add_argument("--hz", type=float, default=60.0, help="packets per second (the app sends 60)")
    ap.add_argument("--warmup", type=int, default=60, help="packets left out of the steady-state figures")
    ap.add_argument("--grid", type=int, default=30, help="procedural rig of grid x grid vertices (no --glb)")
    ap.add_argument("--glb", type=Path, default=None, help="drive this rig instead (ARKit-named blendshapes)")
    ap.add_argument("--size", default="640,480", help="Chromium window size")
    ap.add_argument("--mode", choices=sorted(MODES), default="software",
                    help="software: SwiftShader WebGL, software compositing (the tests' flags; the canvas is read "
                         "back on the page's main thread every draw); swiftshader: SwiftShader for WebGL and the "
                         "compositor (no main-thread readback, as with a GPU); gpu: Chromium's defaults")
    ap.add_argument("--flag", action="append", default=[], help="one more Chromium flag (repeatable)")
    ap.add_argument("--linger", type=float, default=0.0, help="seconds Chromium stays up after the run (a trace)")
    args = ap.parse_args()

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source tree
    import numpy as np

    from nfrtool.exchange.livelink import encode_packet
    from nfrtool.jobs.live import LiveParams, LiveServer, latency_stats

    chromium = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    if chromium is None:
        sys.exit("Chromium not found")
    tmp = Path(tempfile.mkdtemp(prefix="nfr-live-"))
    glb = args.glb
    if glb is None:
        from nfrtool.exchange.gltf import write_glb
        from nfrtool.exchange.mesh import Mesh
        from nfrtool.exchange.names import ARKIT_SHAPE_NAMES, N_AU, arkit_matrix
        from nfrtool.faces.procedural import IDENTITIES, expression_offsets, grid_face

        v, f = grid_face(IDENTITIES["ada"], n=args.grid)
        ict = np.stack([expression_offsets(v, np.eye(N_AU)[i]) for i in range(N_AU)])
        glb = tmp / "rig.glb"
        write_glb(glb, Mesh(v, f), np.einsum("ak,kvc->avc", arkit_matrix(), ict), list(ARKIT_SHAPE_NAMES))

    server = LiveServer(glb, LiveParams(port=0, udp_host="127.0.0.1", ws_port=0, http_port=0, drain_s=1.0))
    box: dict = {}
    th = threading.Thread(target=lambda: box.setdefault("summary", server.run()), daemon=True)
    th.start()
    assert server.ready.wait(10), "the live server did not start"
    gl = MODES[args.mode]
    proc = subprocess.Popen([chromium, "--headless", "--no-sandbox", *gl, f"--window-size={args.size}", "--no-first-run",
                             f"--user-data-dir={tmp / 'profile'}", *args.flag, server.ports.url],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = np.random.default_rng(0)
    load = os.getloadavg()
    try:
        if not server.connected.wait(60):
            sys.exit("the page did not connect")
        time.sleep(1.0)  # the page's hello
        t0 = time.perf_counter()
        for i in range(args.packets):
            udp.sendto(encode_packet(list(rng.uniform(0, 1, 61)), frame=i), ("127.0.0.1", server.ports.udp))
            delay = t0 + (i + 1) / args.hz - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        end = time.monotonic() + 20
        while server.summary.acks < args.packets and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(0.5)  # the last draw's message
    finally:
        udp.close()
        server.stop()
        th.join(30)
        time.sleep(args.linger)
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
        shutil.rmtree(tmp, ignore_errors=True)
    s = box["summary"]
    applied = {a["ack"]: float(a["lat"]) for a in server.acks}
    drawn = {q: float(x) for d in server.drawn for q, x in zip(d["drawn"], d["lat"])}
    framed = {q: float(x) for d in server.drawn for q, x in zip(d["drawn"], d["next"])}
    render = [float(d["render"]) for d in server.drawn]
    steady_render = [float(d["render"]) for d in server.drawn if min(d["drawn"]) >= args.warmup]
    print(f"{glb.name}: {args.packets} packets at {args.hz:g} Hz, Chromium {args.mode} mode; load average before {load[0]:.2f} {load[1]:.2f} "
          f"{load[2]:.2f}, after {' '.join(f'{x:.2f}' for x in os.getloadavg())}; {os.cpu_count()} CPUs")
    print(f"  received {s.frames}, applied {len(applied)}, drawn {len(drawn)} in {s.draws} draws")

    def row(name: str, ms: list[float]) -> None:
        st = latency_stats(ms)
        if st:
            print(f"  {name:<38} median {st['median']:7.2f}  p95 {st['p95']:7.2f}  max {st['max']:7.2f} ms  (n={st['n']})")

    for label, keep in (("all packets", lambda q: True), (f"after {args.warmup} warm-up packets", lambda q: q >= args.warmup)):
        print(label + ":")
        if keep(0):
            row("UDP receive -> WebSocket send", server._send_ms)
        row("UDP receive -> page applied", [v for q, v in applied.items() if keep(q)])
        row("UDP receive -> page drawn", [v for q, v in drawn.items() if keep(q)])
        row("UDP receive -> next page frame", [v for q, v in framed.items() if keep(q)])
        if keep(0):
            row("UDP receive -> ack back (round trip)", server._ack_ms)
        row("page renderer.render() per draw", render if keep(0) else steady_render)


if __name__ == "__main__":
    main()
