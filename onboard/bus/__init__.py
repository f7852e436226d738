"""The CAN bus: message definitions (``superball.dbc``), encoding/decoding, transports."""
