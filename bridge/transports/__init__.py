"""Where frames travel: bus maps, the in-process link, the hub and its client, SLCAN, fault injection.

Everything here is a python-can bus or works on python-can buses; nothing here knows a device.
"""
