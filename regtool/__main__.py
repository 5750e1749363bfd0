import sys

from regtool.cli import main

sys.exit(main())
