"""``python -m usvs``: the ``usvs`` command line."""
import sys

from usvs.pipeline.cli import main

sys.exit(main())
