"""``python -m pirem.diagnose``: see :mod:`pirem.diagnose.cli`."""
import sys

from pirem.diagnose.cli import main

sys.exit(main())
