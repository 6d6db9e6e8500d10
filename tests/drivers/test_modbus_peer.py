"""Our Modbus driver against an independent instrument: a pymodbus server written from
docs/modbus-map.md alone (nothing from drivers/ or simulator/ is imported here).

The peer measures each target as target − 0.002 mm · normal, instantly.
"""

from __future__ import annotations

import asyncio
import struct
import threading

import numpy as np
import pytest
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from toothscan.drivers import open_instrument
from toothscan.drivers.instrument import InstrumentAlarm


def s32(values) -> list[int]:
    """int32 -> registers, high word first (docs: "ABCD")."""
    return list(struct.unpack(f">{2 * len(values)}H", struct.pack(f">{len(values)}i", *values)))


def from_s32(regs) -> list[int]:
    return list(struct.unpack(f">{len(regs) // 2}i", struct.pack(f">{len(regs)}H", *regs)))


def text(s: str, n: int) -> list[int]:
    raw = s.encode().ljust(2 * n, b"\0")
    return [raw[i] << 8 | raw[i + 1] for i in range(0, 2 * n, 2)]


class PeerInstrument:
    """Register image of docs/modbus-map.md, kept in two Python lists."""

    def __init__(self) -> None:
        self.ir = [0] * 37864
        self.ir[0:2] = [0x5453, 1]
        self.ir[2:18] = text("peer-gmi", 16)
        self.ir[18:26] = text("9.9", 8)
        self.ir[26:34] = text("PEER-1", 8)
        self.ir[34:42] = text("toothscan-mb/1", 8)
        self.ir[42:46] = [0, 4096, 9, 2048]
        self.ir[120:122] = s32([1_000_000])
        self.seq = 5000  # next sample sequence number

    async def action(self, fc, start, address, count, regs, values):
        if fc == 4:
            regs[address - start : address - start + count] = self.ir[address : address + count]
        elif fc == 16 and address == 0:
            self.command(values, regs)
        return None

    def command(self, values, holding) -> None:
        code, token, args = values[0], values[1], list(values[2:]) + [0] * 12
        if token == self.ir[130]:
            return
        self.ir[130:133] = [token, 2, 0]
        if code == 1:  # HOME
            self.ir[101] = 1
        elif code == 3:  # SCAN_LINE
            line = args[0] << 16 | args[1]
            n = args[2] << 16 | args[3]
            t = np.array(from_s32(holding[1000 : 1000 + 12 * n]), dtype=float).reshape(n, 6)
            if not self.ir[101]:
                self.ir[100], self.ir[102], self.ir[103:119] = 3, 100, text("not homed", 16)
                self.ir[130:133] = [token, 3, 100]
                self.ir[140:144] = [line >> 16, line & 0xFFFF, 5, 0]
                return
            xyz_nm = np.rint(t[:, :3] - 2000 * t[:, 3:] / 1e9).astype(int)  # 0.002 mm = 2000 nm
            first = self.seq
            for j in range(n):
                slot = 1000 + 9 * (self.seq % 4096)
                self.ir[slot : slot + 9] = [self.seq >> 16, self.seq & 0xFFFF, j] + s32(
                    xyz_nm[j].tolist())
                self.seq += 1
            last = self.seq - 1
            self.ir[140:154] = ([line >> 16, line & 0xFFFF, 3, 0, n >> 16, n & 0xFFFF,
                                 n >> 16, n & 0xFFFF, first >> 16, first & 0xFFFF,
                                 last >> 16, last & 0xFFFF, self.seq >> 16, self.seq & 0xFFFF])


@pytest.fixture
def peer():
    inst = PeerInstrument()
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()

    async def start():
        bits = [False] * 16
        device = SimDevice(id=1, action=inst.action, simdata=(
            [SimData(0, values=bits, datatype=DataType.BITS)],
            [SimData(0, values=bits, datatype=DataType.BITS)],
            [SimData(0, count=1000 + 12 * 2048, values=0, datatype=DataType.REGISTERS)],
            [SimData(0, count=37864, values=0, datatype=DataType.REGISTERS)]))
        server = ModbusTcpServer(device, address=("127.0.0.1", 0))
        await server.serve_forever(background=True)
        return server

    server = asyncio.run_coroutine_threadsafe(start(), loop).result(5)
    port = server.transport.sockets[0].getsockname()[1]
    yield inst, f"modbus+tcp://127.0.0.1:{port}?unit=1&timeout=1"
    asyncio.run_coroutine_threadsafe(server.shutdown(), loop).result(5)
    loop.call_soon_threadsafe(loop.stop)
    thread.join(timeout=5)
    loop.close()


def test_driver_identifies_homes_and_scans_an_independent_server(peer):
    inst_model, url = peer
    c = np.array([[100.0, 5.0, -30.0], [100.5, 5.5, -30.25], [101.0, 6.0, -30.5]])
    n = np.tile([0.6, 0.0, 0.8], (3, 1))
    with open_instrument(url) as inst:
        ident = inst.identify()
        assert (ident.model, ident.firmware, ident.serial_number, ident.probe_radius) == (
            "peer-gmi", "9.9", "PEER-1", 1.0)
        with pytest.raises(InstrumentAlarm) as info:
            list(inst.scan_line(4, c, n))
        assert info.value.code == 100 and info.value.text == "not homed"
        inst.home()
        assert inst.status().homed
        batches = list(inst.scan_line(4, c, n))
    seq = np.concatenate([b.seq for b in batches])
    xyz = np.concatenate([b.xyz for b in batches])
    assert seq.tolist() == [5000, 5001, 5002]
    assert np.concatenate([b.index for b in batches]).tolist() == [0, 1, 2]
    np.testing.assert_allclose(xyz, c - 0.002 * n, atol=1e-6)
