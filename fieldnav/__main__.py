import sys

from fieldnav.cli import main

sys.exit(main())
