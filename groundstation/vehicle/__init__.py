"""The vehicle over MAVLink: the link (pymavlink codec on asyncio UDP / serial, TIMESYNC), commands
with ACKs and retries and parameters (``commands``), the ``VehicleState`` kept from telemetry
(``state``), the read-only preflight check (``preflight``: readiness, ``groundstation check``) and
the MAVSDK check (``mavsdk_check``, an independent client answering with the same report).

May import: ``groundstation.wire``, ``groundstation.exit_codes``, ``groundstation.storage`` (JSON
values of a check report). Never ``flight`` (a flight uses a vehicle, not the other way round),
never jax.
"""
