"""Probe calibration from a tracked recording: PLUS N-wire phantoms (fCal) and Krupa & Chaumette's
crossed strings; exports in PLUS's and ITK's formats."""
