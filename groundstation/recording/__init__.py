"""The flight recorder: MCAP + Rerun off the 100 Hz path (``recorder``), the MCAP file
(``mcap_file``: schemas, writer sink, reader, recovery), the Rerun recording (``rrd_file``) and
the flight folder (``log_folder``).

May import: ``groundstation.wire``, ``storage``, ``exit_codes``. Never ``flight``, ``vehicle``,
``postflight`` or ``research`` (what it records comes to it as values), never jax.
"""
