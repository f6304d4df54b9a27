"""What goes in and out of usvs: frame sources, recordings, results and their files.

- frames in: :mod:`~usvs.pipeline.io.sources` (image folders, multi-page TIFF, video, DICOM cine,
  usvs sequences, PLUS recordings), :mod:`~usvs.pipeline.io.dicom`, :mod:`~usvs.pipeline.io.plus`
  (PLUS / 3D Slicer tracked sequences, read lazily; header in :mod:`~usvs.pipeline.io.plus_header`,
  random access into the zlib stream in :mod:`~usvs.pipeline.io.inflate`),
  :mod:`~usvs.pipeline.io.igtl` (OpenIGTLink, the live link);
- tracked points out: :mod:`~usvs.pipeline.io.tracks` (``usvs track``: detection, tracking, the CSV);
- runs out: :mod:`~usvs.pipeline.io.sequence` (rendered PNG + ``sequence.jsonl``),
  :mod:`~usvs.pipeline.io.plus_write` / :mod:`~usvs.pipeline.io.plus_record` (PLUS sequences),
  :mod:`~usvs.pipeline.io.recording` (Rerun), :mod:`~usvs.pipeline.io.layouts` (its blueprints),
  :mod:`~usvs.pipeline.io.live` (``--spawn`` / ``--connect`` / ``--serve``),
  :mod:`~usvs.pipeline.io.screenshot`, :mod:`~usvs.pipeline.io.plots` (the papers' figures as PNG),
  :mod:`~usvs.pipeline.io.jsonout` (strict JSON);
- safety: :mod:`~usvs.pipeline.io.paths` (no output over an input),
  :mod:`~usvs.pipeline.io.native_stderr` (C libraries' stderr caught into the one error line).
"""
