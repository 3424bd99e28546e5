"""Run recordings in MCAP (python-can writer/reader plugins, the recorder, the reader) and CAN log files."""
