"""usvs.control: the brain.  Features, interaction matrices, control laws, estimators, robot layer.

Pure functions over numpy arrays; it never imports ``render`` or ``pipeline``.  The probe-guidance
(Krupa & Chaumette 2006) and instrument-guidance (Vitrani et al. 2007) controllers land here.
"""
