"""The toothscan Modbus register map (docs/modbus-map.md): addresses, codes and encodings.

All addresses are 0-based protocol addresses. 32-bit values take two registers, high word
first (big-endian word and byte order, "ABCD"). Lengths are mm as int32 nanometres (1e-6 mm);
unit normals as int32 × 1e-9; strings ASCII, two characters per register, high byte first,
NUL-padded. Shared by the Modbus driver and the simulator's Modbus server.
"""

from __future__ import annotations

import numpy as np

from toothscan.geometry.errors import BadInput

MAGIC = 0x5453  # "TS"
MAP_VERSION = 1
PROTOCOL = "toothscan-mb/1"  # fits IR 34..41

# input registers: identity
IR_MAGIC, IR_VERSION = 0, 1
IR_MODEL, IR_FIRMWARE, IR_SERIAL, IR_PROTOCOL = 2, 18, 26, 34  # 16, 8, 8, 8 registers
IR_RING_SLOTS, IR_RECORD_REGS, IR_MAX_TARGETS = 42, 44, 45
IDENTITY_REGS = 46
# input registers: status
IR_STATE, IR_FLAGS, IR_ALARM_CODE, IR_ALARM_TEXT = 100, 101, 102, 103  # text: 16 registers
IR_RADIUS, IR_POSITION = 120, 122  # int32 nm; 3 × int32 nm
IR_CMD_TOKEN, IR_CMD_RESULT, IR_CMD_ERROR = 130, 131, 132
IR_LINE, LINE_REGS = 140, 14  # line block: see LINE_FIELDS
IR_POINT = 160  # probe point: seq u32, x, y, z int32 nm
STATUS_BASE, STATUS_REGS = 100, 68  # 100..167, read in one request


def _in_status(address: int, n: int) -> slice:
    return slice(address - STATUS_BASE, address - STATUS_BASE + n)


# the status block as slices of its 68 registers
S_STATE, S_FLAGS, S_ALARM_CODE = (a - STATUS_BASE for a in (IR_STATE, IR_FLAGS, IR_ALARM_CODE))
S_ALARM_TEXT = _in_status(IR_ALARM_TEXT, 16)
S_RADIUS = _in_status(IR_RADIUS, 2)
S_POSITION = _in_status(IR_POSITION, 6)
S_COMMAND = _in_status(IR_CMD_TOKEN, 3)  # token, result, error
S_LINE = _in_status(IR_LINE, LINE_REGS)
S_POINT = _in_status(IR_POINT, 8)  # seq u32, x, y, z int32 nm
# input registers: sample ring
IR_RING = 1000
RING_SLOTS = 4096
RECORD_REGS = 9  # seq u32, index u16, x, y, z int32 nm
MAX_READ = 125  # registers per read request (Modbus limit)
RECORDS_PER_READ = MAX_READ // RECORD_REGS  # 13
EMPTY_SEQ = 0xFFFFFFFF

# holding registers
HR_COMMAND, HR_TOKEN, HR_ARGS = 0, 1, 2  # args: 12 registers
HR_TARGETS = 1000
TARGET_REGS = 12  # centre x, y, z int32 nm; normal x, y, z int32 × 1e-9
MAX_TARGETS = 2048
MAX_WRITE = 123  # registers per write request (Modbus limit)
TARGETS_PER_WRITE = MAX_WRITE // TARGET_REGS  # 10

CMD_HOME, CMD_SET_PROBE, CMD_SCAN_LINE, CMD_PROBE_POINT, CMD_ABORT = 1, 2, 3, 4, 5
FLAG_HOMED, FLAG_BUSY = 1, 2  # bits of IR 101
RESULT_NONE, RESULT_RUNNING, RESULT_DONE, RESULT_ERROR = 0, 1, 2, 3
STATES = ("idle", "moving", "scanning", "alarm")
LINE_STATES = ("none", "loaded", "scanning", "done", "aborted", "alarm", "failed")
# line block at IR_LINE: field -> register offset (u32 each, but state: u16)
LINE_FIELDS = {"line_id": 0, "state": 2, "n_targets": 4, "produced": 6, "first_seq": 8,
               "last_seq": 10, "head": 12}

NM_PER_MM = 1_000_000
NORMAL_SCALE = 1_000_000_000


def u32_to_regs(v: int) -> list[int]:
    """Unsigned 32-bit value -> [high, low]."""
    v = int(v) & 0xFFFFFFFF
    return [v >> 16, v & 0xFFFF]


def i32_to_regs(values: np.ndarray) -> list[int]:
    """int32 values -> registers, high word first."""
    a = np.asarray(values, dtype=np.int64)
    if a.size and (a.min() < -(1 << 31) or a.max() > (1 << 31) - 1):
        raise BadInput("value outside the int32 range of the register map")
    return np.asarray(a, dtype=">i4").view(">u2").astype(int).tolist()


def regs_to_i32(regs: list[int] | np.ndarray) -> np.ndarray:
    """Registers (high word first) -> int32 values (int64 array)."""
    r = np.asarray(regs, dtype=np.int64)
    if len(r) % 2:
        raise BadInput("odd number of registers for 32-bit values")
    return np.asarray(r.astype(">u2").view(">i4"), dtype=np.int64)


def regs_to_u32(regs: list[int] | np.ndarray) -> np.ndarray:
    """Registers (high word first) -> unsigned 32-bit values (int64 array)."""
    r = np.asarray(regs, dtype=np.int64).reshape(-1, 2)
    return (r[:, 0] << 16) | r[:, 1]


def mm_to_regs(values: np.ndarray) -> list[int]:
    """Lengths, mm -> int32 nm registers."""
    v = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(v)):
        raise BadInput("length is not finite")
    return i32_to_regs(np.rint(v * NM_PER_MM))


def regs_to_mm(regs: list[int] | np.ndarray) -> np.ndarray:
    """int32 nm registers -> mm."""
    return regs_to_i32(regs) / NM_PER_MM


def str_to_regs(text: str, n_regs: int) -> list[int]:
    """ASCII text -> n_regs registers (2 characters each, high byte first, NUL-padded)."""
    raw = text.encode("ascii", errors="replace")[: 2 * n_regs].ljust(2 * n_regs, b"\0")
    return [raw[i] << 8 | raw[i + 1] for i in range(0, len(raw), 2)]


def regs_to_str(regs: list[int]) -> str:
    """Inverse of :func:`str_to_regs` (stops at the first NUL)."""
    raw = b"".join(bytes([r >> 8 & 0xFF, r & 0xFF]) for r in regs)
    return raw.split(b"\0", 1)[0].decode("ascii", errors="replace")


def target_regs(centres: np.ndarray, normals: np.ndarray) -> list[int]:
    """Targets (k, 3) mm and unit normals (k, 3) -> k × 12 registers."""
    c = np.asarray(centres, dtype=float).reshape(-1, 3)
    n = np.asarray(normals, dtype=float).reshape(-1, 3)
    if len(c) != len(n) or not np.all(np.isfinite(n)) or np.abs(n).max(initial=0) > 1 + 1e-9:
        raise BadInput("normals must be finite unit vectors, one per target")
    if not np.all(np.isfinite(c)):
        raise BadInput("probe centres must be finite")
    rec = np.empty((len(c), 6), dtype=np.int64)
    rec[:, :3] = np.rint(c * NM_PER_MM)
    rec[:, 3:] = np.clip(np.rint(n * NORMAL_SCALE), -(1 << 31), (1 << 31) - 1)
    return i32_to_regs(rec.ravel())


def regs_to_targets(regs: list[int] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`target_regs`: (centres mm, normals)."""
    v = regs_to_i32(regs).reshape(-1, 6).astype(float)
    return v[:, :3] / NM_PER_MM, v[:, 3:] / NORMAL_SCALE


def record_regs(seq: int, index: int, xyz: np.ndarray) -> list[int]:
    """One ring record (9 registers)."""
    return u32_to_regs(seq) + [int(index) & 0xFFFF] + mm_to_regs(np.asarray(xyz).ravel()[:3])


def regs_to_records(regs: list[int] | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """k × 9 registers -> (seq u32, index, xyz mm (k, 3))."""
    r = np.asarray(regs, dtype=np.int64).reshape(-1, RECORD_REGS)
    seq = (r[:, 0] << 16) | r[:, 1]
    xyz = regs_to_i32(r[:, 3:].ravel()).reshape(-1, 3) / NM_PER_MM
    return seq, r[:, 2].astype(np.int32), xyz


def slot_address(seq: int) -> int:
    """Input-register address of the ring slot holding sample ``seq``."""
    return IR_RING + (int(seq) % RING_SLOTS) * RECORD_REGS
