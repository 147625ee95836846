"""``python -m nsbc_rt``: the ``nsbc-rt`` command line (:func:`nsbc_rt.cli.main`)."""

import sys

from nsbc_rt.cli import main

if __name__ == "__main__":
    sys.exit(main())
