"""The fault matrix: seeded flights with one fault each, judged by what crossed the link (the
relay's witness), the vehicle's own counters and the logs (``groundstation faults``)."""
