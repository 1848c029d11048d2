"""The Live Link Face app's UDP packet (ARKit face capture from an iPhone), and its CSV recording.

The layout, as the open-source receivers read it (JimWest/PyLiveLinkFace ``decode``,
shun126/livelinkface_arkit_receiver), every number big-endian::

    uint8    packet version (6)
    int32    n, then n UTF-8 bytes: the device id (a UUID, 36 characters)
    int32    n, then n UTF-8 bytes: the subject name
    int32    frame number  \\
    float32  sub-frame      |  Unreal's FQualifiedFrameTime: the timecode as frames at the rate
    int32    fps numerator  |
    int32    fps denominator/
    uint8    value count (61)
    61 x float32: the 52 ARKit blendshapes in Live Link order, then head yaw/pitch/roll,
                  left eye yaw/pitch/roll, right eye yaw/pitch/roll

(PyLiveLinkFace reads the first 4 bytes as a little-endian version and puts a ``$`` before the id:
those are the version byte and the id's big-endian length, 36 = ``$``.)

The packet's blendshape order is ARKit's (Unreal's ``EARFaceBlendShape``: ``JawLeft, JawRight`` …
``MouthLeft, MouthRight``), which differs from the app's CSV header in two pairs (``JawRight,
JawLeft`` … ``MouthRight, MouthLeft``, the order of :data:`~nfrtool.exchange.names.ARKIT_NAMES`):
:data:`PACKET_NAMES` is the packet's order; :func:`livelink_csv` writes the CSV's order.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field

from nfrtool.core.errors import NfrError
from nfrtool.exchange.names import ARKIT_NAMES

#: the packet version the app sends
PACKET_VERSION = 6
#: blendshapes, then the head and eye angles
N_SHAPES = 52
N_VALUES = 61
ANGLE_NAMES: tuple[str, ...] = ("HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
                                "RightEyeYaw", "RightEyePitch", "RightEyeRoll")


def _packet_order() -> tuple[str, ...]:
    names = list(ARKIT_NAMES)
    for a, b in (("JawRight", "JawLeft"), ("MouthRight", "MouthLeft")):
        i, j = names.index(a), names.index(b)
        names[i], names[j] = names[j], names[i]
    return tuple(names)


#: the 52 blendshape names (upper camel, as the CSV header spells them) in the packet's order
PACKET_NAMES: tuple[str, ...] = _packet_order()
#: the same, lower camel (the names of ARKit-named rigs: ``eyeBlinkLeft`` ...)
PACKET_SHAPE_NAMES: tuple[str, ...] = tuple(n[0].lower() + n[1:] for n in PACKET_NAMES)
#: packet index of each CSV column (ARKIT_NAMES order)
CSV_FROM_PACKET: tuple[int, ...] = tuple(PACKET_NAMES.index(n) for n in ARKIT_NAMES)
_TIME = struct.Struct(">ifii")
_FLOATS = struct.Struct(f">{N_VALUES}f")


class LiveLinkError(NfrError):
    """A UDP datagram that is not a Live Link Face packet."""


@dataclass(frozen=True)
class LiveLinkFrame:
    """One packet: who sent it, its timecode (frames at ``fps_num / fps_den``) and its 61 values."""

    device_id: str
    subject: str
    frame: int
    sub_frame: float
    fps_num: int
    fps_den: int
    values: tuple[float, ...] = field(repr=False)
    version: int = PACKET_VERSION

    @property
    def blendshapes(self) -> tuple[float, ...]:
        """The 52 blendshape weights, packet order (:data:`PACKET_NAMES`)."""
        return self.values[:N_SHAPES]

    @property
    def angles(self) -> tuple[float, ...]:
        """Head yaw/pitch/roll, left eye, right eye (radians), :data:`ANGLE_NAMES`."""
        return self.values[N_SHAPES:]

    @property
    def fps(self) -> float:
        """The timecode's frame rate (60 when the packet says nothing usable)."""
        return self.fps_num / self.fps_den if self.fps_num > 0 and self.fps_den > 0 else 60.0

    def timecode(self) -> str:
        """``HH:MM:SS:FF.fff`` as Live Link Face's CSV writes it (frame FF plus the sub-frame)."""
        rate = self.fps
        whole = max(int(round(rate)), 1)
        total_s, ff = divmod(max(self.frame, 0), whole)
        h, m, s = (total_s // 3600) % 24, (total_s // 60) % 60, total_s % 60
        sub = min(max(self.sub_frame, 0.0), 0.999)
        return f"{h:02d}:{m:02d}:{s:02d}:{ff:02d}.{min(int(round(sub * 1000)), 999):03d}"


def _string(data: bytes, pos: int, what: str) -> tuple[str, int]:
    if pos + 4 > len(data):
        raise LiveLinkError(f"Live Link packet: truncated before the {what} ({len(data)} bytes)")
    (n,) = struct.unpack_from(">i", data, pos)
    if n < 0 or pos + 4 + n > len(data) or n > 1024:
        raise LiveLinkError(f"Live Link packet: bad {what} length {n} ({len(data)} bytes)")
    raw = data[pos + 4:pos + 4 + n]
    try:
        return raw.decode("utf-8").rstrip("\0"), pos + 4 + n
    except UnicodeDecodeError:
        raise LiveLinkError(f"Live Link packet: the {what} is not UTF-8") from None


def parse_packet(data: bytes) -> LiveLinkFrame:
    """One UDP datagram -> :class:`LiveLinkFrame`; :class:`LiveLinkError` (one line) when malformed."""
    data = bytes(data)
    if not data:
        raise LiveLinkError("Live Link packet: empty datagram")
    version = data[0]
    device, pos = _string(data, 1, "device id")
    subject, pos = _string(data, pos, "subject name")
    need = pos + _TIME.size + 1
    if len(data) < need:
        raise LiveLinkError(f"Live Link packet: no frame time or values after the names ({len(data)} bytes)")
    frame, sub, num, den = _TIME.unpack_from(data, pos)
    count = data[pos + _TIME.size]
    if count != N_VALUES:
        raise LiveLinkError(f"Live Link packet: {count} values, expected {N_VALUES}")
    if len(data) != need + _FLOATS.size:
        raise LiveLinkError(f"Live Link packet: {len(data)} bytes, expected {need + _FLOATS.size} for {N_VALUES} values")
    values = _FLOATS.unpack_from(data, need)
    return LiveLinkFrame(device, subject, frame, sub, num, den, tuple(values), version)


def encode_packet(values, *, device_id: str = "00000000-0000-0000-0000-000000000000", subject: str = "nfrtool",
                  frame: int = 0, sub_frame: float = 0.0, fps_num: int = 60, fps_den: int = 1,
                  version: int = PACKET_VERSION) -> bytes:
    """The packet :func:`parse_packet` reads: ``values`` is 61 floats (or 52 blendshapes, angles 0), packet order."""
    vals = [float(v) for v in values]
    if len(vals) == N_SHAPES:
        vals += [0.0] * (N_VALUES - N_SHAPES)
    if len(vals) != N_VALUES:
        raise ValueError(f"encode_packet: {len(vals)} values, expected {N_SHAPES} or {N_VALUES}")
    dev, sub = device_id.encode("utf-8"), subject.encode("utf-8")
    return b"".join((bytes([version]), struct.pack(">i", len(dev)), dev, struct.pack(">i", len(sub)), sub,
                     _TIME.pack(frame, sub_frame, fps_num, fps_den), bytes([N_VALUES]), _FLOATS.pack(*vals)))


def csv_row_to_packet(row) -> list[float]:
    """A Live Link CSV row's 61 values (CSV order: ARKIT_NAMES then the angles) in packet order."""
    row = [float(v) for v in row]
    out = [0.0] * N_VALUES
    for csv_i, pkt_i in enumerate(CSV_FROM_PACKET):
        out[pkt_i] = row[csv_i]
    out[N_SHAPES:] = row[N_SHAPES:N_VALUES] if len(row) >= N_VALUES else [0.0] * (N_VALUES - N_SHAPES)
    return out


def swap_mouth_lr(values) -> tuple[float, ...]:
    """``values`` (packet order) with mouthLeft and mouthRight exchanged."""
    v = list(values)
    i, j = PACKET_NAMES.index("MouthLeft"), PACKET_NAMES.index("MouthRight")
    v[i], v[j] = v[j], v[i]
    return tuple(v)


def livelink_csv(frames: list[LiveLinkFrame]) -> str:
    """Frames as a Live Link Face CSV (the app's header and column order), which ``read_weights`` reads."""
    lines = [",".join(["Timecode", "BlendShapeCount", *ARKIT_NAMES, *ANGLE_NAMES])]
    for fr in frames:
        shapes = [fr.values[i] for i in CSV_FROM_PACKET]
        cells = [fr.timecode(), str(N_VALUES), *(f"{x:.8g}" for x in (*shapes, *fr.angles))]
        lines.append(",".join(cells))
    return "\n".join(lines) + "\n"
