"""``toothscan instrument URL identify|status|home``: a quick check at the machine."""

from __future__ import annotations

import click

from toothscan.drivers.instrument import InstrumentError


@click.command()
@click.argument("url")
@click.argument("action", type=click.Choice(["identify", "status", "home"]))
def instrument(url: str, action: str) -> None:
    """Connect to the instrument at URL and identify it, show its status, or home it.

    URL: serial:///dev/ttyUSB0?baud=115200, socket://HOST:PORT, modbus+tcp://HOST:PORT?unit=1,
    modbus+rtu:///dev/ttyUSB1?baud=115200, modbus+rtu://socket://HOST:PORT,
    ipp://HOST:PORT?tool=NAME (I++ DME) or sim://?...
    """
    from toothscan.instruments import connect_instrument

    inst = connect_instrument(url)  # BadInput (exit 2) if it cannot be reached
    try:
        if action == "identify":
            for key, value in inst.identify().to_dict().items():
                click.echo(f"{key}: {value}")
        elif action == "status":
            st = inst.status()
            click.echo(f"state: {st.state}")
            click.echo(f"homed: {'yes' if st.homed else 'no'}")
            click.echo(f"probe_radius: {st.probe_radius:g} mm")
            click.echo("position: " + ", ".join(f"{v:.4f}" for v in st.position) + " mm")
            if st.alarm_code:
                click.echo(f"alarm: {st.alarm_code} {st.alarm_text}")
        else:
            inst.home()
            click.echo("homed")
    except InstrumentError as exc:
        click.echo(f"toothscan: instrument: {exc}", err=True)
        raise SystemExit(1) from None
    finally:
        inst.close()
