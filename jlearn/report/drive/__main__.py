"""`python -m jlearn.report.drive`: the driving study's tables (see jlearn.report.drive.main)."""

import sys

from jlearn.report.drive import main

if __name__ == "__main__":
    sys.exit(main())
