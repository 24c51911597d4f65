"""An OCPP 2.0.1 gateway: a CSMS that charging stations connect to, bridged to the evfleet bus (docs/ocpp.md)."""
