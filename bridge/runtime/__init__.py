"""Binding one device to its buses: streams, the node runtime (virtual and real time), schedulers, host link."""
