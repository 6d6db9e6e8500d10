"""toothscan simulator: a virtual gear measuring instrument (docs/simulator.md).

:class:`~toothscan.simulator.instrument.SimInstrument` is an Instrument in this process
(``sim://``, opened by :func:`~toothscan.simulator.url.open_sim`) and the machine behind the
protocol servers (:mod:`~toothscan.simulator.serve`): serial protocol on a pseudo-terminal
or TCP, Modbus TCP and RTU.
"""
