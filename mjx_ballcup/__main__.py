import sys

from mjx_ballcup.cli import main

sys.exit(main())
