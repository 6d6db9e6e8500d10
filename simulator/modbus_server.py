"""Serves the toothscan Modbus register map (docs/modbus-map.md) for a simulated instrument.

Built on pymodbus's current server API: a :class:`pymodbus.simulator.SimDevice` per server
whose ``action=`` hook answers the input registers from the instrument's state, runs the
commands written to the holding registers, and injects the transport faults ``delay``
(in the hook), ``drop``, ``disconnect`` and, on RTU only, ``corrupt`` (on the outgoing
frame). Each connection's requests go through :class:`_Handler`: only function codes 3, 4,
6 and 16 and only the server's unit id are served, and the connection is known to the hook,
so the one-controlling-client rule holds (:class:`~simulator.server_links.Controller`: while a
motion runs, commands and target uploads from another connection get exception 6). Requests
outside the map's blocks get exception 2 (docs/modbus-map.md, "Requests and exceptions").
The asyncio servers run on one background thread; everything binds 127.0.0.1 unless told
otherwise, and :meth:`ModbusSimServer.stop` releases every port.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from contextvars import ContextVar
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymodbus import FramerType
from pymodbus.constants import ExcCodes
from pymodbus.pdu import ExceptionResponse
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.server.requesthandler import ServerRequestHandler
from pymodbus.simulator import DataType, SimData, SimDevice

from toothscan.drivers import modbus_map as mm
from toothscan.geometry.errors import BadInput
from toothscan.simulator.faults import FaultConfig
from toothscan.simulator.instrument import SimAborted, SimAlarm, SimInstrument
from toothscan.simulator.server_links import Controller

logging.getLogger("pymodbus").addHandler(logging.NullHandler())  # no last-resort stderr noise

E_ABORTED, E_INTERNAL = 8, 9
DEAD_S = 0.1  # s a serial line stays dead after a "disconnect" fault
IR_SIZE = mm.IR_RING + mm.RING_SLOTS * mm.RECORD_REGS
HR_SIZE = mm.HR_TARGETS + mm.MAX_TARGETS * mm.TARGET_REGS
COMMAND_REGS = mm.HR_ARGS + 12  # HR 0..13: code, token, 12 arguments
FUNCTION_CODES = (3, 4, 6, 16)
IR_BLOCKS = ((mm.IR_MAGIC, mm.IDENTITY_REGS), (mm.STATUS_BASE, mm.STATUS_REGS),
             (mm.IR_RING, IR_SIZE - mm.IR_RING))
HR_BLOCKS = ((mm.HR_COMMAND, COMMAND_REGS), (mm.HR_TARGETS, HR_SIZE - mm.HR_TARGETS))
UNIT_TOLERANCE = 1e-6  # |normal| of a target may differ from 1 by this much
_CLIENT: ContextVar[object | None] = ContextVar("toothscan_modbus_client", default=None)
"""The connection whose request the hook is answering (set by :class:`_Handler`)."""


def in_block(blocks: tuple[tuple[int, int], ...], address: int, count: int) -> bool:
    """Whether registers address..address+count-1 lie inside one of ``blocks``."""
    return any(base <= address and address + count <= base + size for base, size in blocks)


@dataclass
class _LineState:
    line_id: int = 0
    state: str = "none"
    n_targets: int = 0
    produced: int = 0
    first_seq: int = 0
    last_seq: int = 0


class ModbusInstrumentState:
    """The simulated instrument behind the register map; shared by all its Modbus servers."""

    def __init__(self, instrument: SimInstrument, faults: FaultConfig | None = None) -> None:
        self.inst = instrument
        self.faults = faults
        self._lock = threading.Lock()
        self.ring_seq = np.full(mm.RING_SLOTS, mm.EMPTY_SEQ, dtype=np.int64)
        self.ring_index = np.zeros(mm.RING_SLOTS, dtype=np.int64)
        self.ring_xyz = np.zeros((mm.RING_SLOTS, 3))
        self.head = 0  # scan samples written to the ring so far
        self.line = _LineState()
        self.token = 0
        self.result = mm.RESULT_NONE
        self.error = 0
        self.point = (0, np.zeros(3))
        self._worker: threading.Thread | None = None
        self.controller = Controller()  # the connection whose motion runs
        ident = instrument.identify()
        self._identity = (
            [mm.MAGIC, mm.MAP_VERSION] + mm.str_to_regs(ident.model, 16)
            + mm.str_to_regs(ident.firmware, 8) + mm.str_to_regs(ident.serial_number, 8)
            + mm.str_to_regs(mm.PROTOCOL, 8) + mm.u32_to_regs(mm.RING_SLOTS)
            + [mm.RECORD_REGS, mm.MAX_TARGETS])

    # --- register reads -------------------------------------------------------------------

    def status_regs(self) -> list[int]:
        """Input registers 100..167."""
        s = self.inst.status()
        busy = self.busy()
        regs = [0] * mm.STATUS_REGS
        state = mm.STATES.index(s.state) if s.state in mm.STATES else 0
        regs[mm.S_STATE] = state
        regs[mm.S_FLAGS] = int(s.homed) | int(busy) << 1
        regs[mm.S_ALARM_CODE] = int(s.alarm_code)
        regs[mm.S_ALARM_TEXT] = mm.str_to_regs(s.alarm_text, 16)
        regs[mm.S_RADIUS] = mm.mm_to_regs([s.probe_radius])
        regs[mm.S_POSITION] = mm.mm_to_regs(np.asarray(s.position))
        regs[mm.S_COMMAND] = [self.token, self.result, self.error]
        ln = self.line
        lb = (mm.u32_to_regs(ln.line_id) + [mm.LINE_STATES.index(ln.state), 0]
              + mm.u32_to_regs(ln.n_targets) + mm.u32_to_regs(ln.produced)
              + mm.u32_to_regs(ln.first_seq) + mm.u32_to_regs(ln.last_seq)
              + mm.u32_to_regs(self.head))
        regs[mm.S_LINE] = lb
        seq, xyz = self.point
        regs[mm.S_POINT] = mm.u32_to_regs(seq) + mm.mm_to_regs(xyz)
        return regs

    def fill_input(self, regs: list[int], start: int, address: int, count: int) -> None:
        """Write the current values of input registers address..address+count-1 into regs."""
        end = address + count
        for base, values in ((0, self._identity), (mm.STATUS_BASE, None)):
            size = len(self._identity) if values is not None else mm.STATUS_REGS
            lo, hi = max(address, base), min(end, base + size)
            if lo < hi:
                values = values if values is not None else self.status_regs()
                regs[lo - start : hi - start] = values[lo - base : hi - base]
        lo, hi = max(address, mm.IR_RING), min(end, IR_SIZE)
        if lo < hi:
            s0 = (lo - mm.IR_RING) // mm.RECORD_REGS
            s1 = (hi - mm.IR_RING + mm.RECORD_REGS - 1) // mm.RECORD_REGS
            with self._lock:
                seq = self.ring_seq[s0:s1].copy()
                idx = self.ring_index[s0:s1].copy()
                xyz = self.ring_xyz[s0:s1].copy()
            rec = np.empty((s1 - s0, mm.RECORD_REGS), dtype=np.int64)
            rec[:, 0], rec[:, 1], rec[:, 2] = seq >> 16, seq & 0xFFFF, idx & 0xFFFF
            rec[:, 3:] = np.asarray(mm.mm_to_regs(xyz.ravel())).reshape(-1, 6)
            flat = rec.ravel().tolist()
            off = mm.IR_RING + s0 * mm.RECORD_REGS
            regs[lo - start : hi - start] = flat[lo - off : hi - off]

    # --- commands -------------------------------------------------------------------------

    def busy(self) -> bool:
        """Whether a motion command runs (its result, 131, still reads 1: a host that saw
        it end may send the next command at once)."""
        return self.result == mm.RESULT_RUNNING

    def refuses(self, client: object) -> bool:
        """Whether a motion of another connection runs (one controlling client)."""
        if not self.busy():
            self.controller.release(self.controller.holder)
            return False
        return self.controller.refuses(client)

    def command(self, values: list[int], holding: list[int], start: int,
                client: object = None) -> ExcCodes | None:
        """A write to HR 0: run the command unless its token was accepted (ABORT takes no
        token: the aborted command keeps its token, result 3, error 8)."""
        if len(values) < 2:
            return ExcCodes.ILLEGAL_VALUE
        code, token = values[0], values[1]
        args = (list(values[2:]) + [0] * 12)[:12]
        if token == 0:
            return ExcCodes.ILLEGAL_VALUE
        if token == self.token and code != mm.CMD_ABORT:
            return None  # a re-sent command (maybe on a new connection): not run again
        if self.refuses(client):
            return ExcCodes.DEVICE_BUSY
        if code == mm.CMD_ABORT:
            self.inst.abort()
            return None
        if self.busy():
            return ExcCodes.DEVICE_BUSY
        try:
            job = self._job(code, args, holding, start)
        except (BadInput, ValueError):
            return ExcCodes.ILLEGAL_VALUE
        if job is None:
            self._accept(token, mm.RESULT_DONE)
            return None
        self._accept(token, mm.RESULT_RUNNING)
        self.controller.release(self.controller.holder)
        self.controller.claim(client)
        self._worker = threading.Thread(target=self._run, args=(job,), daemon=True,
                                        name="modbus-motion")
        self._worker.start()
        return None

    def _accept(self, token: int, result: int) -> None:
        self.token, self.result, self.error = token, result, 0

    def _job(self, code: int, args: list[int], holding: list[int], start: int):
        """Validate a command; returns the motion to run on the worker (None if done)."""
        if code == mm.CMD_HOME:
            return self.inst.home_axes
        if code == mm.CMD_SET_PROBE:
            self.inst.set_probe(float(mm.regs_to_mm(args[0:2])[0]))
            return None
        if code == mm.CMD_SCAN_LINE:
            line_id = int(mm.regs_to_u32(args[0:2])[0])
            n = int(mm.regs_to_u32(args[2:4])[0])
            if not 1 <= n <= mm.MAX_TARGETS:
                raise BadInput(f"line of {n} targets")
            base = mm.HR_TARGETS - start
            c, a = mm.regs_to_targets(holding[base : base + n * mm.TARGET_REGS])
            _check_unit(a)
            self.line = _LineState(line_id, "scanning", n)
            return lambda: self._scan(line_id, c, a)
        if code == mm.CMD_PROBE_POINT:
            c, a = mm.regs_to_targets(args)
            _check_unit(a)
            return lambda: self._probe(c[0], a[0])
        raise BadInput(f"unknown command {code}")

    def _scan(self, line_id: int, centres: np.ndarray, normals: np.ndarray) -> None:
        for seq, index, xyz in self.inst.scan_samples(line_id, centres, normals):
            slot = int(seq) % mm.RING_SLOTS
            with self._lock:
                self.ring_seq[slot] = int(seq) % (1 << 32)
                self.ring_index[slot] = int(index)
                self.ring_xyz[slot] = xyz
                self.head += 1
                ln = self.line
                if ln.produced == 0:
                    ln.first_seq = int(seq) % (1 << 32)
                ln.last_seq = int(seq) % (1 << 32)
                ln.produced += 1

    def _probe(self, centre: np.ndarray, normal: np.ndarray) -> None:
        seq, xyz = self.inst.probe_sample(centre, normal)
        self.point = (int(seq) % (1 << 32), np.asarray(xyz, dtype=float))

    def _run(self, job: Any) -> None:
        try:
            job()
            self.result = mm.RESULT_DONE  # first: a host that sees the line done may go on
            if self.line.state == "scanning":
                self.line.state = "done"
        except SimAlarm as exc:
            self._fail("alarm", exc.code)
        except SimAborted:
            self._fail("aborted", E_ABORTED)
        except Exception:  # noqa: BLE001 - reported through the result registers
            self._fail("failed", E_INTERNAL)

    def _fail(self, line_state: str, code: int) -> None:
        if self.line.state == "scanning":
            self.line.state = line_state
        self.error, self.result = code, mm.RESULT_ERROR

    def stop(self) -> None:
        try:
            self.inst.abort()
        finally:
            if self._worker is not None:
                self._worker.join(timeout=5)

    # --- pymodbus hooks -------------------------------------------------------------------

    def device(self, unit: int) -> SimDevice:
        """A SimDevice with this state behind its registers (one per server)."""

        async def action(fc: int, start: int, address: int, count: int,
                         regs: list[int], values: Any) -> ExcCodes | None:
            f = self.faults
            if f is not None and f.draw("delay"):
                await asyncio.sleep(f.delay_s)
            if fc == 4:
                if not in_block(IR_BLOCKS, address, count):
                    return ExcCodes.ILLEGAL_ADDRESS
                self.fill_input(regs, start, address, count)
                return None
            if not in_block(HR_BLOCKS, address, count):
                return ExcCodes.ILLEGAL_ADDRESS
            if fc == 3:
                return None
            client = _CLIENT.get()
            if address < mm.HR_TARGETS:  # the command block: one write of the whole command
                if fc != 16 or address != mm.HR_COMMAND:
                    return ExcCodes.ILLEGAL_ADDRESS
                return self.command(list(values), regs, start, client)
            return ExcCodes.DEVICE_BUSY if self.refuses(client) else None

        return SimDevice(
            id=unit,
            simdata=(
                [SimData(0, values=[False] * 16, datatype=DataType.BITS, readonly=True)],
                [SimData(0, values=[False] * 16, datatype=DataType.BITS, readonly=True)],
                [SimData(0, count=HR_SIZE, values=0, datatype=DataType.REGISTERS)],
                [SimData(0, count=IR_SIZE, values=0, datatype=DataType.REGISTERS,
                         readonly=True)],
            ),
            action=action,
        )

    def tracer(self, corrupt: bool, line: bool = False):
        """trace_packet hook: drop, disconnect and (RTU) corrupt outgoing frames.

        ``line``: a serial line, which has no connection to close: a disconnect makes it
        dead (no replies) for DEAD_S seconds instead.
        """
        server_box: list[Any] = []
        dead_until = [0.0]

        def trace(sending: bool, data: bytes) -> bytes:
            f = self.faults
            if not sending or f is None or not data:
                return data
            if time.monotonic() < dead_until[0] or f.draw("drop"):
                return b""
            if f.draw("disconnect"):
                if line:
                    dead_until[0] = time.monotonic() + DEAD_S
                elif server_box:
                    asyncio.get_running_loop().call_soon(_close_connections, server_box[0])
                return b""
            if corrupt and f.draw("corrupt"):
                buf = bytearray(data)
                buf[f.choice("corrupt", len(buf))] ^= 1 + f.choice("corrupt", 255)
                return bytes(buf)
            return data

        return trace, server_box


def _close_connections(server: Any) -> None:
    for conn in list(server.active_connections.values()):
        conn.close()


def _check_unit(normals: np.ndarray) -> None:
    """BadInput unless every approach normal is a unit vector."""
    norm = np.linalg.norm(normals, axis=1)
    if (np.abs(norm - 1.0) > UNIT_TOLERANCE).any():
        raise BadInput("approach normal is not a unit vector")


class _Handler(ServerRequestHandler):
    """One connection of a server: serves only :data:`FUNCTION_CODES` (else exception 1) and
    only the server's unit id (TCP: exception 11 for another; a serial bus: silence), and
    lets the register hook know which connection asks (:data:`_CLIENT`)."""

    def __init__(self, owner: Any, unit: int, state: ModbusInstrumentState) -> None:
        super().__init__(owner, owner.trace_packet, owner.trace_pdu, owner.trace_connect)
        self.unit = unit
        self.state = state

    async def handle_request(self) -> None:
        pdu = self.last_pdu
        if not pdu:
            return
        if pdu.dev_id != self.unit:
            if isinstance(self.server, ModbusTcpServer):  # on a serial bus: not for us
                self._exception(pdu, ExcCodes.GATEWAY_NO_RESPONSE)
            return
        if pdu.function_code not in FUNCTION_CODES:
            self._exception(pdu, ExcCodes.ILLEGAL_FUNCTION)
            return
        _CLIENT.set(self)
        await super().handle_request()

    def _exception(self, pdu: Any, code: ExcCodes) -> None:
        response = ExceptionResponse(pdu.function_code, code)
        response.transaction_id = pdu.transaction_id
        response.dev_id = pdu.dev_id
        self.server_send(response, self.last_addr)

    def callback_disconnected(self, exc: Exception | None) -> None:
        super().callback_disconnected(exc)
        self.state.controller.release(self)


def _serving(cls: type, unit: int, state: ModbusInstrumentState) -> type:
    """``cls`` (a pymodbus server class) whose connections are :class:`_Handler`."""

    class Server(cls):  # type: ignore[misc, valid-type]
        def callback_new_connection(self) -> _Handler:
            return _Handler(self, unit, state)

    Server.__name__ = f"Toothscan{cls.__name__}"
    return Server


def _listen_error(host: str, port: int) -> str:
    """Why a TCP port cannot be listened on (pymodbus reports only that it failed)."""
    import socket

    try:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            probe.bind((host, port))
    except OSError as exc:
        return exc.strerror or str(exc)
    except (TypeError, ValueError) as exc:
        return str(exc)
    return "the address was refused"


class ModbusSimServer:
    """Modbus TCP and RTU servers for one instrument state, on a background asyncio loop."""

    def __init__(self, state: ModbusInstrumentState) -> None:
        self.state = state
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, daemon=True,
                                        name="modbus-server")
        self._thread.start()
        self._servers: list[Any] = []

    def _run(self, coro: Any, timeout: float = 10.0) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def add_tcp(self, host: str = "127.0.0.1", port: int = 0, unit: int = 1) -> tuple[str, int]:
        """Serve Modbus TCP; returns the bound (host, port)."""

        async def start() -> tuple[str, int]:
            trace, box = self.state.tracer(corrupt=False)
            server = _serving(ModbusTcpServer, unit, self.state)
            srv = server(self.state.device(unit), address=(host, port), trace_packet=trace)
            box.append(srv)
            try:
                await srv.serve_forever(background=True)
            except (RuntimeError, OSError) as exc:
                raise BadInput(f"modbus-tcp: cannot listen on {host}:{port} "
                               f"({_listen_error(host, port)})") from exc
            self._servers.append(srv)
            return srv.transport.sockets[0].getsockname()[:2]

        return self._run(start())

    def add_rtu(self, port: str, baud: int = 115200, unit: int = 1) -> str:
        """Serve Modbus RTU on a tty path or on ``socket://host:port`` (port 0: a free one)."""

        async def start() -> str:
            trace, box = self.state.tracer(corrupt=True, line=not port.startswith("socket://"))
            server = _serving(ModbusSerialServer, unit, self.state)
            srv = server(self.state.device(unit), framer=FramerType.RTU, port=port,
                         baudrate=baud, trace_packet=trace, reconnect_delay=0.1)
            box.append(srv)
            try:
                await srv.serve_forever(background=True)
            except RuntimeError:
                raise BadInput(f"modbus-rtu: cannot open {port}") from None
            self._servers.append(srv)
            if port.startswith("socket://"):
                host, p = srv.transport.sockets[0].getsockname()[:2]
                return f"socket://{host}:{p}"
            return port

        return self._run(start())

    def stop(self) -> None:
        """Stop motion and every server; release the ports; end the loop thread."""
        self.state.stop()

        async def shutdown() -> None:
            for srv in self._servers:
                await srv.shutdown()
            self._servers.clear()
            pending = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for task in pending:  # e.g. replies held back by the delay fault
                task.cancel()
            await asyncio.gather(*pending, return_exceptions=True)

        if self.loop.is_running():
            try:
                self._run(shutdown())
            finally:
                self.loop.call_soon_threadsafe(self.loop.stop)
                self._thread.join(timeout=5)
        self.loop.close()
