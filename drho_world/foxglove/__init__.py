"""A run seen in Foxglove: drho messages as Foxglove scene, laser-scan, transform, log and
time-series messages (``scene``), served live over the Foxglove SDK's WebSocket server (``live``)
or written to an MCAP file Foxglove opens as it is (``export``)."""
