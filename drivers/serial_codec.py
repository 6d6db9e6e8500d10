"""Codec of the toothscan serial protocol (docs/serial-protocol.md).

A frame is one ASCII line ``TAG SP BODY "*" CRC LF``: TAG five decimal digits, BODY a command
``Name(args)`` or a reply starting with ``&`` (ack), ``#`` (data), ``%`` (done) or ``!``
(error), CRC the CRC-32 (IEEE, as zlib) of the bytes before ``*`` in 8 upper-case hex digits.
Coordinates cross the line as int32 nanometres (1e-6 mm); unit normals as int32 × 1e-9.
Every decoder raises :class:`geometry.errors.BadInput` for anything that does not validate.
"""

from __future__ import annotations

import base64
import binascii
import re
import struct
from dataclasses import dataclass

import numpy as np

from toothscan.geometry.errors import BadInput

MAX_LINE = 2048  # bytes, terminator included
SAMPLE_RECORD = struct.Struct(">IHiii")  # seq mod 2**32, index, x, y, z (nm)
TARGET_RECORD = struct.Struct(">iiiiii")  # centre x, y, z (nm), normal x, y, z (1e-9)
MAX_SAMPLES_PER_FRAME = 32  # 32 * 18 bytes -> 768 base64 characters
MAX_TARGETS_PER_FRAME = 32  # 32 * 24 bytes -> 1024 base64 characters
NM_PER_MM = 1_000_000
NORMAL_SCALE = 1_000_000_000
SEQ_MOD = 1 << 32
INT32 = (-(1 << 31), (1 << 31) - 1)

REPLY_KINDS = "&#%!"
_TAG = re.compile(rb"\d{5}")
_CALL = re.compile(r"([A-Za-z][A-Za-z0-9]*)\((.*)\)")
_B64 = re.compile(r"[A-Za-z0-9+/]*={0,2}")
_NUMBER = re.compile(r"[-+]?(\d+(\.\d*)?|\.\d+)([eE][-+]?\d+)?")


@dataclass(frozen=True)
class Frame:
    """One validated line: ``tag`` 0..99999 and ``body`` (ASCII text, no CR/LF, no ``*``)."""

    tag: int
    body: str

    @property
    def kind(self) -> str:
        """'&', '#', '%', '!' for replies, 'C' for a command."""
        return self.body[0] if self.body[0] in REPLY_KINDS else "C"


def crc32_hex(data: bytes) -> bytes:
    """CRC-32 (zlib polynomial) of ``data`` as 8 upper-case hex digits."""
    return b"%08X" % (binascii.crc32(data) & 0xFFFFFFFF)


def encode_frame(tag: int, body: str) -> bytes:
    """Encode one frame; raises BadInput for a tag outside 0..99999 or a body that cannot go."""
    if not 0 <= tag <= 99999:
        raise BadInput(f"frame tag {tag} outside 0..99999")
    raw = body.encode("ascii", errors="strict") if body.isascii() else None
    if not raw or b"*" in raw or any(c < 0x20 or c > 0x7E for c in raw):
        raise BadInput(f"frame body {body[:40]!r} is empty or not printable ASCII")
    head = b"%05d %s" % (tag, raw)
    frame = head + b"*" + crc32_hex(head) + b"\n"
    if len(frame) > MAX_LINE:
        raise BadInput(f"frame of {len(frame)} bytes is longer than {MAX_LINE}")
    return frame


def decode_frame(line: bytes) -> Frame:
    """Validate one received line (with or without its LF / CRLF) and return the frame."""
    if len(line) > MAX_LINE:
        raise BadInput(f"line of {len(line)} bytes is longer than {MAX_LINE}")
    line = line.rstrip(b"\n").rstrip(b"\r")
    star = line.rfind(b"*")
    if star < 7 or len(line) - star != 9:
        raise BadInput("frame has no '*' followed by an 8-digit checksum")
    head, crc = line[:star], line[star + 1 :]
    if crc != crc32_hex(head):
        raise BadInput(f"frame checksum {crc!r} does not match {crc32_hex(head)!r}")
    if not _TAG.fullmatch(head[:5]) or head[5:6] != b" ":
        raise BadInput("frame does not start with a 5-digit tag and a space")
    body = head[6:]
    if not body or any(c < 0x20 or c > 0x7E for c in body):
        raise BadInput("frame body is empty or not printable ASCII")
    return Frame(int(head[:5]), body.decode("ascii"))


# --- arguments ---------------------------------------------------------------------------


def format_args(*args: object) -> str:
    """Format call arguments: ints, floats (repr, exact round trip), quoted strings, b64 bytes."""
    out = []
    for a in args:
        if isinstance(a, bytes):
            out.append(base64.b64encode(a).decode("ascii"))
        elif isinstance(a, str):
            if '"' in a or "\\" in a or not a.isprintable() or not a.isascii():
                raise BadInput(f"string argument {a[:40]!r} has a quote, backslash or non-ASCII")
            out.append(f'"{a}"')
        elif isinstance(a, bool):
            out.append("1" if a else "0")
        elif isinstance(a, int | np.integer):
            out.append(str(int(a)))
        elif isinstance(a, float | np.floating):
            if not np.isfinite(a):
                raise BadInput(f"number argument {a} is not finite")
            out.append(repr(float(a)))
        else:
            raise BadInput(f"argument of type {type(a).__name__} cannot be sent")
    return ",".join(out)


def call(name: str, *args: object) -> str:
    """Body of a command or data reply ``Name(arg,...)``."""
    return f"{name}({format_args(*args)})"


def parse_call(text: str) -> tuple[str, list[str]]:
    """Split ``Name(a,b,"c")`` into the name and raw argument strings (quotes kept)."""
    m = _CALL.fullmatch(text)
    if not m:
        raise BadInput(f"{text[:40]!r} is not of the form Name(args)")
    inner = m.group(2)
    args: list[str] = []
    i = 0
    while i < len(inner):
        if inner[i] == '"':
            end = inner.find('"', i + 1)
            if end < 0:
                raise BadInput(f"unterminated string in {text[:40]!r}")
            args.append(inner[i : end + 1])
            i = end + 1
        else:
            end = inner.find(",", i)
            end = len(inner) if end < 0 else end
            if end == i:
                raise BadInput(f"empty argument in {text[:40]!r}")
            args.append(inner[i:end])
            i = end
        if i < len(inner):
            if inner[i] != ",":
                raise BadInput(f"expected ',' in {text[:40]!r}")
            i += 1
            if i == len(inner):
                raise BadInput(f"trailing ',' in {text[:40]!r}")
    return m.group(1), args


def arg_int(raw: str, name: str, lo: int = 0, hi: int = SEQ_MOD - 1) -> int:
    """An integer argument in lo..hi."""
    if not re.fullmatch(r"-?\d{1,12}", raw):
        raise BadInput(f"{name} {raw[:20]!r} is not an integer")
    value = int(raw)
    if not lo <= value <= hi:
        raise BadInput(f"{name} {value} outside {lo}..{hi}")
    return value


def arg_float(raw: str, name: str) -> float:
    """A finite decimal argument."""
    if not _NUMBER.fullmatch(raw):
        raise BadInput(f"{name} {raw[:20]!r} is not a number")
    value = float(raw)
    if not np.isfinite(value):
        raise BadInput(f"{name} {raw[:20]!r} is not finite")
    return value


def arg_str(raw: str, name: str) -> str:
    """A double-quoted string argument."""
    if len(raw) < 2 or raw[0] != '"' or raw[-1] != '"':
        raise BadInput(f"{name} {raw[:20]!r} is not a quoted string")
    return raw[1:-1]


def arg_b64(raw: str, name: str, record: int) -> bytes:
    """A base64 argument whose decoded length is a positive multiple of ``record`` bytes."""
    if not _B64.fullmatch(raw) or len(raw) % 4:
        raise BadInput(f"{name} is not base64")
    data = base64.b64decode(raw, validate=True)
    if not data or len(data) % record:
        raise BadInput(f"{name} holds {len(data)} bytes, not a multiple of {record}")
    return data


def expect_args(args: list[str], n: int, name: str) -> None:
    if len(args) != n:
        raise BadInput(f"{name} takes {n} arguments, got {len(args)}")


# --- samples and targets -----------------------------------------------------------------


def mm_to_nm(values: np.ndarray, what: str) -> np.ndarray:
    """mm -> int64 nm, rounded; BadInput if any value is not finite or overflows int32."""
    v = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(v)):
        raise BadInput(f"{what} has values that are not finite")
    nm = np.rint(v * NM_PER_MM).astype(np.int64)
    if nm.size and (nm.min() < INT32[0] or nm.max() > INT32[1]):
        raise BadInput(f"{what} outside ±2147 mm")
    return nm


def pack_samples(seq: np.ndarray, index: np.ndarray, xyz: np.ndarray) -> bytes:
    """Pack samples (seq int, index 0..65535, xyz mm (k, 3)) into 18-byte records."""
    nm = mm_to_nm(xyz, "sample xyz").reshape(-1, 3)
    index = np.asarray(index, dtype=np.int64)
    if index.size and (index.min() < 0 or index.max() > 0xFFFF):
        raise BadInput("sample index outside 0..65535")
    rec = np.empty(len(nm), dtype=[("s", ">u4"), ("i", ">u2"), ("xyz", ">i4", 3)])
    rec["s"] = np.asarray(seq, dtype=np.int64) % SEQ_MOD
    rec["i"] = index
    rec["xyz"] = nm
    return rec.tobytes()


def unpack_samples(data: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`pack_samples`: (seq mod 2**32 int64, index int32, xyz mm float)."""
    if not data or len(data) % SAMPLE_RECORD.size:
        raise BadInput(f"sample data of {len(data)} bytes is not a multiple of 18")
    rec = np.frombuffer(data, dtype=[("s", ">u4"), ("i", ">u2"), ("xyz", ">i4", 3)])
    return (
        rec["s"].astype(np.int64),
        rec["i"].astype(np.int32),
        rec["xyz"].astype(np.float64) / NM_PER_MM,
    )


def pack_targets(centres: np.ndarray, normals: np.ndarray) -> bytes:
    """Pack probe-centre targets (mm) and unit normals into 24-byte records."""
    c = mm_to_nm(centres, "probe centres").reshape(-1, 3)
    n = np.asarray(normals, dtype=float).reshape(-1, 3)
    if len(n) != len(c) or not np.all(np.isfinite(n)) or np.abs(n).max(initial=0) > 1.0 + 1e-9:
        raise BadInput("normals must be finite unit vectors, one per target")
    rec = np.empty((len(c), 6), dtype=">i4")
    rec[:, :3] = c
    rec[:, 3:] = np.clip(np.rint(n * NORMAL_SCALE), INT32[0], INT32[1])
    return rec.tobytes()


def unpack_targets(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`pack_targets`: (centres mm (k, 3), normals (k, 3))."""
    if not data or len(data) % TARGET_RECORD.size:
        raise BadInput(f"target data of {len(data)} bytes is not a multiple of 24")
    rec = np.frombuffer(data, dtype=">i4").reshape(-1, 6).astype(np.float64)
    return rec[:, :3] / NM_PER_MM, rec[:, 3:] / NORMAL_SCALE


def quantize_targets(centres: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The targets exactly as the instrument receives them (nm and 1e-9 grids)."""
    return unpack_targets(pack_targets(centres, normals))


def samples_body(seq: np.ndarray, index: np.ndarray, xyz: np.ndarray) -> str:
    """Data reply ``# S <base64 records>``."""
    return "# S " + base64.b64encode(pack_samples(seq, index, xyz)).decode("ascii")


def parse_samples_body(body: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parse a ``# S`` data reply body."""
    if not body.startswith("# S "):
        raise BadInput("data reply is not a sample frame '# S ...'")
    return unpack_samples(arg_b64(body[4:], "sample frame", SAMPLE_RECORD.size))


def unwrap_seq(seq32: np.ndarray, near: int) -> np.ndarray:
    """Extend seq mod 2**32 to the full sequence numbers closest to ``near``."""
    base = near - (near % SEQ_MOD)
    full = base + np.asarray(seq32, dtype=np.int64)
    full = np.where(full - near > SEQ_MOD // 2, full - SEQ_MOD, full)
    return np.where(near - full > SEQ_MOD // 2, full + SEQ_MOD, full)
