"""CLI: ``live`` — the Live Link Face app's stream drives the viewer page (see :mod:`nfrtool.jobs.live`)."""
from __future__ import annotations

import click

from nfrtool.cli.base import command
from nfrtool.cli.options import InputPath, OutputPath

_PORT = click.IntRange(0, 65535)


@command("live")
@click.argument("target", type=InputPath("file"))
@click.option("--port", type=_PORT, default=11111, show_default=True,
              help="UDP port the Live Link Face app sends to (the app's default; 0: any free port).")
@click.option("--udp-host", default="0.0.0.0", show_default=True,
              help="Interface the UDP port listens on (0.0.0.0: every one, so the phone reaches it).")
@click.option("--ws-port", type=_PORT, default=11112, show_default=True,
              help="WebSocket port that pushes the weights to the page (127.0.0.1 only).")
@click.option("--http-port", type=_PORT, default=11113, show_default=True,
              help="HTTP port that serves the page and the rig (127.0.0.1 only).")
@click.option("--record", type=OutputPath("file"), default=None,
              help="Write the received frames to this Live Link Face CSV (`nfrtool animate` reads it).")
@click.option("--swap-mouth-lr", is_flag=True,
              help="Exchange mouthLeft and mouthRight: some app versions send them swapped "
                   "(github.com/nmfisher/blender_livelinkface/pull/1). Off by default.")
@click.option("--frames", type=click.IntRange(min=1), default=None, help="Stop after this many frames.")
@click.option("--seconds", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Stop after this many seconds (default: run until Ctrl-C).")
@click.option("--open", "open_page", is_flag=True, help="Open the page in the default browser.")
def live_cmd(target, port, udp_host, ws_port, http_port, record, swap_mouth_lr, frames, seconds, open_page):
    """Preview a .glb rig live from an iPhone: receive the Live Link Face app's UDP stream (in the app,
    Live Link target = this computer's IP address, port 11111) and drive the viewer page in the browser
    over a local WebSocket. Prints the page's URL; the rig's blendshapes are matched by ARKit name
    (an ICT-named rig works too). Stops after --frames/--seconds or on Ctrl-C, then prints the frames
    received and the latency (UDP receive -> WebSocket send, and -> the page applying it)."""
    from nfrtool.core import progress
    from nfrtool.jobs.live import LiveParams, run_live

    params = LiveParams(port=port, udp_host=udp_host, ws_port=ws_port, http_port=http_port, frames=frames,
                        seconds=seconds, record=record, swap_mouth_lr=swap_mouth_lr)

    def ready(ports) -> None:
        progress.info(f"listening for Live Link Face on UDP {udp_host}:{ports.udp}; open {ports.url}")
        if open_page:
            import webbrowser

            webbrowser.open(ports.url)

    for line in run_live(target, params, on_ready=ready).lines():
        progress.info(line)


COMMANDS = [live_cmd]
