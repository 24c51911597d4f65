"""An OCPP gateway: a CSMS that 2.0.1 and 1.6J charging stations connect to, bridged to the bus (docs/ocpp.md)."""
