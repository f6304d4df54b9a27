"""The servo loops: measure -> features -> law -> robot -> record, one iteration per image.

- :mod:`~usvs.pipeline.servo.loop`: what both loops share, the seam for a lab's own scanner and
  tracker (:class:`~usvs.pipeline.servo.loop.Measurement`, ``Prediction``, the hold rules, identity
  scoring, the runner);
- :mod:`~usvs.pipeline.servo.probe`: probe guidance (Krupa & Chaumette 2006), controller
  ``ProbeServo`` and simulated loop ``ProbeLoop``; :mod:`~usvs.pipeline.servo.probe_sensing` (the
  simulated scanner and the crossings' measurement), :mod:`~usvs.pipeline.servo.probe_scenario`,
  :mod:`~usvs.pipeline.servo.probe_summary` (the run's figures, computed as it goes);
- :mod:`~usvs.pipeline.servo.instrument`: instrument guidance through a trocar (Vitrani et al.
  2007), ``InstrumentServo`` and ``InstrumentLoop``; :mod:`~usvs.pipeline.servo.instrument_sensing`,
  :mod:`~usvs.pipeline.servo.instrument_scenario`, :mod:`~usvs.pipeline.servo.instrument_summary`;
- :mod:`~usvs.pipeline.servo.calibration`: the automatic spatial calibration (Krupa & Chaumette,
  section 1);
- :mod:`~usvs.pipeline.servo.timing` (image rate, latency, the ``[timing]`` / ``[safety]`` tables),
  :mod:`~usvs.pipeline.servo.faults` (fault injection), :mod:`~usvs.pipeline.servo.live` (the loops
  closed over OpenIGTLink);
- ``scenarios/*.toml``: the built-in tasks (``usvs scenes`` lists them).
"""
