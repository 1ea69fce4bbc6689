"""`python -m sitl_mock` = the `sitl-mock` console script."""

import sys

from sitl_mock.cli import main

sys.exit(main())
