"""usvs.pipeline: the eyes and the loop.  Frame sources and sinks, recording, the ``usvs`` command line
and the benchmarks.  The only package that imports both ``render`` and ``control``."""
